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

Every share comes with its 95 % Wilson interval, over all flights and per slice (cannon side,
cannon height and launch speed in thirds of their ranges, shape, flight index in the episode);
two policies are compared by McNemar's mid-p test on the flights both completed.

Held-out keys are split from fold_in(key(seed), HELD_OUT_TAG). Training's episode keys are split
from split(fold_in(key(seed), generation))[1], a key made by split, never by fold_in alone, so
the two sets can only meet through a collision of the PRNG's hash.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

from shaper import policy as policy_lib
from shaper import launch as launch_lib, rules, scoring
from shaper import scene as scene_lib
from shaper import sim
from shaper import stats
from shaper.rundir import load_champion
from shaper.settings import RUN_RANGES, RunConfig
from shaper.usage import Range, check_numbers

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
# Flight index groups of the episode (1-based, inclusive; None: no upper end). The first flight
# starts with the arm at rest, hanging down; later ones find it where the last one left it.
FLIGHT_INDEX_GROUPS = ((1, 1), (2, 5), (6, 20), (21, None))
SLICE_FAMILIES = ("cannon_side", "cannon_height", "launch_speed", "shape", "flight_index")
# The outcome the paired comparisons test: the one the arm is there to prevent; and the end
# the arm is paid most for, tested too (the cannon and the safe wall are shares of their own).
COMPARED = "target_wall"
GOAL = "goal_box"


# Every numeric setting of EvalConfig, checked by its __post_init__ (shaper.usage); the
# bounds, far past any real evaluation, are the run's own where they are the same setting.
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
        check_numbers(self, EVAL_RANGES)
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


def parse_episode_steps(text: str) -> int:
    """An episode length as the scripts take it: an integer, or "paper" (PAPER_EPISODE_STEPS)."""
    if text == "paper":
        return PAPER_EPISODE_STEPS
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"episode steps {text!r}: give an integer or 'paper'") from None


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


def outcome_summary(ends) -> dict:
    """Flights, the share of each of ENDS and its 95 % Wilson interval, of ends (N,) (indices
    into ENDS). No flights: shares None, intervals [0, 1]."""
    ends = np.asarray(ends).reshape(-1)
    n = len(ends)
    counts = {e: int(np.sum(ends == i)) for i, e in enumerate(ENDS)}
    return {"flights": n,
            "outcomes": {e: (k / n if n else None) for e, k in counts.items()},
            "intervals": {e: list(stats.wilson_interval(k, n)) for e, k in counts.items()}}


def _thirds(values, bounds, unit: str):
    """(labels (3,), codes of `values` 0..2): thirds of the range `bounds` (lo, hi)."""
    lo, hi = bounds
    edges = lo + (hi - lo) * np.array([0.0, 1 / 3, 2 / 3, 1.0])
    labels = tuple(f"{a:.2f}..{b:.2f} {unit}" for a, b in zip(edges[:-1], edges[1:]))
    # A degenerate range (lo == hi) puts everything in the first third.
    codes = np.clip(np.searchsorted(edges[1:-1], values, side="right"), 0, 2) if hi > lo else \
        np.zeros(np.shape(values), int)
    return labels, codes


def flight_index_labels() -> tuple:
    return tuple(f"{a}" if a == b else (f"{a}+" if b is None else f"{a}-{b}")
                 for a, b in FLIGHT_INDEX_GROUPS)


# ------------------------------------------------------------------------------ the evaluation

@dataclasses.dataclass
class Evaluation:
    """Per-flight results of every agent over A agents, E episodes and F flight slots (the
    most flights any agent completed in an episode).

    agents: the policy name of each agent row (random genomes share "random")."""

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
        rows = [i for i, a in enumerate(self.agents) if a == name]
        if not rows:
            raise KeyError(f"no policy {name!r}: the evaluation has {list(dict.fromkeys(self.agents))}")
        return rows

    def slice_codes(self) -> dict:
        """{family: (labels, codes (E, F) int index into labels)} for SLICE_FAMILIES."""
        E, F = self.shape.shape
        per_episode = lambda x: np.broadcast_to(np.asarray(x)[:, None], (E, F))
        rc = self.rules_config
        index = np.arange(1, F + 1)
        group = np.zeros(F, int)
        for g, (lo, _) in enumerate(FLIGHT_INDEX_GROUPS):
            group[index >= lo] = g
        return {
            "cannon_side": (SIDES, per_episode(np.where(self.fires_right, 0, 1))),
            "cannon_height": _thirds(per_episode(self.cannon_height), rc.cannon_height, "m"),
            "launch_speed": _thirds(self.speed, rc.speed, "m/s"),
            "shape": (tuple(self.shapes), self.shape),
            "flight_index": (flight_index_labels(), np.broadcast_to(group, (E, F))),
        }

    def policy_stats(self, name: str) -> dict:
        """Over the completed flights of every agent of `name` (pooled): flights, outcome
        shares with 95 % intervals, arm contacts and mean score per flight under each table,
        and the same shares per slice of the flights."""
        rows = self.rows(name)
        end, done = self.end[rows], self.completed[rows]            # (agents, E, F)
        summary = outcome_summary(end[done])
        flights = summary["flights"]
        counts = np.zeros(len(rules.EVENTS))
        for i, e in enumerate(ENDS):
            counts[rules.EVENTS.index(e)] = np.sum(end[done] == i)
        counts[_ARM] = self.contacts[rows][done].sum()
        per_flight = lambda x: float(x / flights) if flights else None
        hits = {}
        for e in self.rules_config.continuing:
            flight_hits = (np.zeros(end.shape, np.int64) if self.hits is None
                           else self.hits[rows][..., ENDS.index(e)])[done]
            counts[rules.EVENTS.index(e)] += flight_hits.sum()
            with_hit = int(np.sum(flight_hits > 0))
            hits[e] = {"per_flight": per_flight(flight_hits.sum()),
                       "flights_with": with_hit / flights if flights else None,
                       "interval": list(stats.wilson_interval(with_hit, flights))}
        slices = {family: [dict(slice=label, **outcome_summary(end[done & (codes == i)]))
                           for i, label in enumerate(labels)]
                  for family, (labels, codes) in self.slice_codes().items()}
        per_episode = None
        if self.episode_counts is not None:
            c = self.episode_counts[rows].reshape(-1, len(rules.EVENTS)).astype(float)
            c[:, rules.EVENTS.index("launches")] += 1      # the trace holds the relaunches
            score = lambda t: scoring.points(c, scoring.table_weights(t))
            mean_ci = lambda x: [float(x.mean()), float(1.96 * x.std(ddof=1) / np.sqrt(len(x)))
                                 if len(x) > 1 else None]
            per_episode = {"episodes": len(c),
                           "events": {e: float(c[:, i].mean()) for i, e in enumerate(rules.EVENTS)},
                           # mean and the half width of its 95 % (normal) interval
                           "score": {t: mean_ci(score(t)) for t in scoring.TABLES}}
        return {"agents": len(rows), **summary,
                "arm_contacts_per_flight": per_flight(counts[_ARM]),
                "hits": hits, "per_episode": per_episode,
                "mean_score": {t: per_flight(scoring.points(counts, scoring.table_weights(t)))
                               for t in scoring.TABLES},
                "slices": slices}

    def compare(self, a: str, b: str, outcome: str = COMPARED) -> dict:
        """McNemar's mid-p test of policies `a` and `b` on `outcome` (one of ENDS, or several
        joined by '+': "goal_box+cannon"), on the flights both completed. A policy of several
        agents (the random genomes) is tested agent against agent and the weakest result
        (largest p) is kept: the claim must hold against each. `significant` and `fewer` are
        for this comparison alone (see `comparisons`)."""
        k = [ENDS.index(name) for name in outcome.split("+")]
        tests = []
        for i, j in itertools.product(self.rows(a), self.rows(b)):
            both = self.completed[i] & self.completed[j]
            tests.append(stats.paired_test(np.isin(self.end[i][both], k),
                                           np.isin(self.end[j][both], k)))
        worst = max(tests, key=lambda t: t["p_value"])
        fewer = None
        if worst["significant"]:
            fewer = a if worst["share_a"] < worst["share_b"] else b
        return {"a": a, "b": b, "outcome": outcome, "tests": len(tests), **worst,
                "fewer": fewer}

    def comparisons(self, outcome: str = COMPARED) -> list:
        """`compare` of every pair of policies, in the report's order, each with Holm's
        adjustment over all of them (stats.holm): `p_holm`, `significant_holm` (at ALPHA for
        the family of comparisons) and `fewer_holm` (the policy with fewer, where so)."""
        names = list(dict.fromkeys(self.agents))
        tests = [self.compare(a, b, outcome) for a, b in itertools.combinations(names, 2)]
        for t, p in zip(tests, stats.holm([t["p_value"] for t in tests])):
            t.update(p_holm=p, significant_holm=p < stats.ALPHA,
                     fewer_holm=t["fewer"] if p < stats.ALPHA else None)
        return tests

    def launches(self) -> dict:
        """What the flights completed by any agent were: sides, shapes, angle, speed and
        height ranges."""
        flown = self.completed.any(axis=0)                          # (E, F)
        E, F = flown.shape
        right = np.broadcast_to(self.fires_right[:, None], (E, F))[flown]
        aim = np.rad2deg(self.aim[flown])
        # Elevation above horizontal, whichever way the cannon fires.
        elevation = (np.where(right, aim, 180.0 - aim) + 180.0) % 360.0 - 180.0
        shape, speed = self.shape[flown], self.speed[flown]
        span = lambda x: [float(x.min()), float(x.max())] if x.size else None
        return {"flights": int(flown.sum()), "fires_right": float(right.mean()) if right.size else 0.0,
                "shapes": {s: int(np.sum(shape == i)) for i, s in enumerate(self.shapes)},
                "elevation_deg": span(elevation), "speed": span(speed),
                "cannon_height": span(self.cannon_height)}

    def to_json(self) -> dict:
        names = list(dict.fromkeys(self.agents))   # champions first, then the baselines
        c = self.config
        return {"flights_aimed": c.flights, "seed": c.seed, "episodes": int(self.end.shape[1]),
                "episode_steps": c.episode_steps, "checkpoint": self.checkpoint,
                "backend": c.backend, "physics": dataclasses.asdict(self.physics),
                "cannon_sides": list(cannon_sides(self.rules_config)),
                "flight_ends": list(flight_ends(self.rules_config)),
                "launches": self.launches(),
                "slices": {f: list(labels) for f, (labels, _) in self.slice_codes().items()},
                "policies": {p: self.policy_stats(p) for p in names},
                "comparisons": self.comparisons(),
                "goal_box_comparisons": self.comparisons(GOAL)}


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
    (evaluate_checkpoint and report.evaluate_runs pass the champion's). log: called with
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


def _number(value, spec: str) -> str:
    """A per-flight figure, or '-' where no flight ended (None)."""
    return "-" if value is None else format(value, spec)


def format_table(report: dict) -> str:
    """The JSON report as a terminal table: outcome shares, the target wall's 95 % interval,
    contacts and scores per flight."""
    policies = report["policies"]
    tables = list(scoring.TABLES)
    head = (["policy", "flights"] + [e.replace("_wall", "").replace("_box", "") for e in ENDS]
            + ["target 95% CI", "contacts"] + [f"score:{t}" for t in tables])
    rows = []
    for name, p in policies.items():
        label = name if p["agents"] == 1 else f"{name} (x{p['agents']})"
        rows.append([label, str(p["flights"])] + [_percent(p["outcomes"][e]) for e in ENDS]
                    + [_interval(p["intervals"][COMPARED])]
                    + [_number(p["arm_contacts_per_flight"], ".2f")]
                    + [_number(p["mean_score"][t], ".1f") for t in tables])
    l = report["launches"]
    shapes = ", ".join(f"{k} {v}" for k, v in l["shapes"].items())
    ph = report["physics"]
    notes = [f"held-out episodes: {report['episodes']} of {report['episode_steps']} steps "
             f"(half per cannon side), aimed at {report['flights_aimed']} completed flights per "
             f"agent; seed {report['seed']}, {ph['substeps']} substeps, backend {report['backend']}",
             f"launches: {100 * l['fires_right']:.0f}% firing right; {shapes}; elevation "
             f"{_span(l['elevation_deg'], '.0f')} deg; speed {_span(l['speed'], '.1f')} m/s; "
             f"cannon height {_span(l['cannon_height'], '.2f')} m",
             "outcome shares of completed flights (a random baseline pools its agents); "
             "contacts: arm contacts per flight; score: mean points per flight under each table"]
    for name, p in policies.items():
        e = p.get("per_episode")
        if e:
            notes.append(f"{name}: per whole episode {e['events']['launches']:.1f} launches, "
                         f"{e['events']['arm_contact']:.1f} arm contacts, score 'all' "
                         f"{e['score']['all'][0]:.0f} +- {e['score']['all'][1] or 0:.0f}")
        for e, h in p.get("hits", {}).items():
            notes.append(f"{name}: {e} hits during flights (they do not end one): "
                         f"{h['per_flight']:.2f} a flight, on {_percent(h['flights_with'])} "
                         f"[{_interval(h['interval'])}] of flights")
    return "\n".join(notes + [""] + _columns(head, rows))


def format_slices(report: dict, outcome: str = COMPARED) -> str:
    """Per slice family, a table of `outcome`'s share [95 % interval] (flights) per policy."""
    names = list(report["policies"])
    lines = []
    for family, labels in report["slices"].items():
        head = [f"{outcome} by {family}"] + names
        rows = [[label] + [_cell(report["policies"][p]["slices"][family][i], outcome) for p in names]
                for i, label in enumerate(labels)]
        lines += _columns(head, rows) + [""]
    return "\n".join(lines)


# The report's paired tests: the target wall's, the goal box's (reports written before
# 2026-12-24 tested the goal box and the cannon together).
COMPARISON_KEYS = ("comparisons", "goal_box_comparisons", "goal_or_cannon_comparisons")


def format_comparisons(report: dict, key: str = "comparisons") -> str:
    """One line per pair of policies: their shares of the compared outcome and McNemar's p
    (key "goal_box_comparisons": of the goal box)."""
    comparisons = report.get(key, [])
    outcome = comparisons[0]["outcome"] if comparisons else COMPARED
    lines = [f"paired tests (McNemar mid-p, the flights both completed) on the {outcome} share; "
             f"significant: Holm-adjusted p < {stats.ALPHA} over the {len(comparisons)} "
             "comparisons of this report"]
    for c in comparisons:
        holm_p = c.get("p_holm", c["p_value"])     # reports from before Holm: unadjusted
        fewer = c.get("fewer_holm", c["fewer"])
        verdict = f"{fewer} fewer" if fewer else "no significant difference"
        if fewer is None and c["significant"]:
            verdict += f" (p < {stats.ALPHA} alone)"
        lines.append(f"  {c['a']} {_percent(c['share_a'])} vs {c['b']} {_percent(c['share_b'])} "
                     f"on {c['flights']} flights: p = {c['p_value']:.2g}, Holm {holm_p:.2g}, {verdict}"
                     + (f" (weakest of {c['tests']} agent pairs)" if c["tests"] > 1 else ""))
    return "\n".join(lines)


def markdown(report: dict) -> str:
    """The report as markdown: every policy's outcome shares with 95 % intervals, a table per
    slice family, and the paired comparisons."""
    names = list(report["policies"])
    ends = [e for e in ENDS if e != "nan" or any(report["policies"][p]["outcomes"]["nan"]
                                                 for p in names)]
    md_row = lambda cells: "| " + " | ".join(cells) + " |"
    head = lambda first: [md_row(first + ["flights"] + ends),
                          md_row(["---"] * len(first) + ["---:"] * (1 + len(ends)))]
    share = lambda s, e: (f"{_percent(s['outcomes'][e])} ({_interval(s['intervals'][e])})"
                          if s["flights"] else "-")
    lines = [f"Held-out flights: {report['episodes']} episodes of {report['episode_steps']} "
             f"control steps, {report['physics']['substeps']} substeps, seed {report['seed']}; "
             "each share with its 95 % Wilson interval.", ""] + head(["policy"])
    for p in names:
        s = report["policies"][p]
        lines.append(md_row([p, str(s["flights"])] + [share(s, e) for e in ends]))
    for family, labels in report["slices"].items():
        lines += ["", f"By {family.replace('_', ' ')}:", ""] + head([family, "policy"])
        for i, label in enumerate(labels):
            for p in names:
                s = report["policies"][p]["slices"][family][i]
                lines.append(md_row([label, p, str(s["flights"])] + [share(s, e) for e in ends]))
    for key in COMPARISON_KEYS:
        comparisons = report.get(key, [])
        if not comparisons:
            continue
        lines += ["", f"Paired tests on the {comparisons[0]['outcome']} share (McNemar mid-p on "
                  f"the flights both completed; significant: Holm-adjusted p < {stats.ALPHA} "
                  f"over the {len(comparisons)} comparisons):", "",
                  md_row(["a", "b", "flights", "a", "b", "p", "p (Holm)", "fewer"]),
                  md_row(["---", "---"] + ["---:"] * 5 + ["---"])]
        for c in comparisons:
            fewer = c.get("fewer_holm", c["fewer"])
            lines.append(md_row([c["a"], c["b"], str(c["flights"]), _percent(c["share_a"]),
                                 _percent(c["share_b"]), f"{c['p_value']:.2g}",
                                 f"{c.get('p_holm', c['p_value']):.2g}", fewer or "not significant"]))
    return "\n".join(lines)


def missing_coverage(report: dict) -> list:
    """What the held-out flights lack (a side, a shape), and the policies that completed
    fewer flights than aimed at: empty for a sizeable evaluation."""
    l = report["launches"]
    # A cannon on the left fires right. Reports from before "cannon_sides" flew both.
    flown = report.get("cannon_sides", SIDES)
    gaps = [f"no flights from the {side} cannon" for side, share in
            (("right", 1 - l["fires_right"]), ("left", l["fires_right"]))
            if share == 0 and side in flown]
    gaps += [f"no {s} flights" for s, n in l["shapes"].items() if n == 0]
    gaps += [f"{name} completed {p['flights']} flights per agent, fewer than the "
             f"{report['flights_aimed']} aimed at" for name, p in report["policies"].items()
             if p["flights"] < report["flights_aimed"] * p["agents"]]
    return gaps


def _percent(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def _interval(bounds) -> str:
    return f"{100 * bounds[0]:.1f}-{100 * bounds[1]:.1f}%"


def _span(bounds, fmt: str) -> str:
    return "-" if bounds is None else f"{bounds[0]:{fmt}}..{bounds[1]:{fmt}}"


def _cell(summary: dict, outcome: str) -> str:
    if not summary["flights"]:
        return "- (0)"
    return (f"{_percent(summary['outcomes'][outcome])} [{_interval(summary['intervals'][outcome])}] "
            f"({summary['flights']})")


def _columns(head, rows) -> list:
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    line = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                               for i, (c, w) in enumerate(zip(r, widths)))
    return [line(head)] + [line(r) for r in rows]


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
    or "mean" (an evolution strategy's distribution mean; rundir.load_champion)."""
    champion, run_config = None, RunConfig()
    if checkpoint is not None:
        loaded = load_champion(checkpoint, genome)
        champion, run_config = loaded.genome, loaded.config
    physics = flown_physics(run_config.physics, substeps, today)
    config = dataclasses.replace(config, episode_steps=config.steps(run_config.episode_steps))
    return evaluate(config, champion, physics=physics, rules_config=run_config.rules,
                    policy_config=run_config.policy_config(),
                    checkpoint=None if checkpoint is None else str(checkpoint), log=log)
