"""shaper.evaluate and scripts/evaluate.py: held-out flights, the same for every policy."""

import dataclasses
import json
import pathlib
import sys

import jax
import numpy as np
import pytest

from shaper import evaluate, rules
from shaper import policy as policy_lib
from shaper.run import RunConfig, Trainer

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "scripts"))
import evaluate as evaluate_script  # noqa: E402

SMALL = dict(flights=60, random_genomes=2)  # 12 episodes x 5 flights; one compile for the file


def a_genome():
    return np.asarray(policy_lib.init_population(RunConfig().policy_config(), jax.random.key(42), 1)[0])


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """champion.{json,npz} as shaper.run.save_champion writes them."""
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
    ends = [evaluate.ENDS[i] for i in f["end"][0]]
    assert ends == ["target_wall", "cannon", "nan", "nan"]     # dead after the blow-up
    assert f["contacts"][0].tolist() == [2, 2, 0, 0]           # contacts up to and at the end
    assert f["step"][0].tolist() == [3, 6, 8, -1]
    unfinished = evaluate.split_flights(events[:, :5], 3)
    assert unfinished["end"][0].tolist() == [rules.OUTCOMES.index("target_wall"), -1, -1]


def test_script_report_and_json(checkpoint, tmp_path, capsys):
    out = tmp_path / "eval.json"
    argv = ["--checkpoint", str(checkpoint), "--flights", "60", "--random-genomes", "2",
            "--json", str(out), "--quiet"]
    assert evaluate_script.main(argv) == 0
    printed = capsys.readouterr().out
    assert "champion" in printed and "still" in printed and "score:all" in printed
    report = json.loads(out.read_text())
    assert report["flights"] == 60 and report["seed"] == 0
    assert set(report["policies"]) == {"champion", "random", "still"}
    for name, p in report["policies"].items():
        assert set(p["outcomes"]) == set(rules.OUTCOMES) | {"nan"}
        assert sum(p["outcomes"].values()) == pytest.approx(1.0)
        assert p["arm_contacts_per_flight"] >= 0
        assert set(p["mean_score"]) == set(rules.TABLES)
        o = p["outcomes"]
        expected = (10 * p["arm_contacts_per_flight"] - 250 * o["target_wall"] + 50 * o["safe_wall"]
                    + 300 * o["goal_box"] + 250 * o["cannon"])
        assert p["mean_score"]["all"] == pytest.approx(expected)
    assert report["policies"]["random"]["agents"] == 2
    # The hanging arm deflects some flights; most still reach the target wall.
    assert report["policies"]["still"]["outcomes"]["target_wall"] > 0.5
    assert report["policies"]["still"]["outcomes"]["cannon"] == 0.0
    assert 0 < report["launches"]["fires_right"] < 1        # both cannon sides


def test_same_seed_same_numbers_and_same_flights_for_everyone():
    genome = a_genome()
    first = evaluate.evaluate(evaluate.EvalConfig(**SMALL), genome)
    again = evaluate.evaluate(evaluate.EvalConfig(**SMALL), genome)
    assert first.to_json() == again.to_json()
    assert first.agents == ["champion", "random", "random", "still"]
    # Every agent met the same launch in every counted flight...
    for x in (first.shape, first.aim):
        assert (x[:, first.counted] == x[:1, first.counted]).all()
    # ...although they fared differently; and the check of that would catch a difference.
    assert not (first.end == first.end[:1]).all()
    tampered = dataclasses.replace(first, aim=first.aim.copy())
    tampered.aim[1, 0, 0] += 0.1
    with pytest.raises(RuntimeError, match="different launches"):
        tampered.launch_of_flight()
    other = evaluate.evaluate(evaluate.EvalConfig(seed=1, **SMALL), genome)
    assert not np.allclose(other.aim[0], first.aim[0])


def test_held_out_keys_are_not_training_keys():
    held = np.asarray(jax.random.key_data(evaluate.held_out_keys(0, 64)))
    trainer = Trainer(RunConfig(population=4, parents=2, episodes_per_agent=8), backend=object())
    for generation in range(20):
        _, keys = trainer.generation_keys(generation)
        train = np.asarray(jax.random.key_data(keys))
        assert not (held[:, None] == train[None]).all(-1).any()


def test_bad_settings_exit_2(tmp_path, capsys):
    assert evaluate_script.main(["--flights", "0"]) == 2
    assert evaluate_script.main(["--checkpoint", str(tmp_path / "none")]) == 2
    assert "does not exist" in capsys.readouterr().err
