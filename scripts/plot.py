#!/usr/bin/env python3
"""Plot SHAPER runs as PNG.

    python scripts/plot.py runs/a --out docs/scores.png          # best and mean per generation,
    python scripts/plot.py runs/a runs/b --out runs.png           # milestones shaded (Figs 5-7)
    python scripts/plot.py --compare curriculum:runs/c0,runs/c1 single:runs/s0,runs/s1 \\
        --out fig8.png                                            # mean and spread over seeds (Fig 8)
    python scripts/plot.py --sweep runs/fig8 --out fig8.png       # the same, grouped by a sweep's runs
    python scripts/plot.py --slices eval.json --out slices.png    # target-wall share per slice
    python scripts/plot.py --curve es:r1.json,r2.json ppo:r3.json --out curves.png
                                                                  # held-out share against steps
    python scripts/plot.py --curve es:r1.json ppo:r3.json --outcome goal_box --out goal.png
    python scripts/plot.py --figures original:runs/o/a,runs/o/b paper:runs/p/a --out figs.png
                                                                  # beside the paper's Figs 5-8

--compare plots --metric per generation: by default "all", the population's mean episode score
under the 'all' table recomputed from the logged event counts, which compares runs trained under
different tables on one scale; "best" and "mean" are the logged scores under the active table.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from shaper.usage import script  # noqa: E402


def parse_args(argv=None):
    from shaper import plots, rules, scoring
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("runs", nargs="*", help="run directories (each holds metrics.csv)")
    p.add_argument("--compare", nargs="+", metavar="LABEL:RUN,RUN",
                   help="groups of runs (e.g. seeds) to compare: mean and spread per group")
    p.add_argument("--sweep", help="a sweep directory: --compare its groups of seeds")
    p.add_argument("--heldout", nargs="+", metavar="REPORT.json",
                   help="results.py reports: held-out target and goal box shares per group, "
                        "both physics steps, seed ranges as error bars")
    p.add_argument("--slices", metavar="REPORT.json",
                   help="an evaluate.py or results.py report (its training physics): the "
                        "target-wall share per slice of the flights, one series per policy, "
                        "95 %% intervals as error bars")
    p.add_argument("--curve", nargs="+", metavar="LABEL:REPORT.json,REPORT.json",
                   help="evaluate.py reports of checkpoints (one each, or one report of "
                        "a run's checkpoints flown --against each other), a colour per label: "
                        "the held-out share of --outcome against the steps each had trained, "
                        "a line per run")
    p.add_argument("--outcome", default="target_wall", choices=rules.OUTCOMES,
                   help="--curve: the outcome whose held-out share is plotted (the target "
                        "wall with a dashed line at 5 %%, the goal box at the 25 %% of issue 37)")
    p.add_argument("--figures", nargs="+", metavar="LABEL:RUN,RUN",
                   help="runs beside the paper's Figures 5-8, a colour per label: a milestone "
                        "run's windows go to Figures 5-7, a single-table run to Figure 8")
    p.add_argument("--metric", default="all",
                   help="--compare: best, mean, a score table (" + ", ".join(scoring.TABLES)
                        + ") or an outcome's share of the training flights ("
                        + ", ".join(plots.SHARE_METRICS) + ")")
    p.add_argument("--band", choices=("minmax", "std"), default="minmax", help="--compare spread")
    p.add_argument("--title")
    p.add_argument("--out", required=True, help="PNG file")
    return p.parse_args(argv)


def parse_groups(specs, flag: str = "--compare") -> dict:
    """['label:run1,run2', ...] -> {label: [run1, run2]}."""
    groups = {}
    for spec in specs:
        label, sep, runs = spec.partition(":")
        runs = [r for r in runs.split(",") if r]
        if not sep or not label or not runs:
            raise ValueError(f"{flag} {spec!r}: write LABEL:RUN[,RUN...]")
        if label in groups:
            raise ValueError(f"{flag}: label {label!r} given twice")
        groups[label] = runs
    return groups


@script("plot.py")
def main(argv=None) -> int:
    args = parse_args(argv)
    from shaper import plots
    try:
        if pathlib.Path(args.out).suffix.lower() != ".png":
            raise ValueError(f"--out {args.out!r}: plots are PNG files")
        if args.slices:
            if args.runs or args.compare or args.sweep or args.heldout:
                raise ValueError("give --slices alone, without runs, --compare, --sweep or --heldout")
            try:
                data = json.loads(pathlib.Path(args.slices).read_text())
            except (OSError, ValueError) as e:
                raise ValueError(f"--slices {args.slices!r}: not a readable report ({e})") from None
            try:
                plots.slices_png(data, args.out, title=args.title)
            except ValueError as e:
                raise ValueError(f"--slices {args.slices!r}: {e}") from None
            print(f"wrote {args.out}")
            return 0
        if args.curve:
            if args.runs or args.compare or args.sweep or args.heldout or args.figures:
                raise ValueError("give --curve alone, without runs, --compare, --sweep, "
                                 "--heldout or --figures")
            groups = {}
            for label, files in parse_groups(args.curve, "--curve").items():
                groups[label] = []
                for f in files:
                    try:
                        groups[label].append(json.loads(pathlib.Path(f).read_text()))
                    except (OSError, ValueError) as e:
                        raise ValueError(f"--curve {f!r}: not a readable evaluate.py report "
                                         f"({e})") from None
            plots.steps_curve_png(groups, args.out, outcome=args.outcome, title=args.title)
            print(f"wrote {args.out}")
            return 0
        if args.figures:
            if args.runs or args.compare or args.sweep or args.heldout:
                raise ValueError("give --figures alone, without runs, --compare, --sweep or --heldout")
            groups = parse_groups(args.figures, "--figures")
            for run in (r for runs in groups.values() for r in runs):
                if not (pathlib.Path(run) / "metrics.csv").exists():
                    raise ValueError(f"{run!r} is not a run directory: it has no metrics.csv")
            plots.paper_figures_png(groups, args.out, title=args.title)
            print(f"wrote {args.out}")
            return 0
        if args.heldout:
            if args.runs or args.compare or args.sweep:
                raise ValueError("give --heldout alone, without runs, --compare or --sweep")
            reports = {}
            for f in args.heldout:
                try:
                    data = json.loads(pathlib.Path(f).read_text())
                except (OSError, ValueError) as e:
                    raise ValueError(f"--heldout {f!r}: not a readable results.py report ({e})") from None
                if "summary" not in data:
                    raise ValueError(f"--heldout {f!r}: no 'summary': write it with results.py --json")
                reports[pathlib.Path(f).stem] = data
            plots.heldout_png(reports, args.out, title=args.title)
            print(f"wrote {args.out}")
            return 0
        if args.sweep:
            if args.runs or args.compare:
                raise ValueError("give --sweep alone, without run directories or --compare")
            from shaper import results
            groups = {}
            for name, d in results.run_dirs([args.sweep]).items():
                groups.setdefault(results.group_of(name), []).append(str(d))
            args.compare = [f"{g}:{','.join(r)}" for g, r in groups.items()]
        if bool(args.runs) == bool(args.compare):
            raise ValueError("give run directories, or --compare groups (not both)")
        groups = parse_groups(args.compare) if args.compare else {"": args.runs}
        for run in (r for runs in groups.values() for r in runs):
            if not (pathlib.Path(run) / "metrics.csv").exists():
                raise ValueError(f"{run!r} is not a run directory: it has no metrics.csv")
        if args.compare:
            plots.compare_png(groups, args.out, metric=args.metric, band=args.band,
                              title=args.title)
        else:
            plots.runs_png(args.runs, args.out, titles=None if args.title is None else
                           [args.title] * len(args.runs))
    except ValueError as e:   # UsageError is one
        print(f"plot.py: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
