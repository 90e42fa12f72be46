"""Strategies behind one ask/tell seam: the paper's GA, and evosax's OpenAI-ES, CMA-ES and
separable (diagonal) CMA-ES.

Every strategy offers
    init(key, population_or_mean) -> state
    ask(key, state) -> (population (P, G), state)
    tell(population (P, G), fitness (P,), state) -> state     # fitness: HIGHER IS BETTER
    milestone_switched(state, switched, to_last) -> state     # the scores' scale changed
    rates(state) -> dict of loggable scalars
    best(state) -> (genome (G,), fitness)                     # best ever told, higher is better
so the training loop can swap the GA for another strategy without touching the simulator.

Sign convention: evosax MINIMISES. The only place where our scores cross into evosax is
`to_evosax_fitness`, which negates them (after replacing non-finite scores by the worst finite
one); `EvosaxStrategy.best` negates evosax's best fitness back. Nothing else flips signs.

evosax 0.3.2 API used here (checked against the installed source):
  algo = evosax.algorithms.Open_ES(population_size, solution, use_antithetic_sampling=True,
             optimizer=optax.sgd(1e-3), std_schedule=optax.constant_schedule(1.0))
  algo = evosax.algorithms.CMA_ES(population_size, solution)
  params = algo.default_params   (a flax struct; CMA_ES's step size is params.std_init = 1.0)
  state = algo.init(key, mean, params)
  population, state = algo.ask(key, state, params)
  state, metrics = algo.tell(key, population, fitness, state, params)   # fitness minimised
  state.best_solution, state.best_fitness (minimised; inf before the first tell), state.std
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
from shaper import pytree

from shaper.evolve.ga import GA, GAConfig, GASettings, Population
from shaper.usage import Range, check_settings, setting

STRATEGIES = ("ga", "openes", "cmaes", "sep_cmaes")

# Stand-in score when a whole population failed (all scores non-finite): all equal, so no
# direction is preferred; large and negative so it reads as "very bad" if logged.
FAILED_SCORE = -1e30


@runtime_checkable
class Strategy(Protocol):
    """The ask/tell seam. Fitness is higher-is-better everywhere on this side of it."""

    def init(self, key: jax.Array, population_or_mean: jax.Array) -> Any: ...

    def ask(self, key: jax.Array, state: Any) -> tuple[jax.Array, Any]: ...

    def tell(self, population: jax.Array, fitness: jax.Array, state: Any) -> Any: ...

    def milestone_switched(self, state: Any, switched: jax.Array, to_last: jax.Array) -> Any: ...

    def rates(self, state: Any) -> dict[str, jax.Array]: ...

    def best(self, state: Any) -> tuple[jax.Array, jax.Array]: ...


def to_evosax_fitness(fitness: jax.Array) -> jax.Array:
    """Our scores (P,) (higher is better) -> evosax fitness (P,) (lower is better).

    Non-finite scores (NaN, +-inf from a failed episode) first become the worst finite score of
    the population (FAILED_SCORE if there is none), so they rank last and never reach evosax.
    """
    fitness = jnp.asarray(fitness, jnp.float32)
    finite = jnp.isfinite(fitness)
    worst = jnp.min(jnp.where(finite, fitness, jnp.inf))
    worst = jnp.where(jnp.any(finite), worst, FAILED_SCORE)
    return -jnp.where(finite, fitness, worst)


@dataclasses.dataclass(frozen=True)
class ESConfig(Population):
    """Settings of the evosax strategies, each declared once (usage.setting); population: P
    (even for OpenES, which samples antithetic pairs)."""

    # Genes live in [-1, 1], so evosax's default step size of 1.0 would be too coarse.
    sigma: float = setting(0.1, Range(0, 100, open_low=True),
                           "openes / cmaes / sep_cmaes: the search distribution's spread "
                           "(openes's constant noise std, cmaes's initial step size)")
    learning_rate: float = setting(0.05, Range(0, 100, open_low=True),
                                   "openes: Adam's step size for the mean (unused by cmaes)")
    # A last stage of finer steps (RESULTS 2t: a goal champion trained on under goal_strict at
    # 0.01 lost most of its target wall, where one command at 0.05 throughout did not; 2u: the
    # goal_strict presets, that stage inside one run).
    final_learning_rate: float | None = setting(
        None, Range(0, 100, open_low=True, optional=True, note="or none: --learning-rate throughout"),
        "openes: Adam's step size under the curriculum's last milestone; at the switch to it "
        "Adam starts afresh from the distribution's mean")
    # Large early steps, fine late ones, in one run: meant for the bare GPU run at the 3-minute
    # mark, not yet measured there (RESULTS 2v).
    learning_rate_end: float | None = setting(
        None, Range(0, 100, open_low=True, optional=True, note="or none: --learning-rate throughout"),
        "openes: Adam's step size falls linearly from --learning-rate to this over "
        "--decay-generations generations, then stays at it")
    decay_generations: int = setting(30, Range(1, 10**6, integer=True),
                                     "openes with --learning-rate-end: the generations over "
                                     "which Adam's step size falls")

    def __post_init__(self):
        check_settings(self)
        if self.learning_rate_end is not None and self.final_learning_rate is not None:
            raise ValueError(f"learning_rate_end={self.learning_rate_end!r}: a run's step size "
                             "either falls over its first generations (--learning-rate-end) or "
                             "drops at its last milestone (--final-learning-rate="
                             f"{self.final_learning_rate!r}): give one of them")

    def learning_rate_schedule(self):
        """Adam's step size: the number, or (with learning_rate_end) an optax schedule of the
        tell's count."""
        if self.learning_rate_end is None:
            return self.learning_rate
        import optax
        return optax.linear_schedule(self.learning_rate, self.learning_rate_end,
                                     self.decay_generations)


def _values(config, cls) -> dict:
    """{field: value} of `config` for the fields of the dataclass `cls`."""
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(cls)}


@dataclasses.dataclass(frozen=True)
class StrategyConfig(ESConfig, GASettings):
    """The strategy stage's settings, as a run declares them (RunConfig.strategy): which
    strategy (`name`) and the tunables of each, declared by their own configs (GASettings,
    ESConfig: this class has their fields); the chosen one's are checked by its own config,
    which `resolve` builds (GAConfig for the GA, ESConfig for evosax's). Defaults: the paper's
    GA at its size."""

    name: str = setting("ga", choices=STRATEGIES, help="ga, openes, cmaes or sep_cmaes")

    def __post_init__(self):
        check_settings(self)
        if self.name == "openes" and isinstance(self.population, int) and self.population % 2:
            raise ValueError(f"population={self.population!r}: openes samples antithetic pairs: "
                             "use an even population")
        for name in ("final_learning_rate", "learning_rate_end"):
            if getattr(self, name) is not None and self.name != "openes":
                raise ValueError(f"{name}={getattr(self, name)!r}: only openes steps with a "
                                 f"learning rate, this run's strategy is {self.name!r}: give none")
        self.resolve()

    @property
    def keeps_mean(self) -> bool:
        """Whether the strategy searches around a distribution mean (evosax's do; the GA keeps
        a population only): what a run's validation choice and `--genome mean` need."""
        return self.name != "ga"

    def resolve(self, plateau_window: int = GAConfig.plateau_window):
        """The chosen strategy's config (make_strategy's), with the GA's plateau window (the
        curriculum's, which RunConfig links)."""
        if self.name == "ga":
            return GAConfig(**_values(self, GASettings), plateau_window=plateau_window)
        return ESConfig(**_values(self, ESConfig))


@pytree.dataclass
class ESState:
    """An evosax state plus the key its next tell uses (our tell takes no key); `final` (bool
    scalar) where a final learning rate is set: whether the tells step at it (the last
    milestone's); None, no leaf, elsewhere, so that those states are as they always were."""

    inner: Any
    tell_key: jax.Array
    final: jax.Array | None = None


class EvosaxStrategy:
    """An evosax 0.3 distribution-based algorithm behind our higher-is-better ask/tell.

    Genomes are not normalised: the distribution's mean and step size keep them in range.
    """

    def __init__(self, name: str, algorithm: Any, params: Any, n_genes: int,
                 final_algorithm: Any = None, learning_rates: tuple[float, float] | None = None,
                 learning_rate_schedule: Any = None):
        """final_algorithm: OpenAI-ES's algorithm for the last milestone, `algorithm` but for
        Adam's step size, and learning_rates (the first, the final) where a final learning
        rate is set; None otherwise. learning_rate_schedule: Adam's step size as a function of
        its step count, where it falls over the first generations (logged by `rates`)."""
        self.name = name
        self.algorithm = algorithm
        self.params = params
        self.n_genes = int(n_genes)
        self.final_algorithm = final_algorithm
        self.learning_rates = learning_rates
        self.learning_rate_schedule = learning_rate_schedule

    @partial(jax.jit, static_argnums=0)
    def init(self, key: jax.Array, population_or_mean: jax.Array) -> ESState:
        """Start from a mean genome (G,), or from a population (P, G) whose row mean is used."""
        x = jnp.asarray(population_or_mean, jnp.float32)
        mean = x if x.ndim == 1 else x.mean(axis=0)
        if mean.shape != (self.n_genes,):
            raise ValueError(
                f"{self.name}: expected a mean ({self.n_genes},) or a population (P, "
                f"{self.n_genes}), got shape {tuple(x.shape)}"
            )
        k_init, k_tell = jax.random.split(key)
        inner = self.algorithm.init(k_init, mean, self.params)
        final = None if self.final_algorithm is None else jnp.zeros((), bool)
        return ESState(inner=inner, tell_key=k_tell, final=final)

    @partial(jax.jit, static_argnums=0)
    def ask(self, key: jax.Array, state: ESState) -> tuple[jax.Array, ESState]:
        """Sample a population (P, G) from the search distribution."""
        k_ask, k_tell = jax.random.split(key)
        population, inner = self.algorithm.ask(k_ask, state.inner, self.params)
        return population, state.replace(inner=inner, tell_key=k_tell)

    @partial(jax.jit, static_argnums=0)
    def tell(self, population: jax.Array, fitness: jax.Array, state: ESState) -> ESState:
        """Update the distribution with scores (P,), higher is better (negated for evosax)."""
        def tell_by(algorithm):
            return lambda: algorithm.tell(state.tell_key, population, to_evosax_fitness(fitness),
                                          state.inner, self.params)[0]
        if self.final_algorithm is None:
            inner = tell_by(self.algorithm)()
        else:   # the same state either way; only Adam's step size differs
            inner = jax.lax.cond(state.final, tell_by(self.final_algorithm),
                                 tell_by(self.algorithm))
        return state.replace(inner=inner)

    def milestone_switched(self, state: ESState, switched: jax.Array,
                           to_last: jax.Array) -> ESState:
        """The state after a generation that ended a milestone where `switched`: unchanged
        (evosax's algorithms keep no plateau window to restart), except where `to_last` (the
        next milestone is the curriculum's last) and a final learning rate is set: from then on
        the tells step at that rate, and Adam starts afresh (no moments, step count 0) from the
        same mean, as a run started from the mean would (--start-from)."""
        del switched
        if self.final_algorithm is None:
            return state
        fresh = self.algorithm.optimizer.init(jnp.zeros((self.n_genes,), jnp.float32))
        opt_state = jax.tree.map(lambda new, old: jnp.where(to_last, new, old), fresh,
                                 state.inner.opt_state)
        return state.replace(inner=state.inner.replace(opt_state=opt_state),
                             final=state.final | to_last)

    def rates(self, state: ESState) -> dict[str, jax.Array]:
        """Loggable numbers: the distribution's step size `std`, and Adam's `learning_rate`
        (of the next tell) where it changes during a run (a final one, or a falling one)."""
        rates = {"std": jnp.asarray(state.inner.std, jnp.float32)}
        if self.learning_rate_schedule is not None:   # Adam's count: the tells so far
            import optax
            count, = (s.count for s in state.inner.opt_state
                      if isinstance(s, optax.ScaleByScheduleState))
            rates["learning_rate"] = jnp.asarray(self.learning_rate_schedule(count), jnp.float32)
        if self.final_algorithm is not None:
            first, final = self.learning_rates
            rates["learning_rate"] = jnp.where(state.final, jnp.float32(final), jnp.float32(first))
        return rates

    def best(self, state: ESState) -> tuple[jax.Array, jax.Array]:
        """Best genome ever told (G,) and its score, higher is better (-inf before any tell)."""
        return state.inner.best_solution, -state.inner.best_fitness

    def mean(self, state: ESState) -> jax.Array:
        """The distribution's mean genome (G,)."""
        return state.inner.mean


def make_strategy(name: str, config: Any = None, n_genes: int = 3100) -> Strategy:
    """Build a strategy by name.

    name: "ga" (config: GAConfig or None for defaults), "openes", "cmaes" or "sep_cmaes" (config: ESConfig
    or None). n_genes: G, the genome length. Raises ValueError for an unknown name and
    TypeError for a config of the wrong kind.
    """
    if name not in STRATEGIES:
        raise ValueError(f"unknown strategy {name!r}; valid choices: {STRATEGIES}")
    if name == "ga":
        config = GAConfig() if config is None else config
        if not isinstance(config, GAConfig):
            raise TypeError(f"strategy 'ga' needs a GAConfig, got {type(config).__name__}")
        return GA(config, n_genes)

    # evosax (and its flax and optax) only when an evosax strategy is asked for.
    import optax
    from evosax import algorithms as evosax_algorithms

    config = ESConfig() if config is None else config
    if not isinstance(config, ESConfig):
        raise TypeError(f"strategy {name!r} needs an ESConfig, got {type(config).__name__}")
    solution = jnp.zeros((int(n_genes),), jnp.float32)  # evosax only reads its shape
    if name == "openes":
        if config.population % 2:
            raise ValueError(
                f"openes samples antithetic pairs: population must be even, got {config.population}"
            )
        def open_es(learning_rate):
            return evosax_algorithms.Open_ES(
                population_size=config.population,
                solution=solution,
                optimizer=optax.adam(learning_rate),
                std_schedule=optax.constant_schedule(config.sigma),
            )
        schedule = config.learning_rate_schedule()
        algorithm = open_es(schedule)
        if config.final_learning_rate is None:
            return EvosaxStrategy(name, algorithm, algorithm.default_params, n_genes,
                                  learning_rate_schedule=schedule if callable(schedule) else None)
        # A final learning rate: a second algorithm, the same but for Adam's step size (its
        # state has the same shape), for the tells of the last milestone.
        return EvosaxStrategy(name, algorithm, algorithm.default_params, n_genes,
                              final_algorithm=open_es(config.final_learning_rate),
                              learning_rates=(config.learning_rate, config.final_learning_rate))
    else:
        # cmaes: a full G x G covariance, eigendecomposed every ask (O(G^3): at the paper's
        # 3,100 genes it costs seconds a generation on a CPU); sep_cmaes: its diagonal, O(G).
        cls = evosax_algorithms.CMA_ES if name == "cmaes" else evosax_algorithms.Sep_CMA_ES
        algorithm = cls(population_size=config.population, solution=solution)
        params = algorithm.default_params.replace(std_init=jnp.asarray(config.sigma, jnp.float32))
    return EvosaxStrategy(name, algorithm, params, n_genes)
