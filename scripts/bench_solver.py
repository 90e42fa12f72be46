#!/usr/bin/env python3
"""Count MJX's Newton iterations a physics step under the scene's flights, by solver setting.

    python scripts/bench_solver.py                                    # 512 simulations, 3 s
    python scripts/bench_solver.py --tolerances 1e-8 1e-6 --sims 2048
    python scripts/bench_solver.py --tolerances 1e-8 --solvers 6/6 6/3 4/4 3/3 --repeats 3

MJX's Newton solver is the physics step's one `lax.while_loop`; under `vmap` it runs until the
batch's slowest simulation has converged, so a batch pays for its most iterations, not their
mean (BENCHMARKS.md, the H100 profile); each iteration runs all its line-search iterations (a
fixed `scan` under `lax.cond`, which `vmap` computes in full). This counts both, for the start
states of `scripts/bench.py`'s `bare_flight` kind (`bench.flight_starts`: episode starts, each
polygon launched, fixed random joint-rate commands; the same for the same seed), under each
`opt.tolerance` (MuJoCo's default 1e-8 first) and each `--solvers` setting (the scene's 6/6 by
default), and how far each moves the polygon's end position from the first record's. The
counts are the same on any device, so they can be had on a CPU; `--repeats N` adds the median
seconds of N calls on this device, side by side.

MJX's `solve` leaves `Data.solver_niter` at 0 (mujoco-mjx 4.1.0); this script runs a copy of
it that keeps its iteration count there, and stops with an error where that copy cannot be
made from the installed version.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import inspect
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import bench  # noqa: E402  (scripts/bench.py: bare_flight's start states)
from shaper import scene as scene_lib  # noqa: E402

_KEEP = "'_impl.efc_force': ctx.efc_force,"


@contextlib.contextmanager
def counting_solve():
    """Within: mujoco.mjx's solver.solve (where the forward pass looks it up at trace time) is
    a copy that also writes its iteration count to Data._impl.solver_niter."""
    from mujoco.mjx._src import solver
    source = inspect.getsource(solver.solve)
    if source.count(_KEEP) != 1:
        raise RuntimeError("this mujoco-mjx's solver.solve is not the one this script knows "
                           f"(no single {_KEEP!r}); its iterations cannot be counted")
    namespace = dict(vars(solver))
    exec(source.replace(_KEEP, _KEEP + " '_impl.solver_niter': ctx.solver_niter,"), namespace)
    original, solver.solve = solver.solve, namespace["solve"]
    try:
        yield
    finally:
        solver.solve = original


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


def count(scene, sims: int, steps: int, tolerances, seed: int, solvers=None,
          repeats: int = 0) -> list[dict]:
    """One record per solver setting ((iterations, ls_iterations), the scene's own if None)
    and tolerance: Newton iterations a physics step (the batch's most and the mean
    simulation's) over `steps` control steps of `sims` flights, and the polygon's end
    position's distance from the first record's. `repeats`: also the median seconds of that
    many calls of each after the first (this device's, side by side; the first compiles)."""
    import statistics
    import time
    import jax
    import numpy as np
    from shaper.sim.mjx import MjxBackend, step
    physics = scene.physics
    solvers = solvers or [(physics.solver_iterations, physics.ls_iterations)]
    backend = MjxBackend(scene)
    starts, shapes = bench.flight_starts(backend, sims, seed)
    rows = jax.vmap(backend.shape_rows)(shapes)
    polygon_xz = np.asarray(scene.ids.polygon_qpos)[:2]

    records, first = [], None
    for iterations, ls_iterations in solvers:
        setting = dataclasses.replace(physics, solver_iterations=iterations,
                                      ls_iterations=ls_iterations)
        backend = MjxBackend(scene if setting == physics else scene_lib.load(setting))
        model0 = backend.model
        for tolerance in tolerances:
            # The backend's model with this tolerance: run's trace reads it, one trace each.
            backend.model = model0.tree_replace({"opt.tolerance": float(tolerance)})

            def run(data, backend=backend):  # defined anew each time: jax.jit caches by function
                step_all = jax.vmap(lambda r, d: step(backend.with_shape_rows(r), d))

                def physics_step(d, _):
                    d = step_all(rows, d)
                    return d, d._impl.solver_niter
                data, niter = jax.lax.scan(physics_step, data, None,
                                           length=steps * physics.substeps)
                return data.qpos[:, polygon_xz], niter

            with counting_solve():
                compiled = jax.jit(run).lower(starts).compile()
            end, niter = jax.block_until_ready(compiled(starts))
            times = []
            for _ in range(repeats):
                t = time.perf_counter()
                jax.block_until_ready(compiled(starts))
                times.append(time.perf_counter() - t)
            seconds = statistics.median(times) if times else None
            end, niter = np.asarray(end), np.asarray(niter)
            first = end if first is None else first
            moved = np.linalg.norm(end - first, axis=-1)
            records.append({
                "tolerance": float(tolerance), "iterations": iterations,
                "ls_iterations": ls_iterations, "sims": sims, "control_steps": steps,
                "batch_most_per_physics_step": float(niter.max(axis=1).mean()),
                "mean_per_physics_step": float(niter.mean()),
                "steps_at_the_cap_share": float((niter == iterations).mean()),
                "end_moved_median_m": float(np.median(moved)),
                "end_moved_over_1cm_share": float((moved > 0.01).mean()),
                "seconds": seconds, "device": str(jax.devices()[0].device_kind),
            })
    return records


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
