"""Plots of runs: score curves with milestone windows (the paper's Figures 5-8)."""

from __future__ import annotations

import pathlib

import numpy as np

MILESTONE_COLOURS = {"contact": "#fde9c9", "safe_wall": "#d9ecf7", "goal_box": "#dff3dc",
                     "all": "#eeeeee"}


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def load_curves(run_dir) -> dict:
    """Columns of a run's metrics.csv as arrays: generation, best, mean, milestone (strings)."""
    from shaper.run import read_metrics
    rows = read_metrics(pathlib.Path(run_dir) / "metrics.csv")
    out = {k: np.array([float(r[k]) for r in rows]) for k in ("generation", "best", "mean")}
    out["milestone"] = np.array([r["milestone"] for r in rows])
    return out


def shade_milestones(ax, generation, milestone):
    """Shade each milestone's window of generations and label it."""
    if len(generation) == 0:
        return
    start = 0
    for i in range(1, len(milestone) + 1):
        if i == len(milestone) or milestone[i] != milestone[start]:
            lo, hi = generation[start] - 0.5, generation[i - 1] + 0.5
            ax.axvspan(lo, hi, color=MILESTONE_COLOURS.get(milestone[start], "#eeeeee"), zorder=0)
            ax.text((lo + hi) / 2, 1.0, milestone[start].replace("_", " "), ha="center", va="bottom",
                    transform=ax.get_xaxis_transform(), fontsize=8)
            start = i


def scores_png(run_dir, path, title: str | None = None):
    """Best and mean score per generation of one run, milestone windows shaded."""
    plt = _pyplot()
    c = load_curves(run_dir)
    fig, ax = plt.subplots(figsize=(8, 4), dpi=100)
    shade_milestones(ax, c["generation"], c["milestone"])
    ax.plot(c["generation"], c["best"], label="best", color="#c0392b", lw=1.2)
    ax.plot(c["generation"], c["mean"], label="mean", color="#2c3e50", lw=1.2)
    ax.set_xlabel("generation")
    ax.set_ylabel("episode score (active table)")
    ax.set_title(title or pathlib.Path(run_dir).name, pad=14)
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = pathlib.Path(path).with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
