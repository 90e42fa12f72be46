"""Held-out evaluation: whole episodes, the same for a champion and the baselines.

The rules draw each episode's launches up front from its key (flight n takes launch n of the
pool), so agents that meet the same episode keys meet the same flights whatever they do. Here
E held-out episodes are flown by every policy in one batch (champions, R random genomes, a
still arm and, with the "intercept" observation, a scripted interceptor), each exactly as long
as an episode of training (the champion's RunConfig.episode_steps; PAPER_EPISODE_STEPS for the
paper's 60 s). Every flight that ends within the episode counts; the one still in the air at
its end does not. Half the episodes have the cannon on the left, half on the right (each half
flown with the rules' cannon_side fixed).

How many episodes: enough that the *expected* number of completed flights per agent is at
least `flights` (EXPECTED_FLIGHT_STEPS a flight, a conservative guess), fixed before anything
is flown. Not "fly until N flights": that would make the episodes, and so every policy's
numbers, depend on which other policies share the batch, and evaluate.py and results.py
would fly different flights. Each policy's report says how many flights it completed.

Each flight's outcome and its arm contacts are read off the per-step event trace: a flight
ends at the step where one outcome event fires, and the arm contacts since the previous end
belong to it. Its launch (shape, aim, speed) is the rules' own pool, drawn again from the
episode's key (launch.reset_episode, launch.flight_launch), and checked against the trace.

What the flights say (shares with their intervals, slices, paired tests) and how that prints:
shaper.report.

Held-out keys are split from fold_in(key(seed), HELD_OUT_TAG). Training's episode keys are split
from split(fold_in(key(seed), generation))[1], a key made by split, never by fold_in alone, so
the two sets can only meet through a collision of the PRNG's hash.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from shaper import policy as policy_lib
from shaper import launch as launch_lib, rules
from shaper import scene as scene_lib
from shaper import sim
from shaper.checkpoints import load_champion
from shaper.settings import RunConfig
from shaper.usage import Range, check_settings, declared

HELD_OUT_TAG = 0x48454C44  # "HELD"
BACKENDS = ("cpu", "mjx")
# Baselines flown beside the champions: random networks, a still arm and, where the observation
# has the inputs it needs, the scripted interceptor (policy.Interceptor).
BASELINES = ("random", "still", "interceptor")
# A flight ends in one of the rules' outcomes, or "nan" where the physics blew up (the
# episode's later flights are then never flown).
ENDS = rules.OUTCOMES + ("nan",)
_END_EVENTS = np.array([rules.EVENTS.index(e) for e in ENDS])
_ARM = rules.EVENTS.index("arm_contact")
PAPER_EPISODE_STEPS = 60 * scene_lib.CONTROL_HZ     # the paper's 60 s episodes: 7,200 steps
# For sizing the evaluation: control steps a completed flight is expected to take. A still arm
# and random networks complete 5.8-7.5 flights per 10 s episode (1.3-1.7 s a flight, the
# unfinished last one included); 2 s leaves room for policies that keep polygons up longer.
EXPECTED_FLIGHT_STEPS = 2 * scene_lib.CONTROL_HZ
# Cannon sides, each flown by half the episodes: a cannon on the left fires right.
SIDES = ("left", "right")

# Every numeric setting of EvalConfig, checked by its __post_init__ (shaper.usage); the
# bounds, far past any real evaluation, are the run's own where they are the same setting.
RUN_RANGES = declared(RunConfig, "range")
EVAL_RANGES = {
    "flights": Range(1, 10_000_000, integer=True),
    "episode_steps": dataclasses.replace(RUN_RANGES["episode_steps"], optional=True,
                                         note="or None for the champion's training length"),
    "seed": RUN_RANGES["seed"],
    "random_genomes": Range(0, 10_000, integer=True, note="0: no random baseline"),
    "episodes_per_run": Range(1, 100_000, integer=True),
    "threads": dataclasses.replace(RUN_RANGES["threads"], optional=True,
                                   note="None or 0: all cores"),
}


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Settings of a held-out evaluation."""

    flights: int = 5000              # N: completed flights aimed at per agent (sets the episodes)
    episode_steps: int | None = None  # control steps an episode; None: the champion's training's
    seed: int = 0
    random_genomes: int = 8          # the random baseline pools this many seeded genomes
    # Episodes per backend call: the per-step trace holds agents x episodes x steps rows
    # (about 70 bytes each: 60 MB for 12 agents x 10 episodes x 7,200 steps).
    episodes_per_run: int = 10
    backend: str = "cpu"
    threads: int | None = None       # cpu backend; None: all cores
    scripted: bool = True            # fly the scripted interceptor too, where the inputs allow

    def __post_init__(self):
        check_settings(self, EVAL_RANGES)
        if self.backend not in BACKENDS:
            raise ValueError(f"backend={self.backend!r}: choose one of {BACKENDS}")

    def steps(self, trained_steps: int) -> int:
        """The episode length: episode_steps, or else the champion's `trained_steps`."""
        return self.episode_steps or int(trained_steps)

    def episodes(self, steps: int) -> int:
        """Episodes of `steps` control steps whose expected completed flights reach `flights`,
        rounded up to an even number (half per cannon side)."""
        per_episode = steps / EXPECTED_FLIGHT_STEPS
        return 2 * math.ceil(self.flights / per_episode / 2)


def closing_config(flights: int, backend: str, seed: int = 0) -> EvalConfig:
    """The flights a run's end flies on its own backend ("cpu" or "mjx"; scripts/evolve.py's
    closing report, results.choose_champion's validation): the champions alone, no baselines;
    on mjx 1,000 episodes a backend call, so that one call fills the card."""
    return EvalConfig(flights=flights, seed=seed, random_genomes=0, scripted=False,
                      backend=backend, episodes_per_run=1000 if backend == "mjx" else 10)


def parse_episode_steps(text: str) -> int:
    """An episode length as the scripts take it: an integer, or "paper" (PAPER_EPISODE_STEPS)."""
    if text == "paper":
        return PAPER_EPISODE_STEPS
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"episode steps {text!r}: give an integer or 'paper'") from None


def add_flags(parser: argparse.ArgumentParser, trained: str) -> None:
    """The held-out episodes' flags that every evaluating script takes, with EvalConfig's
    defaults: --flights, --episode-steps (`trained` names whose training episodes it defaults
    to: "the checkpoint's"), --seed, --random-genomes and --threads."""
    d = EvalConfig()
    parser.add_argument("--flights", type=int, default=d.flights,
                        help="completed held-out flights aimed at per agent: sets the number of "
                             "episodes")
    parser.add_argument("--episode-steps", type=_episode_steps_flag, default=d.episode_steps,
                        help="control steps per episode: an integer, or 'paper' (the paper's 60 s, "
                             f"{PAPER_EPISODE_STEPS}) (default: {trained} training episodes)")
    parser.add_argument("--seed", type=int, default=d.seed, help="picks the held-out flights")
    parser.add_argument("--random-genomes", type=int, default=d.random_genomes,
                        help="random-weight agents of the random baseline (0: none; the baselines "
                             "fly the same flights for a given --seed and physics, so one report "
                             "of them serves every champion)")
    parser.add_argument("--threads", type=int, help="cpu backend threads (default: all cores)")


def _episode_steps_flag(text: str) -> int:
    """--episode-steps as argparse reads it: parse_episode_steps, its message kept."""
    try:
        return parse_episode_steps(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


# ------------------------------------------------------------------------------ building blocks

@functools.lru_cache(maxsize=8)  # two cannon sides at two physics steps, and spares
def cached_backend(name: str, physics: scene_lib.Physics, rules_config: rules.RulesConfig,
                   threads: int | None = None):
    """One backend per setting, reused: its jitted steps are compiled for the instance."""
    return sim.make_backend(name, scene_lib.load(physics), rules_config, threads=threads)


@functools.lru_cache(maxsize=8)
def cached_policy(policy_config: policy_lib.PolicyConfig):
    """The network's policy function, one object per config (jit caches compile on it)."""
    return policy_lib.make_policy(policy_config)


@functools.lru_cache(maxsize=8)
def mixed_policy(policy_config: policy_lib.PolicyConfig, rules_config: rules.RulesConfig):
    """policy_lib.Mixed of the network and, where the observation allows, the scripted
    interceptor (else a still arm): params {"genome": (G,), "still": bool, "scripted": bool}."""
    interceptor = (policy_lib.Interceptor(rules_config, max_rate=policy_config.max_rate)
                   if policy_lib.interceptor_can_read(rules_config) else policy_lib.Still())
    return policy_lib.Mixed(cached_policy(policy_config), interceptor)


def held_out_keys(seed: int, episodes: int):
    """(episodes,) PRNG keys of the held-out episodes for `seed`."""
    return jax.random.split(jax.random.fold_in(jax.random.key(seed), HELD_OUT_TAG), episodes)


def random_genomes(policy_config: policy_lib.PolicyConfig, seed: int, count: int):
    """(count, G) seeded random genomes, drawn as the training's first population is."""
    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), HELD_OUT_TAG), 1)
    return np.asarray(policy_lib.init_population(policy_config, key, count))


def split_flights(events, flights: int | None = None, ending=ENDS):
    """The completed flights of each simulation, from a per-step event trace.

    events: (..., T, len(EVENTS)) int. flights: slots per simulation (None: as many as the
    simulation with most completed flights has, at least 1). ending: the ENDS that end a
    flight under the rules flown (rules.RulesConfig.flight_ends, and "nan"); the others are
    hits during a flight. Returns a dict of (..., flights) arrays:
      end:      int index into ENDS, -1 where no flight ended (not within T steps, or never
                flown after a "nan" end: the blown-up simulation is dead)
      contacts: arm contacts of the flight
      step:     the control step the flight ended at (-1: not ended)
    and hits: (..., flights, len(ENDS)) the flight's hits of each of ENDS not in `ending`."""
    events = np.asarray(events)
    lead, steps = events.shape[:-2], events.shape[-2]
    ends_flight = np.isin(np.array(ENDS), list(ending))
    ends = events[..., _END_EVENTS] * ends_flight        # (..., T, len(ENDS))
    cum_hits = np.cumsum(events[..., _END_EVENTS] * ~ends_flight, axis=-2).reshape(
        (-1, steps, len(ENDS)))
    per_step = ends.sum(-1)
    if per_step.max(initial=0) > 1:
        raise RuntimeError("a control step ended a flight in more than one way")
    end_kind = np.where(per_step > 0, ends.argmax(-1), -1).reshape(-1, steps)
    cum_contacts = np.cumsum(events[..., _ARM], axis=-1).reshape(-1, steps)
    if flights is None:
        flights = max(1, int((end_kind >= 0).sum(-1).max(initial=0)))
    out = {k: np.full((end_kind.shape[0], flights), -1, np.int64) for k in ("end", "step")}
    out["contacts"] = np.zeros((end_kind.shape[0], flights), np.int64)
    hits = np.zeros((end_kind.shape[0], flights, len(ENDS)), np.int64)
    for i in range(end_kind.shape[0]):
        at = np.flatnonzero(end_kind[i] >= 0)[:flights]
        n = len(at)
        out["end"][i, :n] = end_kind[i, at]
        out["step"][i, :n] = at
        out["contacts"][i, :n] = np.diff(np.r_[0, cum_contacts[i, at]])
        hits[i, :n] = np.diff(np.concatenate([np.zeros((1, len(ENDS)), np.int64),
                                              cum_hits[i, at]]), axis=0)
    out = {k: v.reshape(lead + (flights,)) for k, v in out.items()}
    out["hits"] = hits.reshape(lead + (flights, len(ENDS)))
    return out


def flight_ends(rules_config: rules.RulesConfig) -> tuple:
    """The ENDS that end a flight under `rules_config`: its flight_ends and "nan"."""
    return rules_config.flight_ends + ("nan",)


def cannon_sides(rules_config: rules.RulesConfig) -> tuple:
    """The cannon sides an evaluation flies, each for an equal share of its episodes: both for
    rules that draw the side, else the rules' own (the original's fixed cannon)."""
    return SIDES if rules_config.cannon_side == "random" else (rules_config.cannon_side,)


@functools.lru_cache(maxsize=8)
def _episode_starts(rules_config: rules.RulesConfig):
    """jit(keys (n,) -> (Episode, pool)) of the rules' reset, batched over episodes."""
    def start(consts, keys):
        episode, pool, _, _ = jax.vmap(lambda k: launch_lib.reset_episode(rules_config, consts, k))(keys)
        return episode, pool
    return jax.jit(start)


def flight_launches(rules_config: rules.RulesConfig, consts: rules.Consts, keys, flights: int):
    """What the rules launch in each episode: the cannon's side and height (n,) and the launch
    of each of the first `flights` flights (a Launch of numpy arrays (n, flights)), drawn again
    from the episode keys (n,) as every backend draws them."""
    episode, pool = jax.tree.map(np.asarray, _episode_starts(rules_config)(consts, keys))
    per_episode = [launch_lib.flight_launch(rules_config, jax.tree.map(lambda x: x[i], pool),
                                       np.arange(flights)) for i in range(len(keys))]
    launch = jax.tree.map(lambda *x: np.stack(x), *per_episode)
    return episode.fires_right, episode.cannon_pos[:, 1], launch



# ------------------------------------------------------------------------------ the evaluation

@dataclasses.dataclass
class Evaluation:
    """Per-flight results of every agent over A agents, E episodes and F flight slots (the
    most flights any agent completed in an episode).

    agents: the policy name of each agent row (random genomes share "random"). What it says:
    shaper.report.to_json."""

    config: EvalConfig        # episode_steps resolved
    agents: list
    end: np.ndarray           # (A, E, F) index into ENDS; -1: no flight ended in this slot
    contacts: np.ndarray      # (A, E, F) arm contacts of the flight
    shape: np.ndarray         # (E, F) the launch of flight f of episode e: shape index,
    aim: np.ndarray           # (E, F) direction, radians,
    speed: np.ndarray         # (E, F) and speed, m/s (the same for every agent)
    fires_right: np.ndarray   # (E,) the cannon stood on the left
    cannon_height: np.ndarray  # (E,) m
    physics: scene_lib.Physics
    rules_config: rules.RulesConfig
    shapes: tuple
    checkpoint: str | None = None
    # (A, E, F, len(ENDS)) hits of the continuing outcomes during each flight (the original's
    # safe wall and cannon score without ending it); None: zeros.
    hits: np.ndarray | None = None
    # (A, E, len(EVENTS)) every event of each whole episode, the flight still in the air at its
    # end included (a policy that holds a polygon for good completes few flights); None: unknown.
    episode_counts: np.ndarray | None = None

    @property
    def completed(self) -> np.ndarray:
        """(A, E, F) bool: the agent completed this flight (it counts)."""
        return self.end >= 0

    def rows(self, name: str) -> list:
        """The agent rows of policy `name` (KeyError: no such policy)."""
        rows = [i for i, a in enumerate(self.agents) if a == name]
        if not rows:
            raise KeyError(f"no policy {name!r}: the evaluation has {list(dict.fromkeys(self.agents))}")
        return rows



def evaluate(config: EvalConfig, champion=None, physics: scene_lib.Physics | None = None,
             rules_config: rules.RulesConfig | None = None,
             policy_config: policy_lib.PolicyConfig | None = None,
             checkpoint: str | None = None, log=None, champions: dict | None = None) -> Evaluation:
    """Fly the held-out episodes with `champion` (a genome (G,), or None), `config.random_genomes`
    random genomes and a still arm, all in the same batches.

    champions: instead of `champion`, several named genomes {name: (G,)} (a sweep's champions,
    which share one network), each reported under its name.
    physics / rules_config / policy_config: the scene, rules and network (default: RunConfig's
    defaults; pass the champion's own). config.episode_steps None: RunConfig's default length
    (evaluate_checkpoint and results.evaluate_runs pass the champion's). log: called with
    progress lines, if given."""
    defaults = RunConfig()
    physics = physics or defaults.physics
    rules_config = rules_config or defaults.rules
    policy_config = policy_config or defaults.policy_config()
    config = dataclasses.replace(config, episode_steps=config.steps(defaults.episode_steps))
    policy = mixed_policy(policy_config, rules_config)

    if champion is not None and champions:
        raise ValueError("give champion or champions, not both")
    champions = dict(champions or ({} if champion is None else {"champion": champion}))
    clash = set(champions) & set(BASELINES)
    if clash:
        raise ValueError(f"champion names {sorted(clash)}: {BASELINES} are the baselines")
    genomes = [np.asarray(g, np.float32)[None] for g in champions.values()]
    agents = list(champions)
    if config.random_genomes:
        genomes.append(random_genomes(policy_config, config.seed, config.random_genomes))
        agents += ["random"] * config.random_genomes
    scripted = ["interceptor"] if config.scripted and policy_lib.interceptor_can_read(rules_config) else []
    for name in ["still"] + scripted:
        genomes.append(np.zeros((1, policy_config.n_genes), np.float32))
        agents.append(name)
    params = {"genome": jnp.asarray(np.concatenate(genomes)),
              "still": jnp.asarray(np.array(agents) == "still"),
              "scripted": jnp.asarray(np.array(agents) == "interceptor")}

    steps, E = config.episode_steps, config.episodes(config.episode_steps)
    keys = held_out_keys(config.seed, E)
    chunks = []   # per backend call: (episodes, flights dict, fires_right, height, launch)
    sides = cannon_sides(rules_config)
    for side, episodes in zip(sides, np.array_split(np.arange(E), len(sides))):
        side_rules = dataclasses.replace(rules_config, cannon_side=side)
        backend = cached_backend(config.backend, physics, side_rules, config.threads)
        consts = rules.make_consts(backend.scene)
        chunk = min(config.episodes_per_run, len(episodes))
        for at in range(0, len(episodes), chunk):
            these = episodes[at: at + chunk]
            n = len(these)
            # Pad to the chunk size with repeats: one batch shape, one compile.
            _, trace = backend.run(policy, params, keys[np.resize(these, chunk)], steps,
                                   record=True)
            flights = split_flights(trace["events"][:, :n], ending=flight_ends(rules_config))  # (A, n, F)
            fires_right, height, launch = flight_launches(side_rules, consts, keys[these],
                                                          flights["end"].shape[-1])
            _check_launches(trace, n, flights, fires_right, height, launch)
            flights["episode_counts"] = np.asarray(trace["events"][:, :n]).sum(axis=2)
            chunks.append((these, flights, fires_right, height, launch))
            if log:
                log(f"  episodes {these[0]}..{these[-1]} of {E} (cannon {side}), {steps} steps")

    A, F = len(agents), max(f["end"].shape[-1] for _, f, *_ in chunks)
    out = {"end": np.full((A, E, F), -1), "contacts": np.zeros((A, E, F), np.int64),
           "hits": np.zeros((A, E, F, len(ENDS)), np.int64),
           "episode_counts": np.zeros((A, E, len(rules.EVENTS)), np.int64)}
    launch_out = {k: np.zeros((E, F), dtype) for k, dtype in
                  (("shape", np.int64), ("aim", np.float64), ("speed", np.float64))}
    fires_right, height = np.zeros(E, bool), np.zeros(E)
    for these, flights, right, h, launch in chunks:
        f = flights["end"].shape[-1]
        out["end"][:, these, :f] = flights["end"]
        out["contacts"][:, these, :f] = flights["contacts"]
        out["hits"][:, these, :f] = flights["hits"]
        out["episode_counts"][:, these] = flights["episode_counts"]
        fires_right[these], height[these] = right, h
        # Slots beyond this chunk's most flights stay unflown; their launches are not needed.
        for k, x in (("shape", launch.shape), ("aim", launch.angle), ("speed", launch.speed)):
            launch_out[k][these, :f] = x
    return Evaluation(config=config, agents=agents, fires_right=fires_right,
                      cannon_height=height, physics=physics, rules_config=rules_config,
                      shapes=backend.scene.shapes, checkpoint=checkpoint, **out, **launch_out)


def _check_launches(trace, n: int, flights: dict, fires_right, height, launch):
    """Raise RuntimeError unless the backend flew what the rules' redrawn pool says: the
    cannon's place, and each completed flight's shape and aim (the trace records them after
    any relaunch, so the launch of a flight ending at step s is the one recorded at s - 1)."""
    placed = trace["placement"].cannon_pos[:n]
    if not (np.array_equal(placed[:, 0] < 0, fires_right) and np.allclose(placed[:, 2], height)):
        raise RuntimeError("the backend placed the cannon elsewhere than the rules' reset")
    step = flights["step"]
    seen = (flights["end"] >= 0) & (step >= 1)
    at = np.maximum(step - 1, 0)
    shape = np.take_along_axis(np.asarray(trace["shape"])[:, :n], at, axis=2)
    aim = np.take_along_axis(np.asarray(trace["aim"])[:, :n], at, axis=2)
    same = (shape == launch.shape[None]) & np.isclose(aim, launch.angle[None], atol=1e-5)
    if not (same | ~seen).all():
        raise RuntimeError("a flight's launch differs from the rules' pool for its episode key")




def flown_physics(physics: scene_lib.Physics, substeps: int | None = None,
                  today: bool = False) -> scene_lib.Physics:
    """The physics a champion trained under `physics` is flown with: with `today`, the step,
    solver and servo settings of today's default (scene.PHYSICS_BEFORE names them) in place of
    its own; `substeps` then overrides the step (a finer re-check)."""
    if today:
        default = scene_lib.Physics()
        physics = dataclasses.replace(physics, **{f: getattr(default, f)
                                                  for f in scene_lib.PHYSICS_BEFORE})
    if substeps is not None:
        physics = dataclasses.replace(physics, substeps=int(substeps))
    return physics


def evaluate_checkpoint(checkpoint, config: EvalConfig = EvalConfig(), substeps: int | None = None,
                        log=None, genome: str = "best", today: bool = False) -> Evaluation:
    """Evaluate a checkpoint's champion (None: only the baselines) under its own RunConfig's
    physics, rules, network and episode length; `substeps` and `today` change the physics
    (flown_physics), config.episode_steps the episode length. genome: "best" (the champion)
    or "mean" (an evolution strategy's distribution mean; checkpoints.load_champion)."""
    champion, run_config = None, RunConfig()
    if checkpoint is not None:
        loaded = load_champion(checkpoint, genome)
        champion, run_config = loaded.genome, loaded.config
    physics = flown_physics(run_config.physics, substeps, today)
    config = dataclasses.replace(config, episode_steps=config.steps(run_config.episode_steps))
    return evaluate(config, champion, physics=physics, rules_config=run_config.rules,
                    policy_config=run_config.policy_config(),
                    checkpoint=None if checkpoint is None else str(checkpoint), log=log)
