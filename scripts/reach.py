#!/usr/bin/env python3
"""Which ends of a flight the arm can reach at all: many scripted open-loop motions on the
same held-out first flights (shaper/reach.py).

    python scripts/reach.py                                  # 1,000 flights x 256 motions
    python scripts/reach.py --substeps 8 --json reach-8.json # 4x finer physics

Every motion (joint rates in --segments pieces of --segment-seconds, timed from the launch,
in the cannon's frame; the first is the still arm) flies every flight from the arm's rest
pose. Prints per outcome (goal box, cannon, either, target wall) the share of flights where
some motion gets it, the best single motion's share and the still arm's, each with its 95 %
interval, how the reachable share grows with the number of motions, and what a selector that
picks a motion from the launch alone gets (cross-validated over the flights). The scene and rules
are the preset's (default: defend, the evolved champion's). Bad settings print one line
naming the value and exit 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from shaper.usage import script  # noqa: E402


def parse_args(argv=None):
    from shaper import reach, settings
    d = reach.ReachConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--preset", choices=tuple(settings.PRESETS), default="defend",
                   help="whose scene and rules (physics step, shapes, flight ends)")
    p.add_argument("--substeps", type=int, help="physics steps per control step (default: the preset's)")
    for field in dataclasses.fields(d):
        flag = "--" + field.name.replace("_", "-")
        kind = float if isinstance(field.default, float) else int
        p.add_argument(flag, type=kind, default=field.default,
                       help={"threads": "cpu backend threads (default: all cores)"}.get(field.name))
    p.add_argument("--json", help="write the report here")
    p.add_argument("--npz", help="also write every motion's end of every flight, the motions "
                   "and the launches' features here")
    return p.parse_args(argv)


@script("reach.py")
def main(argv=None):
    args = parse_args(argv)
    from shaper import reach, settings
    try:
        config = reach.ReachConfig(**{f.name: getattr(args, f.name)
                                      for f in dataclasses.fields(reach.ReachConfig)})
        given = {} if args.substeps is None else {"substeps": args.substeps}
        run = settings.RunConfig.of(**{**settings.PRESETS[args.preset], **given})
        for flag in ("json", "npz"):
            if getattr(args, flag) and pathlib.Path(getattr(args, flag)).is_dir():
                raise ValueError(f"--{flag} {getattr(args, flag)}: is a directory; give a file name")
    except (ValueError, settings.UsageError) as e:
        print(f"reach.py: {e}", file=sys.stderr)
        return 2
    physics, rules_config = run.physics, run.rules
    print(f"shaper reach: {config.flights} first flights x {config.programs} motions, "
          f"{args.preset} preset, {physics.substeps} substeps")
    start = time.perf_counter()
    motions = reach.programs(config)
    flown = reach.first_flight_ends(config, physics, rules_config, motions, log=print)
    report = reach.summary(flown["end"], flown["fires_right"], flown["features"])
    report.update(preset=args.preset, substeps=physics.substeps, config=dataclasses.asdict(config),
                  seconds=time.perf_counter() - start)
    print(reach.format_summary(report))
    print(f"{report['seconds']:.0f} s")
    if args.json:
        pathlib.Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.json).write_text(json.dumps(report, indent=1))
    if args.npz:
        import numpy as np
        pathlib.Path(args.npz).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(args.npz, motions=motions, features_names=np.array(reach.FEATURES),
                            **flown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
