#!/usr/bin/env python3
"""Evaluate a champion against random weights and a still arm on held-out flights.

    python scripts/evaluate.py --checkpoint runs/x                   # ~5,000 flights each
    python scripts/evaluate.py --checkpoint runs/x --substeps 8 --json eval.json   # finer physics
    python scripts/evaluate.py --checkpoint runs/x --episode-steps paper   # 60 s episodes
    python scripts/evaluate.py --checkpoint docs/champion-defend --physics today  # an old champion, today's physics
    python scripts/evaluate.py --flights 200 --markdown eval.md      # the baselines alone
    python scripts/evaluate.py --checkpoint runs/x --against docs/champion   # two champions, paired

Every policy flies the same flights: whole held-out episodes (never training's keys), as long
as the champion's training episodes, half with the cannon on each side, enough of them that
about --flights flights per agent complete; every flight that ends within its episode counts.
Prints per policy the share of flights ending at each outcome with the target wall's 95 %
interval, arm contacts and mean score per flight under every score table; the target-wall
share per slice (cannon side, cannon height, launch speed, shape, flight index); and which
policies differ significantly on the same flights (McNemar's mid-p test, Holm-adjusted over
the pairs tested).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from shaper.usage import script, settings_checked  # noqa: E402


def parse_args(argv=None):
    from shaper import evaluate
    d = evaluate.EvalConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", help="run directory, champion.json or a checkpoint .json "
                   "(default: none, the baselines alone)")
    p.add_argument("--against", nargs="+", default=(), metavar="CHECKPOINT",
                   help="other champions flown on the same flights in the same batch, each "
                        "named by its path and tested against --checkpoint flight by flight "
                        "(they must share its network, scene and rules)")
    p.add_argument("--genome", choices=("best", "mean"), default="best",
                   help="the checkpoint's best agent, or an evolution strategy's distribution mean")
    evaluate.add_flags(p, "the checkpoint's")
    p.add_argument("--physics", choices=("own", "today"), default="own",
                   help="own: the checkpoint's physics; today: the step, solver and servo "
                        "settings of today's default physics in place of its own (a champion "
                        "trained before 2026-12-21 on the scene as it is now)")
    p.add_argument("--substeps", type=int, help="physics steps per control step "
                   "(default: the checkpoint's, or today's with --physics today)")
    p.add_argument("--backend", choices=evaluate.BACKENDS, default=d.backend)
    p.add_argument("--episodes-per-run", type=int, default=d.episodes_per_run,
                   help="episodes per backend call (bounds the per-step trace's memory)")
    p.add_argument("--json", help="also write the report to this file")
    p.add_argument("--markdown", help="also write the report as markdown tables to this file")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p.parse_args(argv)


def against(args, config, log):
    """--checkpoint's champion ("champion") and every --against one (named by its path) on the
    same held-out flights, under --checkpoint's physics and episode length."""
    import dataclasses
    from shaper import checkpoints, results, settings
    if args.checkpoint is None:
        raise settings.UsageError("--against needs --checkpoint: the champion it is tested against")
    names = ["champion", *map(str, args.against)]
    if len(set(names)) < len(names):
        raise settings.UsageError(f"--against {' '.join(map(str, args.against))}: give each "
                                  "checkpoint once, none named 'champion'")
    champions = {n: checkpoints.load_champion(p, args.genome)
                 for n, p in zip(names, [args.checkpoint, *args.against])}
    results.check_one_batch(champions, today=args.physics == "today", substeps=args.substeps)
    steps = champions["champion"].config.episode_steps
    config = dataclasses.replace(config, episode_steps=config.steps(steps))
    result = results.evaluate_runs(champions, config, args.substeps, log=log,
                                  today=args.physics == "today")
    return dataclasses.replace(result, checkpoint=str(args.checkpoint))


@script("evaluate.py")
def main(argv=None) -> int:
    args = parse_args(argv)
    from shaper.cache import enable_compilation_cache
    enable_compilation_cache()
    from shaper import evaluate, report
    with settings_checked():
        config = evaluate.EvalConfig(
            flights=args.flights, seed=args.seed, episode_steps=args.episode_steps,
            random_genomes=args.random_genomes, episodes_per_run=args.episodes_per_run,
            backend=args.backend, threads=args.threads)
        if args.substeps is not None and args.substeps < 1:
            raise ValueError(f"--substeps={args.substeps}: must be >= 1")
        log = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
        t0 = time.perf_counter()
        if args.against:
            result = against(args, config, log)
        else:
            result = evaluate.evaluate_checkpoint(args.checkpoint, config, args.substeps,
                                                  log=log, genome=args.genome,
                                                  today=args.physics == "today")
    out = report.to_json(result)
    if args.against:   # the policies named by their checkpoints (plot.py --curve reads them)
        out["against"] = [str(path) for path in args.against]
    out["wall_seconds"] = round(time.perf_counter() - t0, 1)
    print(report.format_table(out))
    print()
    print(report.format_slices(out))
    print(report.format_comparisons(out))
    print(report.format_comparisons(out, "goal_box_comparisons"))
    for gap in report.missing_coverage(out):
        print(f"note: {gap}: give more --flights")
    for name, text in ((args.json, lambda: json.dumps(out, indent=1)),
                       (args.markdown, lambda: report.markdown(out))):
        if name:
            path = pathlib.Path(name)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text() + "\n")
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
