"""shaper.evaluate and scripts/evaluate.py: held-out flights, the same for every policy."""

import dataclasses
import json
import pathlib
import sys

import jax
import numpy as np
import pytest

from shaper import evaluate, launch, rules, scene, scoring
from shaper import report as report_lib
from shaper import policy as policy_lib
from shaper import settings
from shaper.settings import RunConfig
from shaper.training import Trainer

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "scripts"))
import evaluate as evaluate_script  # noqa: E402

# 6 episodes of 2 s (3 per cannon side, one backend call each): one compile per side for the file.
SMALL = dict(flights=6, episode_steps=240, random_genomes=2)
SMALL_ARGS = ["--flights", "6", "--episode-steps", "240", "--random-genomes", "2"]


def a_genome():
    return np.asarray(policy_lib.init_population(RunConfig().policy_config(), jax.random.key(42), 1)[0])


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """champion.{json,npz} as shaper.checkpoints.save_champion writes them."""
    run_dir = tmp_path_factory.mktemp("run")
    meta = {"score": 0.0, "generation": 7, "table": "contact", "run": RunConfig().to_json(),
            "n_genes": RunConfig().policy_config().n_genes}
    (run_dir / "champion.json").write_text(json.dumps(meta))
    np.savez(run_dir / "champion.npz", genome=a_genome())
    return run_dir


def test_split_flights_reads_outcomes_and_contacts():
    E = {e: i for i, e in enumerate(rules.EVENTS)}
    events = np.zeros((1, 12, len(rules.EVENTS)), np.int32)
    for step, name in ((1, "arm_contact"), (2, "arm_contact"), (3, "target_wall"),
                       (5, "arm_contact"), (6, "cannon"), (6, "arm_contact"), (8, "nan")):
        events[0, step, E[name]] = 1
    f = evaluate.split_flights(events, 4)
    ends = [evaluate.ENDS[i] if i >= 0 else None for i in f["end"][0]]
    assert ends == ["target_wall", "cannon", "nan", None]      # dead after the blow-up
    assert f["contacts"][0].tolist() == [2, 2, 0, 0]           # contacts up to and at the end
    assert f["step"][0].tolist() == [3, 6, 8, -1]
    # By default as many slots as the most flights any simulation completed.
    assert evaluate.split_flights(events)["end"].shape == (1, 3)
    # The flight still in the air at the episode's end is not counted.
    unfinished = evaluate.split_flights(events[:, :5])
    assert unfinished["end"][0].tolist() == [rules.OUTCOMES.index("target_wall")]


def test_episodes_expect_the_flights_aimed_at():
    config = evaluate.EvalConfig()
    assert config.flights >= 5000
    for steps in (1200, evaluate.PAPER_EPISODE_STEPS):
        episodes = config.episodes(steps)
        assert episodes % 2 == 0            # half per cannon side
        assert episodes * steps / evaluate.EXPECTED_FLIGHT_STEPS >= config.flights
        assert (episodes - 2) * steps / evaluate.EXPECTED_FLIGHT_STEPS < config.flights
    assert config.steps(1200) == 1200 and evaluate.EvalConfig(episode_steps=7200).steps(1200) == 7200


@pytest.mark.slow
def test_script_report_and_json(checkpoint, tmp_path, capsys):
    out, md = tmp_path / "eval.json", tmp_path / "eval.md"
    argv = ["--checkpoint", str(checkpoint), *SMALL_ARGS, "--json", str(out),
            "--markdown", str(md), "--quiet"]
    assert evaluate_script.main(argv) == 0
    printed = capsys.readouterr().out
    assert "champion" in printed and "still" in printed and "score:all" in printed
    assert "target_wall by flight_index" in printed and "McNemar" in printed
    report = json.loads(out.read_text())
    assert report["flights_aimed"] == 6 and report["seed"] == 0
    assert report["episodes"] == 6 and report["episode_steps"] == 240
    assert set(report["policies"]) == {"champion", "random", "still"}
    for name, p in report["policies"].items():
        assert p["flights"] > 0
        assert set(p["outcomes"]) == set(rules.OUTCOMES) | {"nan"}
        assert sum(p["outcomes"].values()) == pytest.approx(1.0)
        for e, share in p["outcomes"].items():     # every share with its interval
            lo, hi = p["intervals"][e]
            assert 0 <= lo <= share <= hi <= 1
        contacts = p["arm_contacts_per_flight"] * p["flights"]    # a count over the flights
        assert contacts == pytest.approx(round(contacts), abs=1e-6)
        assert set(p["mean_score"]) == set(scoring.TABLES)
        o = p["outcomes"]
        expected = (10 * p["arm_contacts_per_flight"] - 250 * o["target_wall"] + 50 * o["safe_wall"]
                    + 300 * o["goal_box"] + 250 * o["cannon"])
        assert p["mean_score"]["all"] == pytest.approx(expected)
        # The slices of each family partition the policy's flights, outcome by outcome.
        assert set(p["slices"]) == set(report_lib.SLICE_FAMILIES)
        for family, rows in p["slices"].items():
            assert [r["slice"] for r in rows] == report["slices"][family]
            assert sum(r["flights"] for r in rows) == p["flights"]
            for e in evaluate.ENDS:
                assert sum(r["flights"] * (r["outcomes"][e] or 0) for r in rows) == \
                    pytest.approx(p["flights"] * o[e])
    assert report["slices"]["cannon_side"] == ["left", "right"]
    assert report["slices"]["flight_index"] == ["1", "2-5", "6-20", "21+"]
    assert report["policies"]["random"]["agents"] == 2
    # The hanging arm deflects some flights; most still reach the target wall.
    assert report["policies"]["still"]["outcomes"]["target_wall"] > 0.5
    assert max(p["arm_contacts_per_flight"] for p in report["policies"].values()) > 0
    assert report["policies"]["still"]["outcomes"]["cannon"] == 0.0
    assert 0 < report["launches"]["fires_right"] < 1        # both cannon sides
    pairs = {(c["a"], c["b"]) for c in report["comparisons"]}
    assert pairs == {("champion", "random"), ("champion", "still"), ("random", "still")}
    for c in report["comparisons"]:
        assert 0 < c["p_value"] <= 1 and c["significant"] == (c["p_value"] < 0.05)
        assert c["tests"] == (2 if "random" in (c["a"], c["b"]) else 1)
    assert "| still |" in md.read_text() and "By flight index" in md.read_text()


@pytest.mark.slow
def test_same_seed_same_numbers_and_same_flights_for_everyone(monkeypatch):
    genome = a_genome()
    first = evaluate.evaluate(evaluate.EvalConfig(**SMALL), genome)
    again = evaluate.evaluate(evaluate.EvalConfig(**SMALL), genome)
    assert report_lib.to_json(first) == report_lib.to_json(again)
    assert first.agents == ["champion", "random", "random", "still"]
    # Half the episodes per cannon side; the episodes are whole, so agents complete
    # different numbers of flights of the same launches, and fare differently.
    assert first.fires_right.tolist() == [True] * 3 + [False] * 3
    assert not (first.end == first.end[:1]).all()
    assert (first.speed[first.completed.any(0)] >= rules.RulesConfig().speed[0]).all()
    other = evaluate.evaluate(evaluate.EvalConfig(seed=1, **SMALL), genome)
    assert not np.allclose(other.aim[:, 0], first.aim[:, 0])
    # Each flight's launch is checked against the trace: the check would catch a pool read
    # one flight off.
    real = launch.flight_launch
    monkeypatch.setattr(launch, "flight_launch", lambda c, pool, f: real(c, pool, f + 1))
    with pytest.raises(RuntimeError, match="rules' pool"):
        evaluate.evaluate(evaluate.EvalConfig(**SMALL), genome)


def test_held_out_keys_are_not_training_keys():
    held = np.asarray(jax.random.key_data(evaluate.held_out_keys(0, 64)))
    trainer = Trainer(RunConfig.of(population=4, parents=2, episodes_per_agent=8), backend=object())
    for generation in range(20):
        _, keys = trainer.generation_keys(generation)
        train = np.asarray(jax.random.key_data(keys))
        assert not (held[:, None] == train[None]).all(-1).any()


@pytest.mark.slow
def test_against_flies_two_champions_on_the_same_flights(checkpoint, tmp_path, capsys):
    # The same genome under two paths: flight for flight the same ends, so neither the target
    # wall nor the goal box differs, and both sit in one report beside the baselines.
    import shutil
    twin = tmp_path / "twin"
    shutil.copytree(checkpoint, twin)
    out = tmp_path / "eval.json"
    argv = ["--checkpoint", str(checkpoint), "--against", str(twin), *SMALL_ARGS,
            "--random-genomes", "0", "--json", str(out), "--quiet"]
    assert evaluate_script.main(argv) == 0
    assert "goal_box share" in capsys.readouterr().out
    report = json.loads(out.read_text())
    assert set(report["policies"]) == {"champion", str(twin), "still"}
    assert report["against"] == [str(twin)]
    assert report["policies"]["champion"]["outcomes"] == report["policies"][str(twin)]["outcomes"]
    for key in ("comparisons", "goal_box_comparisons"):
        pair = next(c for c in report[key] if {c["a"], c["b"]} == {"champion", str(twin)})
        assert pair["a_only"] == pair["b_only"] == 0 and pair["p_value"] == 1.0
    still = next(c for c in report["goal_box_comparisons"] if c["b"] == "still")
    assert still["outcome"] == "goal_box"
    assert evaluate_script.main(["--against", str(twin)]) == 2
    assert "--against needs --checkpoint" in capsys.readouterr().err


def test_bad_settings_exit_2(tmp_path, capsys):
    assert evaluate_script.main(["--flights", "0"]) == 2
    assert evaluate_script.main(["--episode-steps", "0"]) == 2
    with pytest.raises(SystemExit):
        evaluate_script.main(["--episode-steps", "long"])
    assert evaluate_script.parse_args(["--episode-steps", "paper"]).episode_steps == 7200
    assert evaluate_script.main(["--checkpoint", str(tmp_path / "none")]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.slow
def test_an_old_champion_flies_its_own_physics_or_todays(tmp_path):
    # docs/champion-defend trained before the physics defaults changed: it replays with its own
    # (scene.PHYSICS_BEFORE), and --physics today puts today's step, solver and servos in.
    before = scene.Physics(**scene.PHYSICS_BEFORE)
    kept = dataclasses.replace(before, gravity=7.0, shapes=("arrow",))
    today = evaluate.flown_physics(kept, today=True)
    assert today == dataclasses.replace(scene.Physics(), gravity=7.0, shapes=("arrow",))
    assert evaluate.flown_physics(kept, substeps=8, today=True).substeps == 8
    assert evaluate.flown_physics(kept) == kept
    for physics, want in (("own", before), ("today", scene.Physics())):
        out = tmp_path / f"{physics}.json"
        assert evaluate_script.main(["--checkpoint", "docs/champion-defend", "--physics", physics,
                                     "--flights", "2", "--episode-steps", "120",
                                     "--random-genomes", "0", "--quiet", "--json", str(out)]) == 0
        flown = json.loads(out.read_text())["physics"]
        assert {f: flown[f] for f in scene.PHYSICS_BEFORE} == \
            {f: getattr(want, f) for f in scene.PHYSICS_BEFORE}
    # A champion of today's physics and one of the former fly together only under today's.
    today_run = tmp_path / "today"
    today_run.mkdir()
    old = json.loads(open("docs/champion-defend/champion.json").read())
    old["run"] = settings.RunConfig.from_json(old["run"]).replace(
        **{f"physics.{f}": getattr(scene.Physics(), f) for f in scene.PHYSICS_BEFORE}).to_json()
    (today_run / "champion.json").write_text(json.dumps(old))
    (today_run / "champion.npz").write_bytes(open("docs/champion-defend/champion.npz", "rb").read())
    pair = ["--checkpoint", "docs/champion-defend", "--against", str(today_run), "--flights", "2",
            "--episode-steps", "120", "--random-genomes", "0", "--quiet"]
    assert evaluate_script.main(pair) == 2
    assert evaluate_script.main([*pair, "--physics", "today"]) == 0


def test_champions_of_other_steps_fly_one_batch_only_at_a_step_given(checkpoint, tmp_path):
    # Two champions trained at 3 and 6 substeps cannot share a batch under their own steps;
    # with --substeps both fly that step, so they can (a fine-tuned champion against its start).
    import shutil
    from shaper import checkpoints, results
    finer = tmp_path / "finer"
    shutil.copytree(checkpoint, finer)
    meta = json.loads((finer / "champion.json").read_text())
    meta["run"]["physics"]["substeps"] = 6
    (finer / "champion.json").write_text(json.dumps(meta))
    champions = {"champion": checkpoints.load_champion(checkpoint),
                 "finer": checkpoints.load_champion(finer)}
    assert champions["finer"].config.physics.substeps == 6 != champions["champion"].config.physics.substeps
    with pytest.raises(settings.UsageError, match="physics.substeps"):
        results.check_one_batch(champions)
    results.check_one_batch(champions, substeps=12)
    meta["run"]["physics"]["gravity"] = 7.0     # another setting still refuses
    (finer / "champion.json").write_text(json.dumps(meta))
    champions["finer"] = checkpoints.load_champion(finer)
    with pytest.raises(settings.UsageError, match="physics.gravity"):
        results.check_one_batch(champions, substeps=12)
