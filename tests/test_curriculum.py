"""The plateau rule, the GA's mutation doubling and the milestone curriculum."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shaper.evolve import curriculum
from shaper.evolve.curriculum import (
    CurriculumConfig,
    empty_history,
    parse_schedule,
    plateaued,
    record,
    schedule_total,
)
from shaper.evolve.ga import GA, GAConfig, uniform_population


def history_of(means, window):
    """Ring buffer and count after recording `means` in order."""
    history, count = empty_history(window), jnp.int32(0)
    for m in means:
        history, count = record(history, count, m)
    return history, count


def flat(means, window=4, gain=0.10):
    history, count = history_of(means, window)
    return bool(plateaued(history, count, window, gain))


# ---------------------------------------------------------------- plateaued


@pytest.mark.parametrize(
    "means, expected",
    [
        ([100, 0, 0, 110.5], False),  # rose 10.5 %: not a plateau
        ([100, 0, 0, 109.5], True),  # rose 9.5 %: plateau
        ([100, 200, 300, 100], True),  # up and back down: the window's ends count
        ([-100, 0, 0, -89.5], False),  # negative mean: a rise of 10.5 % of |-100|
        ([-100, 0, 0, -90.5], True),  # ... and of 9.5 %
        ([0, 0, 0, 0], True),  # zero mean, no rise
        ([0, 0, 0, 1e-3], False),  # zero mean, any real rise counts
        ([50, 50, 50, 40], True),  # a fall is a plateau
    ],
)
def test_plateaued_condition(means, expected):
    assert flat(means) is expected


def test_plateaued_needs_a_full_window():
    assert not flat([5, 5, 5])  # count 3 < window 4
    assert flat([5, 5, 5, 5])


def test_plateaued_uses_the_oldest_mean_of_the_window():
    # After 5 records in a window of 4 the oldest is the 2nd mean (1), the newest 105.
    assert not flat([100, 1, 1, 1, 105])
    assert flat([1, 100, 1, 1, 105])  # oldest 100, newest 105: up 5 % only


def test_record_replaces_non_finite_means_with_the_previous_one():
    history, count = history_of([3.0, jnp.nan, jnp.inf], 4)
    np.testing.assert_array_equal(history[:3], [3.0, 3.0, 3.0])
    assert int(count) == 3


def test_plateaued_jits_and_checks_the_window():
    history, count = history_of([1, 1, 1, 1], 4)
    assert bool(jax.jit(plateaued, static_argnums=(2, 3))(history, count, 4, 0.1))
    with pytest.raises(ValueError, match="window"):
        plateaued(history, count, 5, 0.1)


# ---------------------------------------------------------------- doubling in the GA


def run_ga(mean_scores, window):
    """Tell a GA populations whose mean score follows `mean_scores`; return per-tell rates."""
    config = GAConfig(population=4, parents=2, plateau_window=window)
    ga = GA(config, 8)
    state = ga.init(jax.random.key(0), uniform_population(jax.random.key(0), 4, 8))
    rows = []
    for g, m in enumerate(mean_scores):
        population, state = ga.ask(jax.random.key(g), state)
        before = (float(state.eta), float(state.gamma))
        state = ga.tell(population, m + jnp.array([-1.0, 0.0, 0.0, 1.0]), state)
        rows.append((before, (float(state.eta), float(state.gamma)), float(state.boost)))
    return rows


@pytest.mark.slow
def test_ga_doubles_rates_exactly_when_the_mean_plateaus():
    window = 5
    rows = run_ga([10.0] * 12, window)  # flat scores
    fired = [g for g, (_, _, boost) in enumerate(rows) if boost == 2.0]
    # The window fills at the 5th tell (index 4), then restarts: next full window at index 9.
    assert fired == [window - 1, 2 * window - 1]
    for g, ((eta, gamma), (eta_after, gamma_after), boost) in enumerate(rows):
        if g in fired:
            assert eta_after == pytest.approx(min(2 * eta, 0.9))
            assert gamma_after == pytest.approx(min(2 * gamma, 0.01))
        else:
            assert (eta_after, gamma_after) == (eta, gamma)
    # Capped at the starting rates: eta was 0.9 * 0.95**4 ~ 0.73 -> 0.9; gamma 0.01 * 0.9**4
    # ~ 0.0066 -> 0.01.
    assert rows[window - 1][1] == pytest.approx((0.9, 0.01))


def test_ga_does_not_double_while_the_mean_rises():
    window = 5
    rising = [10.0 * 1.03**g for g in range(15)]  # +12.6 % over every 5-generation window
    assert all(boost == 1.0 for _, _, boost in run_ga(rising, window))
    slow = [10.0 * 1.02**g for g in range(6)]  # +8.2 % over the window: doubles at index 4
    assert [g for g, (_, _, b) in enumerate(run_ga(slow, window)) if b == 2.0] == [4]


# ---------------------------------------------------------------- milestone curriculum


def run_curriculum(config, means):
    """Feed per-generation means; return (milestone after each, switched flags)."""
    update = jax.jit(curriculum.update, static_argnums=0)
    state = curriculum.init(config)
    milestones, switches = [], []
    for m in means:
        state, switched = update(config, state, jnp.float32(m))
        milestones.append(int(state.milestone))
        switches.append(bool(switched))
    return milestones, switches


def test_schedule_switches_at_the_right_generations():
    config = CurriculumConfig(mode="schedule", schedule="3,2,4")
    milestones, switches = run_curriculum(config, [1.0] * 12)
    assert [g for g, s in enumerate(switches) if s] == [2, 4]
    assert milestones == [0, 0, 1, 1, 2, 2, 2, 2, 2, 2, 2, 2]  # the last milestone stays
    assert schedule_total(config) == 9
    assert curriculum.tables(config) == ("contact", "safe_wall", "goal_box")


def test_plateau_mode_switches_when_the_mean_stops_rising():
    config = CurriculumConfig(mode="plateau", window=4)
    rising = [10.0 * 1.2**g for g in range(6)]  # indices 0..5, +20 % a generation
    milestones, switches = run_curriculum(config, rising + [rising[-1]] * 10)
    fired = [g for g, s in enumerate(switches) if s]
    # Index 7 still rose 20 % over its window (4..7); the window 5..8 is flat: switch at 8.
    # The window then restarts, so the next switch needs 4 more generations: index 12.
    # After that the last milestone is kept.
    assert fired == [8, 12]
    assert milestones[7] == 0 and milestones[8] == 1 and milestones[-1] == 2


def test_plateau_mode_respects_min_generations():
    config = CurriculumConfig(mode="plateau", window=3, min_generations=7)
    _, switches = run_curriculum(config, [1.0] * 10)
    assert [g for g, s in enumerate(switches) if s] == [6]


def test_plateau_window_restarts_on_a_switch():
    # With no minimum stay, only the restarted window keeps milestone 2 from following at once.
    config = CurriculumConfig(mode="plateau", window=4, min_generations=1)
    _, switches = run_curriculum(config, [1.0] * 10)
    assert [g for g, s in enumerate(switches) if s] == [3, 7]


def test_single_mode_never_switches():
    config = CurriculumConfig(mode="single")
    milestones, switches = run_curriculum(config, [1.0] * 250)
    assert not any(switches) and set(milestones) == {0}
    assert curriculum.tables(config) == ("all",)
    with pytest.raises(ValueError, match="'single'"):
        schedule_total(config)


@pytest.mark.parametrize("text", ["", "300,,100", "300,abc,100", "300,0,100", "1.5,2,3", "-3"])
def test_bad_schedule_strings_raise_with_the_value(text):
    with pytest.raises(ValueError) as info:
        parse_schedule(text)
    assert repr(text) in str(info.value)


def test_schedule_parsing_and_config_checks():
    assert parse_schedule(" 300, 300,100 ") == (300, 300, 100)
    assert CurriculumConfig(mode="schedule", schedule="300,300,100").schedule == (300, 300, 100)
    with pytest.raises(ValueError, match="'weekly'"):
        CurriculumConfig(mode="weekly")
    with pytest.raises(ValueError, match="2 entries"):
        CurriculumConfig(mode="schedule", schedule=(300, 300))
    assert CurriculumConfig().least_generations == 100  # defaults to the window
