"""Training: one generation, the loop around it, checkpoints and metrics.

A run directory holds
  config.json                 every setting (RunConfig), so a run can be resumed or replayed
  metrics.csv                 one row per generation
  checkpoints/latest.{npz,json}          after every generation (a killed run loses at most one)
  checkpoints/gen_NNNNN.{npz,json}       every `checkpoint_every` generations
  checkpoints/switch_NNNNN.{npz,json}    the whole population at each milestone switch
  champion.{npz,json}         the best agent of the last generation, with what replays it
  scores.png                  best and mean score per generation, milestones shaded
  run.lock                    flock'ed by the one process writing the run (pid, host, since)
"""

from __future__ import annotations

import csv
import dataclasses
import fcntl
import functools
import io
import json
import math
import os
import pathlib
import socket
import sys
import time
import zipfile
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from shaper import policy as policy_lib
from shaper import pytree
from shaper import rules
from shaper import scene as scene_lib
from shaper.evolve import curriculum as curriculum_lib
from shaper.evolve import ga as ga_lib
from shaper.evolve import strategies as strategies_lib

BACKENDS = ("auto", "mjx", "cpu")
CURRICULA = curriculum_lib.MODES


class UsageError(ValueError):
    """Bad settings or a bad run directory: the message names the value and what is valid."""


class RunFailed(RuntimeError):
    """A run that cannot go on (every agent of a generation failed): the message says which
    run and generation, and what to check."""


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Every setting of a training run. Defaults: the paper's GA at its size."""

    population: int = 16
    parents: int = 6
    generations: int = 700
    episode_steps: int = 7200
    episodes_per_agent: int = 1
    crossover: str = "uniform"
    mutation: str = ga_lib.GAConfig.mutation
    eta0: float = ga_lib.GAConfig.eta0
    eta_decay: float = ga_lib.GAConfig.eta_decay
    eta_floor: float = ga_lib.GAConfig.eta_floor
    gamma0: float = ga_lib.GAConfig.gamma0
    gamma_decay: float = ga_lib.GAConfig.gamma_decay
    gamma_floor: float = ga_lib.GAConfig.gamma_floor
    strategy: str = "ga"
    curriculum: str = "plateau"            # plateau | schedule | single
    schedule: tuple = (300, 300, 100)      # generations per milestone, schedule mode
    single_table: str = "all"              # the table of single mode
    window: int = 100                      # the plateau rule's window (milestones and mutation)
    seed: int = 0
    backend: str = "auto"
    threads: int = 0                       # cpu backend; 0: all cores
    substeps: int = scene_lib.Physics.substeps
    gravity: float = scene_lib.Physics.gravity
    max_joint_rate: float = scene_lib.Physics.max_joint_rate
    obs_scaling: str = rules.RulesConfig.obs_scaling
    observation: str = rules.RulesConfig.observation
    count_per_step: bool = False
    hidden: tuple = (100,)
    activation: str = "linear"
    biases: bool = False
    # "paper": the evolved network; "brax_ppo": Brax's PPO policy (scripts/ppo.py writes it
    # into its champions' settings, policy.NETWORKS)
    network: str = "paper"
    base_policy: str = "none"              # "interceptor": the network adds to the scripted one
    output_scale: float = 0.0              # rad/s per unit of network output; 0: max_joint_rate
    sigma: float = 0.1                     # openes / cmaes / sep_cmaes
    learning_rate: float = 0.05            # openes
    checkpoint_every: int = 25

    def __post_init__(self):
        def need(ok, name, valid):
            if not ok:
                raise UsageError(f"{name.replace('_', '-')}={getattr(self, name)!r}: {valid}")
        need(isinstance(self.population, int) and self.population >= 2, "population", "must be an integer >= 2")
        need(isinstance(self.parents, int) and 1 <= self.parents < self.population, "parents",
             f"must be an integer with 1 <= parents < population ({self.population})")
        need(isinstance(self.generations, int) and self.generations > 0, "generations", "must be an integer > 0")
        need(isinstance(self.episode_steps, int) and self.episode_steps > 0, "episode_steps", "must be an integer > 0")
        need(isinstance(self.episodes_per_agent, int) and self.episodes_per_agent > 0,
             "episodes_per_agent", "must be an integer > 0")
        need(self.crossover in ga_lib.CROSSOVERS, "crossover", f"choose one of {tuple(ga_lib.CROSSOVERS)}")
        need(self.strategy in strategies_lib.STRATEGIES, "strategy", f"choose one of {strategies_lib.STRATEGIES}")
        need(self.curriculum in CURRICULA, "curriculum", f"choose one of {CURRICULA}")
        need(self.backend in BACKENDS, "backend", f"choose one of {BACKENDS}")
        need(self.single_table in rules.TABLES, "single_table", f"choose one of {tuple(rules.TABLES)}")
        need(isinstance(self.window, int) and self.window >= 1, "window", "must be an integer >= 1")
        need(isinstance(self.threads, int) and self.threads >= 0, "threads", "must be an integer >= 0 (0: all cores)")
        need(isinstance(self.checkpoint_every, int) and self.checkpoint_every >= 1, "checkpoint_every",
             "must be an integer >= 1")
        need(self.strategy != "openes" or self.population % 2 == 0, "population",
             "openes samples antithetic pairs: use an even population")
        need(self.activation in policy_lib.ACTIVATIONS, "activation", f"choose one of {tuple(policy_lib.ACTIVATIONS)}")
        need(self.network in policy_lib.NETWORKS, "network", f"choose one of {policy_lib.NETWORKS}")
        need(self.obs_scaling in ("program", "metric"), "obs_scaling", "choose 'program' or 'metric'")
        need(self.observation in rules.OBSERVATIONS, "observation", f"choose one of {tuple(rules.OBSERVATIONS)}")
        need(self.base_policy in policy_lib.BASES, "base_policy", f"choose one of {policy_lib.BASES}")
        need(self.base_policy == "none" or self.observation == "intercept", "base_policy",
             "the interceptor reads the 'intercept' inputs: add --observation intercept")
        need(self.output_scale >= 0, "output_scale", "must be >= 0 rad/s (0: the joint-rate limit)")
        try:
            self.physics()
        except ValueError as e:   # Physics checks its own settings: name them as the flags
            name, _, rest = str(e).partition("=")
            raise UsageError(f"--{name.replace('_', '-')}={rest}") from None
        try:
            self.curriculum_config(), self.policy_config(), self.ga_config()
        except UsageError:
            raise
        except ValueError as e:
            raise UsageError(str(e)) from None

    # ------------------------------------------------------------------ derived settings
    def physics(self) -> scene_lib.Physics:
        return scene_lib.Physics(substeps=self.substeps, gravity=self.gravity,
                                 max_joint_rate=self.max_joint_rate)

    def rules_config(self) -> rules.RulesConfig:
        return rules.RulesConfig(obs_scaling=self.obs_scaling, observation=self.observation,
                                 count_per_step=self.count_per_step)

    def policy_config(self) -> policy_lib.PolicyConfig:
        rules_config = self.rules_config()
        return policy_lib.PolicyConfig(hidden=tuple(self.hidden), activation=self.activation,
                                       biases=self.biases,
                                       output_scale=self.output_scale or self.max_joint_rate,
                                       max_rate=self.max_joint_rate,
                                       inputs=len(rules.observation_names(rules_config)),
                                       base=self.base_policy,
                                       base_rules=rules_config if self.base_policy != "none" else None,
                                       network=self.network)

    def ga_config(self) -> ga_lib.GAConfig:
        return ga_lib.GAConfig(population=self.population, parents=self.parents,
                               crossover=self.crossover, mutation=self.mutation,
                               eta0=self.eta0, eta_decay=self.eta_decay, eta_floor=self.eta_floor,
                               gamma0=self.gamma0, gamma_decay=self.gamma_decay,
                               gamma_floor=self.gamma_floor, plateau_window=self.window)

    def curriculum_config(self) -> curriculum_lib.CurriculumConfig:
        return curriculum_lib.CurriculumConfig(mode=self.curriculum, window=self.window,
                                               schedule=tuple(self.schedule),
                                               single_table=self.single_table)

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_json(cls, d: dict) -> "RunConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise UsageError(f"config.json has unknown settings {sorted(unknown)}")
        d = dict(d)
        # Runs from before the setting had the paper's inputs (the default is now "sincos").
        d.setdefault("observation", "paper")
        for name in ("schedule", "hidden"):
            if name in d:
                d[name] = tuple(d[name])
        return cls(**d)


# Mutation gentler than the original's: its swap mutation shuffles 50-90 % of a child's genes,
# which makes every child a random network; a 1-5 % swap plus uniform noise of 0.02-0.1
# lets children inherit. Measured on the cpu preset: see README.
GENTLE_MUTATION = dict(eta0=0.05, eta_decay=0.95, eta_floor=0.01, gamma0=0.1, gamma_decay=0.99,
                       gamma_floor=0.02)

PRESETS = {
    # The paper: 16 agents, 6 parents, 700 generations of 7,200-step episodes, milestones in
    # the windows of its Figures 5-7.
    "paper": dict(population=16, parents=6, generations=700, episode_steps=7200,
                  episodes_per_agent=1, curriculum="schedule", schedule=(300, 300, 100),
                  observation="paper"),
    # A bare run on a small CPU: shorter episodes, a larger population, done in minutes.
    "cpu": dict(population=32, parents=8, generations=600, episode_steps=1200,
                episodes_per_agent=2, curriculum="schedule", schedule=(250, 250, 100), window=50,
                **GENTLE_MUTATION),
    # One GPU: many agents and episodes per generation.
    "gpu": dict(population=1024, parents=64, generations=200, episode_steps=7200,
                episodes_per_agent=4, curriculum="schedule", schedule=(80, 80, 40), window=20,
                **GENTLE_MUTATION),
}


def gpu_available() -> bool:
    try:
        return any(d.platform == "gpu" for d in jax.devices())
    except RuntimeError:
        return False


def resolve_backend(name: str) -> str:
    if name == "auto":
        return "mjx" if gpu_available() else "cpu"
    return name


# ---------------------------------------------------------------------------------- trainer

@jax.tree_util.register_dataclass
@dataclasses.dataclass
class TrainState:
    """Everything a run carries between generations (a pytree)."""

    strategy: object
    curriculum: curriculum_lib.CurriculumState
    generation: jax.Array      # int32, generations completed


class Trainer:
    """Builds the scene, backend, policy and strategy of a RunConfig and runs generations."""

    def __init__(self, config: RunConfig, backend=None):
        self.config = config
        self.scene = scene_lib.load(config.physics())
        self.rules_config = config.rules_config()
        self.policy_config = config.policy_config()
        self.policy = policy_lib.make_policy(self.policy_config)
        self.backend_name = resolve_backend(config.backend)
        if backend is not None:
            self.backend = backend
        elif self.backend_name == "mjx":
            from shaper.sim.mjx import MjxBackend
            self.backend = MjxBackend(self.scene, self.rules_config)
        else:
            from shaper.sim.cpu import CpuBackend
            self.backend = CpuBackend(self.scene, self.rules_config, threads=config.threads or None)
        n_genes = self.policy_config.n_genes
        if config.strategy == "ga":
            strategy_config = config.ga_config()
        else:
            strategy_config = strategies_lib.ESConfig(population=config.population, sigma=config.sigma,
                                                      learning_rate=config.learning_rate)
        self.strategy = strategies_lib.make_strategy(config.strategy, strategy_config, n_genes)
        self.curriculum_config = config.curriculum_config()
        self.table_names = curriculum_lib.tables(self.curriculum_config)
        self.tables = jnp.stack([jnp.asarray(rules.table_weights(t)) for t in self.table_names])
        self.key = jax.random.key(config.seed)

    def init(self) -> TrainState:
        k_init, k_strategy = jax.random.split(jax.random.fold_in(self.key, -1 % 2**31))
        population = policy_lib.init_population(self.policy_config, k_init, self.config.population)
        return TrainState(strategy=self.strategy.init(k_strategy, population),
                          curriculum=curriculum_lib.init(self.curriculum_config),
                          generation=jnp.int32(0))

    def generation_keys(self, generation: int):
        """Keys of generation g: its breeding, and its E episodes (shared by all agents)."""
        k = jax.random.fold_in(self.key, generation)
        k_ask, k_episodes = jax.random.split(k)
        return k_ask, jax.random.split(k_episodes, self.config.episodes_per_agent)

    def _finish(self, state: TrainState, population, score, counts):
        """Tell the strategy, update the curriculum. score: (P, E), counts: (P, E, n_events)."""
        fitness = score.mean(axis=1)
        finite = jnp.isfinite(fitness) & (fitness > rules.NAN_SCORE / 2)
        mean = jnp.sum(jnp.where(finite, fitness, 0.0)) / jnp.maximum(finite.sum(), 1)
        strategy_state = self.strategy.tell(population, jnp.where(finite, fitness, -jnp.inf),
                                            state.strategy)
        curriculum, switched = curriculum_lib.update(self.curriculum_config, state.curriculum, mean)
        if hasattr(strategy_state, "history_count"):
            # A new table puts scores on a new scale: the mutation-doubling window restarts too.
            strategy_state = strategy_state.replace(
                history_count=jnp.where(switched, 0, strategy_state.history_count))
        stats = {"fitness": fitness, "finite": finite, "mean": mean, "switched": switched,
                 "counts": counts.sum(axis=(0, 1)), "population": population}
        return TrainState(strategy_state, curriculum, state.generation + 1), stats

    def step(self, state: TrainState):
        """One generation: ask, P x E episodes under the current milestone's table, tell.

        Returns (state, stats). On the mjx backend the whole generation is one jitted call."""
        states, stats = self._alone.step([state])
        return states[0], stats[0]

    @functools.cached_property
    def _alone(self):
        return Lockstep([self])

    @property
    def steps_per_generation(self) -> int:
        c = self.config
        return c.population * c.episodes_per_agent * c.episode_steps


# Settings that fix the model, the rules and the policy network: agents that differ in none of
# them can fly in one batch (a sweep's champions on held-out flights).
MODEL_SETTINGS = ("substeps", "gravity", "max_joint_rate", "obs_scaling", "observation",
                  "count_per_step", "hidden", "activation", "biases", "network", "base_policy",
                  "output_scale")
# And every run of one Lockstep must share the backend and the shape of the batched call too.
SHARED_SETTINGS = ("backend", "threads", *MODEL_SETTINGS, "episode_steps", "episodes_per_agent")


def first_difference(configs, settings=SHARED_SETTINGS):
    """(setting, one value, another) of the first of `settings` the RunConfigs disagree on,
    or None."""
    first = configs[0]
    for c in configs[1:]:
        for name in settings:
            if getattr(c, name) != getattr(first, name):
                return name, getattr(first, name), getattr(c, name)
    return None


class Lockstep:
    """Several trainers stepped a generation at a time through one batched backend call.

    Each run keeps its own strategy, curriculum, seed and launches: a run's generations are
    the same alone or in a sweep (tests/test_run.py). Batching them fills the cpu backend's
    threads (its rate per simulation rises up to about 64 simulations) and the GPU."""

    def __init__(self, trainers):
        self.trainers = list(trainers)
        first = self.trainers[0]
        differ = first_difference([t.config for t in self.trainers])
        if differ:
            name, a, b = differ
            raise UsageError(f"{name.replace('_', '-')}: runs stepped together must share it, "
                             f"but one has {a!r} and another {b!r}")
        self.backend, self.policy = first.backend, first.policy
        self.sizes = [t.config.population for t in self.trainers]
        self.traces = 0     # times the mjx generation was traced (tests: once per Lockstep)

    @property
    def steps_per_generation(self) -> int:
        return sum(t.steps_per_generation for t in self.trainers)

    def _keys(self, states):
        pairs = [t.generation_keys(int(s.generation)) for t, s in zip(self.trainers, states)]
        return tuple(k for k, _ in pairs), tuple(e for _, e in pairs)

    def _ask(self, states, k_asks, episode_keys):
        """Every run's population, milestone table and episode keys, stacked for one call."""
        populations, asked = [], []
        for t, s, k in zip(self.trainers, states, k_asks):
            population, strategy_state = t.strategy.ask(k, s.strategy)
            populations.append(population)
            asked.append(dataclasses.replace(s, strategy=strategy_state))
        if len(self.trainers) == 1:   # one run: every agent meets the same episodes
            table = self.trainers[0].tables[states[0].curriculum.milestone]
            return populations, asked, populations[0], table, episode_keys[0]
        tables = jnp.concatenate([
            jnp.broadcast_to(t.tables[s.curriculum.milestone], (n, len(rules.EVENTS)))
            for t, s, n in zip(self.trainers, states, self.sizes)])
        keys = jnp.concatenate([jnp.broadcast_to(e[None], (n,) + e.shape)
                                for e, n in zip(episode_keys, self.sizes)])
        return populations, asked, jnp.concatenate(populations), tables, keys

    def _tell(self, populations, asked, score, counts):
        out, stats, at = [], [], 0
        for t, s, population, n in zip(self.trainers, asked, populations, self.sizes):
            new, st = t._finish(s, population, score[at:at + n], counts[at:at + n])
            out.append(new)
            stats.append(st)
            at += n
        return out, stats

    def step(self, states):
        """One generation of every run. Returns (states, stats), a list each."""
        k_asks, episode_keys = self._keys(states)
        # Typed and placed as the generation's outputs are, fresh or from a checkpoint: a weak
        # type or another placement makes generation 2 trace and compile its calls again (on
        # mjx the whole episode, tens of seconds; on cpu ask, the episode's calls and tell).
        states = jax.device_put(pytree.strong(list(states)), self.backend.placement)
        if self.trainers[0].backend_name == "mjx":
            return self._generation_jit(states, k_asks, episode_keys)
        populations, asked, params, table, keys = self._ask_jit(states, k_asks, episode_keys)
        steps = self.trainers[0].config.episode_steps
        result = self.backend.run(self.policy, params, keys, table, steps)
        return self._tell_jit(populations, asked, result.score, result.counts)

    @functools.cached_property
    def _ask_jit(self):
        return jax.jit(self._ask)

    @functools.cached_property
    def _tell_jit(self):
        return jax.jit(self._tell)

    @functools.cached_property
    def _generation_jit(self):
        def generation(states, k_asks, episode_keys):
            self.traces += 1
            populations, asked, params, table, keys = self._ask(states, k_asks, episode_keys)
            steps = self.trainers[0].config.episode_steps
            episode, _, _ = self.backend._run(self.policy, steps, False, params, keys, table)
            return self._tell(populations, asked, episode.score, episode.counts)
        return jax.jit(generation)


# ---------------------------------------------------------------------------- saving state

def _flatten(tree):
    """A pytree -> {path: numpy array}, PRNG keys as their key data."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = jax.tree_util.keystr(path)
        if jnp.issubdtype(getattr(leaf, "dtype", np.float32), jax.dtypes.prng_key):
            out["key:" + name] = np.asarray(jax.random.key_data(leaf))
        else:
            out[name] = np.asarray(leaf)
    return out


def _unflatten(template, arrays):
    """Inverse of _flatten into the structure of `template`."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    values = []
    for path, leaf in leaves:
        name = jax.tree_util.keystr(path)
        if "key:" + name in arrays:
            data = jnp.asarray(arrays["key:" + name])
            if data.shape != jax.random.key_data(leaf).shape:
                raise UsageError(f"checkpoint key {name} has shape {data.shape}, "
                                 f"this run needs {jax.random.key_data(leaf).shape}")
            values.append(jax.random.wrap_key_data(data))
        elif name in arrays:
            value = jnp.asarray(arrays[name])
            if value.shape != np.shape(leaf):
                raise UsageError(f"checkpoint field {name} has shape {value.shape}, "
                                 f"this run needs {np.shape(leaf)}")
            values.append(value.astype(leaf.dtype))
        else:
            raise UsageError(f"checkpoint lacks field {name}")
    return jax.tree_util.tree_unflatten(treedef, values)


def _atomic_write(path: pathlib.Path, data: bytes):
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def save_checkpoint(path: pathlib.Path, trainer: Trainer, state: TrainState, info: dict, stats):
    """Write `path`.npz (every array of the state, and the generation's population and scores
    from `stats`, whatever the strategy keeps, so that any checkpoint names its best agent) and
    `path`.json (what it is), atomically: the .json is written last and names the .npz, so a
    reader never sees half a checkpoint."""
    arrays = {"state/" + k: v for k, v in _flatten(state).items()}
    arrays["population"] = np.asarray(stats["population"])
    arrays["scores"] = _champion_scores(stats)
    arrays["rng_key"] = np.asarray(jax.random.key_data(trainer.key))
    _atomic_write(path.with_suffix(".npz"), _npz_bytes(arrays))
    meta = {"generation": int(state.generation),
            "milestone": trainer.table_names[int(state.curriculum.milestone)],
            "npz": path.with_suffix(".npz").name, **info}
    _atomic_write(path.with_suffix(".json"), json.dumps(meta, indent=1).encode())


def _champion_scores(stats) -> np.ndarray:
    """A generation's scores with failed episodes (non-finite) at -inf: the champion is their
    argmax, in the champion file and in any checkpoint alike."""
    return np.where(np.asarray(stats["finite"]), np.asarray(stats["fitness"]), -np.inf)


def load_checkpoint(path: pathlib.Path, trainer: Trainer) -> TrainState:
    with np.load(path.with_suffix(".npz")) as z:
        arrays = {k[len("state/"):]: z[k] for k in z.files if k.startswith("state/")}
    return _unflatten(trainer.init(), arrays)


def save_champion(run_dir: pathlib.Path, trainer: Trainer, genome, score: float, generation: int,
                  table: str):
    """champion.npz (the genome) and champion.json (everything that replays it). `score` is
    its mean episode score in the last generation, under `table`."""
    meta = {"score": float(score), "generation": int(generation), "table": table,
            "run": trainer.config.to_json(), "n_genes": int(np.size(genome))}
    _atomic_write(run_dir / "champion.npz", _npz_bytes({"genome": np.asarray(genome, np.float32)}))
    _atomic_write(run_dir / "champion.json", json.dumps(meta, indent=1).encode())


@dataclasses.dataclass(frozen=True)
class Champion:
    """A trained agent and the settings it was trained under."""

    genome: np.ndarray
    config: RunConfig
    score: float
    generation: int
    table: str          # the score table of its last generation
    path: pathlib.Path  # the .json it was loaded from (its .npz lies beside it)

    def policy(self):
        return policy_lib.make_policy(self.config.policy_config())


ES_MEAN = "state/.strategy.inner.mean"


def load_champion(path) -> Champion:
    """Load a champion from a run directory, its champion.{npz,json}, or any checkpoint
    (the best agent of that checkpoint's population; in an evosax strategy's checkpoint
    written before populations were saved, the distribution's mean)."""
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / "champion.json"
    path = path.with_suffix(".json")
    if not path.exists():
        raise UsageError(f"checkpoint {str(path)!r} does not exist: give a run directory, its "
                         "champion.json or a checkpoint .json")
    meta = json.loads(path.read_text())
    run_dir = path.parent if path.name == "champion.json" else path.parent.parent
    if "run" in meta:
        config = RunConfig.from_json(meta["run"])
    else:
        config = RunConfig.from_json(json.loads((run_dir / "config.json").read_text()))
    with np.load(path.with_suffix(".npz")) as z:
        if "genome" in z.files:
            genome = z["genome"]
        elif "population" in z.files:
            best = int(np.argmax(np.where(np.isfinite(z["scores"]), z["scores"], -np.inf)))
            genome = z["population"][best]
        elif ES_MEAN in z.files:   # an evosax run's checkpoint from before 0dc75b9
            genome = z[ES_MEAN]
        else:
            raise UsageError(f"{str(path)!r} holds no genome or population")
    return Champion(genome=np.asarray(genome, np.float32), config=config,
                    score=float(meta.get("score", math.nan)), generation=int(meta.get("generation", -1)),
                    table=meta.get("table") or meta.get("milestone") or "all", path=path)


# ---------------------------------------------------------------------------------- metrics

def metric_names(trainer: Trainer) -> list:
    rates = list(trainer.strategy.rates(trainer.init().strategy))
    return (["generation", "milestone", "best", "mean", "median", *rates,
             *[f"n_{e}" for e in rules.EVENTS], "switched", "wall_seconds",
             "steps_per_second", "physics_steps_per_second"])


def metric_row(trainer: Trainer, state_before: TrainState, state: TrainState, stats, seconds,
               steps: int | None = None) -> dict:
    """One metrics.csv row. `steps`: control steps simulated in `seconds` (default this run's
    generation; in a sweep, every run's generation, as they were stepped together)."""
    fitness = np.asarray(stats["fitness"])
    finite = np.asarray(stats["finite"])
    ok = fitness[finite] if finite.any() else np.array([np.nan])
    counts = np.asarray(stats["counts"])
    steps = trainer.steps_per_generation if steps is None else steps
    row = {"generation": int(state.generation), 
           "milestone": trainer.table_names[int(state_before.curriculum.milestone)],
           "best": float(ok.max()), "mean": float(ok.mean()), "median": float(np.median(ok))}
    row.update({k: float(v) for k, v in trainer.strategy.rates(state.strategy).items()})
    row.update({f"n_{e}": int(c) for e, c in zip(rules.EVENTS, counts)})
    row.update({"switched": int(bool(stats["switched"])), "wall_seconds": round(seconds, 4),
                "steps_per_second": round(steps / seconds, 1),
                "physics_steps_per_second": round(steps * trainer.scene.physics.substeps / seconds, 1)})
    return row


def read_metrics(path) -> list:
    path = pathlib.Path(path)
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ------------------------------------------------------------------------------ run directory

LOCK_NAME = "run.lock"


class RunLock:
    """An exclusive flock on `run.lock` in a run directory, held while one process writes the
    run. The file says who holds it (pid, host, since when); the kernel drops the lock when its
    process dies, so a file left by a killed run blocks nothing."""

    def __init__(self, directory: pathlib.Path):
        self.directory = pathlib.Path(directory)
        self.path = self.directory / LOCK_NAME
        self._fd = None

    def acquire(self):
        """Take the lock, or raise UsageError naming its holder."""
        self.directory.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = dict(line.partition(" ")[::2] for line in
                          os.pread(fd, 4096, 0).decode(errors="replace").splitlines())
            os.close(fd)
            who = (f"pid {holder['pid']} on {holder.get('host', '?')}, since {holder.get('since', '?')}"
                   if "pid" in holder else "a process that has not yet written its pid")
            raise UsageError(f"{str(self.directory)!r} is in use: {who} holds {LOCK_NAME}. One "
                             "process writes a run at a time: wait for it to end, or stop it") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, (f"pid {os.getpid()}\nhost {socket.gethostname()}\n"
                       f"since {time.strftime('%Y-%m-%dT%H:%M:%S%z')}\n").encode(), 0)
        self._fd = fd

    def release(self):
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def resumed_config(out: pathlib.Path, stored: RunConfig, asked: dict) -> RunConfig:
    """The config a resume of the run in `out` goes on with. `asked`: settings given with the
    resume. Each must be the run's own (UsageError names the first that is not), except
    `generations`, which may extend the run: in schedule mode the last milestone's entry grows
    by as many (it is never left, so its entry only says how long the run goes on)."""
    generations = asked.get("generations", stored.generations)
    if not (isinstance(generations, int) and generations >= stored.generations):
        raise UsageError(f"--resume {str(out)!r}: generations={generations!r}: a resume can extend "
                         f"the run's {stored.generations} generations, not shorten them")
    config = stored
    if generations > stored.generations:
        schedule = tuple(stored.schedule)
        if stored.curriculum == "schedule":
            schedule = (*schedule[:-1], schedule[-1] + generations - stored.generations)
        config = dataclasses.replace(stored, generations=generations, schedule=schedule)
    for name, value in asked.items():
        have = getattr(config, name)
        if isinstance(have, tuple):
            value = tuple(value)
        if name == "schedule" and config.curriculum == "schedule":
            same = len(value) == len(have) and value[:-1] == have[:-1]
        else:
            same = name == "generations" or value == have
        if not same:
            raise UsageError(f"--resume {str(out)!r}: its config has {name}={have!r} but this run "
                             f"asks for {value!r}; resume with the run's own settings (only "
                             "--generations may grow)")
    return config


def prepare_run_dir(out: pathlib.Path, config: RunConfig | None, resume: bool,
                    settings: dict | None = None):
    """Check `out` before anything is written. Returns the config to use. On resume the
    settings asked for are `config`'s, or `settings` (the flags given) where config is None."""
    cfg_path = out / "config.json"
    if resume:
        if not cfg_path.exists():
            raise UsageError(f"--resume {str(out)!r}: no config.json there, so it is not a run")
        stored = RunConfig.from_json(json.loads(cfg_path.read_text()))
        asked = dataclasses.asdict(config) if config is not None else dict(settings or {})
        config = resumed_config(out, stored, asked)
        if not _checkpoint_paths(out / "checkpoints"):
            raise UsageError(f"--resume {str(out)!r}: no checkpoint yet (checkpoints/latest.json)")
        return config
    # A run.lock alone is what a run killed before its first write leaves.
    if out.exists() and (not out.is_dir() or any(p.name != LOCK_NAME for p in out.iterdir())):
        if cfg_path.exists():
            raise UsageError(f"--out {str(out)!r} already holds a run: pass --resume {str(out)!r} "
                             "to continue it, or choose a new --out")
        raise UsageError(f"--out {str(out)!r} exists and is not a run directory: choose a new or "
                         "empty directory")
    return config


def _checkpoint_paths(ckpt_dir: pathlib.Path) -> list:
    """The checkpoints (paths without suffix) a resume may start from, in the order it tries
    them: latest, then gen_NNNNN and switch_NNNNN, latest generation first."""
    stems = {p.stem for p in ckpt_dir.glob("*.npz")} | {p.stem for p in ckpt_dir.glob("*.json")}
    numbered = sorted((s for s in stems if s.partition("_")[0] in ("gen", "switch")
                       and s.partition("_")[2].isdigit()),
                      key=lambda s: (-int(s.partition("_")[2]), s))
    return [ckpt_dir / s for s in (["latest"] if "latest" in stems else []) + numbered]


def _intact_state(path: pathlib.Path, trainer: Trainer) -> tuple:
    """(state, None) if the checkpoint at `path` is intact: its .json parses, its .npz loads
    with every field of the state at the right shape, and both name the same generation;
    else (None, why)."""
    try:
        generation = int(json.loads(path.with_suffix(".json").read_text())["generation"])
    except FileNotFoundError:
        return None, "no .json"
    except (OSError, ValueError, KeyError, TypeError) as e:
        return None, f".json: {type(e).__name__}: {e}"
    npz = path.with_suffix(".npz")
    if not npz.exists():
        return None, "no .npz"
    if not zipfile.is_zipfile(npz):   # np.load would take it for a pickle
        return None, ".npz: not a zip archive (cut short or overwritten)"
    try:
        state = load_checkpoint(path, trainer)
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        return None, f".npz: {type(e).__name__}: {e}"
    if int(state.generation) != generation:
        return None, f".json says generation {generation}, .npz holds {int(state.generation)}"
    return state, None


class RunDir:
    """One run's directory: its config, metrics.csv, checkpoints and champion."""

    def __init__(self, out, config: RunConfig | None, resume: bool, backend=None,
                 settings: dict | None = None):
        self.out = pathlib.Path(out)
        self.config = prepare_run_dir(self.out, config, resume, settings)
        self.resume = resume
        self.trainer = Trainer(self.config, backend=backend)
        self.ckpt_dir = self.out / "checkpoints"
        self.names = metric_names(self.trainer)
        self.lock = RunLock(self.out)
        self._resumed = None

    def take(self):
        """Lock the directory; on resume, then find the state to go on from (nothing written
        but run.lock). Raises UsageError if another process holds it or no checkpoint is intact."""
        self.lock.acquire()
        if self.resume:
            try:
                self._resumed = self._newest_intact()
            except BaseException:
                self.lock.release()
                raise

    def _newest_intact(self) -> TrainState:
        """The newest intact checkpoint's state; says on stderr which ones it skipped and why."""
        skipped = []
        for path in _checkpoint_paths(self.ckpt_dir):
            state, why = _intact_state(path, self.trainer)
            if state is None:
                skipped.append(f"{path.name} ({why})")
                continue
            if skipped:
                print(f"resume {str(self.out)!r}: skipped damaged checkpoints {'; '.join(skipped)}; "
                      f"resuming from {path.name} (generation {int(state.generation)})",
                      file=sys.stderr, flush=True)
            return state
        raise UsageError(f"--resume {str(self.out)!r}: no intact checkpoint in {str(self.ckpt_dir)!r}: "
                         + "; ".join(skipped))

    def open(self) -> TrainState:
        """The state to go on from: the newest intact checkpoint, or a fresh start (written
        out). Call after take()."""
        if self.resume:
            state = self._resumed
            done = int(state.generation)
            # Rows past the checkpoint (a kill between the two writes, or a damaged latest
            # checkpoint) are redone.
            rows = [r for r in read_metrics(self.out / "metrics.csv") if int(r["generation"]) <= done]
            buf = io.StringIO()
            w = csv.DictWriter(buf, fieldnames=self.names)
            w.writeheader()
            w.writerows(rows)
            _atomic_write(self.out / "metrics.csv", buf.getvalue().encode())
            if RunConfig.from_json(json.loads((self.out / "config.json").read_text())) != self.config:
                # Extended (--generations): the new count, written whole or not at all.
                _atomic_write(self.out / "config.json",
                              json.dumps(self.config.to_json(), indent=1).encode())
            return state
        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        _atomic_write(self.out / "config.json", json.dumps(self.config.to_json(), indent=1).encode())
        with open(self.out / "metrics.csv", "w", newline="") as f:
            csv.DictWriter(f, fieldnames=self.names).writeheader()
        return self.trainer.init()

    def done(self, state: TrainState) -> bool:
        return int(state.generation) >= self.config.generations

    def record(self, before: TrainState, state: TrainState, stats, seconds: float, steps: int) -> dict:
        """The metrics row, then the checkpoints of this generation (in that order: a kill
        between them costs only the redone generation), then the champion after the last."""
        row = metric_row(self.trainer, before, state, stats, seconds, steps)
        with open(self.out / "metrics.csv", "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.names).writerow(row)
            f.flush()
            os.fsync(f.fileno())
        if not np.asarray(stats["finite"]).any():
            return row   # nothing to keep: train_runs stops, and a resume would redo it
        g, trainer, config = int(state.generation), self.trainer, self.config
        info = {"best": row["best"], "mean": row["mean"]}
        save_checkpoint(self.ckpt_dir / "latest", trainer, state, info, stats)
        if row["switched"]:
            save_checkpoint(self.ckpt_dir / f"switch_{g:05d}", trainer, state, info, stats)
        if g % config.checkpoint_every == 0 or row["switched"] or g == config.generations:
            if g % config.checkpoint_every == 0:
                save_checkpoint(self.ckpt_dir / f"gen_{g:05d}", trainer, state, info, stats)
            _refresh_plot(self.out)
        if g == config.generations:
            fitness = _champion_scores(stats)
            best = int(np.argmax(fitness))
            save_champion(self.out, trainer, np.asarray(stats["population"])[best], fitness[best],
                          g, row["milestone"])
        return row


def train(config: RunConfig, out, resume: bool = False, progress: bool = True,
          stop_after: int | None = None, backend=None):
    """Run (or resume) a training run into directory `out`. Returns (trainer, state).

    stop_after: end after this many generations of this call (tests use it to fake a kill)."""
    (run_dir, state), = train_many([config], [out], resume, progress, stop_after, backend)
    return run_dir.trainer, state


def open_runs(configs, outs, resume: bool = False, backend=None, settings: dict | None = None) -> list:
    """RunDirs of several runs that will be stepped together, all checked and locked before any
    is written to; the later runs share the first one's backend. settings: on resume with
    configs of None, the settings given (each must be the run's own; generations may grow)."""
    runs = []
    for config, out in zip(configs, outs, strict=True):
        runs.append(RunDir(out, config, resume, backend=backend, settings=settings))
        backend = runs[0].trainer.backend
    Lockstep([r.trainer for r in runs])   # raises if they cannot share one call
    try:
        for r in runs:
            r.take()
    except BaseException:
        for r in runs:
            r.lock.release()
        raise
    return runs


def train_many(configs, outs, resume: bool = False, progress: bool = True,
               stop_after: int | None = None, backend=None):
    """Train (or resume) several runs, each in its own directory, their generations stepped
    together through one batched backend call (see Lockstep). A run that has all its
    generations drops out. Returns [(RunDir, state)] in the order given."""
    return train_runs(open_runs(configs, outs, resume, backend), progress, stop_after)


def train_runs(runs, progress: bool = True, stop_after: int | None = None):
    """The loop of train_many over RunDirs from open_runs. Releases their locks at the end."""
    try:
        return _train_runs(runs, progress, stop_after)
    finally:
        for r in runs:
            r.lock.release()


def _train_runs(runs, progress: bool, stop_after: int | None):
    states = [r.open() for r in runs]
    bar = None
    if progress:
        from tqdm import tqdm
        total = max(r.config.generations for r in runs)
        bar = tqdm(total=total, initial=min(int(s.generation) for s in states), unit="gen",
                   dynamic_ncols=True)
    ran, lockstep, active_before = 0, None, None
    try:
        while True:
            active = [i for i, (r, s) in enumerate(zip(runs, states)) if not r.done(s)]
            if not active:
                break
            if active != active_before:   # a run that finished drops out
                lockstep = Lockstep([runs[i].trainer for i in active])
                active_before = active
            before = [states[i] for i in active]
            t0 = time.perf_counter()
            after, stats = lockstep.step(before)
            jax.block_until_ready(after)
            seconds = time.perf_counter() - t0
            rows = []
            for i, b, a, st in zip(active, before, after, stats):
                rows.append(runs[i].record(b, a, st, seconds, lockstep.steps_per_generation))
                states[i] = a
            failed = [(runs[i], int(a.generation)) for i, a, st in zip(active, after, stats)
                      if not np.asarray(st["finite"]).any()]
            if failed:
                raise RunFailed("; ".join(
                    f"{str(r.out)!r}: every agent of generation {g} scored NaN (its physics blew "
                    "up in every episode)" for r, g in failed)
                    + ". Its metrics row is written, no checkpoint. Check the physics settings "
                    "(--max-joint-rate, --substeps, --gravity) and the policy's output "
                    "(--output-scale, --base-policy)")
            if bar is not None:
                bar.set_postfix_str(_progress_text(runs[active[0]].trainer, after[0], rows, len(active)))
                bar.update(min(int(s.generation) for s in states) - bar.n)
            ran += 1
            if stop_after is not None and ran >= stop_after:
                break
    finally:
        if bar is not None:
            bar.close()
    return list(zip(runs, states))


# ---------------------------------------------------------------------------------- sweeps

def parse_vary(spec: str) -> tuple:
    """'curriculum=schedule,single' -> ('curriculum', ['schedule', 'single']), each value
    converted to the RunConfig field's type (tuples split on '/': 'schedule=300/300/100')."""
    fields = {f.name: f for f in dataclasses.fields(RunConfig)}
    name, sep, values = spec.partition("=")
    name = name.strip().replace("-", "_")
    if not sep or not values:
        raise UsageError(f"--vary={spec!r}: write SETTING=VALUE[,VALUE...], e.g. curriculum=schedule,single")
    if name not in fields or name in ("seed",):
        valid = sorted(set(fields) - {"seed"})
        raise UsageError(f"--vary={spec!r}: {name!r} is not a setting that can vary; "
                         f"use --seeds for seeds, or one of {valid}")
    default = fields[name].default
    def convert(text):
        try:
            if isinstance(default, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                return text.lower() in ("true", "1")
            if isinstance(default, tuple):
                return tuple(int(x) for x in text.split("/"))
            return type(default)(text)
        except ValueError:
            raise UsageError(f"--vary={spec!r}: {text!r} is not a valid {name} "
                             f"(like {default!r})") from None
    return name, [convert(v.strip()) for v in values.split(",")]


def sweep_configs(base: RunConfig, seeds, vary=()) -> dict:
    """{run name: RunConfig} of every combination of the `vary` settings and the seeds.
    A run name lists what differs from `base`, e.g. 'curriculum=single-seed=3'."""
    import itertools
    names = [n for n, _ in vary]
    if len(set(names)) != len(names):
        raise UsageError(f"--vary names a setting twice: {names}")
    runs = {}
    for combo in itertools.product(*[values for _, values in vary]):
        for seed in seeds:
            settings = dict(zip(names, combo), seed=int(seed))
            if settings.get("curriculum") == "schedule" and "schedule" in settings:
                settings.setdefault("generations", sum(settings["schedule"]))
            try:
                config = dataclasses.replace(base, **settings)
            except UsageError as e:
                raise UsageError(f"run {settings}: {e}") from None
            label = "-".join(f"{k}={'/'.join(map(str, v)) if isinstance(v, tuple) else v}"
                             for k, v in settings.items())
            runs[label] = config
    return runs


def write_sweep(out: pathlib.Path, runs: dict, vary=()):
    """sweep.json: the run names (subdirectories of `out`) and what varied, for --resume."""
    out.mkdir(parents=True, exist_ok=True)
    meta = {"runs": list(runs), "vary": {n: list(v) for n, v in vary}}
    _atomic_write(out / "sweep.json", json.dumps(meta, indent=1).encode())


def read_sweep(out: pathlib.Path) -> list:
    path = pathlib.Path(out) / "sweep.json"
    if not path.exists():
        return []
    return json.loads(path.read_text())["runs"]


def _progress_text(trainer, state, rows, n_runs: int) -> str:
    row = rows[0]
    speed = f"{row['steps_per_second'] / 1e3:.0f}k steps/s"
    if n_runs > 1:
        best = np.median([r["best"] for r in rows])
        return f"{n_runs} runs, median best={best:.0f} {speed}"
    rate = ", ".join(f"{k}={row[k]:.3g}" for k in trainer.strategy.rates(state.strategy)
                     if k in ("eta", "gamma", "std"))
    return f"{row['milestone']} best={row['best']:.0f} mean={row['mean']:.0f} {rate} {speed}"


def _refresh_plot(out: pathlib.Path):
    from shaper import plots
    plots.scores_png(out, out / "scores.png")
