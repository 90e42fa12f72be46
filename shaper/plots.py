"""Plots of runs: score curves with milestone windows (the paper's Figures 5-7), and
curriculum against single-table runs over several seeds (Figure 8)."""

from __future__ import annotations

import json
import pathlib

import numpy as np

from shaper import rules, scoring
from shaper.checkpoints import read_checkpoint, trained_so_far
from shaper.metrics import outcome_share, read_metrics
from shaper.settings import RunConfig, UsageError

MILESTONE_COLOURS = {"contact": "#fde9c9", "safe_wall": "#d9ecf7", "goal_box": "#dff3dc",
                     "all": "#eeeeee"}


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def load_curves(run_dir) -> dict:
    """Columns of a run's metrics.csv as arrays: generation, best, mean, milestone (strings)."""
    rows = read_metrics(pathlib.Path(run_dir) / "metrics.csv")
    out = {k: np.array([float(r[k]) for r in rows]) for k in ("generation", "best", "mean")}
    out["milestone"] = np.array([r["milestone"] for r in rows])
    return out


def shade_milestones(ax, generation, milestone, alpha: float = 1.0):
    """Shade each milestone's window of generations and label it."""
    if len(generation) == 0:
        return
    start = 0
    for i in range(1, len(milestone) + 1):
        if i == len(milestone) or milestone[i] != milestone[start]:
            lo, hi = generation[start] - 0.5, generation[i - 1] + 0.5
            ax.axvspan(lo, hi, color=MILESTONE_COLOURS.get(milestone[start], "#eeeeee"), zorder=0,
                       alpha=alpha)
            ax.text((lo + hi) / 2, 1.0, milestone[start].replace("_", " "), ha="center", va="bottom",
                    transform=ax.get_xaxis_transform(), fontsize=8)
            start = i


def _draw_scores(ax, curves: dict, title: str):
    shade_milestones(ax, curves["generation"], curves["milestone"])
    ax.plot(curves["generation"], curves["best"], label="best", color="#c0392b", lw=1.2)
    ax.plot(curves["generation"], curves["mean"], label="mean", color="#2c3e50", lw=1.2)
    ax.set_xlabel("generation")
    ax.set_ylabel("episode score (active table)")
    ax.set_title(title, pad=14)
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)


def _save(fig, path):
    """Write atomically: the training loop refreshes a run's plot while others may read it."""
    plt = _pyplot()
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)


def scores_png(run_dir, path, title: str | None = None):
    """Best and mean score per generation of one run, milestone windows shaded."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4), dpi=100)
    _draw_scores(ax, load_curves(run_dir), title or pathlib.Path(run_dir).name)
    _save(fig, path)


def runs_png(run_dirs, path, titles=None):
    """scores_png of several runs, one panel each, stacked (the paper's Figures 5-7)."""
    run_dirs = [pathlib.Path(r) for r in run_dirs]
    if len(run_dirs) == 1:
        return scores_png(run_dirs[0], path, None if titles is None else titles[0])
    plt = _pyplot()
    fig, axes = plt.subplots(len(run_dirs), 1, figsize=(8, 3.2 * len(run_dirs)), dpi=100,
                             sharex=True, squeeze=False)
    for i, (ax, run_dir) in enumerate(zip(axes[:, 0], run_dirs)):
        _draw_scores(ax, load_curves(run_dir), titles[i] if titles else run_dir.name)
        if i < len(run_dirs) - 1:
            ax.set_xlabel("")
    _save(fig, path)


# ------------------------------------------------------------------ curriculum against single table

METRICS = ("best", "mean")  # and any score table's name, or an outcome's share: see metric_curve
SHARE_METRICS = tuple(f"{o}_share" for o in rules.OUTCOMES)


def metric_curve(run_dir, metric: str):
    """(generation, value) arrays of one run.

    metric: "best" or "mean", the logged episode scores under the table active at the time
    (not comparable across runs with different curricula); or a score table's name, e.g.
    "all": the population's mean episode score under that table, recomputed from the logged
    event counts, so that runs trained under different tables compare on one scale; or an
    outcome's share, e.g. "goal_box_share": of the generation's completed training flights."""
    c = load_curves(run_dir)
    if metric in METRICS:
        return c["generation"], c[metric]
    if metric not in scoring.TABLES and metric not in SHARE_METRICS:
        raise ValueError(f"metric={metric!r}: choose one of "
                         f"{METRICS + tuple(scoring.TABLES) + SHARE_METRICS}")
    run_dir = pathlib.Path(run_dir)
    rows = read_metrics(run_dir / "metrics.csv")
    if metric in SHARE_METRICS:   # NaN where a generation completed no flight
        outcome = metric.removesuffix("_share")
        return c["generation"], np.array([outcome_share(r, outcome) for r in rows])
    try:
        config = RunConfig.from_json(json.loads((run_dir / "config.json").read_text()))
        episodes = config.strategy.population * config.episodes_per_agent
    except UsageError:   # not an evolution run's settings (a PPO run's): one episode a row
        episodes = 1
    # An event newer than the run (goal_approach, 2026-12-24) counted none: it has no column.
    counts = np.array([[float(r.get(f"n_{e}", 0)) for e in rules.EVENTS] for r in rows]
                      ).reshape(-1, len(rules.EVENTS))
    # A generation's counts are pooled over its episodes: their points, not an episode's score.
    return c["generation"], scoring.points(counts, scoring.table_weights(metric)) / episodes


def group_curves(run_dirs, metric: str):
    """(generation (G,), values (runs, G)) over the generations every run of the group has."""
    curves = [metric_curve(r, metric) for r in run_dirs]
    common = curves[0][0]
    for g, _ in curves[1:]:
        common = np.intersect1d(common, g)
    values = np.stack([v[np.isin(g, common)] for g, v in curves])
    return common, values


def compare_png(groups: dict, path, metric: str = "all", band: str = "minmax",
                title: str | None = None):
    """Mean over each group's runs (e.g. seeds) per generation, with a band of their spread
    (band "minmax" or "std"): curriculum against single-table runs (the paper's Figure 8).

    groups: {label: [run_dir, ...]}. Milestone windows are shaded where every run of the first
    group with a curriculum switched at the same generations."""
    if band not in ("minmax", "std"):
        raise ValueError(f"band={band!r}: choose 'minmax' or 'std'")
    if not groups or any(len(runs) == 0 for runs in groups.values()):
        raise ValueError("give at least one run directory per group")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.2), dpi=100)
    for runs in groups.values():
        milestones = [load_curves(r) for r in runs]
        if len(set(milestones[0]["milestone"])) > 1 and all(
                np.array_equal(m["milestone"], milestones[0]["milestone"]) for m in milestones):
            shade_milestones(ax, milestones[0]["generation"], milestones[0]["milestone"], alpha=0.45)
            break
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, runs) in enumerate(groups.items()):
        generation, values = group_curves(runs, metric)
        mean = values.mean(axis=0)
        if band == "std":
            lo, hi = mean - values.std(axis=0), mean + values.std(axis=0)
        else:
            lo, hi = values.min(axis=0), values.max(axis=0)
        colour = colours[i % len(colours)]
        ax.plot(generation, mean, color=colour, lw=1.4, label=f"{label} (mean of {len(runs)})")
        ax.fill_between(generation, lo, hi, color=colour, alpha=0.2, lw=0,
                        label=f"{label}: {'min-max' if band == 'minmax' else '+-1 std'}")
    if metric in METRICS:
        ylabel = f"{metric} episode score (active table)"
    elif metric in SHARE_METRICS:
        ylabel = f"{metric.removesuffix('_share').replace('_', ' ')} share of training flights"
    else:
        ylabel = f"population mean score, '{metric}' table"
    ax.set_xlabel("generation")
    ax.set_ylabel(ylabel)
    ax.set_title(title or " vs ".join(groups), pad=14)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    _save(fig, path)


def heldout_rows(reports: dict) -> list:
    """[(label, {physics: {share: [values over seeds]}})] from results.py reports
    {name: its JSON}: every group of each, labelled 'name: group', and each baseline once."""
    rows, baselines = [], {}
    for name, data in reports.items():
        for group, by_physics in data["summary"].items():
            if group.startswith("("):
                baselines.setdefault(group, by_physics)
            else:
                rows.append((f"{name}: {group}", by_physics))
    return rows + sorted(baselines.items())


def heldout_png(reports: dict, path, shares=("target", "goal"), title: str | None = None):
    """Held-out outcome shares of results.py reports, one panel per share: per group the mean
    over seeds at each physics step, with the range over seeds as error bars."""
    plt = _pyplot()
    rows = heldout_rows(reports)
    if not rows:
        raise ValueError("the reports hold no groups")
    physics = list(rows[0][1])
    fig, axes = plt.subplots(1, len(shares), figsize=(5 + 3 * len(shares), 0.9 + 0.32 * len(rows)),
                             sharey=True)
    axes = np.atleast_1d(axes)
    y = np.arange(len(rows))
    height = 0.8 / len(physics)
    colours = ("#2c3e50", "#e67e22", "#27ae60")
    for ax, share in zip(axes, shares):
        for k, label in enumerate(physics):
            values = [100 * np.asarray(by.get(label, {}).get(share, [np.nan])) for _, by in rows]
            mean = np.array([v.mean() for v in values])
            err = np.array([[m - v.min(), v.max() - m] for m, v in zip(mean, values)]).T
            ax.barh(y + (k - (len(physics) - 1) / 2) * height, mean, height, xerr=err,
                    color=colours[k % len(colours)], label=label, capsize=2)
        ax.set_xlabel(f"{share} share of held-out flights, %")
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y)
    axes[0].set_yticklabels([label for label, _ in rows], fontsize=8)
    axes[0].invert_yaxis()
    axes[-1].legend(loc="lower right", fontsize=8)
    if title:
        fig.suptitle(title)
    _save(fig, path)


def curve_points(reports, outcome: str = "target_wall") -> dict:
    """{run directory: [(steps, share, low, high)] in order of steps} from evaluate.py reports
    of checkpoints (each report's "checkpoint", its "champion" policy, and the checkpoints it
    flew --against, policies named by their paths: each one's share of `outcome` with the 95 %
    interval), with the steps each checkpoint had trained (checkpoints.trained_so_far)."""
    runs = {}
    for data in reports:
        policies = data.get("policies", {})
        if "checkpoint" not in data or "champion" not in policies:
            raise ValueError("a report without a checkpoint's champion: write it with "
                             "evaluate.py --checkpoint ... --json")
        flown = {"champion": data["checkpoint"], **{p: p for p in data.get("against", ())}}
        for name, checkpoint in flown.items():
            path, _, run_dir = read_checkpoint(checkpoint)
            policy = policies[name]
            low, high = policy["intervals"][outcome]
            runs.setdefault(str(run_dir), []).append(
                (trained_so_far(path)["steps"], policy["outcomes"][outcome], low, high))
    return {run: sorted(points) for run, points in runs.items()}


# The dashed line of a --curve plot, by outcome: the target wall's 5 % (a defender's first bar),
# the goal box's 25 % (issue 37's bar for a goal-box champion).
CURVE_LINES = {"target_wall": 0.05, "goal_box": 0.25}


def steps_curve_png(groups: dict, path, outcome: str = "target_wall", title: str | None = None):
    """Held-out share of `outcome` against simulated control steps: a line per run (a colour
    per group, e.g. a training method), the 95 % intervals as error bars, `goal` as a dashed
    line (CURVE_LINES, where the outcome has one). groups: {label: [evaluate.py report, ...]}
    (curve_points)."""
    goal = CURVE_LINES.get(outcome)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.2), dpi=100)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, reports) in enumerate(groups.items()):
        for k, points in enumerate(curve_points(reports, outcome).values()):
            steps, share, low, high = (np.array(v, float) for v in zip(*points))
            ax.errorbar(steps / 1e6, 100 * share, yerr=100 * np.stack([share - low, high - share]),
                        color=colours[i % len(colours)], marker="o", ms=3, lw=1.2, capsize=2,
                        label=label if k == 0 else None)
    if goal is not None:
        ax.axhline(100 * goal, color="0.3", ls="--", lw=1, label=f"{100 * goal:g} %")
    ax.set_xlabel("simulated control steps, millions")
    ax.set_ylabel(f"held-out {outcome.replace('_', ' ')} share, %")
    ax.set_ylim(bottom=0)
    ax.set_title(title or " vs ".join(groups), pad=14)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    _save(fig, path)


def slice_report(data: dict) -> tuple:
    """(report, label) of a held-out JSON: evaluate.py's report itself, or the first (the
    training physics') report of a results.py file."""
    if "reports" in data:
        label, report = next(iter(data["reports"].items()))
        return report, label
    if "policies" in data and "slices" in data:
        return data, f"{data['physics']['substeps']} substeps"
    raise ValueError("neither an evaluate.py nor a results.py report (no 'policies' with "
                     "'slices', no 'reports'): write it with --json")


def slices_png(data: dict, path, outcome: str = "target_wall", title: str | None = None):
    """The share of held-out flights ending at `outcome` per slice (cannon side, cannon height,
    launch speed, shape, flight index), one panel per slice family and one series per policy,
    with the 95 % Wilson intervals as error bars. data: an evaluate.py or results.py JSON."""
    report, label = slice_report(data)
    plt = _pyplot()
    families = list(report["slices"])
    names = list(report["policies"])
    fig, axes = plt.subplots(1, len(families), figsize=(3.2 * len(families), 4.2), sharey=True,
                             squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    width = 0.8 / len(names)
    for ax, family in zip(axes[0], families):
        labels = report["slices"][family]
        x = np.arange(len(labels))
        for k, name in enumerate(names):
            rows = report["policies"][name]["slices"][family]
            share = np.array([np.nan if r["outcomes"][outcome] is None else 100 * r["outcomes"][outcome]
                              for r in rows])
            lo = np.array([100 * r["intervals"][outcome][0] for r in rows])
            hi = np.array([100 * r["intervals"][outcome][1] for r in rows])
            has = np.isfinite(share)
            err = np.stack([share - lo, hi - share])[:, has]
            ax.errorbar(x[has] + (k - (len(names) - 1) / 2) * width, share[has], yerr=err,
                        fmt="o", ms=4, capsize=2, color=colours[k % len(colours)],
                        label=name)
        ax.set_xticks(x)
        ax.set_xticklabels(labels, rotation=30, ha="right", fontsize=8)
        ax.set_title(family.replace("_", " "), fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].set_ylabel(f"{outcome.replace('_', ' ')} share of held-out flights, %")
    axes[0, -1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    fig.suptitle(title or f"held out, {label}: 95 % Wilson intervals", fontsize=10)
    _save(fig, path)


# ------------------------------------------------------------------ beside the paper's figures

# The paper's Figures 5-8, as its text describes them (its plots are of the maximum score per
# generation; the levels are what its text says the average levelled off at).
PAPER_FIGURES = (
    ("Figure 5: contact priority", "contact",
     "paper: the maximum rises; the average levels off at about 250,000"),
    ("Figure 6: safe wall priority", "safe_wall",
     "paper: the average levels off at about 35,000"),
    ("Figure 7: goal box priority", "goal_box", "paper: no level given"),
    ("Figure 8: a single scoring function", None,
     "paper: levels out at about 7,000 (300 generations)"),
)


def paper_figures_png(groups: dict, path, title: str | None = None):
    """paper_figures(groups, title), written to `path`."""
    _save(paper_figures(groups, title), path)


def paper_figures(groups: dict, title: str | None = None):
    """The figure of four panels beside the paper's Figures 5-8: the best (solid) and mean
    (dashed) episode score per generation of each group's runs ({label: [run_dir, ...]}, a
    colour per label), under the table active then. A milestone run's generations under each
    of the three milestones go to Figures 5-7, a single-table run's to Figure 8; each panel
    quotes what the paper's text says of its figure."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5), dpi=100)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    drawn = np.zeros(len(PAPER_FIGURES), bool)
    for k, (label, runs) in enumerate(groups.items()):
        colour = colours[k % len(colours)]
        for run in runs:
            c = load_curves(run)
            single = len(set(c["milestone"])) == 1
            for i, (_, milestone, _) in enumerate(PAPER_FIGURES):
                if (milestone is None) != single:
                    continue
                rows = np.ones(len(c["generation"]), bool) if single else c["milestone"] == milestone
                if not rows.any():
                    continue
                ax = axes.flat[i]
                name = f"{label}: {pathlib.Path(run).name}"
                ax.plot(c["generation"][rows], c["best"][rows], color=colour, lw=1.1,
                        label=f"{name} best")
                ax.plot(c["generation"][rows], c["mean"][rows], color=colour, lw=0.9, ls="--",
                        label=f"{name} mean")
                drawn[i] = True
    for i, (ax, (name, milestone, paper)) in enumerate(zip(axes.flat, PAPER_FIGURES)):
        table = milestone or "one table"
        ax.set_title(f"{name}\n({paper})", fontsize=9)
        ax.set_xlabel("generation")
        ax.set_ylabel(f"episode score, {table.replace('_', ' ')}")
        ax.grid(alpha=0.3)
        if drawn[i]:
            ax.legend(fontsize=7, loc="best")
        else:
            ax.text(0.5, 0.5, "no run of this kind given", ha="center", va="center",
                    transform=ax.transAxes, fontsize=9, color="#888888")
    if title:
        fig.suptitle(title)
    return fig
