"""MJX's Newton iterations counted a physics step under the scene's flights, by solver setting
(scripts/bench_solver.py is the command line; its docstring says what is counted and why).

MJX's `solve` leaves `Data.solver_niter` at 0 (mujoco-mjx 4.1.0): counting_solve puts in its
place a copy of it that keeps its iteration count there, and raises where that copy cannot be
made from the installed version.
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import statistics
import time

import jax
import numpy as np
from mujoco.mjx._src import solver

from shaper import scene as scene_lib
from shaper.bench.mjx import flight_starts
from shaper.sim.mjx import MjxBackend, step

_KEEP = "'_impl.efc_force': ctx.efc_force,"


@contextlib.contextmanager
def counting_solve():
    """Within: mujoco.mjx's solver.solve (where the forward pass looks it up at trace time) is
    a copy that also writes its iteration count to Data._impl.solver_niter."""
    source = inspect.getsource(solver.solve)
    if source.count(_KEEP) != 1:
        raise RuntimeError("this mujoco-mjx's solver.solve is not the one shaper.bench.solver knows "
                           f"(no single {_KEEP!r}); its iterations cannot be counted")
    namespace = dict(vars(solver))
    exec(source.replace(_KEEP, _KEEP + " '_impl.solver_niter': ctx.solver_niter,"), namespace)
    original, solver.solve = solver.solve, namespace["solve"]
    try:
        yield
    finally:
        solver.solve = original


def count(scene, sims: int, steps: int, tolerances, seed: int, solvers=None,
          repeats: int = 0) -> list[dict]:
    """One record per solver setting ((iterations, ls_iterations), the scene's own if None)
    and tolerance: Newton iterations a physics step (the batch's most and the mean
    simulation's) over `steps` control steps of `sims` flights, and the polygon's end
    position's distance from the first record's. `repeats`: also the median seconds of that
    many calls of each after the first (this device's, side by side; the first compiles)."""
    physics = scene.physics
    solvers = solvers or [(physics.solver_iterations, physics.ls_iterations)]
    backend = MjxBackend(scene)
    starts, shapes = flight_starts(backend, sims, seed)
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
