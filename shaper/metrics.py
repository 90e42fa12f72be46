"""A run's metrics.csv: one row per generation, written row by row and read back without the
rows a kill tore."""

from __future__ import annotations

import csv
import io
import math
import os
import pathlib

import numpy as np

from shaper import rules
from shaper.files import atomic_write


def start_metrics(path: pathlib.Path, names):
    """A new metrics.csv at `path`: its header of column `names` alone."""
    buf = io.StringIO()
    csv.DictWriter(buf, fieldnames=names).writeheader()
    atomic_write(pathlib.Path(path), buf.getvalue().encode())


def append_metrics(path: pathlib.Path, names, row: dict):
    """Append `row` to metrics.csv at `path` and flush it to disk (a kill leaves at most one
    torn row, which read_metrics leaves out)."""
    with open(path, "a", newline="") as f:
        csv.DictWriter(f, fieldnames=names).writerow(row)
        f.flush()
        os.fsync(f.fileno())


def metric_names(trainer) -> list:
    rates = list(trainer.strategy.rates(trainer.init().strategy))
    return (["generation", "milestone", "best", "mean", "median", *rates,
             *[f"n_{e}" for e in rules.EVENTS], "switched", "wall_seconds",
             "steps_per_second", "physics_steps_per_second"])


def metric_row(trainer, state_before, state, stats, seconds,
               steps: int | None = None) -> dict:
    """One metrics.csv row. `steps`: control steps simulated in `seconds` (default this run's
    generation; in a sweep, every run's generation, as they were stepped together)."""
    fitness = np.asarray(stats["fitness"])
    finite = np.asarray(stats["finite"])
    ok = fitness[finite] if finite.any() else np.array([np.nan])
    counts = np.asarray(stats["counts"])
    steps = trainer.steps_per_generation if steps is None else steps
    row = {"generation": int(state.generation), 
           "milestone": trainer.table_names[int(state_before.curriculum.milestone)],
           "best": float(ok.max()), "mean": float(ok.mean()), "median": float(np.median(ok))}
    row.update({k: float(v) for k, v in trainer.strategy.rates(state.strategy).items()})
    row.update({f"n_{e}": int(c) for e, c in zip(rules.EVENTS, counts)})
    row.update({"switched": int(bool(stats["switched"])), "wall_seconds": round(seconds, 4),
                "steps_per_second": round(steps / seconds, 1),
                "physics_steps_per_second": round(steps * trainer.scene.physics.substeps / seconds, 1)})
    return row


def outcome_share(row: dict, outcome: str = "target_wall") -> float:
    """The share of a metrics row's completed flights (its n_<outcome> counts over every
    agent of the generation) that ended in `outcome`; NaN if none completed."""
    done = sum(int(row[f"n_{o}"]) for o in rules.OUTCOMES)
    return int(row[f"n_{outcome}"]) / done if done else math.nan


def read_metrics(path, damaged: list | None = None) -> list:
    """metrics.csv's rows ({column: text}) that parse completely: a line ended, every column
    filled, no NUL. A row torn by a kill or a full disk (its line cut short: `1`, the start of
    `10,...`; a tail of NULs a crash left) is left out, and appended to `damaged` (a list) if
    given: a resume drops it and redoes its generation."""
    path = pathlib.Path(path)
    if not path.exists():
        return []
    text = path.read_bytes().decode("utf-8", errors="replace")
    lines = text.splitlines(keepends=True)
    if not lines:
        return []
    header, body = lines[0], lines[1:]
    names = next(csv.reader([header.strip("\r\n").replace("\0", "")]), [])
    rows = []
    for line in body:
        cells = None
        if line.endswith("\n") and "\0" not in line and "\ufffd" not in line:
            cells = next(csv.reader([line.rstrip("\r\n")]), [])
        if cells is not None and len(cells) == len(names) and all(c != "" for c in cells):
            rows.append(dict(zip(names, cells)))
        elif line.strip("\r\n") and damaged is not None:
            damaged.append(line)
    return rows
