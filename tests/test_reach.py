"""shaper.reach, policy.Program and scripts/reach.py: what scripted motions reach on the
same first flights."""

import dataclasses
import json
import pathlib
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from shaper import evaluate, reach, rules, scene, settings
from shaper import policy as policy_lib

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "scripts"))
import reach as reach_script  # noqa: E402

DEFEND = settings.RunConfig.of(**settings.PRESETS["defend"])


def obs_at(rules_config, age_seconds):
    names = rules.observation_names(rules_config)
    obs = np.zeros(len(names), np.float32)
    obs[names.index("flight_age")] = age_seconds / rules_config.flight_timeout
    return jnp.asarray(obs)


def test_program_flies_each_segment_then_holds_still():
    rules_config = DEFEND.rules
    program = policy_lib.Program(rules_config, segment_seconds=0.25, max_rate=4.0)
    rates = jnp.asarray([[1.0, -1.0, 0.5], [0.0, 0.25, -0.5]])
    for age, want in ((0.0, [4, -4, 2]), (0.2, [4, -4, 2]), (0.3, [0, 1, -2]), (0.6, [0, 0, 0])):
        np.testing.assert_allclose(program({"rates": rates}, obs_at(rules_config, age)), want,
                                   atol=1e-5, err_msg=f"flight age {age} s")


def test_program_needs_the_flight_age():
    with pytest.raises(ValueError, match="observation='sincos'.*flight_age"):
        policy_lib.Program(dataclasses.replace(DEFEND.rules, observation="sincos"))
    with pytest.raises(ValueError, match="segment_seconds=0"):
        policy_lib.Program(DEFEND.rules, segment_seconds=0)


def test_summary_counts_a_flight_reachable_when_any_motion_gets_there():
    goal, cannon, target = (evaluate.ENDS.index(n) for n in ("goal_box", "cannon", "target_wall"))
    safe = evaluate.ENDS.index("safe_wall")
    ends = np.array([[target, target, safe, target],      # motion 0: the still arm
                     [goal, target, safe, -1],
                     [goal, cannon, target, target]])
    report = reach.summary(ends, fires_right=np.array([True, True, False, False]))
    gc = report["outcomes"]["goal_or_cannon"]
    assert gc["reachable"]["share"] == 0.5                      # flights 0 and 1
    assert gc["best_program"] == {**gc["best_program"], "index": 2, "share": 0.5}
    assert gc["still"]["share"] == 0.0
    assert [c["share"] for c in gc["curve"]] == [0.0, 0.25, 0.5]   # with 1, 2 and 3 motions
    assert report["outcomes"]["goal_box"]["reachable"]["share"] == 0.25
    off = report["outcomes"]["off_target_wall"]
    assert off["reachable"]["share"] == 0.75     # flight 3: motion 1 never ended it, the rest hit it
    assert off["best_program"]["share"] == 0.5 and off["still"]["share"] == 0.25
    assert report["unended"]["share"] == 0.0
    assert report["goal_or_cannon_by_side"]["left"]["share"] == 1.0
    assert report["goal_or_cannon_by_side"]["right"]["share"] == 0.0
    low, high = gc["reachable"]["interval"]
    assert low < 0.5 < high


@pytest.mark.slow
def test_the_still_motion_ends_first_flights_as_the_evaluations_still_arm():
    """Motion 0 is the still arm: on the same held-out keys its first flights end as those of
    the evaluation's still arm (the same episodes, sides and physics)."""
    config = reach.ReachConfig(flights=4, programs=3, seconds=2.0, episodes_per_run=2)
    physics, rules_config = DEFEND.physics, DEFEND.rules
    flown = reach.first_flight_ends(config, physics, rules_config, reach.programs(config))
    held_out = evaluate.evaluate(
        evaluate.EvalConfig(flights=3, episode_steps=config.steps, random_genomes=0,
                            scripted=False, episodes_per_run=2),
        physics=physics, rules_config=rules_config, policy_config=DEFEND.policy_config())
    assert held_out.end.shape[1] == config.flights
    np.testing.assert_array_equal(flown["end"][0], held_out.end[0, :, 0])
    np.testing.assert_array_equal(flown["fires_right"], held_out.fires_right)
    assert (flown["end"] >= 0).mean() > 0.5     # most first flights end within 2 s


def test_the_script_refuses_bad_settings_without_writing(tmp_path, capsys):
    out = tmp_path / "reach.json"
    assert reach_script.main(["--flights", "3", "--json", str(out)]) == 2
    assert "flights=3: must be even" in capsys.readouterr().err
    assert reach_script.main(["--programs", "0", "--json", str(out)]) == 2
    assert "programs=0" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_the_script_writes_its_report(tmp_path):
    out = tmp_path / "reach.json"
    assert reach_script.main(["--flights", "2", "--programs", "2", "--seconds", "1.5",
                              "--episodes-per-run", "1", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["flights"] == 2 and report["programs"] == 2
    assert report["substeps"] == scene.Physics().substeps
    assert set(report["outcomes"]) == {"goal_box", "cannon", "target_wall", "goal_or_cannon",
                                       "off_target_wall"}


def test_the_selector_learns_which_motion_suits_which_launch():
    # Motion 1 sends shape-0 launches to the goal box and shape-1 launches to the target wall;
    # motion 2 the other way round; the still arm (motion 0) sends all to a safe wall. The
    # cross-validated selector flies the right motion on every flight; scoring goal-or-cannon
    # alone, it is indifferent to where the others go.
    goal, target, safe = (evaluate.ENDS.index(n) for n in ("goal_box", "target_wall", "safe_wall"))
    rng = np.random.default_rng(0)
    shape = np.arange(40) % 2
    features = np.stack([rng.uniform(-1, 1, 40), rng.uniform(0, 1, 40), rng.uniform(5, 9, 40),
                         shape], -1)
    ends = np.stack([np.full(40, safe), np.where(shape == 0, goal, target),
                     np.where(shape == 1, goal, target)])
    chosen = reach.selector_shares(ends, features, penalty=0.0)
    assert chosen["goal_or_cannon"]["share"] == 1.0 and chosen["target_wall"]["share"] == 0.0
    # A launch feature that says nothing: the shapes mixed, the selector can only guess.
    blind = features.copy()
    blind[:, 3] = 0
    guess = reach.selector_shares(ends, blind, penalty=0.0)
    assert guess["goal_or_cannon"]["share"] < 0.8
    # Scoring the target wall -2 makes the safe still arm the better guess.
    careful = reach.selector_shares(ends, blind, penalty=2.0)
    assert careful["target_wall"]["share"] < guess["target_wall"]["share"]
