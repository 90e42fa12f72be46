"""MJX timed: "bare" is jit(scan(vmap(step))) of the backend's step (shaper.sim.mjx.step: mjx.step
with the arm's contacts mended) over N copies of the scene's data, no rules; "episode" is
MjxBackend.run (policy and rules) for N = P agents x E episodes. compile_seconds is the first
call minus the steady-state median."""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from shaper import profiling
from shaper import scene as scene_lib
from shaper.bench.choices import (BARE_KINDS, MJX_SIZES_CPU, MJX_SIZES_GPU, MJX_VARIANTS,
                                  PHYSICS_VARIANTS)
from shaper.bench.common import (Settings, bench_rules, evidence, has_gpu, log, make_agents,
                                 time_first_and_steady)
from shaper.sim import collision
from shaper.sim import mjx as mjx_backend
from shaper.sim.mjx import MjxBackend


def memory(device) -> dict:
    """{"peak_bytes_in_use": bytes} where the device reports its peak, else {}."""
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if not stats or "peak_bytes_in_use" not in stats:
        return {}
    return {"peak_bytes_in_use": int(stats["peak_bytes_in_use"])}


def is_oom(error: Exception) -> bool:
    text = str(error).lower()
    return "resource_exhausted" in text or "out of memory" in text or isinstance(error, MemoryError)


def physics_variant(name: str) -> dict:
    """The shaper.scene.Physics fields a PHYSICS_VARIANTS choice changes ({} for the others)."""
    return {"newton8": dict(solver_iterations=8, ls_iterations=8),
            "before": scene_lib.PHYSICS_BEFORE}.get(name, {})


def variant_model(scene, name: str):
    """The scene's model (its first shape in play) with one MJX_VARIANTS choice changed."""
    spec = scene_lib.load_spec(dataclasses.replace(scene.physics, **physics_variant(name)))
    spec.geom("polygon").meshname = scene.shapes[0]
    nan = [math.nan] * 6
    if name == "box_walls":
        for wall in ("left_wall", "right_wall", "ceiling", "floor"):
            g, box = spec.geom(wall), spec.geom(f"{wall}_visual")
            g.type, g.size, g.pos, g.quat = mujoco.mjtGeom.mjGEOM_BOX, box.size, box.pos, [1, 0, 0, 0]
    elif name == "box_goal":
        for side, pos, size in (("goal_top", (0, 0, 0.75), (1.0, 0.5, 0.05)),
                                ("goal_bottom", (0, 0, -0.75), (1.0, 0.5, 0.05)),
                                ("goal_back", (1.0, 0, 0), (0.05, 0.5, 0.8))):
            g = spec.geom(side)
            g.type, g.fromto, g.pos, g.size = mujoco.mjtGeom.mjGEOM_BOX, nan, pos, size
    elif name == "pairs2":
        spec.add_numeric(name="max_geom_pairs", data=[2])
    elif name == "no_contacts":
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    elif name not in ("as_is", "mjx_capsule_mesh", *PHYSICS_VARIANTS):
        raise ValueError(f"variant {name!r}: choose one of {MJX_VARIANTS}")
    return spec.compile()


def _random_rates(key, scene, sims: int):
    """(sims, nu) fixed joint-rate commands, uniform over the actuators' range."""
    return jax.random.uniform(key, (sims, scene.model.nu), minval=-1.0,
                              maxval=1.0) * scene.physics.max_joint_rate


def _seed_keys(seed: int):
    """(rates key, shapes key) of the bare kinds' random draws for `seed`: one derivation, so
    that every kind (and bench_solver.py) draws the same commands for the same seed."""
    return jax.random.split(jax.random.key(seed))


def flight_starts(backend: MjxBackend, sims: int, seed: int):
    """`bare_flight`'s start states for `sims` simulations of MjxBackend `backend`: episode
    starts (MjxBackend.start: each polygon launched, its shape the launch's), each with fixed
    random joint-rate commands as ctrl. Returns (datas, shapes). scripts/bench_solver.py counts
    the solver's iterations from the same states."""
    k_rates, k_shapes = _seed_keys(seed)
    keys = jax.random.split(jax.random.fold_in(k_shapes, 1), sims)
    (_, _, _, starts, shapes), _ = jax.vmap(backend.start)(keys)
    return starts.replace(ctrl=_random_rates(k_rates, backend.scene, sims)), shapes


def mjx_bare(scene, sims: int, settings: Settings, variant: str = "as_is", picked: bool = False,
             flight: bool = False) -> dict:
    """jit(scan of K = mjx_steps x substeps steps of vmap(mjx.step)) over `sims` datas of the
    scene's model, or of one of its MJX_VARIANTS. `picked`: each simulation a random shape
    whose mesh it picks every control step (MjxBackend's pick), as episodes do. `flight`
    (picked too): the simulations start from episode starts (MjxBackend.start: the polygon
    launched, its shape the launch's) and read the touch sensors every control step."""
    substeps, steps = scene.physics.substeps, settings.mjx_steps
    nstep = steps * substeps
    # The backend's step (the arm's contacts mended), or MJX's own for that variant.
    mjx_step = mjx.step if variant == "mjx_capsule_mesh" else mjx_backend.step
    mj_model = variant_model(scene, variant)
    collision.check_planar(mj_model)
    model = mjx.put_model(mj_model)
    data0 = mjx.make_data(mj_model)
    k_rates, k_shapes = _seed_keys(settings.seed)
    rates = _random_rates(k_rates, scene, sims)
    # Fixed random joint-rate commands: the arms move, the polygon falls from its XML place.
    datas = jax.vmap(lambda ctrl: data0.replace(ctrl=ctrl))(rates)
    datas = jax.block_until_ready(datas)
    step = jax.vmap(mjx_step, in_axes=(None, 0))

    def run(m, d):
        d, _ = jax.lax.scan(lambda d, _: (step(m, d), None), d, None, length=nstep)
        return d.qpos

    if picked:
        backend = MjxBackend(scene)
        model = backend.model
        shapes = jax.random.randint(k_shapes, (sims,), 0, len(scene.shapes))

        def control(shape, d):
            m = backend.shaped(shape)
            return jax.lax.fori_loop(0, substeps, lambda _, d: mjx_step(m, d), d)

        def run(m, d):
            del m
            d, _ = jax.lax.scan(lambda d, _: (jax.vmap(control)(shapes, d), None), d, None,
                                length=steps)
            return d.qpos

    if flight:
        datas, shapes = flight_starts(backend, sims, settings.seed)
        datas = jax.block_until_ready(datas)

        def run(m, d):
            # The sensors summed each control step, so that XLA keeps them, as an episode's
            # rules read them; the sum itself is one small reduction.
            def control_step(carry, _):
                d, touched = carry
                d = backend.batch_physics(shapes, d)
                return (d, touched + d.sensordata.sum(axis=-1)), None
            del m
            (d, touched), _ = jax.lax.scan(control_step, (d, jnp.zeros(sims)), None,
                                           length=steps)
            return jnp.concatenate([d.qpos, touched[:, None]], axis=-1)

    compiled = {}

    def call():
        # The first call traces and compiles (ahead of time, to read the executable's memory
        # needs); later calls reuse it, as jax.jit's own cache would.
        if "run" not in compiled:
            compiled["run"] = jax.jit(run).lower(model, datas).compile()
        return compiled["run"](model, datas)

    record = time_first_and_steady(call, sims * steps, substeps, settings.repeats)
    qpos = np.asarray(record.pop("last"))
    record["nan_sims"] = int((~np.isfinite(qpos).all(axis=-1)).sum())
    record.update(executable_memory(compiled["run"], sims))
    if settings.profile:
        record["profile"] = profiled(call, compiled["run"], steps)
    return record


def profiled(call, compiled, steps: int) -> dict:
    """One more call under jax.profiler: its kernels' time by source (shaper.profiling)."""
    try:
        record = profiling.profile_call(call, compiled.as_text(), steps)
    except Exception as e:  # a profiler that cannot run here leaves the timings standing
        record = {"error": f"{type(e).__name__}: {str(e)[:500]}"}
    log("profile: " + profiling.format_profile(record).replace("\n", "\n    "))
    return record


def executable_memory(compiled, sims: int) -> dict:
    """Device bytes one call of a compiled executable needs: arguments, outputs and scratch."""
    try:
        m = compiled.memory_analysis()
        total = (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
                 - m.alias_size_in_bytes)
    except Exception:  # not every backend reports it
        return {}
    return {"executable_bytes": int(total), "executable_bytes_per_sim": total / sims}


class NoPhysicsBackend(MjxBackend):
    """MjxBackend with mjx.step left out: the state only moves by the rules' relaunches (and
    the clock), to time the rest of a control step alone."""

    def batch_physics(self, shape, data):
        return data.replace(time=data.time + self.scene.physics.substeps * self.model.opt.timestep)


def compile_phases(backend, policy, params, keys, steps: int) -> tuple:
    """Seconds to trace, lower and compile the episodes' program (the compile a cache hit when
    the persistent cache holds it): where a first call's wait goes. Returns (seconds by phase,
    the compiled program)."""
    t0 = time.perf_counter()
    traced = type(backend).episodes.trace(backend, policy, params, keys, int(steps))
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    compiled = lowered.compile()
    t3 = time.perf_counter()
    return ({"trace_seconds": t1 - t0, "lower_seconds": t2 - t1, "xla_compile_seconds": t3 - t2},
            compiled)


def timed_episodes(backend, policy, params, keys, steps: int, repeats: int,
                   profile: bool = False, **fields) -> dict:
    """backend.episodes for P agents (`params`) x E episodes (`keys`, (E,)) of `steps` control
    steps, timed: the first call and the median of `repeats` more (time_first_and_steady), then
    `fields`, its compile by phase (compile_phases) and what the episodes did (evidence); with
    `profile`, one more call's kernels."""
    sims = len(jax.tree.leaves(params)[0]) * len(keys)
    phases, compiled = compile_phases(backend, policy, params, keys, steps)
    call = lambda: backend.episodes(policy, params, keys, steps)
    record = time_first_and_steady(call, sims * steps, backend.scene.physics.substeps, repeats)
    # The jitted call reuses the program compile_phases made: its wait is the phases'.
    record["compile_seconds"] += sum(phases.values())
    record.update(fields, **phases, **evidence(record.pop("last")))
    if profile:
        record["profile"] = profiled(call, compiled, steps)
    return record


def mjx_episode(scene, sims: int, settings: Settings, physics: bool = True) -> dict:
    """MjxBackend.run for sims = P agents x E episodes of `mjx_steps` control steps. Not
    `physics`: mjx.step left out (NoPhysicsBackend), to time the rest of a control step alone."""
    episodes = settings.mjx_episodes
    if sims % episodes:
        raise ValueError(f"size {sims} is not a multiple of --mjx-episodes={episodes}")
    policy, params, keys = make_agents(sims // episodes, episodes, settings.seed)
    backend = (MjxBackend if physics else NoPhysicsBackend)(scene, bench_rules())
    return timed_episodes(backend, policy, params, keys, settings.mjx_steps, settings.repeats,
                          settings.profile, population=sims // episodes, episodes=episodes)


def mjx_records(settings: Settings, cache_dir):
    """The mjx records of `settings`, yielded one at a time, size by size (each kind, then at
    the smallest size each variant's bare step); after each, JAX's caches are cleared."""
    device = jax.devices()[0]
    sizes = settings.sizes or (MJX_SIZES_GPU if has_gpu() else MJX_SIZES_CPU)
    scene = scene_lib.load()
    peak = memory(device).get("peak_bytes_in_use", 0)
    for sims in sorted(sizes):
        for kind in settings.mjx_kinds:
            log(f"mjx {kind}: {sims} sims, {settings.mjx_steps} control steps x "
                f"{scene.physics.substeps} substeps, {settings.repeats} repeats ...")
            # bare runs on the default device; episodes shard agents over all of them.
            record = {"backend": "mjx", "kind": kind, "sims": sims, "device": device.device_kind,
                      "devices": 1 if kind == "bare" else len(jax.devices()),
                      "substeps": scene.physics.substeps, "steps": settings.mjx_steps,
                      "shapes": list(scene.shapes), "compilation_cache": cache_dir is not None}
            try:
                if kind in BARE_KINDS:
                    variant = "mjx_capsule_mesh" if kind == "bare_picked_own" else "as_is"
                    record.update(mjx_bare(scene, sims, settings, variant,
                                           picked=kind != "bare", flight=kind == "bare_flight"))
                elif kind in ("episode", "episode_no_physics"):
                    record.update(mjx_episode(scene, sims, settings, physics=kind == "episode"))
                else:
                    one = scene_lib.load(scene.physics, shapes=scene.shapes[:1])
                    record.update(mjx_episode(one, sims, settings), shapes=list(one.shapes))
                log(f"mjx {kind}: {record['steps_per_second']:,.0f} steps/s "
                    f"({record['physics_steps_per_second']:,.0f} physics), compile "
                    f"{record['compile_seconds']:.1f} s")
            except Exception as e:  # an out-of-memory size (or any failure) is recorded, not fatal
                record["error"] = f"{type(e).__name__}: {str(e)[:2000]}"
                record["out_of_memory"] = is_oom(e)
                log(f"mjx {kind}: {sims} sims failed: {record['error'][:300]}")
            used = memory(device)
            if used:
                # JAX's peak is the process's since it started and cannot be reset: it measures
                # this record only where this record raised it.
                record.update(used)
                record["peak_set_here"] = used["peak_bytes_in_use"] > peak
                if record["peak_set_here"] and "error" not in record:
                    record["peak_bytes_per_sim"] = used["peak_bytes_in_use"] / sims
                peak = max(peak, used["peak_bytes_in_use"])
            yield record
            jax.clear_caches()  # drop this size's executables before the next, larger one
        for variant in (settings.variants if sims == min(sizes) else ()):
            log(f"mjx bare, variant {variant}: {sims} sims ...")
            record = {"backend": "mjx", "kind": f"bare:{variant}", "sims": sims,
                      "device": device.device_kind, "devices": 1,
                      "substeps": scene.physics.substeps, "steps": settings.mjx_steps,
                      "shapes": [scene.shapes[0]], "compilation_cache": cache_dir is not None}
            try:
                record.update(mjx_bare(scene, sims, settings, variant))
                log(f"mjx bare:{variant}: {record['physics_steps_per_second']:,.0f} physics steps/s")
            except Exception as e:
                record["error"] = f"{type(e).__name__}: {str(e)[:2000]}"
                log(f"mjx bare:{variant}: failed: {record['error'][:300]}")
            yield record
            jax.clear_caches()
