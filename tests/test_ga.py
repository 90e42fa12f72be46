"""The GA's operators, selection, schedule and a toy run (shaper.evolve.ga)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shaper.evolve.ga import (
    CROSSOVERS,
    GA,
    NORMALISATIONS,
    GAConfig,
    average_crossover,
    get_crossover,
    normalise,
    select_parents,
    single_point_crossover,
    swap_mutation,
    uniform_crossover,
    uniform_mutation,
    uniform_population,
)

G = 64


def two_parents():
    """Parents that differ at every gene: a > 0 > b."""
    a = jnp.linspace(0.1, 0.9, G)
    b = -jnp.linspace(0.2, 0.8, G)
    return a, b


# ---------------------------------------------------------------- crossover


def test_uniform_crossover_takes_each_gene_from_a_parent():
    a, b = two_parents()
    child = np.asarray(uniform_crossover(jax.random.key(0), a, b))
    from_a, from_b = child == np.asarray(a), child == np.asarray(b)
    assert np.all(from_a | from_b)
    # Both parents contribute, roughly half each.
    assert 0.25 * G < from_a.sum() < 0.75 * G


def test_single_point_crossover_is_prefix_plus_suffix():
    a, b = two_parents()
    cuts = set()
    for seed in range(20):
        child = np.asarray(single_point_crossover(jax.random.key(seed), a, b))
        from_a = child == np.asarray(a)
        assert np.all(from_a | (child == np.asarray(b)))
        c = int(from_a.sum())
        assert 1 <= c <= G - 1
        assert np.all(from_a[:c]) and not np.any(from_a[c:])  # a prefix, then b
        cuts.add(c)
    assert len(cuts) > 5  # the cut point really is random


def test_average_crossover_is_the_mean():
    a, b = two_parents()
    np.testing.assert_allclose(average_crossover(jax.random.key(0), a, b), (a + b) / 2)


def test_unknown_crossover_names_value_and_choices():
    with pytest.raises(ValueError, match="'bogus'.*uniform"):
        get_crossover("bogus")
    with pytest.raises(ValueError, match="'bogus'"):
        GAConfig(crossover="bogus")
    assert set(CROSSOVERS) == {"uniform", "single_point", "average"}


# ---------------------------------------------------------------- mutation


@pytest.mark.parametrize("eta", [0.1, 0.5, 0.9])
def test_swap_mutation_with_no_nudge_permutes_about_eta_genes(eta):
    n = 200
    x = jax.random.uniform(jax.random.key(1), (n,), minval=-1, maxval=1)  # distinct values
    y = np.asarray(swap_mutation(jax.random.key(2), x, jnp.float32(eta), 0.0))
    np.testing.assert_array_equal(np.sort(y), np.sort(np.asarray(x)))
    moved = int(np.sum(y != np.asarray(x)))
    k = round(eta * n)
    # The k chosen genes are shuffled among themselves; a few may land back in place.
    assert k - 6 <= moved <= k


def test_swap_mutation_nudges_exactly_the_chosen_genes():
    n, eta, gamma = 200, 0.3, 0.05
    x = jnp.zeros((n,))  # all equal: shuffling changes nothing, only the nudges show
    y = np.asarray(swap_mutation(jax.random.key(3), x, jnp.float32(eta), gamma))
    assert int(np.sum(y != 0)) == round(eta * n)
    assert np.max(np.abs(y)) <= gamma


def test_swap_mutation_jits_with_traced_eta():
    x = jnp.arange(10.0)
    f = jax.jit(swap_mutation)
    for eta in (0.0, 0.5, 1.0):
        y = f(jax.random.key(0), x, jnp.float32(eta), jnp.float32(0.0))
        assert int(jnp.sum(y != x)) <= round(eta * 10)


def test_uniform_mutation_is_bounded_and_touches_every_gene():
    x = jnp.zeros((G,))
    y = np.asarray(uniform_mutation(jax.random.key(0), x, 0.01))
    assert np.all(y != 0) and np.max(np.abs(y)) <= 0.01


# ---------------------------------------------------------------- normalisation


@pytest.mark.parametrize("mode", ["scale", "clip", "minmax"])
def test_normalise_lands_in_unit_interval(mode):
    x = 3.0 * jax.random.normal(jax.random.key(0), (G,))
    y = np.asarray(normalise(x, mode))
    assert np.all(np.abs(y) <= 1.0 + 1e-6)
    if mode == "minmax":
        assert np.isclose(y.min(), -1) and np.isclose(y.max(), 1)
    if mode == "scale":  # shape preserved: a multiple of x with the largest gene at +-1
        np.testing.assert_allclose(y * np.max(np.abs(np.asarray(x))), x, rtol=1e-5)


def test_normalise_scale_leaves_genomes_already_in_range():
    x = jnp.linspace(-0.9, 0.9, G)
    np.testing.assert_array_equal(normalise(x, "scale"), x)
    np.testing.assert_array_equal(normalise(3 * x, "none"), 3 * x)
    assert set(NORMALISATIONS) == {"scale", "clip", "minmax", "none"}
    with pytest.raises(ValueError, match="'wrong'"):
        normalise(x, "wrong")


# ---------------------------------------------------------------- config


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"population": 1}, "population.*1"),
        ({"parents": 0}, "parents.*0"),
        ({"parents": 16}, "parents.*16"),
        ({"normalisation": "l2"}, "'l2'.*scale"),
        ({"mutation": "flip"}, "'flip'.*swap"),
    ],
)
def test_config_validation_names_the_bad_value(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        GAConfig(**kwargs)


# ---------------------------------------------------------------- selection and breeding


def labelled_population(p, n):
    """Row r has genes r*1000 + (0..n-1): every gene says which row it came from."""
    return (1000.0 * jnp.arange(p)[:, None] + jnp.arange(n)[None, :]).astype(jnp.float32)


def bred_once(config, population, fitness, seed=0):
    ga = GA(config, population.shape[1])
    state = ga.init(jax.random.key(0), population)
    first, state = ga.ask(jax.random.key(1), state)
    np.testing.assert_array_equal(first, population)  # first ask: unchanged
    state = ga.tell(population, fitness, state)
    children, state = ga.ask(jax.random.key(seed), state)
    return np.asarray(children), state


@pytest.mark.slow
def test_selection_keeps_the_best_parents_unchanged_best_first():
    config = GAConfig(population=10, parents=4)
    population = uniform_population(jax.random.key(5), 10, G)
    fitness = jnp.array([3.0, -1.0, 7.0, 0.5, 9.0, 2.0, -5.0, 8.0, 1.0, 0.0])
    out, _ = bred_once(config, population, fitness)
    np.testing.assert_array_equal(out[:4], np.asarray(population)[[4, 7, 2, 0]])
    assert out.shape == (10, G)
    assert np.all(np.abs(out) <= 1.0)  # children normalised


def test_children_come_from_two_distinct_parents():
    p, k, n = 12, 5, 64
    config = GAConfig(population=p, parents=k, mutation="none", normalisation="none")
    population = labelled_population(p, n)
    fitness = -jnp.arange(p, dtype=jnp.float32)  # rows 0..k-1 are the parents
    for seed in range(5):
        out, _ = bred_once(config, population, fitness, seed)
        for child in out[k:]:
            rows = child // 1000
            np.testing.assert_array_equal(child % 1000, np.arange(n))  # gene j from a gene j
            assert set(rows.astype(int)) <= set(range(k))
            assert len(set(rows.astype(int))) == 2  # two different parents


def test_non_finite_fitness_is_never_selected():
    p, n = 8, 16
    config = GAConfig(population=p, parents=3, mutation="none", normalisation="none")
    population = labelled_population(p, n)
    fitness = jnp.array([jnp.nan, 1.0, jnp.nan, 5.0, -jnp.inf, 2.0, jnp.inf, 3.0])
    out, state = bred_once(config, population, fitness)
    np.testing.assert_array_equal(out[:3], np.asarray(population)[[3, 7, 5]])
    assert set((out // 1000).astype(int).ravel()) <= {3, 5, 7}
    assert np.all(np.isfinite(out))
    assert float(state.best_fitness) == 5.0

    # Fewer finite scores than parent slots: the slots are refilled from the finite ones.
    fitness = jnp.array([jnp.nan, jnp.nan, 4.0, jnp.nan, -jnp.inf, jnp.nan, 6.0, jnp.nan])
    np.testing.assert_array_equal(select_parents(fitness, 3), [6, 2, 6])
    out, _ = bred_once(config, population, fitness)
    assert set((out // 1000).astype(int).ravel()) <= {2, 6}


@pytest.mark.slow
def test_same_key_same_population():
    config = GAConfig(population=8, parents=3)
    population = uniform_population(jax.random.key(0), 8, G)
    fitness = jnp.arange(8.0)
    a, _ = bred_once(config, population, fitness, seed=7)
    b, _ = bred_once(config, population, fitness, seed=7)
    c, _ = bred_once(config, population, fitness, seed=8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[3:], c[3:])


# ---------------------------------------------------------------- schedule


@pytest.mark.slow
def test_rates_decay_once_per_breeding_to_their_floors():
    # A window longer than the run: the doubling rule cannot fire.
    config = GAConfig(population=4, parents=2, plateau_window=1000)
    ga = GA(config, 8)
    state = ga.init(jax.random.key(0), uniform_population(jax.random.key(0), 4, 8))
    etas, gammas = [], []
    for g in range(60):
        population, state = ga.ask(jax.random.key(g), state)
        state = ga.tell(population, jnp.ones(4), state)
        etas.append(float(state.eta))
        gammas.append(float(state.gamma))
    # The first ask only returns the initial population: no decay until the second.
    assert etas[0] == pytest.approx(0.9) and gammas[0] == pytest.approx(0.01)
    assert etas[1] == pytest.approx(0.9 * 0.95) and gammas[1] == pytest.approx(0.01 * 0.9)
    assert etas[-1] == pytest.approx(0.5) and gammas[-1] == pytest.approx(0.001)
    assert all(x >= y for x, y in zip(etas, etas[1:]))
    assert float(state.boost) == 1.0


# ---------------------------------------------------------------- a toy run


@pytest.mark.slow
def test_ga_improves_a_toy_maximisation():
    n = 20
    config = GAConfig()  # the paper's settings: 16 agents, 6 parents, uniform crossover
    ga = GA(config, n)

    def score(x):  # (P, G) -> (P,), best 0 at x = 0.5
        return -jnp.sum((x - 0.5) ** 2, axis=-1)

    def generation(state, key):
        population, state = ga.ask(key, state)
        return ga.tell(population, score(population), state), jnp.max(score(population))

    population = uniform_population(jax.random.key(0), config.population, n)
    state = ga.init(jax.random.key(0), population)
    state, best = jax.lax.scan(generation, state, jax.random.split(jax.random.key(1), 50))
    first, last = float(best[0]), float(ga.best(state)[1])
    assert last > first + 0.8 * abs(first)  # error cut at least five-fold
    assert last == pytest.approx(float(jnp.max(best)))
    assert int(state.generation) == 50


def test_best_is_the_best_ever_told():
    ga = GA(GAConfig(population=4, parents=2), 8)
    good = uniform_population(jax.random.key(0), 4, 8)
    state = ga.init(jax.random.key(0), good)
    assert float(ga.best(state)[1]) == -np.inf
    state = ga.tell(good, jnp.array([1.0, 9.0, jnp.nan, 2.0]), state)
    state = ga.tell(good * 0.5, jnp.array([3.0, 4.0, 5.0, jnp.inf]), state)  # a worse generation
    genome, fitness = ga.best(state)
    assert float(fitness) == 9.0
    np.testing.assert_array_equal(genome, good[1])
