"""Strategies behind the ask/tell seam (shaper.evolve.strategies)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shaper.evolve.ga import GA, GAConfig, uniform_population
from shaper.evolve.strategies import (
    STRATEGIES,
    ESConfig,
    Strategy,
    StrategyConfig,
    make_strategy,
    to_evosax_fitness,
)

G = 20


def score(x):
    """Toy maximisation: (P, G) -> (P,), best 0 at x = 0.5."""
    return -jnp.sum((x - 0.5) ** 2, axis=-1)


def evolve(strategy, generations, seed=0, population=16):
    """Run ask/score/tell in one jitted scan; return (state, mean score per generation)."""
    start = uniform_population(jax.random.key(seed), population, G)
    state = strategy.init(jax.random.key(seed), start)

    def generation(state, key):
        genomes, state = strategy.ask(key, state)
        scores = score(genomes)
        return strategy.tell(genomes, scores, state), jnp.mean(scores)

    keys = jax.random.split(jax.random.key(seed + 1), generations)
    return jax.lax.scan(generation, state, keys)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["openes", "cmaes", "sep_cmaes"])
def test_evosax_strategies_get_better_at_maximising(name):
    strategy = make_strategy(name, ESConfig(population=16, sigma=0.1), G)
    assert isinstance(strategy, Strategy)
    state, means = evolve(strategy, 100)
    means = np.asarray(means)
    # A sign slip would make them minimise the score, i.e. walk away from 0.5.
    assert means[-10:].mean() > 0.2 * means[:5].mean()  # scores are negative: error cut 5x
    genome, best = strategy.best(state)
    assert float(best) > -0.5 and float(best) <= 0.0
    np.testing.assert_allclose(float(score(genome[None])[0]), float(best), rtol=1e-4, atol=1e-5)
    assert float(jnp.linalg.norm(strategy.mean(state) - 0.5)) < 0.5  # start mean ~0: ||.|| ~ 2.2
    assert set(strategy.rates(state)) == {"std"}


def test_non_finite_scores_become_the_worst_before_evosax():
    evosax_fitness = to_evosax_fitness(jnp.array([1.0, jnp.nan, 3.0, -jnp.inf, jnp.inf]))
    np.testing.assert_array_equal(evosax_fitness, [-1.0, -1.0, -3.0, -1.0, -1.0])
    assert bool(jnp.all(jnp.isfinite(to_evosax_fitness(jnp.full(4, jnp.nan)))))


def test_evosax_strategy_survives_failed_episodes():
    strategy = make_strategy("cmaes", None, G)
    state = strategy.init(jax.random.key(0), jnp.zeros(G))
    genomes, state = strategy.ask(jax.random.key(1), state)
    scores = score(genomes).at[::3].set(jnp.nan)
    state = strategy.tell(genomes, scores, state)
    genomes, state = strategy.ask(jax.random.key(2), state)
    assert bool(jnp.all(jnp.isfinite(genomes)))
    assert float(strategy.best(state)[1]) == pytest.approx(float(jnp.nanmax(scores)))


def test_ga_through_make_strategy():
    strategy = make_strategy("ga", GAConfig(population=16, parents=6), G)
    assert isinstance(strategy, GA) and isinstance(strategy, Strategy)
    state, means = evolve(strategy, 40)
    assert float(means[-1]) > 0.2 * float(means[0])
    assert set(strategy.rates(state)) == {"eta", "gamma", "boost"}
    assert float(strategy.best(state)[1]) > -0.5


def test_unknown_strategy_and_wrong_config():
    with pytest.raises(ValueError, match="'pso'.*ga.*openes.*cmaes"):
        make_strategy("pso", None, G)
    with pytest.raises(TypeError, match="ESConfig"):
        make_strategy("openes", GAConfig(), G)
    with pytest.raises(ValueError, match="even"):
        make_strategy("openes", ESConfig(population=15), G)
    assert STRATEGIES == ("ga", "openes", "cmaes", "sep_cmaes")


@pytest.mark.slow
@pytest.mark.parametrize("name", STRATEGIES)
def test_a_milestone_switch_restarts_only_the_gas_doubling_window(name):
    # After a switch the scores are on the new table's scale: the GA's plateau window starts
    # empty, so the doubling rule cannot fire on a drop that only the new scale made.
    config = GAConfig(population=16, parents=6, plateau_window=3) if name == "ga" else None
    strategy = make_strategy(name, config, G)
    state, _ = evolve(strategy, 5)
    kept = strategy.milestone_switched(state, jnp.bool_(False), jnp.bool_(False))
    switched = strategy.milestone_switched(state, jnp.bool_(True), jnp.bool_(True))
    assert_same_state(kept, state)
    if name == "ga":
        assert int(switched.history_count) == 0
        # A generation scored on a worse scale: a plateau for the full window, none after a switch.
        def boost_after_a_fall(s):
            genomes, s = strategy.ask(jax.random.key(9), s)
            return float(strategy.tell(genomes, jnp.full(16, -1e4), s).boost)
        assert boost_after_a_fall(state) == 2.0 and boost_after_a_fall(switched) == 1.0
    else:
        assert_same_state(switched, state)


def assert_same_state(a, b):
    data = lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(data(x), data(y))


def test_a_final_learning_rate_restarts_adam_at_the_last_milestone_only():
    # RESULTS 2t's second stage as part of one run: at the switch to the last milestone Adam
    # starts afresh at the final rate from the same mean, as a run started from that mean would.
    strategy = make_strategy("openes", ESConfig(population=16, learning_rate=0.05,
                                                final_learning_rate=0.01), G)
    state, _ = evolve(strategy, 5)
    assert float(strategy.rates(state)["learning_rate"]) == pytest.approx(0.05)
    assert int(state.inner.opt_state[0].count) == 5
    assert_same_state(strategy.milestone_switched(state, jnp.bool_(True), jnp.bool_(False)), state)
    last = strategy.milestone_switched(state, jnp.bool_(True), jnp.bool_(True))
    assert float(strategy.rates(last)["learning_rate"]) == pytest.approx(0.01)
    adam = last.inner.opt_state[0]
    assert int(adam.count) == 0
    assert not np.any(np.asarray(adam.mu)) and not np.any(np.asarray(adam.nu))
    np.testing.assert_array_equal(strategy.mean(last), strategy.mean(state))
    # Adam's first step from fresh moments moves every gene by the rate itself (m/sqrt(v) is
    # the gradient's sign): 0.01 after the restart, where the old state would step otherwise.
    def step(s):
        genomes, s = strategy.ask(jax.random.key(3), s)
        return np.abs(np.asarray(strategy.mean(strategy.tell(genomes, score(genomes), s))
                             - strategy.mean(s)))
    np.testing.assert_allclose(step(last), 0.01, rtol=1e-3)
    assert not np.allclose(step(state), 0.01, rtol=1e-3)


def test_a_falling_learning_rate_steps_adam_linearly_down_then_holds():
    # --learning-rate-end: 0.1 at the first tell, 0.1 - k x 0.03 at the k-th, 0.01 from the
    # third on; Adam's first step from fresh moments moves every gene by the rate itself.
    strategy = make_strategy("openes", ESConfig(population=16, learning_rate=0.1,
                                                learning_rate_end=0.01, decay_generations=3), G)
    state = strategy.init(jax.random.key(0), jnp.zeros(G))
    genomes, asked = strategy.ask(jax.random.key(3), state)
    first = strategy.tell(genomes, score(genomes), asked)
    np.testing.assert_allclose(np.abs(np.asarray(strategy.mean(first) - strategy.mean(state))),
                               0.1, rtol=1e-3)
    rates = [float(strategy.rates(state)["learning_rate"])]
    for k in range(5):
        genomes, state = strategy.ask(jax.random.key(k), state)
        state = strategy.tell(genomes, score(genomes), state)
        rates.append(float(strategy.rates(state)["learning_rate"]))
    np.testing.assert_allclose(rates, [0.1, 0.07, 0.04, 0.01, 0.01, 0.01], rtol=1e-5)
    # The same run without it steps at 0.1 throughout and logs no rate.
    plain = make_strategy("openes", ESConfig(population=16, learning_rate=0.1), G)
    assert set(plain.rates(plain.init(jax.random.key(0), jnp.zeros(G)))) == {"std"}
    with pytest.raises(ValueError, match=r"learning_rate_end=0.01: only openes"):
        StrategyConfig(name="ga", population=16, learning_rate_end=0.01)
    with pytest.raises(ValueError, match=r"learning_rate_end=0.01: .* give one of them"):
        ESConfig(population=16, learning_rate_end=0.01, final_learning_rate=0.01)


def test_without_a_final_learning_rate_adam_keeps_its_plain_state():
    # The checkpoints written before the setting hold the state without the flag: a run
    # without it keeps that structure, so they still resume.
    plain = make_strategy("openes", ESConfig(population=16), G)
    state, _ = evolve(plain, 2)
    assert state.final is None
    final = make_strategy("openes", ESConfig(population=16, final_learning_rate=0.01), G)
    flagged, _ = evolve(final, 2)
    assert len(jax.tree.leaves(flagged)) == len(jax.tree.leaves(state)) + 1
    assert_same_state(plain.milestone_switched(state, jnp.bool_(True), jnp.bool_(True)), state)
    assert set(plain.rates(state)) == {"std"}
    with pytest.raises(ValueError, match=r"final_learning_rate=0.01: only openes"):
        StrategyConfig(name="cmaes", population=16, final_learning_rate=0.01)
