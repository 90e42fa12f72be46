"""Results over many runs: every champion of a sweep on the same held-out flights, at the
training physics and at a finer step, summarised per group of seeds (each run's shares and
their intervals, slices and paired tests are shaper.report's report of the batch).

A run's group is its name without its seed ('curriculum=single-seed=3' -> 'curriculum=single');
a run outside a sweep is its own group.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import re

import numpy as np

from shaper import checkpoints
from shaper import evaluate as evaluate_lib
from shaper import metrics, settings, sweeps
from shaper import report as report_lib
from shaper import scene as scene_lib
from shaper import stats

# The outcome shares a results table shows, and what they sum.
SHARES = {"target": ("target_wall",), "safe": ("safe_wall",), "neutral": ("neutral_wall",),
          "goal": ("goal_box",), "cannon": ("cannon",), "timeout": ("timeout",)}


def run_dirs(paths) -> dict:
    """{run name: directory} of the given sweep or run directories, in order."""
    out = {}
    for path in map(pathlib.Path, paths):
        names = sweeps.read_sweep(path)
        if names:
            for n in names:
                out[n if len(paths) == 1 else f"{path.name}/{n}"] = path / n
        elif (path / "config.json").exists():
            out[path.name] = path
        else:
            raise settings.UsageError(f"{str(path)!r} is neither a run nor a sweep directory "
                                     "(no config.json or sweep.json)")
    return out


def group_of(name: str) -> str:
    """The run's name without its seed."""
    group = re.sub(r"(^|-)seed=\d+$", "", name.split("/")[-1])
    prefix = name.rsplit("/", 1)[0] + "/" if "/" in name else ""
    return prefix + (group or "seeds")


CHAMPION_FILES = {"champion": "champion.json", "latest": "checkpoints/latest.json"}


def load_champions(runs: dict, which: str = "champion") -> dict:
    """{run name: Champion}: each run's champion, or with which="latest" the best agent of its
    latest checkpoint (a run cut short). Refuses runs without one and runs that cannot fly in
    one batch."""
    if which not in CHAMPION_FILES:
        raise settings.UsageError(f"agents from {which!r}: must be one of {sorted(CHAMPION_FILES)}")
    files = {n: pathlib.Path(d) / CHAMPION_FILES[which] for n, d in runs.items()}
    missing = [n for n, f in files.items() if not f.exists()]
    if missing:
        hint = " (unfinished? --agents latest takes their latest checkpoints)" if which == "champion" else ""
        raise settings.UsageError(f"runs without {CHAMPION_FILES[which]}{hint}: {missing}")
    champions = {name: checkpoints.load_champion(f) for name, f in files.items()}
    check_one_batch(champions, "runs")
    return champions


def check_one_batch(champions: dict, what: str = "champions", today: bool = False,
                    substeps: int | None = None) -> None:
    """UsageError unless the champions ({name: Champion}) share the settings that fix the
    model, the rules and the network (settings.MODEL_SETTINGS): else they cannot fly in one
    batch. The physics settings that evaluate.flown_physics replaces may differ, as every
    champion flies the replacement: with `today` today's step, solver and servo, with
    `substeps` (not None) that step."""
    replaced = {f"physics.{f}" for f in scene_lib.PHYSICS_BEFORE} if today else set()
    if substeps is not None:
        replaced.add("physics.substeps")
    differ = settings.first_difference([c.config for c in champions.values()],
                                       [n for n in settings.MODEL_SETTINGS if n not in replaced])
    if differ:
        name, a, b = differ
        raise settings.UsageError(f"the {what} differ in {name} ({a!r} and {b!r}): evaluate them apart")


def evaluate_runs(champions: dict, config: evaluate_lib.EvalConfig, substeps: int | None = None,
                  log=None, today: bool = False) -> evaluate_lib.Evaluation:
    """Every champion ({run name: Champion}, from load_champions), the random genomes and a
    still arm on the same held-out episodes, in one batch; `substeps` and `today` change the
    physics (evaluate.flown_physics), config.episode_steps the episodes' length (None: the
    runs' training length, which they must then share). Returns the Evaluation, with a policy
    per run name."""
    configs = [c.config for c in champions.values()]
    first = configs[0]
    if config.episode_steps is None:
        differ = settings.first_difference(configs, ("episode_steps",))
        if differ:
            raise settings.UsageError(f"the runs trained on episodes of {differ[1]!r} and "
                                     f"{differ[2]!r} steps: give the held-out length "
                                     "(--episode-steps)")
    config = dataclasses.replace(config, episode_steps=config.steps(first.episode_steps))
    physics = evaluate_lib.flown_physics(first.physics, substeps, today)
    return evaluate_lib.evaluate(config, physics=physics, rules_config=first.rules,
                                 policy_config=first.policy_config(), log=log,
                                 champions={n: c.genome for n, c in champions.items()})


def shares(policy: dict) -> dict:
    """A policy's outcome shares grouped as in SHARES (NaN if it completed no flight)."""
    if not policy["flights"]:
        return {k: math.nan for k in SHARES}
    return {k: sum(policy["outcomes"][e] for e in ends) for k, ends in SHARES.items()}


def share_intervals(policy: dict) -> dict:
    """95 % Wilson intervals of a policy's shares grouped as in SHARES ([0, 1] if it completed
    no flight); a group's count is the sum of its outcomes' counts."""
    n = policy["flights"]
    return {k: stats.wilson_interval(int(round(v * n)) if n else 0, n)
            for k, v in shares(policy).items()}


def training_seconds(run_dir) -> float:
    """Wall-clock seconds of a run's generations (in a sweep: of the batch it was stepped in)."""
    rows = metrics.read_metrics(pathlib.Path(run_dir) / "metrics.csv")
    return float(sum(float(r["wall_seconds"]) for r in rows))


def summarise(runs: dict, reports: dict) -> dict:
    """{group: {physics label: {share: [values over seeds]}}} plus the baselines per physics.

    reports: {physics label (e.g. '2 substeps'): evaluate_runs report}."""
    out = {}
    for label, report in reports.items():
        for name in runs:
            group = out.setdefault(group_of(name), {}).setdefault(label, {})
            for k, v in shares(report["policies"][name]).items():
                group.setdefault(k, []).append(v)
        for base in evaluate_lib.BASELINES:
            if base in report["policies"]:
                out.setdefault(f"({base})", {})[label] = {k: [v] for k, v in
                                                           shares(report["policies"][base]).items()}
    return out


def largest_shifts(summary: dict, reports: dict) -> dict:
    """How far the finer physics moved the shares: the largest change, in share points, of a
    group's mean and of a single run (grouped shares, SHARES), and of any outcome of any
    policy, baselines included (with both values and their 95 % intervals). Needs exactly
    two physics: reports {coarse label: report, fine label: report}."""
    coarse, fine = list(reports)
    # NaN (a policy without completed flights) is no change to report.
    largest = lambda changes: max((c for c in changes if np.isfinite(c[0])),
                                  default=(math.nan, None, None))
    group = largest((abs(np.mean(by[coarse][k]) - np.mean(by[fine][k])), g, k)
                    for g, by in summary.items() for k in SHARES)
    a, b = reports[coarse]["policies"], reports[fine]["policies"]
    single = largest((abs(shares(a[n])[k] - shares(b[n])[k]), n, k) for n in a for k in SHARES)
    change, policy, outcome = largest((abs(a[n]["outcomes"][e] - b[n]["outcomes"][e]), n, e)
                                      for n in a for e in evaluate_lib.ENDS
                                      if a[n]["flights"] and b[n]["flights"])
    return {"group_mean": {"points": 100 * group[0], "group": group[1], "share": group[2]},
            "single_run": {"points": 100 * single[0], "run": single[1], "share": single[2]},
            "any_outcome": {"points": 100 * change, "policy": policy, "outcome": outcome,
                            "coarse": a[policy]["outcomes"][outcome] if policy else None,
                            "fine": b[policy]["outcomes"][outcome] if policy else None,
                            "coarse_interval": a[policy]["intervals"][outcome] if policy else None,
                            "fine_interval": b[policy]["intervals"][outcome] if policy else None}}


def markdown(summary: dict, runs: dict | None = None, reports: dict | None = None) -> str:
    """Tables: per group, mean over seeds [min-max] of every share at each physics; then, with
    `runs` and `reports`, one row per run: its completed flights and each share [95 % interval]."""
    labels = list(next(iter(summary.values())))
    head = "| group | seeds | physics | " + " | ".join(SHARES) + " |"
    rule = "| --- | ---: | --- |" + " ---: |" * len(SHARES)
    lines = [head, rule]
    cell = lambda v: (f"{100 * np.mean(v):.1f} %" if len(v) == 1 else
                      f"{100 * np.mean(v):.1f} % [{100 * np.min(v):.1f}-{100 * np.max(v):.1f}]")
    for group, by_label in summary.items():
        for label in labels:
            values = by_label[label]
            n = len(next(iter(values.values())))
            lines.append(f"| {group} | {n} | {label} | " + " | ".join(cell(values[k]) for k in SHARES) + " |")
    if runs and reports:
        lines += ["", "| run | physics | flights | " + " | ".join(SHARES) + " | training s |",
                  "| --- | --- | ---: |" + " ---: |" * (len(SHARES) + 1)]
        for name, d in runs.items():
            for label, report in reports.items():
                p = report["policies"][name]
                s, ci = shares(p), share_intervals(p)
                lines.append(f"| {name} | {label} | {p['flights']} | "
                             + " | ".join(f"{100 * s[k]:.1f} % [{100 * ci[k][0]:.1f}-{100 * ci[k][1]:.1f}]"
                                          for k in SHARES)
                             + f" | {training_seconds(d):.0f} |")
    return "\n".join(lines)


# Validation flights: neither training's keys nor the held-out reports' (seed 0).
VALIDATION_SEED = 1


def episode_score(policy: dict, table: str) -> float:
    """A policy's mean score per episode under `table` (report.policy_stats), what training's
    fitness averages."""
    return policy["per_episode"]["score"][table][0]


def choice_line(record: dict) -> str:
    """choose_champion's record as one sentence: both genomes' episode scores and where their
    validation flights ended (the target wall, the goal box, the cannon and the safe wall apart),
    and which became the champion."""
    def said(genome):
        if not record["flights"][genome]:
            return f"{genome} {record['episode_score'][genome]:.0f} (no flight completed)"
        o = record["outcomes"][genome]
        ends = ", ".join(f"{o[k]:.1%} {k.replace('_', ' ')}"
                         for k in ("target_wall", "goal_box", "cannon", "safe_wall"))
        return f"{genome} {record['episode_score'][genome]:.0f} ({ends})"
    return (f"champion chosen on validation flights (seed {record['seed']}, "
            f"{record['flights_aimed']} aimed at; '{record['table']}' points an episode): "
            f"{said('best')}, {said('mean')}: the {record['chosen']}")


def choose_champion(run_dir, backend: str = "cpu", log=None) -> dict | None:
    """The champion of a finished run whose config asks for validation flights
    (validation_flights) and whose strategy keeps a distribution mean: its champion file's
    genome (the last generation's best agent) and that generation's mean fly the same
    validation flights (seed VALIDATION_SEED), and the one with the higher mean episode score
    under the champion's table is written as champion.{npz,json}, which records the choice and
    both results. Returns that record, or None where there is nothing to choose: no champion
    yet, none asked, the GA, or a champion chosen already (here or by scripts/champion.py)."""
    run_dir = pathlib.Path(run_dir)
    if not (run_dir / "champion.json").exists():
        return None
    meta = checkpoints.read_checkpoint(run_dir / "champion.json")[1]
    best = checkpoints.load_champion(run_dir)
    flights = best.config.validation_flights
    if not flights or "chosen" in meta or not best.config.strategy.keeps_mean:
        return None
    mean = checkpoints.load_champion(run_dir, "mean")
    if mean.generation != best.generation:
        raise settings.UsageError(
            f"{str(run_dir)!r}: its champion is of generation {best.generation} but its latest "
            f"checkpoint of {mean.generation}: resume the run to its end first")
    config = evaluate_lib.closing_config(flights, backend, seed=VALIDATION_SEED)
    result = evaluate_runs({"best": best, "mean": mean}, config, log=log)
    flown = {g: report_lib.policy_stats(result, g) for g in checkpoints.GENOMES}
    scores = {g: episode_score(p, best.table) for g, p in flown.items()}
    chosen = "mean" if scores["mean"] > scores["best"] else "best"
    record = {"chosen": chosen, "flights_aimed": flights, "seed": VALIDATION_SEED,
              "table": best.table, "episode_score": scores,
              "flights": {g: p["flights"] for g, p in flown.items()},
              "outcomes": {g: p["outcomes"] for g, p in flown.items()}}
    extra = {"score": best.score} if chosen == "best" else {}
    checkpoints.save_genome(run_dir / "champion", best.config,
                            (mean if chosen == "mean" else best).genome, **extra,
                            generation=best.generation, table=best.table,
                            engine=meta.get("engine"), chosen=chosen, validation=record)
    return record
