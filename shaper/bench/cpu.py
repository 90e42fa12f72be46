"""The cpu backend timed: CpuBackend.run with the paper's 28-100-3 linear network (random
genomes) and the rules, E=1 episode per agent, after a warm-up call, once for each loop (native:
the episode as one XLA program stepping C MuJoCo through a custom call; batch: a Python loop
over mujoco.batch); beside them, the open-loop ceiling for the same model, simulations and
threads: C MuJoCo stepping with fixed ctrl and no rules, by the fastest of Batch.step in a loop
(one call per control step), Batch.rollout and mujoco.rollout.Rollout (both in chunks of
`rollout_chunk` control steps) and the native stepper in an XLA loop."""

from __future__ import annotations

import dataclasses
import functools
import statistics
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from shaper import scene as scene_lib
from shaper.bench.choices import CEILING_PATHS, LOOPS, STUDY_SHAPES, STUDY_SUBSTEPS
from shaper.bench.common import Settings, bench_rules, evidence, log, make_agents, timed
from shaper.scene import CONTROL_DT
from shaper.sim import native
from shaper.sim.cpu import CpuBackend, default_threads


def resolve_native(settings: Settings):
    """Fill the native-dependent defaults of `loops` and `ceiling_paths` in `settings`; an
    explicit native choice where the native loop cannot build is a ValueError that says why."""
    why = native.available()
    asked = set(settings.loops or ()) | set(settings.ceiling_paths or ())
    if why is not None and "native" in asked:
        raise ValueError(f"--loops/--ceiling-paths native: the native loop cannot run here: {why}")
    if settings.loops is None:
        settings.loops = LOOPS if why is None else ("batch",)
    if settings.ceiling_paths is None:
        settings.ceiling_paths = tuple(p for p in CEILING_PATHS if p != "native" or why is None)


def _chunks(steps: int, chunk: int) -> list:
    return [chunk] * (steps // chunk) + ([steps % chunk] if steps % chunk else [])


def ceiling_batch_step(b, arrays, model, substeps: int, steps: int, repeats: int):
    """The backend's own Batch from the model's default state, ctrl 0, one Batch.step(nstep=
    substeps) per control step in a Python loop: the backend's stepping without its rules."""
    def run():
        b.reset()
        arrays["geom_pos"][:] = model.geom_pos
        arrays["ctrl"][:] = 0.0
        for _ in range(steps):
            b.step(nstep=substeps)
        return arrays["time"].copy()
    return timed(run, repeats)


def ceiling_batch_rollout(b, arrays, model, substeps: int, steps: int, chunk: int, repeats: int):
    """The same Batch through Batch.rollout, `chunk` control steps per call, recording qpos."""
    nsim = arrays["qpos"].shape[0]
    sizes = _chunks(steps, chunk)
    buffers = {n * substeps: {"qpos": np.empty((nsim, n * substeps, model.nq))} for n in set(sizes)}

    def run():
        b.reset()
        arrays["geom_pos"][:] = model.geom_pos
        arrays["ctrl"][:] = 0.0
        for n in sizes:
            b.rollout(nstep=n * substeps, record=("qpos",), out=buffers[n * substeps])
        return arrays["time"].copy()
    return timed(run, repeats)


def ceiling_rollout(model, nsim: int, threads: int, substeps: int, steps: int, chunk: int,
                    repeats: int):
    """mujoco.rollout.Rollout(nthread=threads): nsim copies of the default state, ctrl 0,
    `chunk` control steps per call, each chunk starting from the last one's final state."""
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    datas = [mujoco.MjData(model) for _ in range(max(threads, 1))]
    mujoco.mj_resetData(model, datas[0])
    start = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, datas[0], start, spec)
    start = np.tile(start, (nsim, 1))
    sizes = _chunks(steps, chunk)
    buffers = {n * substeps: (np.zeros((nsim, n * substeps, model.nu)),
                              np.empty((nsim, n * substeps, start.shape[1])),
                              np.empty((nsim, n * substeps, model.nsensordata))) for n in set(sizes)}
    models = [model] * nsim  # skip_checks wants one model per rollout
    with mj_rollout.Rollout(nthread=threads) as pool:
        def run():
            state0 = start.copy()
            for n in sizes:
                control, state, sensordata = buffers[n * substeps]
                pool.rollout(models, datas, state0, control, nstep=n * substeps, state=state,
                             sensordata=sensordata, skip_checks=True)
                state0 = state[:, -1].copy()
            return state0[:, 0]  # mjSTATE_FULLPHYSICS starts with the time
        return timed(run, repeats)


def ceiling_native(backend: CpuBackend, population: int, steps: int, repeats: int):
    """The backend's native stepper from the model's default state, ctrl 0, no relaunches:
    `steps` control steps in one XLA loop, as the native episode runs them without its rules."""
    stepper = backend.stepper(population)
    d0 = backend.default_data
    mocap = [np.broadcast_to(x, (population,) + x.shape) for x in (d0.mocap_pos, d0.mocap_quat)]
    loop = _native_open_loop(population, stepper.state_width, stepper.state_slices["time"].start)

    def run():
        stepper.start(*mocap)
        return np.asarray(loop(jnp.int32(stepper.id), jnp.int32(steps)), np.float64)
    return timed(run, repeats)


@functools.cache
def _native_open_loop(population: int, width: int, clock_column: int):
    """jit(fori_loop of the native step with ctrl 0), compiled once per size: -> the clocks
    (column `clock_column` of the state rows)."""
    out = jnp.zeros((population, native.OUT_WIDTH), jnp.float32)

    @jax.jit
    def loop(handle, n):
        body = lambda t, clock: native.step(handle, out, width)[:, clock_column]
        return jax.lax.fori_loop(0, n, body, jnp.zeros(population))
    return loop


def measure_cpu(scene, threads: int, population: int, settings: Settings) -> list:
    """cpu-backend records, one per loop of `settings.loops`: real episodes and, beside them,
    the open-loop ceiling (the fastest of `settings.ceiling_paths`)."""
    cpu = jax.devices("cpu")[0]
    substeps, steps = scene.physics.substeps, settings.steps
    base = {"backend": "cpu", "kind": "episode", "population": population, "episodes": 1,
            "sims": population, "threads": threads, "shapes": list(scene.shapes),
            "substeps": substeps, "steps": steps}
    backends, warmup = {}, {}
    # The rules' jitted call runs on the host CPU even where JAX's default device is a GPU.
    with jax.default_device(cpu):
        policy, params, keys = make_agents(population, 1, settings.seed)
        params, keys = jax.device_put((params, keys), cpu)
        for loop in settings.loops:
            t0 = time.perf_counter()
            backends[loop] = CpuBackend(scene, bench_rules(), threads=threads, loop=loop)
            jax.block_until_ready(backends[loop].run(policy, params, keys, min(steps, 10)))
            warmup[loop] = time.perf_counter() - t0
    any_backend = next(iter(backends.values()))
    b, arrays = any_backend.batch(population)
    native_backend = None
    if "native" in settings.ceiling_paths:
        native_backend = backends.get("native") or CpuBackend(
            scene, bench_rules(), threads=threads, loop="native")

    def ceiling(path):
        if path == "batch.step":
            return ceiling_batch_step(b, arrays, scene.model, substeps, steps, 1)
        if path == "batch.rollout":
            return ceiling_batch_rollout(b, arrays, scene.model, substeps, steps,
                                         settings.rollout_chunk, 1)
        if path == "native":
            return ceiling_native(native_backend, population, steps, 1)
        return ceiling_rollout(scene.model, population, threads, substeps, steps,
                               settings.rollout_chunk, 1)

    # Episodes of every loop and every ceiling path take turns, one timed run each per repeat:
    # this shared machine's speed drifts by up to 2x within minutes, and the ratios must not
    # measure that.
    times = {loop: [] for loop in backends}
    parts = {loop: {} for loop in backends}
    results = {}
    ceiling_times, short = {path: [] for path in settings.ceiling_paths}, {}
    for _ in range(settings.repeats):
        for loop, backend in backends.items():
            with jax.default_device(cpu):
                t, results[loop] = timed(lambda: backend.run(policy, params, keys, steps), 1)
            times[loop] += t
            for part, spent in backend.timings.items():
                parts[loop].setdefault(part, []).append(spent)
        for path in settings.ceiling_paths:
            t, clocks = ceiling(path)
            ceiling_times[path] += t
            # A simulation that stopped stepping (a warning, a reset) would flatter the ceiling.
            behind = int(np.sum(np.abs(clocks - steps * CONTROL_DT) > 0.5 * CONTROL_DT / substeps))
            if behind:
                short[path] = short.get(path, 0) + behind
    sims_steps = population * steps
    paths = {path: sims_steps / statistics.median(t) for path, t in ceiling_times.items()}
    best = max(paths, key=paths.get)
    records = []
    for loop in backends:
        seconds = statistics.median(times[loop])
        record = dict(base, loop=loop, warmup_seconds=warmup[loop], seconds=seconds,
                      times=times[loop], steps_per_second=sims_steps / seconds,
                      physics_steps_per_second=sims_steps * substeps / seconds,
                      **evidence(results[loop].counts))
        # Where a control step's time goes, microseconds (medians over the repeats). Batch
        # loop: the rest of `seconds` is the loop's own Python. Native loop: physics is the
        # custom call (its write-back included), rules all the rest of the XLA program.
        record["us_per_control_step"] = {part: 1e6 * statistics.median(v) / steps
                                         for part, v in parts[loop].items()}
        record.update(ceiling_steps_per_second=paths[best], ceiling_path=best,
                      ceiling_physics_steps_per_second=paths[best] * substeps,
                      ceiling_by_path=paths, ratio=record["steps_per_second"] / paths[best])
        if short:
            record["ceiling_sims_not_at_end"] = short
        records.append(record)
    return records


def cpu_plan(settings: Settings) -> list:
    """(population, shapes, substeps) of every cpu record, each measured once."""
    default = scene_lib.Physics().substeps
    plan = [(p, scene_lib.SHAPES, default) for p in settings.populations]
    top = max(settings.populations)
    if "shapes" in settings.studies:
        plan += [(top, STUDY_SHAPES, default), (top, scene_lib.SHAPES, default)]
    if "substeps" in settings.studies:
        plan += [(top, scene_lib.SHAPES, s) for s in STUDY_SUBSTEPS]
    seen, unique = set(), []
    for item in plan:
        if item not in seen:
            seen.add(item)
            unique.append(item)
    return unique


def cpu_records(settings: Settings):
    """The cpu records of `settings` (resolve_native first), yielded a list at a time: each
    plan item's (cpu_plan) at each thread count."""
    threads = settings.threads or (default_threads(),)
    scenes = {}
    for population, shapes, substeps in cpu_plan(settings):
        key = (shapes, substeps)
        if key not in scenes:
            scenes[key] = scene_lib.load(dataclasses.replace(scene_lib.Physics(), substeps=substeps),
                                         shapes=shapes)
        for t in threads:
            log(f"cpu: population {population}, {t} threads, {len(shapes)} shapes, "
                f"{substeps} substeps, {settings.steps} steps x {settings.repeats} ...")
            records = measure_cpu(scenes[key], t, population, settings)
            for r in records:
                split = ", ".join(f"{k} {v:.0f}" for k, v in r["us_per_control_step"].items())
                log(f"cpu {r['loop']}: {r['steps_per_second']:,.0f} steps/s "
                    f"({r['physics_steps_per_second']:,.0f} physics), ceiling "
                    f"{r['ceiling_steps_per_second']:,.0f} by {r['ceiling_path']} "
                    f"({r['ratio']:.0%}); per control step, us: {split}; "
                    f"warm-up {r['warmup_seconds']:.1f} s")
            yield records
