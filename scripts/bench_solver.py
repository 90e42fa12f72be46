#!/usr/bin/env python3
"""Count MJX's Newton iterations a physics step under the scene's flights, by solver tolerance.

    python scripts/bench_solver.py                                    # 512 simulations, 3 s
    python scripts/bench_solver.py --tolerances 1e-8 1e-6 1e-5 --sims 2048

MJX's Newton solver is the physics step's one `lax.while_loop`; under `vmap` it runs until the
batch's slowest simulation has converged, so a batch pays for its most iterations, not their
mean (BENCHMARKS.md, the H100 profile). This counts both, for the same start states as
`scripts/bench.py`'s `bare_flight` kind (episode starts, each polygon launched, fixed random
joint-rate commands), under each `opt.tolerance` given (MuJoCo's default 1e-8 first), and how
far each tolerance moves the polygon's end position from the first one's. It counts, it does
not time: the counts are the same on any device, so this runs on a CPU.

MJX's `solve` leaves `Data.solver_niter` at 0 (mujoco-mjx 4.1.0); this script runs a copy of
it that keeps its iteration count there, and stops with an error where that copy cannot be
made from the installed version.
"""

from __future__ import annotations

import argparse
import contextlib
import inspect
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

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


def count(scene, sims: int, steps: int, tolerances, seed: int) -> list[dict]:
    """One record per tolerance: Newton iterations a physics step (the batch's most and the
    mean simulation's) over `steps` control steps of `sims` flights, and the polygon's end
    position's distance from the first tolerance's."""
    import jax
    import numpy as np
    from shaper.sim.mjx import MjxBackend, step
    backend = MjxBackend(scene)
    k_rates, k_starts = jax.random.split(jax.random.key(seed))
    (_, _, _, starts, shapes), _ = jax.vmap(backend.start)(jax.random.split(k_starts, sims))
    rates = jax.random.uniform(k_rates, (sims, scene.model.nu), minval=-1.0,
                               maxval=1.0) * scene.physics.max_joint_rate
    starts = starts.replace(ctrl=rates)
    rows = jax.vmap(backend._shape_rows_of)(shapes)
    polygon_xz = np.asarray(scene.ids.polygon_qpos)[:2]

    records, first, model0 = [], None, backend.model
    for tolerance in tolerances:
        # The backend's model with this tolerance: run's trace reads it, one trace each.
        backend.model = model = model0.tree_replace({"opt.tolerance": float(tolerance)})

        def run(data):  # defined anew each time: jax.jit caches by function
            step_all = jax.vmap(lambda r, d: step(backend._with_shape(r), d))

            def physics_step(d, _):
                d = step_all(rows, d)
                return d, d._impl.solver_niter
            data, niter = jax.lax.scan(physics_step, data, None,
                                       length=steps * scene.physics.substeps)
            return data.qpos[:, polygon_xz], niter

        with counting_solve():
            end, niter = jax.jit(run)(starts)
        end, niter = np.asarray(end), np.asarray(niter)
        first = end if first is None else first
        moved = np.linalg.norm(end - first, axis=-1)
        records.append({
            "tolerance": float(tolerance), "sims": sims, "control_steps": steps,
            "iterations_max": int(model.opt.iterations),
            "batch_most_per_physics_step": float(niter.max(axis=1).mean()),
            "mean_per_physics_step": float(niter.mean()),
            "steps_at_the_cap_share": float((niter == model.opt.iterations).mean()),
            "end_moved_median_m": float(np.median(moved)),
            "end_moved_over_1cm_share": float((moved > 0.01).mean()),
        })
    return records


def main(argv=None) -> int:
    from shaper import scene as scene_lib
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sims", type=int, default=512)
    p.add_argument("--steps", type=int, default=360, help="control steps (120 a second)")
    p.add_argument("--tolerances", type=float, nargs="+", default=(1e-8, 1e-7, 1e-6, 1e-5))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=pathlib.Path, help="also write the records here")
    args = p.parse_args(argv)
    if args.sims < 1 or args.steps < 1:
        p.error(f"--sims {args.sims}, --steps {args.steps}: both must be >= 1")
    bad = [t for t in args.tolerances if not t > 0]
    if bad:
        p.error(f"--tolerances {bad}: each must be > 0 (MuJoCo's default 1e-8)")
    records = count(scene_lib.load(), args.sims, args.steps, args.tolerances, args.seed)
    for r in records:
        print(f"tolerance {r['tolerance']:g}: Newton iterations a physics step, the batch's most "
              f"{r['batch_most_per_physics_step']:.2f}, the mean simulation's "
              f"{r['mean_per_physics_step']:.2f} (of {r['iterations_max']}); polygons' end "
              f"moved from tolerance {records[0]['tolerance']:g}'s: median "
              f"{r['end_moved_median_m']:.1e} m, {r['end_moved_over_1cm_share']:.1%} over 1 cm")
    if args.json:
        args.json.write_text(json.dumps(records, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
