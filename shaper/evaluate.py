"""Held-out evaluation: the same fixed flights for a champion and two baselines.

The rules draw each episode's launches up front from its key (flight n takes launch n of the
pool), so agents that meet the same episode keys meet the same flights whatever they do. Here
E held-out episodes are flown by every policy in one batch (champion, R random genomes, a still
arm and, with the "intercept" observation, a scripted interceptor), each run long enough that
every agent completes its first K flights, and exactly those K flights are counted (E * K = N;
the last episode may count fewer). Each flight's outcome and its arm contacts are read off the
per-step event trace: a flight ends at the step where one outcome event fires, and the arm
contacts since the previous end belong to it.

Held-out keys are split from fold_in(key(seed), HELD_OUT_TAG). Training's episode keys are split
from split(fold_in(key(seed), generation))[1], a key made by split, never by fold_in alone, so
the two sets can only meet through a collision of the PRNG's hash.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from shaper import policy as policy_lib
from shaper import rules
from shaper import scene as scene_lib
from shaper.sim import episode as episode_lib

HELD_OUT_TAG = 0x48454C44  # "HELD"
BACKENDS = ("cpu", "mjx")
# Baselines flown beside the champions: random networks, a still arm and, where the observation
# has the inputs it needs, the scripted interceptor (policy.Interceptor).
BASELINES = ("random", "still", "interceptor")
# A flight ends in one of the rules' outcomes, or "nan" where the physics blew up (that flight
# and the episode's remaining ones are never flown).
ENDS = rules.OUTCOMES + ("nan",)
_END_EVENTS = np.array([rules.EVENTS.index(e) for e in ENDS])
_ARM = rules.EVENTS.index("arm_contact")
# First try at the episode length: one timeout plus ~1.7 s per other flight (most flights end
# within 1.5 s). Episodes that fall short are flown again, twice as long each time, up to the
# length that guarantees K flights (K timeouts).
_SPARE_STEPS_PER_FLIGHT = 200


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Settings of a held-out evaluation."""

    flights: int = 1000              # N: flights counted per policy (per random genome)
    seed: int = 0
    flights_per_episode: int = 5     # K: the first K flights of each episode are counted
    random_genomes: int = 8          # the random baseline averages this many seeded genomes
    episodes_per_run: int = 20       # episodes per backend call: bounds the per-step trace's memory
    backend: str = "cpu"
    threads: int | None = None       # cpu backend; None: all cores
    scripted: bool = True            # fly the scripted interceptor too, where the inputs allow

    def __post_init__(self):
        for name in ("flights", "flights_per_episode", "episodes_per_run"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"{name}={getattr(self, name)!r}: must be an integer >= 1")
        if not (isinstance(self.random_genomes, int) and self.random_genomes >= 0):
            raise ValueError(f"random_genomes={self.random_genomes!r}: must be an integer >= 0 "
                             "(0: no random baseline)")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend={self.backend!r}: choose one of {BACKENDS}")

    @property
    def episodes(self) -> int:
        return -(-self.flights // self.flights_per_episode)


# ------------------------------------------------------------------------------ building blocks

@functools.lru_cache(maxsize=4)
def cached_backend(name: str, physics: scene_lib.Physics, rules_config: rules.RulesConfig,
                   threads: int | None = None):
    """One backend per setting, reused: its jitted steps are compiled for the instance."""
    scene = scene_lib.load(physics)
    if name == "mjx":
        from shaper.sim.mjx import MjxBackend
        return MjxBackend(scene, rules_config)
    from shaper.sim.cpu import CpuBackend
    return CpuBackend(scene, rules_config, threads=threads)


@functools.lru_cache(maxsize=8)
def cached_policy(policy_config: policy_lib.PolicyConfig):
    """The network's policy function, one object per config (jit caches compile on it)."""
    return policy_lib.make_policy(policy_config)


@functools.lru_cache(maxsize=8)
def mixed_policy(policy_config: policy_lib.PolicyConfig, rules_config: rules.RulesConfig):
    """policy({"genome": (G,), "still": bool, "scripted": bool}, obs): the network, a still arm
    where `still`, the scripted interceptor where `scripted`.

    One policy function lets the champion and the baselines share one batch and one compile."""
    interceptor = (policy_lib.Interceptor(rules_config, max_rate=policy_config.max_rate)
                   if policy_lib.interceptor_can_read(rules_config) else episode_lib.still_policy)
    return MixedPolicy(cached_policy(policy_config), interceptor)


@dataclasses.dataclass(frozen=True)
class MixedPolicy:
    """See `mixed_policy`. Prepares the network's genome once, as `policy_lib.Policy` does."""

    net: policy_lib.Policy
    interceptor: object

    def prepare(self, params):
        return dict(params, genome=self.net.prepare(params["genome"]))

    def apply(self, prepared, obs):
        ctrl = jnp.where(prepared["scripted"], self.interceptor(None, obs),
                         self.net.apply(prepared["genome"], obs))
        return jnp.where(prepared["still"], episode_lib.still_policy(None, obs), ctrl)

    def __call__(self, params, obs):
        return self.apply(self.prepare(params), obs)


def held_out_keys(seed: int, episodes: int):
    """(episodes,) PRNG keys of the held-out episodes for `seed`."""
    return jax.random.split(jax.random.fold_in(jax.random.key(seed), HELD_OUT_TAG), episodes)


def random_genomes(policy_config: policy_lib.PolicyConfig, seed: int, count: int):
    """(count, G) seeded random genomes, drawn as the training's first population is."""
    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), HELD_OUT_TAG), 1)
    return np.asarray(policy_lib.init_population(policy_config, key, count))


def split_flights(events, flights: int):
    """The first `flights` flights of each simulation, from a per-step event trace.

    events: (..., T, len(EVENTS)) int. Returns a dict of (..., flights) arrays:
      end:      int index into ENDS, -1 where the flight did not end within T steps
      contacts: arm contacts of the flight
      step:     the control step the flight ended at (-1: not ended)
    After a "nan" end the simulation is dead: its remaining flights are "nan" too."""
    events = np.asarray(events)
    lead, steps = events.shape[:-2], events.shape[-2]
    ends = events[..., _END_EVENTS]                      # (..., T, len(ENDS))
    per_step = ends.sum(-1)
    if per_step.max(initial=0) > 1:
        raise RuntimeError("a control step ended a flight in more than one way")
    end_kind = np.where(per_step > 0, ends.argmax(-1), -1).reshape(-1, steps)
    cum_contacts = np.cumsum(events[..., _ARM], axis=-1).reshape(-1, steps)
    out = {k: np.full((end_kind.shape[0], flights), -1, np.int64) for k in ("end", "step")}
    out["contacts"] = np.zeros((end_kind.shape[0], flights), np.int64)
    nan = ENDS.index("nan")
    for i in range(end_kind.shape[0]):
        at = np.flatnonzero(end_kind[i] >= 0)[:flights]
        n = len(at)
        out["end"][i, :n] = end_kind[i, at]
        out["step"][i, :n] = at
        out["contacts"][i, :n] = np.diff(np.r_[0, cum_contacts[i, at]])
        if n and end_kind[i, at[-1]] == nan:
            out["end"][i, n:] = nan
    return {k: v.reshape(lead + (flights,)) for k, v in out.items()}


# ------------------------------------------------------------------------------ the evaluation

@dataclasses.dataclass
class Evaluation:
    """Per-flight results of every agent: arrays (A, E, K) over agents, episodes and flights.

    agents: the policy name of each agent row (random genomes share "random")."""

    config: EvalConfig
    agents: list
    end: np.ndarray           # index into ENDS
    contacts: np.ndarray      # arm contacts
    shape: np.ndarray         # the launch each agent met: shape index
    aim: np.ndarray           # and launch angle, radians
    counted: np.ndarray       # (E, K) bool: the flight is one of the N counted
    fires_right: np.ndarray   # (E,) the cannon stood on the left
    cannon_height: np.ndarray  # (E,)
    physics: scene_lib.Physics
    shapes: tuple
    checkpoint: str | None = None

    def policy_stats(self, name: str) -> dict:
        """Outcome shares, arm contacts per flight and mean score per flight under each table,
        over the counted flights of every agent of `name`."""
        rows = [i for i, a in enumerate(self.agents) if a == name]
        end = self.end[rows][:, self.counted]           # (agents, N)
        contacts = self.contacts[rows][:, self.counted]
        flights = end.size
        shares = {e: float(np.sum(end == i) / flights) for i, e in enumerate(ENDS)}
        counts = np.zeros(len(rules.EVENTS))
        for i, e in enumerate(ENDS):
            counts[rules.EVENTS.index(e)] = np.sum(end == i)
        counts[_ARM] = contacts.sum()
        scores = {t: float(counts @ rules.table_weights(t) / flights) for t in rules.TABLES}
        # The first flight of an episode starts with the arm at rest, hanging down; later ones
        # find it wherever the last flight left it.
        target = self.end[rows] == ENDS.index("target_wall")           # (agents, E, K)
        by_flight = [float(target[:, self.counted[:, k], k].mean())
                     for k in range(self.counted.shape[1]) if self.counted[:, k].any()]
        return {"agents": len(rows), "outcomes": shares,
                "arm_contacts_per_flight": float(contacts.sum() / flights), "mean_score": scores,
                "target_wall_by_flight": by_flight}

    def launch_of_flight(self):
        """(shape, aim), each (E, K): the launch of each flight, read from an agent that flew it;
        raises RuntimeError unless every agent that flew a counted flight met that launch."""
        flown = self.end != ENDS.index("nan")
        who = np.argmax(flown, axis=0)                      # (E, K) the first agent that flew it
        pick = lambda x: np.take_along_axis(x, who[None], axis=0)[0]
        shape, aim = pick(self.shape), pick(self.aim)
        same = (self.shape == shape) & np.isclose(self.aim, aim)
        if not (same | ~flown)[:, self.counted].all():
            raise RuntimeError("agents met different launches in the same held-out flight")
        return shape, aim

    def launches(self) -> dict:
        """What the counted flights were: sides, shapes, angle and height ranges."""
        shape, aim = self.launch_of_flight()
        shape, aim = shape[self.counted], np.rad2deg(aim[self.counted])
        right = np.broadcast_to(self.fires_right[:, None], self.counted.shape)[self.counted]
        # Elevation above horizontal, whichever way the cannon fires.
        elevation = np.where(right, aim, 180.0 - aim)
        elevation = (elevation + 180.0) % 360.0 - 180.0
        return {"fires_right": float(right.mean()),
                "shapes": {s: int(np.sum(shape == i)) for i, s in enumerate(self.shapes)},
                "elevation_deg": [float(elevation.min()), float(elevation.max())],
                "cannon_height": [float(self.cannon_height.min()), float(self.cannon_height.max())]}

    def to_json(self) -> dict:
        names = list(dict.fromkeys(self.agents))   # champions first, then the baselines
        c = self.config
        return {"flights": int(self.counted.sum()), "seed": c.seed,
                "episodes": int(self.counted.shape[0]), "flights_per_episode": c.flights_per_episode,
                "checkpoint": self.checkpoint, "backend": c.backend,
                "physics": dataclasses.asdict(self.physics),
                "launches": self.launches(),
                "policies": {p: self.policy_stats(p) for p in names}}


def evaluate(config: EvalConfig, champion=None, physics: scene_lib.Physics | None = None,
             rules_config: rules.RulesConfig | None = None,
             policy_config: policy_lib.PolicyConfig | None = None,
             checkpoint: str | None = None, log=None, champions: dict | None = None) -> Evaluation:
    """Fly the held-out flights with `champion` (a genome (G,), or None), `config.random_genomes`
    random genomes and a still arm, all in the same batches.

    champions: instead of `champion`, several named genomes {name: (G,)} (a sweep's champions,
    which share one network), each reported under its name.
    physics / rules_config / policy_config: the scene, rules and network (default: RunConfig's
    defaults; pass the champion's own). log: called with progress lines, if given."""
    from shaper.run import RunConfig
    defaults = RunConfig()
    physics = physics or defaults.physics()
    rules_config = rules_config or defaults.rules_config()
    policy_config = policy_config or defaults.policy_config()
    backend = cached_backend(config.backend, physics, rules_config, config.threads)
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

    K, E = config.flights_per_episode, config.episodes
    keys = held_out_keys(config.seed, E)
    table = rules.table_weights("all")  # the trace's events do not depend on it
    longest = K * rules_config.timeout_steps
    first_try = min(longest, rules_config.timeout_steps + (K - 1) * _SPARE_STEPS_PER_FLIGHT)
    chunk = min(config.episodes_per_run, E)

    A = len(agents)
    out = {"end": np.full((A, E, K), -1), "contacts": np.zeros((A, E, K), np.int64),
           "shape": np.zeros((A, E, K), np.int64), "aim": np.zeros((A, E, K))}
    fires_right, height = np.zeros(E, bool), np.zeros(E)
    todo, steps = np.arange(E), first_try
    while len(todo):
        for at in range(0, len(todo), chunk):
            episodes = todo[at: at + chunk]
            # Pad to the chunk size with repeats: one batch shape, one compile.
            padded = np.resize(episodes, chunk)
            _, trace = backend.run(policy, params, keys[padded], table, steps, record=True)
            n = len(episodes)
            flights = split_flights(trace["events"][:, :n], K)
            # The launch in play during the step a flight ended (shape/aim are recorded after
            # any relaunch, so the previous step's).
            step = np.maximum(flights["step"] - 1, 0)
            take = lambda x: np.take_along_axis(x[:, :n], step, axis=2)
            for name, value in (("end", flights["end"]), ("contacts", flights["contacts"]),
                                ("shape", take(trace["shape"])), ("aim", take(trace["aim"]))):
                out[name][:, episodes] = value
            fires_right[episodes] = trace["placement"].cannon_pos[:n, 0] < 0
            height[episodes] = trace["placement"].cannon_pos[:n, 2]
            if log:
                log(f"  episodes {episodes[0]}..{episodes[-1]} of {E}, {steps} steps")
        short = (out["end"] < 0).any(axis=(0, 2))
        if steps >= longest and short.any():
            raise RuntimeError(f"{int(short.sum())} episodes completed fewer than {K} flights "
                               f"in {steps} steps, which K timeouts guarantee")
        todo, steps = np.flatnonzero(short), min(longest, 2 * steps)
        if len(todo) and log:
            log(f"  {len(todo)} episodes ended fewer than {K} flights: flying them {steps} steps")

    counted = np.arange(E * K).reshape(E, K) < config.flights
    result = Evaluation(config=config, agents=agents, counted=counted, fires_right=fires_right,
                        cannon_height=height, physics=physics, shapes=backend.scene.shapes,
                        checkpoint=checkpoint, **out)
    result.launch_of_flight()  # every policy faced the same flights
    return result


def format_table(report: dict) -> str:
    """The JSON report as a terminal table."""
    policies = report["policies"]
    tables = list(rules.TABLES)
    head = (["policy"] + [e.replace("_wall", "").replace("_box", "") for e in ENDS]
            + ["contacts"] + [f"score:{t}" for t in tables])
    rows = []
    for name, p in policies.items():
        label = name if p["agents"] == 1 else f"{name} (x{p['agents']})"
        rows.append([label] + [f"{100 * p['outcomes'][e]:.1f}%" for e in ENDS]
                    + [f"{p['arm_contacts_per_flight']:.2f}"]
                    + [f"{p['mean_score'][t]:.1f}" for t in tables])
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    line = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                               for i, (c, w) in enumerate(zip(r, widths)))
    l = report["launches"]
    shapes = ", ".join(f"{k} {v}" for k, v in l["shapes"].items())
    ph = report["physics"]
    notes = [f"{report['flights']} held-out flights per agent ({report['episodes']} episodes x "
             f"{report['flights_per_episode']}), seed {report['seed']}, {ph['substeps']} substeps, "
             f"backend {report['backend']}",
             f"launches: {100 * l['fires_right']:.0f}% firing right; {shapes}; elevation "
             f"{l['elevation_deg'][0]:.0f}..{l['elevation_deg'][1]:.0f} deg; cannon height "
             f"{l['cannon_height'][0]:.2f}..{l['cannon_height'][1]:.2f} m",
             "outcome shares per flight; contacts: arm contacts per flight; score: mean points per "
             "flight under each table", ""]
    return "\n".join(notes + [line(head)] + [line(r) for r in rows])


def missing_coverage(report: dict) -> list:
    """What the held-out flights lack (a side, a shape): empty for any sizeable N."""
    l = report["launches"]
    gaps = [f"no flights from the {side} cannon" for side, share in
            (("left", l["fires_right"]), ("right", 1 - l["fires_right"])) if share == 0]
    gaps += [f"no {s} flights" for s, n in l["shapes"].items() if n == 0]
    return gaps



def evaluate_checkpoint(checkpoint, config: EvalConfig = EvalConfig(), substeps: int | None = None,
                        log=None) -> Evaluation:
    """Evaluate a checkpoint's champion (None: only the baselines) under its own RunConfig's
    physics, rules and network; `substeps` overrides the physics step (a finer re-check)."""
    from shaper.run import RunConfig, load_champion
    champion, run_config = None, RunConfig()
    if checkpoint is not None:
        loaded = load_champion(checkpoint)
        champion, run_config = loaded.genome, loaded.config
    physics = run_config.physics()
    if substeps is not None:
        physics = dataclasses.replace(physics, substeps=int(substeps))
    return evaluate(config, champion, physics=physics, rules_config=run_config.rules_config(),
                    policy_config=run_config.policy_config(),
                    checkpoint=None if checkpoint is None else str(checkpoint), log=log)
