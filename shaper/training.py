"""Training: the state a run carries, one generation, and the loop around it.

    trainer = Trainer(config)                         # scene, backend, policy, strategy, tables
    generation = make_generation([trainer], trainer.backend)
    states, stats = generation([trainer.init()])      # ask, episodes, score, tell

`train` / `train_many` run that loop over run directories (shaper.rundir), several runs'
generations stepped together through one batched backend call (a sweep, shaper.sweeps).
"""

from __future__ import annotations

import dataclasses
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from shaper import metrics
from shaper import policy as policy_lib
from shaper import pytree
from shaper import scoring
from shaper import scene as scene_lib
from shaper import sim
from shaper.evolve import curriculum as curriculum_lib
from shaper.evolve import strategies as strategies_lib
from shaper.rundir import RunDir, RunLock, prepare_run_dir
from shaper.settings import RunConfig
from shaper.sweeps import check_shared


class RunFailed(RuntimeError):
    """A run that cannot go on (every agent of a generation failed): the message says which
    run and generation, and what to check."""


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
        self.scene = scene_lib.load(config.physics)
        self.rules_config = config.rules
        self.policy_config = config.policy_config()
        self.policy = policy_lib.make_policy(self.policy_config)
        self.backend = backend or sim.make_backend(config.backend, self.scene, self.rules_config,
                                                   threads=config.threads or None)
        n_genes = self.policy_config.n_genes
        self.strategy = strategies_lib.make_strategy(config.strategy.name, config.strategy_config(),
                                                     n_genes)
        self.curriculum_config = config.curriculum
        self.table_names = curriculum_lib.tables(self.curriculum_config)
        self.tables = jnp.stack([jnp.asarray(scoring.table_weights(t)) for t in self.table_names])
        self.key = jax.random.key(config.seed)

    def init(self, start=None) -> TrainState:
        """A fresh state: the search started from random genomes, or from the genome `start`
        (G,) (a fresh run's start_from: checkpoints.load_start), which each strategy's init
        takes as its own (an evolution strategy's mean, every agent of the GA). Without `start`
        also the template a resume loads its checkpoint into: it reads no file."""
        k_init, k_strategy = jax.random.split(jax.random.fold_in(self.key, -1 % 2**31))
        population = (policy_lib.init_population(self.policy_config, k_init,
                                                 self.config.strategy.population)
                      if start is None else jnp.asarray(start, jnp.float32))
        return TrainState(strategy=self.strategy.init(k_strategy, population),
                          curriculum=curriculum_lib.init(self.curriculum_config),
                          generation=jnp.int32(0))

    def generation_keys(self, generation: int):
        """Keys of generation g: its breeding, and its E episodes (shared by all agents)."""
        k = jax.random.fold_in(self.key, generation)
        k_ask, k_episodes = jax.random.split(k)
        return k_ask, jax.random.split(k_episodes, self.config.episodes_per_agent)

    def _finish(self, state: TrainState, population, counts):
        """Score the episodes under the milestone's table, tell the strategy, update the
        curriculum. counts: (P, E, n_events)."""
        score = scoring.score(counts, self.tables[state.curriculum.milestone])
        fitness = score.mean(axis=1)
        finite = jnp.isfinite(fitness) & (fitness > scoring.NAN_SCORE / 2)
        mean = jnp.sum(jnp.where(finite, fitness, 0.0)) / jnp.maximum(finite.sum(), 1)
        strategy_state = self.strategy.tell(population, jnp.where(finite, fitness, -jnp.inf),
                                            state.strategy)
        curriculum, switched = curriculum_lib.update(self.curriculum_config, state.curriculum, mean)
        last = curriculum_lib.last_milestone(self.curriculum_config)
        to_last = switched & (curriculum.milestone == last)
        strategy_state = self.strategy.milestone_switched(strategy_state, switched, to_last)
        stats = {"fitness": fitness, "finite": finite, "mean": mean, "switched": switched,
                 "counts": counts.sum(axis=(0, 1)), "population": population}
        return TrainState(strategy_state, curriculum, state.generation + 1), stats

    @property
    def steps_per_generation(self) -> int:
        return self.config.steps_per_generation


def make_generation(trainers, backend):
    """`generation(states) -> (states, stats)`, a list each in the order of `trainers`: one
    generation of every run, each with its own strategy, curriculum, seed and launches, their
    episodes in one call of `backend`: ask, the episodes (their event counts), then score and
    tell. Where the backend's episodes trace, the whole generation is one jitted program;
    elsewhere ask and tell are jitted around the backend's call."""
    trainers = list(trainers)
    policy, steps = trainers[0].policy, trainers[0].config.episode_steps
    sizes = [t.config.strategy.population for t in trainers]

    def ask(states, k_asks, episode_keys):
        """Every run's population and episode keys, stacked for one call."""
        populations, asked = [], []
        for t, s, k in zip(trainers, states, k_asks):
            population, strategy_state = t.strategy.ask(k, s.strategy)
            populations.append(population)
            asked.append(dataclasses.replace(s, strategy=strategy_state))
        if len(trainers) == 1:   # one run: every agent meets the same episodes
            return populations, asked, populations[0], episode_keys[0]
        keys = jnp.concatenate([jnp.broadcast_to(e[None], (n,) + e.shape)
                                for e, n in zip(episode_keys, sizes)])
        return populations, asked, jnp.concatenate(populations), keys

    def tell(populations, asked, counts):
        out, stats, at = [], [], 0
        for t, s, population, n in zip(trainers, asked, populations, sizes):
            new, st = t._finish(s, population, counts[at:at + n])
            out.append(new)
            stats.append(st)
            at += n
        # Strong types out (OpenAI-ES's tell keeps its std weak): the next generation's
        # pytree.strong then casts nothing outside this program.
        return pytree.strong(out), stats

    ask_jit, tell_jit = jax.jit(ask), jax.jit(tell)

    def one_generation(states, k_asks, episode_keys):
        populations, asked, params, keys = ask_jit(states, k_asks, episode_keys)
        return tell_jit(populations, asked, backend.episodes(policy, params, keys, steps))

    step = jax.jit(one_generation) if backend.traceable else one_generation

    def generation(states):
        pairs = [t.generation_keys(int(s.generation)) for t, s in zip(trainers, states)]
        # Typed and placed as the generation's outputs are, fresh or from a checkpoint: a weak
        # type or another placement makes generation 2 trace and compile its calls again (on
        # mjx the whole episode, tens of seconds; on cpu ask, the episode's calls and tell).
        states = jax.device_put(pytree.strong(list(states)), backend.placement)
        return step(states, tuple(k for k, _ in pairs), tuple(e for _, e in pairs))

    return generation


def train(config: RunConfig, out, resume: bool = False, progress: bool = True,
          stop_after: int | None = None, backend=None, refresh_plot=None):
    """Run (or resume) a training run into directory `out`. Returns (trainer, state).
    refresh_plot(out): redraws the run's plot after the generations that checkpoint.

    stop_after: end after this many generations of this call (tests use it to fake a kill)."""
    (run_dir, state), = train_many([config], [out], resume, progress, stop_after, backend,
                                   refresh_plot)
    return run_dir.trainer, state


def open_runs(configs, outs, resume: bool = False, backend=None, settings: dict | None = None,
              refresh_plot=None) -> list:
    """RunDirs of several runs that will be stepped together, all checked and locked before any
    is written to; the later runs share the first one's backend. settings: on resume with
    configs of None, the settings given (each must be the run's own; generations may grow)."""
    outs = [pathlib.Path(out) for out in outs]
    checked = [prepare_run_dir(out, config, resume, settings)
               for config, out in zip(configs, outs, strict=True)]
    check_shared(checked)   # before any is locked or written
    # Every lock before the slow setup (the scene, the backend, the trainers' first states):
    # a second writer is refused at once.
    locks = [RunLock(out) for out in outs]
    try:
        for lock in locks:
            lock.acquire()
        runs = []
        for config, out, lock in zip(checked, outs, locks):
            runs.append(RunDir(out, Trainer(config, backend=backend), resume, refresh_plot, lock))
            backend = runs[0].trainer.backend
        for r in runs:
            r.take()
    except BaseException:
        for lock in locks:
            lock.abandon()
        raise
    return runs


def train_many(configs, outs, resume: bool = False, progress: bool = True,
               stop_after: int | None = None, backend=None, refresh_plot=None):
    """Train (or resume) several runs, each in its own directory, their generations stepped
    together through one batched backend call (make_generation). A run that has all its
    generations drops out. Returns [(RunDir, state)] in the order given."""
    return train_runs(open_runs(configs, outs, resume, backend, refresh_plot=refresh_plot),
                      progress, stop_after)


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
    ran, generation, active_before = 0, None, None
    try:
        while True:
            active = [i for i, (r, s) in enumerate(zip(runs, states)) if not r.done(s)]
            if not active:
                break
            if active != active_before:   # a run that finished drops out
                trainers = [runs[i].trainer for i in active]
                generation = make_generation(trainers, trainers[0].backend)
                steps = sum(t.steps_per_generation for t in trainers)
                active_before = active
            before = [states[i] for i in active]
            t0 = time.perf_counter()
            after, stats = generation(before)
            jax.block_until_ready(after)
            seconds = time.perf_counter() - t0
            rows = []
            for i, b, a, st in zip(active, before, after, stats):
                rows.append(runs[i].record(b, a, st, seconds, steps))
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


def _progress_text(trainer, state, rows, n_runs: int) -> str:
    row = rows[0]
    speed = f"{row['steps_per_second'] / 1e3:.0f}k steps/s"
    if n_runs > 1:
        best = np.median([r["best"] for r in rows])
        target = np.median([metrics.outcome_share(r) for r in rows])
        return f"{n_runs} runs, median best={best:.0f} target={target:.1%} {speed}"
    rate = ", ".join(f"{k}={row[k]:.3g}" for k in trainer.strategy.rates(state.strategy)
                     if k in ("eta", "gamma", "std"))
    return (f"{row['milestone']} best={row['best']:.0f} mean={row['mean']:.0f} "
            f"target={metrics.outcome_share(row):.1%} {rate} {speed}")
