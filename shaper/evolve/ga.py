"""The paper's genetic algorithm (SHAPER section 3.3) behind an ask/tell seam.

A genome is one flat float32 vector of G network weights (G = 3100 for the 28 -> 100 -> 3
network); a population is (P, G). Scores are HIGHER-IS-BETTER (we maximise).

One generation:
  1. `ask(key, state)` breeds the next population from the last told one:
       truncation selection: the best `parents` survive unchanged, at the front, best first;
       the other P - parents rows are children, each from two random distinct parents by the
       crossover, then mutated (swap mutation over a fraction eta of the genes with nudges up to
       gamma, then uniform mutation up to gamma) and normalised into [-1, 1].
     The very first ask (nothing told yet) returns the initial population unchanged.
  2. the caller scores the population;
  3. `tell(population, fitness, state)` records the scores.

Mutation schedule (where each step happens, once):
  - decay, in `ask`: every breeding uses the current (eta, gamma) and then decays them,
    eta <- max(eta * eta_decay, eta_floor), gamma <- max(gamma * gamma_decay, gamma_floor),
    so the first children are bred with eta0 and gamma0 exactly;
  - doubling, in `tell`: the told population's mean score goes into a ring buffer, and when
    `curriculum.plateaued` says it has not risen by plateau_gain over plateau_window
    generations, eta <- min(2 eta, eta0) and gamma <- min(2 gamma, gamma0), and the window
    restarts (so the rule cannot fire again before another full window; a milestone switch
    restarts it too, `milestone_switched`). `state.boost` is 2.0 after a tell that doubled,
    else 1.0.
After `tell`, `state.eta` and `state.gamma` are the rates the next breeding will use (log them).

Operators are pure functions of one genome, lifted to the population with jax.vmap.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
from shaper import pytree
from shaper.usage import Range, check_settings, setting

from shaper.policy import uniform_genomes

from shaper.evolve.curriculum import empty_history, plateaued, record

# --------------------------------------------------------------------------------------------
# Per-genome operators: a, b, x are (G,) float32 genomes
# --------------------------------------------------------------------------------------------


def uniform_crossover(key: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """Each gene from a or from b with probability 1/2. a, b: (G,) -> (G,)."""
    take_a = jax.random.bernoulli(key, 0.5, a.shape)
    return jnp.where(take_a, a, b)


def single_point_crossover(key: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """Genes [0, c) from a and [c, G) from b, with the cut c uniform in [1, G-1].

    a, b: (G,) with G >= 2 -> (G,). Both parents always contribute at least one gene. Which
    parent gives the prefix does not matter: the GA draws the pair in random order.
    """
    n = a.shape[0]
    cut = jax.random.randint(key, (), 1, n)  # maxval exclusive: c in [1, n-1]
    return jnp.where(jnp.arange(n) < cut, a, b)


def average_crossover(key: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """The mean of the two parents, (a + b) / 2 (key unused; kept for a common signature)."""
    del key
    return (a + b) / 2


CROSSOVERS = {
    "uniform": uniform_crossover,
    "single_point": single_point_crossover,
    "average": average_crossover,
}


def get_crossover(name: str):
    """Look up a crossover by name; ValueError naming the value and the valid choices."""
    if name not in CROSSOVERS:
        raise ValueError(f"crossover={name!r}: choose one of {tuple(CROSSOVERS)}")
    return CROSSOVERS[name]


def swap_mutation(key: jax.Array, x: jax.Array, eta: jax.Array, gamma: jax.Array,
                  nudge_low: float = -1.0) -> jax.Array:
    """Shuffle round(eta * G) randomly chosen genes among their positions and nudge each of them.

    x: (G,); eta: traced float in [0, 1], the fraction of genes touched; gamma: float, the
    nudge bound, each chosen gene gets uniform noise in [nudge_low * gamma, gamma] (static
    nudge_low: -1, the paper's both ways; 0, the original program's upwards). Returns (G,).
    With gamma = 0 the result is a permutation of x (same multiset of values). Shapes do not
    depend on eta: the k chosen positions are the first k of a random permutation, selected by
    a mask, and their values are shuffled by sorting random keys that pin the others in place.
    """
    n = x.shape[0]
    k_pos, k_shuffle, k_nudge = jax.random.split(key, 3)
    k = jnp.round(jnp.clip(eta, 0.0, 1.0) * n).astype(jnp.int32)
    positions = jax.random.permutation(k_pos, n)  # positions[:k] are the chosen ones
    slot = jnp.arange(n)
    chosen_slot = slot < k
    # Random keys in [0, 1) for chosen slots, 1 + slot for the rest: argsort permutes the first
    # k slots at random and leaves the others where they are.
    order = jnp.argsort(jnp.where(chosen_slot, jax.random.uniform(k_shuffle, (n,)), 1.0 + slot))
    values = x[positions][order]
    shuffled = x.at[positions].set(values)
    chosen = jnp.zeros((n,), bool).at[positions].set(chosen_slot)
    nudge = jax.random.uniform(k_nudge, (n,), x.dtype, nudge_low, 1.0) * gamma
    return shuffled + jnp.where(chosen, nudge, 0.0)


def upward_swap_mutation(key: jax.Array, x: jax.Array, eta: jax.Array, gamma: jax.Array) -> jax.Array:
    """The original program's mutation: swap_mutation whose chosen genes are nudged by noise in
    [0, gamma) only, and no other gene changes. x: (G,) -> (G,)."""
    return swap_mutation(key, x, eta, gamma, nudge_low=0.0)


def uniform_mutation(key: jax.Array, x: jax.Array, gamma: jax.Array) -> jax.Array:
    """Add uniform noise in [-gamma, gamma] to every gene. x: (G,) -> (G,)."""
    return x + jax.random.uniform(key, x.shape, x.dtype, -1.0, 1.0) * gamma


NORMALISATIONS = ("scale", "clip", "minmax", "none")


def normalise(x: jax.Array, mode: str = "scale") -> jax.Array:
    """Bring a genome into [-1, 1] after mutation. x: (G,) -> (G,); mode is static.

    "scale":  divide by max |x| when it exceeds 1 (keeps the genome's shape; default);
    "clip":   clip each gene to [-1, 1] (what the original program did);
    "minmax": affine map of [min x, max x] onto [-1, 1] (a constant genome is only clipped);
    "none":   unchanged.
    Non-finite genes are zeroed first (except in "none") so a NaN can never spread.
    """
    if mode not in NORMALISATIONS:
        raise ValueError(f"normalisation={mode!r}: choose one of {NORMALISATIONS}")
    if mode == "none":
        return x
    x = jnp.where(jnp.isfinite(x), x, 0.0)
    if mode == "scale":
        return x / jnp.maximum(jnp.max(jnp.abs(x)), 1.0)
    if mode == "clip":
        return jnp.clip(x, -1.0, 1.0)
    lo, hi = jnp.min(x), jnp.max(x)
    span = hi - lo
    mapped = 2.0 * (x - lo) / jnp.where(span > 0, span, 1.0) - 1.0
    return jnp.where(span > 0, mapped, jnp.clip(x, -1.0, 1.0))


# Mutation steps: "swap+uniform" is the paper's (swap with nudges, then uniform noise);
# "swap_up" the original program's (swap with upward nudges only: upward_swap_mutation).
MUTATIONS = ("swap+uniform", "swap", "uniform", "swap_up", "none")


def mutate(key: jax.Array, x: jax.Array, eta: jax.Array, gamma: jax.Array, mode: str) -> jax.Array:
    """Apply the mutation steps named by `mode` (static, one of MUTATIONS). x: (G,) -> (G,)."""
    k_swap, k_uniform = jax.random.split(key)
    if mode in ("swap+uniform", "swap"):
        x = swap_mutation(k_swap, x, eta, gamma)
    if mode == "swap_up":
        x = upward_swap_mutation(k_swap, x, eta, gamma)
    if mode in ("swap+uniform", "uniform"):
        x = uniform_mutation(k_uniform, x, gamma)
    return x


# --------------------------------------------------------------------------------------------
# Selection
# --------------------------------------------------------------------------------------------


def rank_fitness(fitness: jax.Array) -> jax.Array:
    """fitness: (P,) -> (P,) with NaN and +-inf mapped to -inf, so they rank below any finite."""
    return jnp.where(jnp.isfinite(fitness), fitness, -jnp.inf).astype(jnp.float32)


def select_parents(fitness: jax.Array, n_parents: int) -> jax.Array:
    """Truncation selection: indices (n_parents,) of the best genomes, best first.

    fitness: (P,), higher is better; ties keep the lower index first. A genome with non-finite
    fitness is never chosen while a finite one exists: if fewer than n_parents are finite, the
    remaining slots repeat the finite ones in rank order. If none is finite, rank order is kept.
    """
    ranked = rank_fitness(fitness)
    order = jnp.argsort(-ranked, stable=True)  # -(-inf) = +inf sorts last
    n_finite = jnp.sum(jnp.isfinite(ranked))
    slot = jnp.arange(n_parents)
    refill = (n_finite > 0) & (slot >= n_finite)
    slot = jnp.where(refill, slot % jnp.maximum(n_finite, 1), slot)
    return order[slot]


def pick_pairs(key: jax.Array, n_children: int, n_parents: int) -> tuple[jax.Array, jax.Array]:
    """Two distinct parent slots per child: (n_children,) int32 each, i != j elementwise.

    j is drawn from the n_parents - 1 other slots (shifted past i). With a single parent both
    are that parent (distinct is impossible; the child is then a mutated copy).
    """
    k_i, k_j = jax.random.split(key)
    i = jax.random.randint(k_i, (n_children,), 0, n_parents)
    if n_parents < 2:
        return i, i
    j = jax.random.randint(k_j, (n_children,), 0, n_parents - 1)
    return i, j + (j >= i)


# --------------------------------------------------------------------------------------------
# The GA
# --------------------------------------------------------------------------------------------


# The population's bound is far past any real run.
MAX_POPULATION = 100_000


@dataclasses.dataclass(frozen=True)
class Population:
    """The setting every strategy has (GAConfig's and strategies.ESConfig's)."""

    population: int = setting(16, Range(2, MAX_POPULATION, integer=True), "agents per generation")


@dataclasses.dataclass(frozen=True)
class GASettings(Population):
    """The GA's settings as a run sets them (strategies.StrategyConfig has them as its own),
    each declared once (usage.setting); defaults from the original program and the paper.
    The mutation schedule: see the module's docstring."""

    parents: int = setting(6, Range(1, MAX_POPULATION, integer=True),
                           "agents kept each generation (truncation selection)")
    crossover: str = setting("uniform", choices=tuple(CROSSOVERS),
                             help="uniform, single_point or average")
    mutation: str = setting("swap+uniform", choices=MUTATIONS,
                            help="swap+uniform (the paper's: swap over a fraction eta with nudges "
                                 "up to gamma, then uniform noise up to gamma), swap, uniform, "
                                 "swap_up (the original program's: swap with nudges in [0, gamma) "
                                 "on the swapped genes only) or none")
    normalisation: str = setting("scale", choices=NORMALISATIONS,
                                 help="how genomes are brought into [-1, 1] after mutation: "
                                      "scale, clip, minmax or none (see ga.normalise)")
    eta0: float = setting(0.9, Range(0, 1), "fraction of genes swapped at first")
    eta_decay: float = setting(0.95, Range(0, 1, open_low=True),
                               "eta's factor after each breeding")
    eta_floor: float = setting(0.5, Range(0, 1), "eta's floor")
    gamma0: float = setting(0.01, Range(0, 100), "mutation amplitude at first")
    gamma_decay: float = setting(0.9, Range(0, 1, open_low=True),
                                 "gamma's factor after each breeding")
    gamma_floor: float = setting(0.001, Range(0, 100), "gamma's floor")


@dataclasses.dataclass(frozen=True)
class GAConfig(GASettings):
    """Every tunable number of the GA: its settings and the doubling rule's plateau (the
    mean not up 10 % over 100 generations), which a run links to its curriculum's window."""

    plateau_window: int = setting(100, Range(1, integer=True),
                                  "generations the doubling rule looks back")
    plateau_gain: float = setting(0.10, Range(0), "the rise under which the rates double")

    def __post_init__(self):
        # Each message starts "name=value:", as the run's settings name them (shaper.settings).
        check_settings(self)
        if not 1 <= self.parents < self.population:
            raise ValueError(f"parents={self.parents!r}: must be an integer with 1 <= parents < "
                             f"population ({self.population})")


@pytree.dataclass
class GAState:
    """Everything that changes during a GA run (a pytree).

    population: (P, G) float32, the last told population (the initial one before any tell).
    fitness: (P,) float32, its scores, non-finite mapped to -inf; all -inf before the first tell.
    eta, gamma: float32, the rates the next breeding uses.
    generation: int32, number of tells so far.
    mean_history: (plateau_window,) float32 ring buffer of mean scores; history_count: int32,
        means recorded since the last doubling (see curriculum.record / plateaued).
    boost: float32, the factor the doubling rule applied in the latest tell (2.0 or 1.0).
    best_genome: (G,) float32 and best_fitness: float32, the best ever told (-inf at first).
    """

    population: jax.Array
    fitness: jax.Array
    eta: jax.Array
    gamma: jax.Array
    generation: jax.Array
    mean_history: jax.Array
    history_count: jax.Array
    boost: jax.Array
    best_genome: jax.Array
    best_fitness: jax.Array


class GA:
    """The paper's GA. Holds only static settings; all that changes lives in GAState.

    ga = GA(GAConfig(), n_genes=3100)
    state = ga.init(key, population)          # population: (P, G)
    population, state = ga.ask(key, state)    # first call: the initial population
    state = ga.tell(population, scores, state)  # scores: (P,), higher is better
    """

    def __init__(self, config: GAConfig = GAConfig(), n_genes: int = 3100):
        if not isinstance(config, GAConfig):
            raise TypeError(f"config must be a GAConfig, got {type(config).__name__}")
        if int(n_genes) < 2:
            raise ValueError(f"n_genes must be >= 2 (crossover needs a cut point), got {n_genes!r}")
        self.config = config
        self.n_genes = int(n_genes)

    # jit treats `self` as static: GAs with equal settings share compiled code.
    def __hash__(self):
        return hash((self.config, self.n_genes))

    def __eq__(self, other):
        return isinstance(other, GA) and (self.config, self.n_genes) == (other.config, other.n_genes)

    def __repr__(self):
        return f"GA({self.config!r}, n_genes={self.n_genes})"

    def _check_population(self, population: jax.Array) -> None:
        expected = (self.config.population, self.n_genes)
        if tuple(population.shape) != expected:
            raise ValueError(
                f"population has shape {tuple(population.shape)}, expected {expected} "
                "(config.population, n_genes)"
            )

    @partial(jax.jit, static_argnums=0)
    def init(self, key: jax.Array, population: jax.Array) -> GAState:
        """Start a run from an initial population (P, G) (e.g. uniform in [-1, 1]), or from one
        genome (G,) that every agent copies (a warm start; breeding spreads them).

        key is unused (the population is given); it keeps the Strategy signature.
        """
        del key
        population = jnp.asarray(population, jnp.float32)
        if population.ndim == 1:
            population = jnp.broadcast_to(population, (self.config.population, population.shape[0]))
        self._check_population(population)
        cfg = self.config
        return GAState(
            population=jnp.asarray(population, jnp.float32),
            fitness=jnp.full((cfg.population,), -jnp.inf, jnp.float32),
            eta=jnp.asarray(cfg.eta0, jnp.float32),
            gamma=jnp.asarray(cfg.gamma0, jnp.float32),
            generation=jnp.zeros((), jnp.int32),
            mean_history=empty_history(cfg.plateau_window),
            history_count=jnp.zeros((), jnp.int32),
            boost=jnp.ones((), jnp.float32),
            best_genome=jnp.asarray(population[0], jnp.float32),
            best_fitness=jnp.asarray(-jnp.inf, jnp.float32),
        )

    def breed(self, key: jax.Array, state: GAState) -> jax.Array:
        """The next population (P, G) from the last told one, with the current rates."""
        cfg = self.config
        n_children = cfg.population - cfg.parents
        k_pairs, k_cross, k_mutate = jax.random.split(key, 3)

        parents = state.population[select_parents(state.fitness, cfg.parents)]
        i, j = pick_pairs(k_pairs, n_children, cfg.parents)
        crossover = get_crossover(cfg.crossover)
        children = jax.vmap(crossover)(jax.random.split(k_cross, n_children), parents[i], parents[j])
        children = jax.vmap(mutate, in_axes=(0, 0, None, None, None))(
            jax.random.split(k_mutate, n_children), children, state.eta, state.gamma, cfg.mutation
        )
        children = jax.vmap(normalise, in_axes=(0, None))(children, cfg.normalisation)
        return jnp.concatenate([parents, children], axis=0)

    @partial(jax.jit, static_argnums=0)
    def ask(self, key: jax.Array, state: GAState) -> tuple[jax.Array, GAState]:
        """Breed the next population (P, G); then decay eta and gamma for the next breeding.

        Before the first tell there is nothing to select from, so the initial population comes
        back unchanged and the rates are not decayed. Call once per tell.
        """
        cfg = self.config
        first = state.generation == 0
        population = jnp.where(first, state.population, self.breed(key, state))
        eta = jnp.maximum(state.eta * cfg.eta_decay, cfg.eta_floor)
        gamma = jnp.maximum(state.gamma * cfg.gamma_decay, cfg.gamma_floor)
        state = state.replace(
            eta=jnp.where(first, state.eta, eta).astype(jnp.float32),
            gamma=jnp.where(first, state.gamma, gamma).astype(jnp.float32),
        )
        return population, state

    @partial(jax.jit, static_argnums=0)
    def tell(self, population: jax.Array, fitness: jax.Array, state: GAState) -> GAState:
        """Record the scores (P,) of `population` (P, G) (higher is better) and apply the
        doubling rule: eta <- min(2 eta, eta0), gamma <- min(2 gamma, gamma0) when the mean score
        plateaued."""
        self._check_population(population)
        cfg = self.config
        population = jnp.asarray(population, jnp.float32)
        ranked = rank_fitness(jnp.asarray(fitness).reshape(cfg.population))
        finite = jnp.isfinite(ranked)
        # Mean over the agents that produced a score; NaN if none did (record() handles that).
        mean = jnp.sum(jnp.where(finite, ranked, 0.0)) / jnp.sum(finite)

        history, count = record(state.mean_history, state.history_count, mean)
        double = plateaued(history, count, cfg.plateau_window, cfg.plateau_gain)
        # Doubling never lifts a rate above where it started: repeated plateaus (common with
        # noisy, negative scores) would otherwise grow the noise without bound.
        eta = jnp.where(double, jnp.minimum(2.0 * state.eta, cfg.eta0), state.eta)
        gamma = jnp.where(double, jnp.minimum(2.0 * state.gamma, cfg.gamma0), state.gamma)

        top = jnp.argmax(ranked)
        improved = ranked[top] > state.best_fitness
        return state.replace(
            population=population,
            fitness=ranked,
            eta=eta.astype(jnp.float32),
            gamma=gamma.astype(jnp.float32),
            generation=state.generation + 1,
            mean_history=history,
            history_count=jnp.where(double, 0, count).astype(jnp.int32),
            boost=jnp.where(double, 2.0, 1.0).astype(jnp.float32),
            best_genome=jnp.where(improved, population[top], state.best_genome),
            best_fitness=jnp.where(improved, ranked[top], state.best_fitness),
        )

    def milestone_switched(self, state: GAState, switched: jax.Array,
                           to_last: jax.Array) -> GAState:
        """The state after a generation that ended a milestone where `switched` (bool scalar):
        the next table puts scores on a new scale, so the doubling rule's window restarts
        (whichever milestone comes next: `to_last` changes nothing here)."""
        del to_last
        return state.replace(history_count=jnp.where(switched, 0, state.history_count))

    def rates(self, state: GAState) -> dict[str, jax.Array]:
        """Loggable numbers: eta, gamma (rates of the next breeding) and boost."""
        return {"eta": state.eta, "gamma": state.gamma, "boost": state.boost}

    def best(self, state: GAState) -> tuple[jax.Array, jax.Array]:
        """The best genome ever told (G,) and its fitness (scalar; -inf before any tell)."""
        return state.best_genome, state.best_fitness


# The initial population is the policy's business: one definition, there.
uniform_population = uniform_genomes
