"""Results over a sweep: every champion on the same held-out flights, coarse and finer."""

import dataclasses
import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from shaper import evaluate, results, scene, settings, sweeps, training

ROOT = pathlib.Path(__file__).resolve().parent.parent
COARSE = scene.Physics().substeps     # the default physics step, against --fine-substeps 4


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    base = settings.RunConfig.of(population=4, parents=2, generations=2, episode_steps=60,
                         curriculum="single", window=2, backend="cpu")
    vary = [("crossover", ["uniform", "average"])]
    runs = sweeps.sweep_configs(base, range(2), vary)
    sweeps.write_sweep(out, runs, vary)
    training.train_many(list(runs.values()), [out / n for n in runs], progress=False)
    return out


def test_group_is_the_name_without_its_seed():
    assert results.group_of("curriculum=single-seed=3") == "curriculum=single"
    assert results.group_of("fig8/strategy=ga-seed=10") == "fig8/strategy=ga"
    assert results.group_of("seed=0") == "seeds"
    assert results.group_of("bare") == "bare"


@pytest.mark.slow
def test_results_of_a_sweep(sweep, tmp_path):
    out, md = tmp_path / "r.json", tmp_path / "r.md"
    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "results.py"), str(sweep),
                             "--flights", "4", "--episode-steps", "240", "--fine-substeps", "4",
                             "--json", str(out), "--markdown", str(md), "--quiet",
                             "--random-genomes", "2"],
                            capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    data = json.loads(out.read_text())
    assert list(data["reports"]) == [f"{COARSE} substeps", "4 substeps"]
    assert set(data["summary"]) == {"crossover=uniform", "crossover=average", "(random)", "(still)"}
    for label, rep in data["reports"].items():
        assert rep["physics"]["substeps"] == int(label.split()[0])
        names = [n for n in rep["policies"] if n not in evaluate.BASELINES]
        assert names == json.loads((sweep / "sweep.json").read_text())["runs"]
        for name in names:
            shares = results.shares(rep["policies"][name])
            assert sum(shares.values()) == pytest.approx(1.0)
        # The summary's per-group values are the runs' own shares, seed by seed.
        got = data["summary"]["crossover=average"][label]["target"]
        want = [rep["policies"][f"crossover=average-seed={s}"]["outcomes"]["target_wall"] for s in (0, 1)]
        np.testing.assert_allclose(got, want)
    assert f"| crossover=uniform | 2 | {COARSE} substeps |" in result.stdout
    # No group's mean can move further than its furthest-moving run.
    shifts = data["largest_shifts"]
    assert shifts["single_run"]["points"] >= shifts["group_mean"]["points"] - 1e-9
    assert f"largest change from {COARSE} substeps to 4 substeps" in result.stdout
    # The largest change of any outcome of any policy, with both values.
    o = shifts["any_outcome"]
    coarse, fine = (data["reports"][label]["policies"][o["policy"]]["outcomes"][o["outcome"]]
                    for label in (f"{COARSE} substeps", "4 substeps"))
    assert (o["coarse"], o["fine"]) == (coarse, fine)
    assert o["points"] == pytest.approx(100 * abs(fine - coarse))
    for rep in data["reports"].values():
        every = [(p, e) for p in rep["policies"] for e in evaluate.ENDS]
        assert max(abs(rep["policies"][p]["outcomes"][e] - data["reports"][f"{COARSE} substeps"]["policies"][p]["outcomes"][e])
                   for p, e in every) <= o["points"] / 100 + 1e-12
        # Every pair of policies tested on the same flights: champions against each other
        # and against each baseline.
        n = len(rep["policies"])                  # 4 champions, random, still
        assert n == 6 and len(rep["comparisons"]) == n * (n - 1) // 2
    assert "McNemar" in result.stdout and "episodes of 240 control steps" in md.read_text()
    # Each run's row: its flights and every share with its interval.
    p = data["reports"][f"{COARSE} substeps"]["policies"]["crossover=uniform-seed=0"]
    lo, hi = results.share_intervals(p)["target"]
    assert lo <= p["outcomes"]["target_wall"] <= hi
    assert (f"| crossover=uniform-seed=0 | {COARSE} substeps | {p['flights']} | "
            f"{100 * p['outcomes']['target_wall']:.1f} % [{100 * lo:.1f}-{100 * hi:.1f}]") in result.stdout


@pytest.mark.slow
def test_results_refuse_an_unfinished_run(tmp_path):
    config = settings.RunConfig.of(population=4, parents=2, generations=3, episode_steps=30,
                           curriculum="single", window=2, backend="cpu")
    training.train(config, tmp_path / "cut", progress=False, stop_after=1)
    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "results.py"), str(tmp_path / "cut")],
                            capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 2 and "'cut'" in result.stderr and "unfinished" in result.stderr
    # Asked to, it flies the best agent of the latest checkpoint instead.
    out = tmp_path / "cut.json"
    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "results.py"), str(tmp_path / "cut"),
                             "--agents", "latest", "--flights", "4", "--episode-steps", "240",
                             "--fine-substeps", "0",
                             "--random-genomes", "0", "--quiet", "--json", str(out)],
                            capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert sum(json.loads(out.read_text())["reports"][f"{COARSE} substeps"]["policies"]["cut"]["outcomes"].values()) == pytest.approx(1.0)
    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "results.py"), str(tmp_path)],
                            capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 2 and "neither a run nor a sweep" in result.stderr


@pytest.mark.slow
def test_plot_groups_a_sweep_by_seeds(sweep, tmp_path):
    out = tmp_path / "fig8.png"
    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "plot.py"), "--sweep", str(sweep),
                             "--out", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert out.stat().st_size > 5000
    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "plot.py"), "--sweep", str(sweep),
                             str(sweep), "--out", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 2 and "--sweep alone" in result.stderr


@pytest.mark.slow
def test_a_champion_flies_the_same_flights_through_evaluate_and_results(sweep):
    """evaluate.py's path (one checkpoint) and results.py's (a sweep in one batch) fly the
    same held-out episodes: the same per-flight outcomes for the same champion."""
    config = evaluate.EvalConfig(flights=4, episode_steps=240, random_genomes=0)
    runs = results.run_dirs([sweep])
    together = results.evaluate_runs(results.load_champions(runs), config)
    for name in list(runs)[:1]:
        alone = evaluate.evaluate_checkpoint(runs[name], config)
        a, b = alone.end[alone.agents.index("champion")], together.end[together.agents.index(name)]
        F = max(a.shape[-1], b.shape[-1])
        pad = lambda x: np.pad(x, ((0, 0), (0, F - x.shape[-1])), constant_values=-1)
        np.testing.assert_array_equal(pad(a), pad(b))
        assert (a >= 0).sum() > 0
        for field in ("fires_right", "cannon_height"):
            np.testing.assert_array_equal(getattr(alone, field), getattr(together, field))
    # Runs trained on different episode lengths need the held-out length given.
    champions = results.load_champions(runs)
    first = next(iter(champions))
    champions[first] = dataclasses.replace(champions[first], config=dataclasses.replace(
        champions[first].config, episode_steps=120))
    with pytest.raises(settings.UsageError, match="--episode-steps"):
        results.evaluate_runs(champions, evaluate.EvalConfig(flights=2))
