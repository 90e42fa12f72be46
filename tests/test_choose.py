"""The champion at a run's end (validation_flights, results.choose_champion): an evolution
strategy's best agent and distribution mean fly the same validation flights, the one with the
higher episode score becomes champion.json, which says so; nothing is chosen twice, for the GA
or where no flights are asked."""

import json
import pathlib
import shutil

import numpy as np
import pytest

from shaper import checkpoints, results, settings, training

from run_helpers import SMALL, evolve_module

ES = dict(SMALL, strategy="openes", hidden=(8,), generations=2, episode_steps=120,
          validation_flights=6)


def trained(tmp_path, **changes):
    out = tmp_path / "run"
    training.train(settings.RunConfig.of(**{**ES, **changes}), out, progress=False)
    return out


@pytest.fixture(scope="module")
def es_run(tmp_path_factory):
    """A finished ES run that asks for 6 validation flights, its champion not chosen yet."""
    return trained(tmp_path_factory.mktemp("es"))


@pytest.fixture
def run(es_run, tmp_path):
    """A copy of es_run for one test to choose in."""
    return pathlib.Path(shutil.copytree(es_run, tmp_path / "run"))


def test_the_better_on_validation_flights_becomes_the_champion(run):
    out = run
    best = checkpoints.load_champion(out).genome
    record = results.choose_champion(out)
    scores = record["episode_score"]
    assert record["chosen"] == ("mean" if scores["mean"] > scores["best"] else "best")
    assert record["seed"] == results.VALIDATION_SEED and record["flights_aimed"] == 6
    want = checkpoints.load_champion(out, "mean").genome if record["chosen"] == "mean" else best
    champion = checkpoints.load_champion(out)
    np.testing.assert_array_equal(champion.genome, want)
    meta = json.loads((out / "champion.json").read_text())
    assert meta["chosen"] == record["chosen"] and meta["validation"] == json.loads(json.dumps(record))
    assert results.choose_champion(out) is None          # chosen once: a resume keeps it
    np.testing.assert_array_equal(checkpoints.load_champion(out).genome, want)


@pytest.mark.parametrize("scores, chosen", [((0.0, 1.0), "mean"), ((1.0, 0.0), "best"),
                                            ((2.0, 2.0), "best")])
def test_the_mean_only_where_it_scores_higher(run, monkeypatch, scores, chosen):
    out = run
    genomes = {"best": checkpoints.load_champion(out).genome,
               "mean": checkpoints.load_champion(out, "mean").genome}
    assert not np.array_equal(genomes["best"], genomes["mean"])
    told = iter(scores)     # best's episode score, then the mean's
    monkeypatch.setattr(results, "episode_score", lambda policy, table: next(told))
    assert results.choose_champion(out)["chosen"] == chosen
    np.testing.assert_array_equal(checkpoints.load_champion(out).genome, genomes[chosen])


def test_nothing_to_choose_without_flights_or_a_mean(tmp_path):
    for changes in (dict(validation_flights=0), dict(strategy="ga")):
        out = trained(tmp_path / next(iter(changes)), **changes)
        before = (out / "champion.json").read_bytes()
        assert results.choose_champion(out) is None
        assert (out / "champion.json").read_bytes() == before
    assert results.choose_champion(tmp_path / "none") is None      # no run there


@pytest.mark.slow
def test_evolve_chooses_and_says_so(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["--population", "4", "--parents", "2", "--generations", "2", "--episode-steps", "120",
            "--hidden", "8", "--backend", "cpu", "--validation-flights", "6", "--final-flights", "0",
            "--no-progress", "--out", str(out)]
    assert evolve_module().main(argv) == 0
    said = capsys.readouterr().out
    chosen = json.loads((out / "champion.json").read_text())["chosen"]
    assert "champion chosen on validation flights (seed 1, 6 aimed at" in said
    assert f": the {chosen} (" in said
    assert evolve_module().main(["--validation-flights", "-1", "--out", str(tmp_path / "bad")]) == 2
    assert "--validation-flights=-1" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_the_choice_said_in_one_line_with_each_outcome_apart():
    ends = {"target_wall": 0.012, "goal_box": 0.5, "cannon": 0.03, "safe_wall": 0.1}
    record = {"chosen": "mean", "flights_aimed": 6, "seed": 1, "table": "goal",
              "episode_score": {"best": 10.4, "mean": 20.6}, "flights": {"best": 0, "mean": 7},
              "outcomes": {"best": {}, "mean": ends}}
    assert results.choice_line(record) == (
        "champion chosen on validation flights (seed 1, 6 aimed at; 'goal' points an episode): "
        "best 10 (no flight completed), mean 21 (1.2% target wall, 50.0% goal box, 3.0% cannon, "
        "10.0% safe wall): the mean")
