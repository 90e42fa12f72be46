"""scripts/plot.py and shaper.plots: score curves of runs, and curriculum against single table."""

import csv
import json
import pathlib
import sys

import numpy as np
import pytest
from PIL import Image

from shaper import plots, rules, scoring
from shaper.settings import RunConfig

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "scripts"))
import plot as plot_script  # noqa: E402


def fake_run(path, seed, curriculum=True, generations=30, population=8):
    """A run directory with config.json and metrics.csv as the training loop writes them."""
    rng = np.random.default_rng(seed)
    path.mkdir(parents=True)
    if curriculum:
        config = RunConfig.of(population=population, parents=2, generations=generations,
                           curriculum="schedule", schedule=(10, 10, 10), seed=seed)
        milestones = ["contact"] * 10 + ["safe_wall"] * 10 + ["goal_box"] * 10
    else:
        config = RunConfig.of(population=population, parents=2, generations=generations,
                           curriculum="single", seed=seed)
        milestones = ["all"] * generations
    (path / "config.json").write_text(json.dumps(config.to_json()))
    names = (["generation", "milestone", "best", "mean"] + [f"n_{e}" for e in rules.EVENTS]
             + ["switched"])
    with open(path / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=names)
        w.writeheader()
        for g in range(1, generations + 1):
            counts = {f"n_{e}": int(rng.integers(0, 40)) for e in rules.EVENTS}
            mean = float(rng.normal(10 * g, 5))
            w.writerow({"generation": g, "milestone": milestones[g - 1], "best": mean + 50,
                        "mean": mean, **counts,
                        "switched": int(g > 1 and milestones[g - 1] != milestones[g - 2])})
    return path


def png_size(path):
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        return im.size


def test_one_and_several_runs(tmp_path):
    a = fake_run(tmp_path / "a", 0)
    b = fake_run(tmp_path / "b", 1, curriculum=False)
    assert plot_script.main([str(a), "--out", str(tmp_path / "one.png")]) == 0
    assert png_size(tmp_path / "one.png") == (800, 400)
    assert plot_script.main([str(a), str(b), "--out", str(tmp_path / "docs" / "two.png")]) == 0
    w, h = png_size(tmp_path / "docs" / "two.png")
    assert w == 800 and h > 600  # stacked panels


def test_compare_groups(tmp_path):
    cur = [fake_run(tmp_path / f"c{s}", s) for s in range(3)]
    single = [fake_run(tmp_path / f"s{s}", 10 + s, curriculum=False) for s in range(2)]
    spec = lambda label, runs: f"{label}:" + ",".join(map(str, runs))
    pixels = {}
    for band in ("minmax", "std"):
        out = tmp_path / f"fig8_{band}.png"
        assert plot_script.main(["--compare", spec("curriculum", cur), spec("single", single),
                                 "--band", band, "--out", str(out)]) == 0
        assert png_size(out) == (800, 420)
        pixels[band] = np.asarray(Image.open(out))
    assert plot_script.main(["--compare", spec("curriculum", cur), "--metric", "best",
                             "--out", str(tmp_path / "best.png")]) == 0
    pixels["best"] = np.asarray(Image.open(tmp_path / "best.png"))
    # Each choice draws its own figure: the spread and the metric are not ignored.
    assert not np.array_equal(pixels["minmax"], pixels["std"])
    assert not np.array_equal(pixels["minmax"][:, :, :3], pixels["best"][:, :, :3])


def test_table_metric_recomputes_scores_from_counts(tmp_path):
    run = fake_run(tmp_path / "r", 3, population=8)
    g, v = plots.metric_curve(run, "all")
    with open(run / "metrics.csv") as f:
        row = next(csv.DictReader(f))
    points = sum(float(row[f"n_{e}"]) * scoring.TABLES["all"].get(e, 0.0) for e in rules.EVENTS)
    assert g[0] == 1 and v[0] == pytest.approx(points / 8)
    # Runs of different lengths compare over the generations they share.
    short = fake_run(tmp_path / "short", 4, generations=20)
    generation, values = plots.group_curves([run, short], "mean")
    assert values.shape == (2, 20) and generation[-1] == 20


def test_share_metric_is_an_outcome_over_the_completed_flights(tmp_path):
    run = fake_run(tmp_path / "r", 5)
    g, v = plots.metric_curve(run, "goal_box_share")
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    flights = sum(int(rows[0][f"n_{o}"]) for o in rules.OUTCOMES)
    assert g[0] == 1 and v[0] == pytest.approx(int(rows[0]["n_goal_box"]) / flights)
    assert np.all((v >= 0) & (v <= 1))
    with pytest.raises(ValueError, match="goal_box_share"):
        plots.metric_curve(run, "goal_share")


def test_metrics_without_a_newer_event_count_none_of_it(tmp_path):
    # A run written before goal_approach existed: its metrics have no such column.
    run = fake_run(tmp_path / "r", 6)
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    for r in rows:
        del r["n_goal_approach"]
    with open(run / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    g, v = plots.metric_curve(run, "goal")
    points = sum(float(rows[0].get(f"n_{e}", 0)) * scoring.TABLES["goal"].get(e, 0.0) for e in rules.EVENTS)
    assert v[0] == pytest.approx(points / 8)


def test_bad_arguments_exit_2(tmp_path, capsys):
    a = fake_run(tmp_path / "a", 0)
    assert plot_script.main(["--compare", "nolabel", "--out", str(tmp_path / "x.png")]) == 2
    assert plot_script.main([str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2
    assert plot_script.main([str(a), "--out", str(tmp_path / "x.svg")]) == 2
    assert plot_script.main(["--compare", f"a:{a}", "--metric", "nope",
                             "--out", str(tmp_path / "x.png")]) == 2
    assert "nope" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


@pytest.mark.slow
def test_plots_a_real_run(tmp_path):
    from shaper import training
    config = RunConfig.of(population=4, parents=2, generations=3, episode_steps=120,
                       curriculum="schedule", schedule=(1, 1, 1), backend="cpu")
    training.train(config, tmp_path / "run", progress=False)
    assert plot_script.main([str(tmp_path / "run"), "--out", str(tmp_path / "scores.png")]) == 0
    assert png_size(tmp_path / "scores.png") == (800, 400)
    assert plot_script.main(["--compare", f"curriculum:{tmp_path / 'run'}",
                             "--out", str(tmp_path / "fig8.png")]) == 0
    generation, values = plots.metric_curve(tmp_path / "run", "contact")
    assert list(generation) == [1, 2, 3] and np.isfinite(values).all()


def fake_report(groups):
    """A results.py report's summary: {group: {physics: {share: [values over seeds]}}}."""
    shares = ("target", "safe", "neutral", "goal", "cannon", "timeout")
    return {"summary": {g: {p: {s: list(v) for s in shares} for p in ("2 substeps", "8 substeps")}
                        for g, v in groups.items()}}


def test_heldout_plot_of_results_reports(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(fake_report({"strategy=ga": (0.2, 0.3), "(still)": (0.76,)})))
    b.write_text(json.dumps(fake_report({"seeds": (0.01, 0.02), "(still)": (0.76,)})))
    rows = plots.heldout_rows({"a": json.loads(a.read_text()), "b": json.loads(b.read_text())})
    # Every group once, labelled by its report; the shared baseline once, last.
    assert [label for label, _ in rows] == ["a: strategy=ga", "b: seeds", "(still)"]
    out = tmp_path / "heldout.png"
    assert plot_script.main(["--heldout", str(a), str(b), "--out", str(out)]) == 0
    w, h = png_size(out)
    assert w > 400 and h > 100


def test_heldout_plot_refuses_what_is_not_a_report(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"results": []}))
    out = tmp_path / "x.png"
    assert plot_script.main(["--heldout", str(bad), "--out", str(out)]) == 2
    assert "bad.json" in capsys.readouterr().err and not out.exists()
    assert plot_script.main(["--heldout", str(tmp_path / "none.json"), "--out", str(out)]) == 2


def fake_eval_report(policies=("champion", "random", "still")):
    """An evaluate.py report's slices, from made-up per-flight outcomes."""
    from shaper import report as report_lib
    rng = np.random.default_rng(0)
    families = {"cannon_side": ["left", "right"], "shape": ["arrow", "square"],
                "flight_index": ["1", "2-5", "6-20", "21+"]}
    report = {"physics": {"substeps": 2}, "slices": families, "policies": {}}
    for name in policies:
        slices = {f: [dict(slice=label, **report_lib.outcome_summary(
                      rng.integers(0, 3, size=0 if label == "21+" else 40)))
                      for label in labels] for f, labels in families.items()}
        report["policies"][name] = {"slices": slices}
    return report


def test_slices_plot_of_evaluate_and_results_reports(tmp_path, capsys):
    one = tmp_path / "eval.json"
    one.write_text(json.dumps(fake_eval_report()))
    many = tmp_path / "results.json"
    many.write_text(json.dumps({"summary": {}, "reports": {"2 substeps": fake_eval_report(),
                                                            "8 substeps": fake_eval_report()}}))
    for source in (one, many):
        out = tmp_path / f"{source.stem}.png"
        assert plot_script.main(["--slices", str(source), "--out", str(out)]) == 0
        w, h = png_size(out)
        assert w > 800 and h > 300
    # The training physics' report of a results.py file.
    report, label = plots.slice_report(json.loads(many.read_text()))
    assert label == "2 substeps"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"summary": {}}))
    assert plot_script.main(["--slices", str(bad), "--out", str(tmp_path / "x.png")]) == 2
    assert "bad.json" in capsys.readouterr().err
    assert plot_script.main(["--slices", str(one), str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2
    assert not (tmp_path / "x.png").exists()


def test_runs_beside_the_papers_figures(tmp_path, capsys):
    milestones = fake_run(tmp_path / "m", 0)
    single = fake_run(tmp_path / "s", 1, curriculum=False)
    other = fake_run(tmp_path / "o", 2)
    out = tmp_path / "figs.png"
    assert plot_script.main(["--figures", f"original:{milestones},{single}", f"paper:{other}",
                             "--out", str(out)]) == 0
    assert png_size(out) == (1200, 750)
    # Each run's generations land in the panels of their milestones.
    import matplotlib.pyplot as plt
    fig = plots.paper_figures({"a": [milestones], "b": [single]})
    assert [len(ax.get_lines()) for ax in fig.axes] == [2, 2, 2, 2]
    plt.close(fig)
    assert plot_script.main(["--figures", "nolabel", "--out", str(out)]) == 2
    assert "--figures 'nolabel'" in capsys.readouterr().err


def checkpoint_report(checkpoint, share, goal_box=0.5):
    """An evaluate.py report of `checkpoint` whose champion sent `share` to the target wall and
    `goal_box` to the goal box."""
    return {"checkpoint": str(checkpoint), "policies": {"champion": {
        "outcomes": {"target_wall": share, "goal_box": goal_box},
        "intervals": {"target_wall": [share - 0.01, share + 0.01],
                      "goal_box": [goal_box - 0.02, goal_box + 0.02]}}}}


def test_curve_of_checkpoints_against_their_steps(tmp_path, capsys):
    from shaper.checkpoints import trained_so_far
    es = fake_run(tmp_path / "es", 0, curriculum=False, generations=6, population=8)
    rows = list(csv.DictReader(open(es / "metrics.csv")))
    with open(es / "metrics.csv", "w", newline="") as f:   # with the generations' wall clock
        w = csv.DictWriter(f, fieldnames=[*rows[0], "wall_seconds"])
        w.writeheader()
        w.writerows({**r, "wall_seconds": 2.0} for r in rows)
    (es / "checkpoints").mkdir()
    (es / "checkpoints" / "gen_00004.json").write_text(json.dumps({"generation": 4}))
    config = RunConfig.from_json(json.loads((es / "config.json").read_text()))
    per = 8 * config.episodes_per_agent * config.episode_steps
    assert trained_so_far(es / "checkpoints" / "gen_00004.json") == {"steps": 4 * per, "seconds": 8.0}
    ppo = tmp_path / "ppo"
    (ppo / "checkpoints").mkdir(parents=True)
    (ppo / "metrics.csv").write_text("eval,env_steps,elapsed_seconds\n0,0,1.5\n1,1000,9.0\n2,2000,17.0\n")
    (ppo / "checkpoints" / "eval_001.json").write_text(json.dumps({"generation": 1, "env_steps": 1000}))
    assert trained_so_far(ppo / "checkpoints" / "eval_001.json") == {"steps": 1000, "seconds": 9.0}
    reports = []
    for name, data in (("a", checkpoint_report(es / "checkpoints" / "gen_00004.json", 0.3)),
                       ("b", checkpoint_report(ppo / "checkpoints" / "eval_001.json", 0.2))):
        reports.append(tmp_path / f"{name}.json")
        reports[-1].write_text(json.dumps(data))
    points = plots.curve_points([json.loads(reports[0].read_text())])
    assert points == {str(es): [(4 * per, 0.3, pytest.approx(0.29), pytest.approx(0.31))]}
    # One report of several checkpoints (evaluate.py --against): a point for each, by its steps.
    (ppo / "checkpoints" / "eval_002.json").write_text(json.dumps({"generation": 2, "env_steps": 2000}))
    both = checkpoint_report(ppo / "checkpoints" / "eval_002.json", 0.1)
    both["policies"][str(ppo / "checkpoints" / "eval_001.json")] = checkpoint_report(None, 0.4)["policies"]["champion"]
    both["against"] = [str(ppo / "checkpoints" / "eval_001.json")]
    assert [p[:2] for p in plots.curve_points([both])[str(ppo)]] == [(1000, 0.4), (2000, 0.1)]
    out = tmp_path / "curve.png"
    assert plot_script.main(["--curve", f"es:{reports[0]}", f"ppo:{reports[1]}", "--out", str(out)]) == 0
    assert png_size(out) == (800, 420)
    # --outcome plots another outcome's share: the goal box's, read from its own column.
    goal = checkpoint_report(es / "checkpoints" / "gen_00004.json", 0.3, goal_box=0.6)
    assert plots.curve_points([goal], "goal_box") == {
        str(es): [(4 * per, 0.6, pytest.approx(0.58), pytest.approx(0.62))]}
    out = tmp_path / "goal.png"
    assert plot_script.main(["--curve", f"es:{reports[0]}", "--outcome", "goal_box",
                             "--out", str(out)]) == 0
    assert png_size(out) == (800, 420)
    with pytest.raises(SystemExit):   # an outcome that is none of the rules' is refused by argparse
        plot_script.main(["--curve", f"es:{reports[0]}", "--outcome", "goal", "--out", str(out)])
    assert "invalid choice: 'goal'" in capsys.readouterr().err
    # A file that is not a report of a checkpoint is refused by name, and nothing is written.
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"policies": {}}))
    assert plot_script.main(["--curve", f"es:{bad}", "--out", str(tmp_path / "no.png")]) == 2
    assert "without a checkpoint" in capsys.readouterr().err and not (tmp_path / "no.png").exists()
