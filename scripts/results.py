#!/usr/bin/env python3
"""Held-out results of many runs: every champion at the training physics and a finer step.

    python scripts/results.py runs/fig8 --json results/fig8.json     # a sweep (sweep.json)
    python scripts/results.py runs/a runs/b --fine-substeps 8        # runs, or several sweeps

All champions, 8 random genomes and a still arm fly the same held-out flights in one batch:
whole episodes as long as the runs' training episodes (or --episode-steps), half with the
cannon on each side, enough that about --flights flights per agent complete; once with the
physics they trained under and once with `--fine-substeps` physics steps per control step
(default: 4x the training's). Prints markdown tables: per group of seeds, the mean and
[min-max] share of flights ending at the target wall, a safe wall, a neutral wall, the goal
box or cannon, or timing out; one row per run with its training wall-clock seconds; the
largest change of any share at the finer step; and which policies (each champion, each
baseline) differ significantly in their target-wall share on the same flights (McNemar's
mid-p test; significant where Holm's adjustment over all the pairs tested keeps p under 5 %). --markdown adds every policy's shares with 95 % intervals
and a table per slice (cannon side, height, launch speed, shape, flight index).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from shaper.usage import script  # noqa: E402


def parse_args(argv=None):
    from shaper import evaluate
    from shaper.results import CHAMPION_FILES
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("dirs", nargs="+", help="sweep or run directories")
    evaluate.add_flags(p, "the runs'")
    p.add_argument("--fine-substeps", type=int,
                   help="physics steps per control step of the re-check (default: 4x training's; "
                        "0: no re-check)")
    p.add_argument("--agents", choices=sorted(CHAMPION_FILES), default="champion",
                   help="each run's champion, or the best agent of its latest checkpoint (runs "
                        "cut short)")
    p.add_argument("--json", help="also write every report to this file")
    p.add_argument("--markdown", help="also write the tables, every policy's intervals, slices "
                   "and paired tests to this markdown file")
    p.add_argument("--quiet", action="store_true")
    return p.parse_args(argv)


@script("results.py")
def main(argv=None) -> int:
    args = parse_args(argv)
    from shaper.cache import enable_compilation_cache
    enable_compilation_cache()
    from shaper import evaluate, report, results
    from shaper.settings import UsageError
    log = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    try:
        config = evaluate.EvalConfig(flights=args.flights, seed=args.seed, threads=args.threads,
                                     random_genomes=args.random_genomes,
                                     episode_steps=args.episode_steps)
        runs = results.run_dirs(args.dirs)
        champions = results.load_champions(runs, args.agents)
        trained = next(iter(champions.values())).config.physics.substeps
        fine = 4 * trained if args.fine_substeps is None else args.fine_substeps
        if fine < 0:
            raise UsageError(f"--fine-substeps={fine}: must be >= 1, or 0 for no re-check")
        reports = {}
        for substeps in [trained] + ([fine] if fine else []):
            t0 = time.perf_counter()
            label = f"{substeps} substeps"
            if log:
                log(f"{len(runs)} champions at {label}")
            reports[label] = report.to_json(results.evaluate_runs(champions, config, substeps, log=log))
            reports[label]["wall_seconds"] = round(time.perf_counter() - t0, 1)
    except (UsageError, ValueError) as e:
        print(f"results.py: error: {e}", file=sys.stderr)
        return 2
    summary = results.summarise(runs, reports)
    tables = results.markdown(summary, runs, reports)
    print(tables)
    shifts = results.largest_shifts(summary, reports) if len(reports) == 2 else None
    notes, shift_note = [], []
    if shifts and shifts["any_outcome"]["policy"]:
        g, r, o = shifts["group_mean"], shifts["single_run"], shifts["any_outcome"]
        shift_note.append(
            f"largest change from {' to '.join(reports)}: {g['points']:.1f} points in a group's "
            f"mean ({g['group']}, {g['share']}), {r['points']:.1f} in a single run ({r['run']}, "
            f"{r['share']}); of any outcome of any policy {o['points']:.1f} points ({o['policy']}, "
            f"{o['outcome']}: {100 * o['coarse']:.1f} % [{interval(o['coarse_interval'])}] to "
            f"{100 * o['fine']:.1f} % [{interval(o['fine_interval'])}])")
        notes += shift_note
    for label, rep in reports.items():
        notes.append("\n".join([f"{label}: " + report.format_comparisons(rep)]
                               + [f"{label}: note: {gap}" for gap in report.missing_coverage(rep)]))
    print("\n" + "\n\n".join(notes))
    if args.json:
        path = pathlib.Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        out = {"runs": {n: str(d) for n, d in runs.items()}, "summary": summary, "reports": reports,
               "largest_shifts": shifts,
               "training_seconds": {n: results.training_seconds(d) for n, d in runs.items()}}
        path.write_text(json.dumps(out, indent=1) + "\n")
        print(f"wrote {path}")
    if args.markdown:
        path = pathlib.Path(args.markdown)
        path.parent.mkdir(parents=True, exist_ok=True)
        sections = [tables] + shift_note + [f"## {label}\n\n{report.markdown(rep)}"
                                           for label, rep in reports.items()]
        path.write_text("\n\n".join(sections) + "\n")
        print(f"wrote {path}")
    return 0


def interval(bounds) -> str:
    return f"{100 * bounds[0]:.1f}-{100 * bounds[1]:.1f} %"


if __name__ == "__main__":
    sys.exit(main())
