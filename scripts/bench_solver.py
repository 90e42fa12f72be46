#!/usr/bin/env python3
"""Count MJX's Newton iterations a physics step under the scene's flights, by solver setting.

    python scripts/bench_solver.py                                    # 512 simulations, 3 s
    python scripts/bench_solver.py --tolerances 1e-8 1e-6 --sims 2048
    python scripts/bench_solver.py --tolerances 1e-8 --solvers 6/6 6/3 4/4 3/3 --repeats 3

MJX's Newton solver is the physics step's one `lax.while_loop`; under `vmap` it runs until the
batch's slowest simulation has converged, so a batch pays for its most iterations, not their
mean (BENCHMARKS.md, the H100 profile); each iteration runs all its line-search iterations (a
fixed `scan` under `lax.cond`, which `vmap` computes in full). This counts both
(shaper.bench.solver), for the start states of `scripts/bench.py`'s `bare_flight` kind
(shaper.bench.mjx.flight_starts: episode starts, each polygon launched, fixed random joint-rate
commands; the same for the same seed), under each `opt.tolerance` (MuJoCo's default 1e-8
first) and each `--solvers` setting (the scene's 6/6 by
default), and how far each moves the polygon's end position from the first record's. The
counts are the same on any device, so they can be had on a CPU; `--repeats N` adds the median
seconds of N calls on this device, side by side.

MJX's `solve` leaves `Data.solver_niter` at 0 (mujoco-mjx 4.1.0); this script runs a copy of
it that keeps its iteration count there, and stops with an error where that copy cannot be
made from the installed version.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from shaper import scene as scene_lib  # noqa: E402


def solver_setting(text: str) -> tuple[int, int]:
    """'ITERATIONS/LS_ITERATIONS', e.g. '6/6' (the scene's default), as two ints >= 1."""
    try:
        iterations, ls_iterations = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: give Newton iterations and line-search iterations as N/M, e.g. 6/6")
    if iterations < 1 or ls_iterations < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: both counts must be >= 1")
    return iterations, ls_iterations


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sims", type=int, default=512)
    p.add_argument("--steps", type=int, default=360, help="control steps (120 a second)")
    p.add_argument("--tolerances", type=float, nargs="+", default=(1e-8, 1e-7, 1e-6, 1e-5))
    p.add_argument("--solvers", type=solver_setting, nargs="+", default=None,
                   metavar="N/M", help="Newton iterations / line-search iterations, each "
                   "crossed with every tolerance (default: the scene's, 6/6)")
    p.add_argument("--repeats", type=int, default=0,
                   help="also time this many calls of each setting after its first and give "
                        "their median (side by side, this device); 0: count only")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=pathlib.Path, help="also write the records here")
    args = p.parse_args(argv)
    if args.sims < 1 or args.steps < 1 or args.repeats < 0:
        p.error(f"--sims {args.sims}, --steps {args.steps}, --repeats {args.repeats}: "
                "need sims and steps >= 1, repeats >= 0")
    bad = [t for t in args.tolerances if not t > 0]
    if bad:
        p.error(f"--tolerances {bad}: each must be > 0 (MuJoCo's default 1e-8)")
    from shaper.bench.solver import count
    records = count(scene_lib.load(), args.sims, args.steps, args.tolerances, args.seed,
                    args.solvers, args.repeats)
    ref = records[0]
    for r in records:
        timing = (f"; {r['seconds']:.2f} s a call, the median of {args.repeats} "
                  f"({r['device']})" if r["seconds"] else "")
        print(f"Newton {r['iterations']}/{r['ls_iterations']}, tolerance {r['tolerance']:g}: "
              f"iterations a physics step, the batch's most "
              f"{r['batch_most_per_physics_step']:.2f}, the mean simulation's "
              f"{r['mean_per_physics_step']:.2f}; polygons' end moved from "
              f"{ref['iterations']}/{ref['ls_iterations']}, {ref['tolerance']:g}'s: median "
              f"{r['end_moved_median_m']:.1e} m, {r['end_moved_over_1cm_share']:.1%} over 1 cm"
              + timing)
    if args.json:
        args.json.write_text(json.dumps(records, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
