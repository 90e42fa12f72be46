#!/usr/bin/env python3
"""Measure simulation throughput: the cpu backend against its open-loop ceiling, and MJX.

    python scripts/bench.py --json bench-cpu.json            # cpu backend (default without a GPU)
    python scripts/bench.py --backend mjx --json bench-gpu.json
    python scripts/bench.py --steps 60 --populations 4 --repeats 1 --studies none   # smoke test

A "step" is one control step (1/120 s) of one simulation; each is `substeps` physics steps
(mj_step calls). Throughputs are summed over every simulation running at once:
steps_per_second = simulations x control steps / wall seconds.

cpu records: CpuBackend.run with the paper's 28-100-3 linear network (random genomes) and the
rules, E=1 episode per agent, timed after a warm-up call, once for each of --loops (native:
the episode as one XLA program stepping C MuJoCo through a custom call; batch: a Python loop
over mujoco.batch); beside them, the open-loop ceiling for the same model, simulations and
threads: C MuJoCo stepping with fixed ctrl and no rules, by the fastest of Batch.step in a loop
(one call per control step), Batch.rollout and mujoco.rollout.Rollout (both in chunks of
--rollout-chunk control steps) and the native stepper in an XLA loop.

mjx records: "bare" is jit(scan(vmap(step))) of the backend's step (shaper.sim.mjx.step: mjx.step
with the arm's contacts mended) over N copies of the scene's data, no rules;
"episode" is MjxBackend.run (policy and rules) for N = P agents x E episodes. compile_seconds
is the first call minus the steady-state median.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.metadata
import json
import os
import pathlib
import platform
import statistics
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

CPU_POPULATIONS = (16, 64, 256)
MJX_SIZES_CPU = (16, 64, 256)
MJX_SIZES_GPU = (1024, 4096, 16384, 65536)
CEILING_PATHS = ("batch.step", "batch.rollout", "rollout", "native")
LOOPS = ("native", "batch")
STUDIES = ("shapes", "substeps")
STUDY_SUBSTEPS = (1, 2, 4)
STUDY_SHAPES = ("arrow",)
SCORE_TABLE = "all"
# Variants of the scene for the bare MJX step, each one choice of the scene undone (or a
# further one taken), to measure what each choice is worth side by side: walls as 0.5 m boxes
# instead of planes, the goal box's sides as boxes instead of capsules, Newton 8/8 iterations
# instead of 4/4, MJX's max_geom_pairs 2, and no contacts at all (the ceiling of everything but
# contacts).
# Kinds of MJX run. bare: mjx.step alone (one shape's model); bare_picked: the same with every
# simulation picking its shape's mesh each control step, as episodes do; bare_picked_own: that with
# MJX's own capsule-mesh contact in place of the mend (what picking costs each); bare_flight: the
# picked step from the episodes' own start states (each polygon launched from its cannon, as an
# episode's first flight) with the touch sensors read every control step: the same physics work
# as an episode's but no rules, policy or relaunch (the other bare kinds' polygon falls from its
# XML place, which makes fewer contacts and solver iterations, and they never read the sensors,
# so XLA drops them); episode: MjxBackend.run;
# episode_one_shape: episodes of a one-shape scene (no pick); episode_no_physics: episodes with
# mjx.step left out (what the policy and the rules' per-step checks cost alone: with no physics
# the polygon never lands, so nothing is launched after each simulation's first). (A still arm's
# episodes are no measure of the physics: what no agent changes, vmap computes once.)
MJX_KINDS = ("bare", "bare_picked", "bare_picked_own", "bare_flight", "episode",
             "episode_one_shape", "episode_no_physics")
# Variants of the physics settings alone (physics_variant): Newton 8/8, and the physics before
# 2026-12-21 (scene.PHYSICS_BEFORE: Newton 4/4, the servos' full gains, a 1/240 s physics
# step; timed over as many physics steps as the scene's, so rates per physics step compare).
PHYSICS_VARIANTS = ("newton8", "before")
# mjx_capsule_mesh: MJX's own capsule-mesh contact in place of the mend (shaper.sim.collision),
# what the mend costs.
MJX_VARIANTS = ("as_is", "box_walls", "box_goal", *PHYSICS_VARIANTS, "pairs2",
                "mjx_capsule_mesh", "no_contacts")
# The paper's inputs (28-100-3), as BENCHMARKS.md measured them, whatever new runs default to.
BENCH_OBSERVATION = "paper"


def log(msg: str):
    print(f"bench: {msg}", flush=True)


def int_list(text: str) -> tuple:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give comma-separated integers, e.g. 16,64") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: give one or more integers >= 1")
    return values


def name_list(choices):
    def parse(text: str) -> tuple:
        names = tuple(v.strip() for v in text.split(",") if v.strip())
        if names == ("none",):
            return ()
        bad = [n for n in names if n not in choices]
        if bad or not names:
            raise argparse.ArgumentTypeError(f"{text!r}: choose from {', '.join(choices)} (or none)")
        return names
    return parse


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--backend", choices=("auto", "cpu", "mjx", "all"), default="auto",
                   help="auto: cpu on a CPU-only machine, all where JAX sees a GPU")
    p.add_argument("--json", help="write the results to this file")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per measurement (median)")
    p.add_argument("--seed", type=int, default=0)
    cpu = p.add_argument_group("cpu backend")
    cpu.add_argument("--steps", type=int, default=2400, help="control steps per timed run")
    cpu.add_argument("--populations", type=int_list, default=CPU_POPULATIONS,
                     help="agents (one episode each)")
    cpu.add_argument("--threads", type=int_list, default=None,
                     help="thread counts, e.g. 1,2 (default: the cores this process may use)")
    cpu.add_argument("--studies", type=name_list(STUDIES), default=STUDIES,
                     help="extra runs at the largest population: shapes (arrow only against all "
                          "five), substeps (1, 2, 4); 'none' for neither")
    cpu.add_argument("--loops", type=name_list(LOOPS), default=None,
                     help="the cpu backend's loops to time, in turn (default: native,batch where "
                          "the native loop builds, else batch)")
    cpu.add_argument("--ceiling-paths", type=name_list(CEILING_PATHS), default=None,
                     help="open-loop paths to time; the ceiling is the fastest (default: all, "
                          "native only where it builds)")
    cpu.add_argument("--rollout-chunk", type=int, default=120,
                     help="control steps per rollout call (bounds the recorded trajectory's memory)")
    mjx_ = p.add_argument_group("mjx backend")
    mjx_.add_argument("--sizes", type=int_list, default=None,
                      help=f"simulations per call (default: {','.join(map(str, MJX_SIZES_CPU))} on "
                           f"CPU, {','.join(map(str, MJX_SIZES_GPU))} on GPU)")
    mjx_.add_argument("--mjx-steps", type=int, default=200, help="control steps per MJX call")
    mjx_.add_argument("--mjx-episodes", type=int, default=1,
                      help="episodes per agent in MJX episode runs (agents = size / episodes)")
    mjx_.add_argument("--mjx-kinds", type=name_list(MJX_KINDS), default=("bare", "episode"),
                      help="bare: mjx.step alone; episode: MjxBackend.run; episode_one_shape: "
                           "the same with one shape only (no per-simulation mesh picking); "
                           "see MJX_KINDS for the rest")
    mjx_.add_argument("--variants", type=name_list(MJX_VARIANTS), default=("no_contacts",),
                      help="scene variants whose bare step is measured too, at the smallest "
                           "of --sizes (see MJX_VARIANTS; 'no_contacts' is the contact-free "
                           "ceiling)")
    mjx_.add_argument("--training", default=None, metavar="PRESET",
                      help="also time, at that evolve.py preset's own size, its episodes (its "
                           "policy, inputs, agents x shared episodes and episode length, random "
                           "genomes of its strategy's first ask) and its whole training "
                           "generation (ask, the same episodes, score and tell): what training "
                           "adds to the episodes, side by side (e.g. gpu)")
    mjx_.add_argument("--profile", action="store_true",
                      help="after timing, one more call of each MJX kind under jax.profiler: "
                           "its kernels' time by source file, the device's idle time per "
                           "control step (shaper.profiling)")
    cache = p.add_argument_group("compilation cache")
    cache.add_argument("--cache-dir", default=None,
                       help="JAX persistent cache where JAX runs on a GPU (default: "
                            "$JAX_COMPILATION_CACHE_DIR or ~/.cache/shaper/jax)")
    cache.add_argument("--no-cache", action="store_true",
                       help="no persistent compilation cache: measure cold compiles")
    args = p.parse_args(argv)
    for name in ("repeats", "steps", "mjx_steps", "mjx_episodes", "rollout_chunk"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}={getattr(args, name)}: must be >= 1")
    if args.ceiling_paths is not None and not args.ceiling_paths:
        p.error("--ceiling-paths: give at least one path")
    if args.loops is not None and not args.loops:
        p.error("--loops: give at least one loop")
    if args.training is not None:
        from shaper import settings
        if args.training not in settings.PRESETS:
            p.error(f"--training={args.training!r}: choose one of {', '.join(settings.PRESETS)}")
    return args


def resolve_native(args):
    """Fill the native-dependent defaults of --loops and --ceiling-paths; an explicit native
    choice where the native loop cannot build is an error that says why."""
    from shaper.sim import native
    why = native.available()
    asked = set(args.loops or ()) | set(args.ceiling_paths or ())
    if why is not None and "native" in asked:
        raise SystemExit(f"--loops/--ceiling-paths native: the native loop cannot run here: {why}")
    if args.loops is None:
        args.loops = LOOPS if why is None else ("batch",)
    if args.ceiling_paths is None:
        args.ceiling_paths = tuple(p for p in CEILING_PATHS if p != "native" or why is None)


# ----------------------------------------------------------------------------- setup

def configure_cache(args) -> str | None:
    """JAX's persistent compilation cache with every compile stored (where JAX runs on a GPU:
    shaper.cache says why not on the CPU), or off with --no-cache."""
    import jax
    if args.no_cache:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    from shaper.cache import enable_compilation_cache
    return enable_compilation_cache(args.cache_dir, every_compile=True)


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _cpu_model() -> str | None:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def machine_info() -> dict:
    import jax
    import mujoco
    from shaper.sim.cpu import default_threads
    devices = jax.devices()
    return {
        "cpu_count": os.cpu_count(),
        "usable_cores": default_threads(),
        "cpu_model": _cpu_model(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in devices],
        "device_kind": devices[0].device_kind,
        "versions": {"mujoco": mujoco.__version__, "mujoco-mjx": _version("mujoco-mjx"),
                     "jax": jax.__version__, "jaxlib": _version("jaxlib"),
                     "numpy": _version("numpy")},
    }


def has_gpu() -> bool:
    import jax
    return jax.default_backend() != "cpu"


def make_agents(population: int, episodes: int, seed: int):
    """The paper's network, `population` random genomes (P, G) and `episodes` keys (E,)."""
    import jax
    from shaper import policy as policy_lib
    from shaper import rules
    config = policy_lib.PolicyConfig(inputs=len(rules.OBSERVATIONS[BENCH_OBSERVATION]))
    k_pop, k_eps = jax.random.split(jax.random.key(seed))
    params = policy_lib.init_population(config, k_pop, population)
    keys = jax.random.split(k_eps, episodes)
    return policy_lib.make_policy(config), jax.block_until_ready(params), keys


def timed(fn, repeats: int):
    """Call fn() `repeats` times, blocking on what it returns. Returns (seconds, last return)."""
    import jax
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return times, out


# ----------------------------------------------------------------------------- cpu backend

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
    import numpy as np
    nsim = arrays["qpos"].shape[0]
    sizes = [chunk] * (steps // chunk) + ([steps % chunk] if steps % chunk else [])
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
    import mujoco
    import numpy as np
    from mujoco import rollout as mj_rollout
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    datas = [mujoco.MjData(model) for _ in range(max(threads, 1))]
    mujoco.mj_resetData(model, datas[0])
    start = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, datas[0], start, spec)
    start = np.tile(start, (nsim, 1))
    sizes = [chunk] * (steps // chunk) + ([steps % chunk] if steps % chunk else [])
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


def ceiling_native(backend, population: int, steps: int, repeats: int):
    """The backend's native stepper from the model's default state, ctrl 0, no relaunches:
    `steps` control steps in one XLA loop, as the native episode runs them without its rules."""
    import jax.numpy as jnp
    import numpy as np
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
    import jax
    import jax.numpy as jnp
    from shaper.sim import native
    out = jnp.zeros((population, native.OUT_WIDTH), jnp.float32)

    @jax.jit
    def loop(handle, n):
        body = lambda t, clock: native.step(handle, out, width)[:, clock_column]
        return jax.lax.fori_loop(0, n, body, jnp.zeros(population))
    return loop


def measure_cpu(scene, threads: int, population: int, args) -> list:
    """cpu-backend records, one per loop: real episodes and, beside them, the open-loop
    ceiling."""
    import jax
    import numpy as np
    from shaper import rules
    from shaper.scene import CONTROL_DT
    from shaper.sim.cpu import CpuBackend
    cpu = jax.devices("cpu")[0]
    substeps = scene.physics.substeps
    base = {"backend": "cpu", "kind": "episode", "population": population, "episodes": 1,
            "sims": population, "threads": threads, "shapes": list(scene.shapes),
            "substeps": substeps, "steps": args.steps}
    backends, warmup = {}, {}
    # The rules' jitted call runs on the host CPU even where JAX's default device is a GPU.
    with jax.default_device(cpu):
        policy, params, keys = make_agents(population, 1, args.seed)
        params, keys = jax.device_put((params, keys), cpu)
        for loop in args.loops:
            t0 = time.perf_counter()
            backends[loop] = CpuBackend(scene, rules.RulesConfig(observation=BENCH_OBSERVATION),
                                        threads=threads, loop=loop)
            jax.block_until_ready(backends[loop].run(policy, params, keys, min(args.steps, 10)))
            warmup[loop] = time.perf_counter() - t0
    any_backend = next(iter(backends.values()))
    b, arrays = any_backend.batch(population)
    native_backend = None
    if "native" in args.ceiling_paths:
        native_backend = backends.get("native") or CpuBackend(
            scene, rules.RulesConfig(observation=BENCH_OBSERVATION), threads=threads, loop="native")

    def ceiling(path):
        if path == "batch.step":
            return ceiling_batch_step(b, arrays, scene.model, substeps, args.steps, 1)
        if path == "batch.rollout":
            return ceiling_batch_rollout(b, arrays, scene.model, substeps, args.steps,
                                         args.rollout_chunk, 1)
        if path == "native":
            return ceiling_native(native_backend, population, args.steps, 1)
        return ceiling_rollout(scene.model, population, threads, substeps, args.steps,
                               args.rollout_chunk, 1)

    # Episodes of every loop and every ceiling path take turns, one timed run each per repeat:
    # this shared machine's speed drifts by up to 2x within minutes, and the ratios must not
    # measure that.
    times = {loop: [] for loop in backends}
    parts = {loop: {} for loop in backends}
    results = {}
    ceiling_times, short = {path: [] for path in args.ceiling_paths}, {}
    for _ in range(args.repeats):
        for loop, backend in backends.items():
            with jax.default_device(cpu):
                t, results[loop] = timed(
                    lambda: backend.run(policy, params, keys, args.steps), 1)
            times[loop] += t
            for part, spent in backend.timings.items():
                parts[loop].setdefault(part, []).append(spent)
        for path in args.ceiling_paths:
            t, clocks = ceiling(path)
            ceiling_times[path] += t
            # A simulation that stopped stepping (a warning, a reset) would flatter the ceiling.
            behind = int(np.sum(np.abs(clocks - args.steps * CONTROL_DT) > 0.5 * CONTROL_DT / substeps))
            if behind:
                short[path] = short.get(path, 0) + behind
    sims_steps = population * args.steps
    paths = {path: sims_steps / statistics.median(t) for path, t in ceiling_times.items()}
    best = max(paths, key=paths.get)
    records = []
    for loop in backends:
        seconds = statistics.median(times[loop])
        record = dict(base, loop=loop, warmup_seconds=warmup[loop], seconds=seconds,
                      times=times[loop], steps_per_second=sims_steps / seconds,
                      physics_steps_per_second=sims_steps * substeps / seconds,
                      **_evidence(results[loop].counts))
        # Where a control step's time goes, microseconds (medians over the repeats). Batch
        # loop: the rest of `seconds` is the loop's own Python. Native loop: physics is the
        # custom call (its write-back included), rules all the rest of the XLA program.
        record["us_per_control_step"] = {part: 1e6 * statistics.median(v) / args.steps
                                         for part, v in parts[loop].items()}
        record.update(ceiling_steps_per_second=paths[best], ceiling_path=best,
                      ceiling_physics_steps_per_second=paths[best] * substeps,
                      ceiling_by_path=paths, ratio=record["steps_per_second"] / paths[best])
        if short:
            record["ceiling_sims_not_at_end"] = short
        records.append(record)
    return records


def _evidence(counts) -> dict:
    """What the timed episodes did, to show they ran: launches and blown-up episodes, from
    their event counts (P, E, len(EVENTS))."""
    import numpy as np
    from shaper import rules, scoring
    counts = np.asarray(counts)
    return {"launches": int(counts[..., rules.EVENTS.index("launches")].sum()),
            "nan_episodes": int((counts[..., rules.EVENTS.index("nan")] > 0).sum()),
            "score_total": float(scoring.score(counts, scoring.table_weights(SCORE_TABLE)).sum())}


def cpu_plan(args):
    """(population, shapes, substeps) of every cpu record, each measured once."""
    from shaper import scene as scene_lib
    default = scene_lib.Physics().substeps
    plan = [(p, scene_lib.SHAPES, default) for p in args.populations]
    top = max(args.populations)
    if "shapes" in args.studies:
        plan += [(top, STUDY_SHAPES, default), (top, scene_lib.SHAPES, default)]
    if "substeps" in args.studies:
        plan += [(top, scene_lib.SHAPES, s) for s in STUDY_SUBSTEPS]
    seen, unique = set(), []
    for item in plan:
        if item not in seen:
            seen.add(item)
            unique.append(item)
    return unique


def run_cpu(args, report) -> None:
    """Append cpu records to report["results"]."""
    from shaper import scene as scene_lib
    from shaper.sim.cpu import default_threads
    threads = args.threads or (default_threads(),)
    scenes = {}
    for population, shapes, substeps in cpu_plan(args):
        key = (shapes, substeps)
        if key not in scenes:
            scenes[key] = scene_lib.load(dataclasses.replace(scene_lib.Physics(), substeps=substeps),
                                         shapes=shapes)
        for t in threads:
            log(f"cpu: population {population}, {t} threads, {len(shapes)} shapes, "
                f"{substeps} substeps, {args.steps} steps x {args.repeats} ...")
            for r in measure_cpu(scenes[key], t, population, args):
                split = ", ".join(f"{k} {v:.0f}" for k, v in r["us_per_control_step"].items())
                log(f"cpu {r['loop']}: {r['steps_per_second']:,.0f} steps/s "
                    f"({r['physics_steps_per_second']:,.0f} physics), ceiling "
                    f"{r['ceiling_steps_per_second']:,.0f} by {r['ceiling_path']} "
                    f"({r['ratio']:.0%}); per control step, us: {split}; "
                    f"warm-up {r['warmup_seconds']:.1f} s")
                report["results"].append(r)
            write_report(report, args)


# ----------------------------------------------------------------------------- mjx

def _memory(device) -> dict:
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if not stats or "peak_bytes_in_use" not in stats:
        return {}
    return {"peak_bytes_in_use": int(stats["peak_bytes_in_use"])}


def _is_oom(error: Exception) -> bool:
    text = str(error).lower()
    return "resource_exhausted" in text or "out of memory" in text or isinstance(error, MemoryError)


def physics_variant(name: str) -> dict:
    """The shaper.scene.Physics fields a PHYSICS_VARIANTS choice changes ({} for the others)."""
    from shaper import scene as scene_lib
    return {"newton8": dict(solver_iterations=8, ls_iterations=8),
            "before": scene_lib.PHYSICS_BEFORE}.get(name, {})


def variant_model(scene, name: str):
    """The scene's model (its first shape in play) with one MJX_VARIANTS choice changed."""
    import math
    import mujoco
    from shaper import scene as scene_lib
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
    import jax
    return jax.random.uniform(key, (sims, scene.model.nu), minval=-1.0,
                              maxval=1.0) * scene.physics.max_joint_rate


def _seed_keys(seed: int):
    """(rates key, shapes key) of the bare kinds' random draws for `seed`: one derivation, so
    that every kind (and bench_solver.py) draws the same commands for the same seed."""
    import jax
    return jax.random.split(jax.random.key(seed))


def flight_starts(backend, sims: int, seed: int):
    """`bare_flight`'s start states for `sims` simulations of MjxBackend `backend`: episode
    starts (MjxBackend.start: each polygon launched, its shape the launch's), each with fixed
    random joint-rate commands as ctrl. Returns (datas, shapes). scripts/bench_solver.py counts
    the solver's iterations from the same states."""
    import jax
    k_rates, k_shapes = _seed_keys(seed)
    keys = jax.random.split(jax.random.fold_in(k_shapes, 1), sims)
    (_, _, _, starts, shapes), _ = jax.vmap(backend.start)(keys)
    return starts.replace(ctrl=_random_rates(k_rates, backend.scene, sims)), shapes


def mjx_bare(scene, sims: int, args, variant: str = "as_is", picked: bool = False,
             flight: bool = False) -> dict:
    """jit(scan of K = mjx_steps x substeps steps of vmap(mjx.step)) over `sims` datas of the
    scene's model, or of one of its MJX_VARIANTS. `picked`: each simulation a random shape
    whose mesh it picks every control step (MjxBackend's pick), as episodes do. `flight`
    (picked too): the simulations start from episode starts (MjxBackend.start: the polygon
    launched, its shape the launch's) and read the touch sensors every control step."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from mujoco import mjx
    from shaper.sim import collision
    from shaper.sim import mjx as mjx_backend
    from shaper.sim.mjx import MjxBackend
    substeps = scene.physics.substeps
    nstep = args.mjx_steps * substeps
    # The backend's step (the arm's contacts mended), or MJX's own for that variant.
    mjx_step = mjx.step if variant == "mjx_capsule_mesh" else mjx_backend.step
    mj_model = variant_model(scene, variant)
    collision.check_planar(mj_model)
    model = mjx.put_model(mj_model)
    data0 = mjx.make_data(mj_model)
    k_rates, k_shapes = _seed_keys(args.seed)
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
                                length=args.mjx_steps)
            return d.qpos

    if flight:
        datas, shapes = flight_starts(backend, sims, args.seed)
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
                                           length=args.mjx_steps)
            return jnp.concatenate([d.qpos, touched[:, None]], axis=-1)

    compiled = {}

    def call():
        # The first call traces and compiles (ahead of time, to read the executable's memory
        # needs); later calls reuse it, as jax.jit's own cache would.
        if "run" not in compiled:
            compiled["run"] = jax.jit(run).lower(model, datas).compile()
        return compiled["run"](model, datas)

    record = _time_first_and_steady(call, sims * args.mjx_steps, substeps, args.repeats)
    qpos = np.asarray(record.pop("last"))
    record["nan_sims"] = int((~np.isfinite(qpos).all(axis=-1)).sum())
    record.update(_executable_memory(compiled["run"], sims))
    if args.profile:
        record["profile"] = profiled(call, compiled["run"], args.mjx_steps)
    return record


def profiled(call, compiled, steps: int) -> dict:
    """One more call under jax.profiler: its kernels' time by source (shaper.profiling)."""
    from shaper import profiling
    try:
        record = profiling.profile_call(call, compiled.as_text(), steps)
    except Exception as e:  # a profiler that cannot run here leaves the timings standing
        record = {"error": f"{type(e).__name__}: {str(e)[:500]}"}
    log("profile: " + profiling.format_profile(record).replace("\n", "\n    "))
    return record


def _executable_memory(compiled, sims: int) -> dict:
    """Device bytes one call of a compiled executable needs: arguments, outputs and scratch."""
    try:
        m = compiled.memory_analysis()
        total = (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
                 - m.alias_size_in_bytes)
    except Exception:  # not every backend reports it
        return {}
    return {"executable_bytes": int(total), "executable_bytes_per_sim": total / sims}


def mjx_episode(scene, sims: int, args, physics: bool = True) -> dict:
    """MjxBackend.run for sims = P agents x E episodes of --mjx-steps control steps. Not
    `physics`: mjx.step left out (the state only moves by the rules' relaunches), to time the
    rest of a control step alone."""
    from shaper import rules
    from shaper.sim.mjx import MjxBackend
    episodes = args.mjx_episodes
    if sims % episodes:
        raise ValueError(f"size {sims} is not a multiple of --mjx-episodes={episodes}")
    policy, params, keys = make_agents(sims // episodes, episodes, args.seed)

    class NoPhysics(MjxBackend):
        def batch_physics(self, shape, data):
            return data.replace(time=data.time + self.scene.physics.substeps * self.model.opt.timestep)

    backend_cls = MjxBackend if physics else NoPhysics
    backend = backend_cls(scene, rules.RulesConfig(observation=BENCH_OBSERVATION))
    phases, compiled = compile_phases(backend, policy, params, keys, args.mjx_steps)
    call = lambda: backend.episodes(policy, params, keys, args.mjx_steps)
    record = _time_first_and_steady(call, sims * args.mjx_steps, scene.physics.substeps,
                                    args.repeats)
    # The jitted call reuses the program compile_phases made: its wait is the phases'.
    record["compile_seconds"] += sum(phases.values())
    record.update(population=sims // episodes, episodes=episodes, **phases,
                  **_evidence(record.pop("last")))
    if args.profile:
        record["profile"] = profiled(call, compiled, args.mjx_steps)
    return record


def compile_phases(backend, policy, params, keys, steps: int) -> tuple:
    """Seconds to trace, lower and compile the episodes' program (the compile a cache hit when
    the persistent cache holds it): where a first call's wait goes. Returns (seconds by phase,
    the compiled program)."""
    import time as time_lib
    t0 = time_lib.perf_counter()
    traced = type(backend).episodes.trace(backend, policy, params, keys, int(steps))
    t1 = time_lib.perf_counter()
    lowered = traced.lower()
    t2 = time_lib.perf_counter()
    compiled = lowered.compile()
    t3 = time_lib.perf_counter()
    return ({"trace_seconds": t1 - t0, "lower_seconds": t2 - t1, "xla_compile_seconds": t3 - t2},
            compiled)


def _time_first_and_steady(call, sim_steps: int, substeps: int, repeats: int) -> dict:
    """First call (compile + run) and the median of `repeats` more; rates from the median."""
    first = timed(call, 1)[0][0]
    times, out = timed(call, repeats)
    seconds = statistics.median(times)
    return {"first_call_seconds": first, "compile_seconds": max(first - seconds, 0.0),
            "seconds": seconds, "times": times, "steps_per_second": sim_steps / seconds,
            "physics_steps_per_second": sim_steps * substeps / seconds, "last": out}


def run_mjx(args, cache_dir, report) -> None:
    """Append mjx records to report["results"], size by size (bare, then episode, per size)."""
    import jax
    from shaper import scene as scene_lib
    device = jax.devices()[0]
    sizes = args.sizes or (MJX_SIZES_GPU if has_gpu() else MJX_SIZES_CPU)
    scene = scene_lib.load()
    peak = _memory(device).get("peak_bytes_in_use", 0)
    for sims in sorted(sizes):
        for kind in args.mjx_kinds:
            log(f"mjx {kind}: {sims} sims, {args.mjx_steps} control steps x "
                f"{scene.physics.substeps} substeps, {args.repeats} repeats ...")
            # bare runs on the default device; episodes shard agents over all of them.
            record = {"backend": "mjx", "kind": kind, "sims": sims, "device": device.device_kind,
                      "devices": 1 if kind == "bare" else len(jax.devices()),
                      "substeps": scene.physics.substeps, "steps": args.mjx_steps,
                      "shapes": list(scene.shapes), "compilation_cache": cache_dir is not None}
            try:
                if kind in ("bare", "bare_picked", "bare_picked_own", "bare_flight"):
                    variant = "mjx_capsule_mesh" if kind == "bare_picked_own" else "as_is"
                    record.update(mjx_bare(scene, sims, args, variant,
                                           picked=kind != "bare", flight=kind == "bare_flight"))
                elif kind in ("episode", "episode_no_physics"):
                    record.update(mjx_episode(scene, sims, args, physics=kind == "episode"))
                else:
                    one = scene_lib.load(scene.physics, shapes=scene.shapes[:1])
                    record.update(mjx_episode(one, sims, args), shapes=list(one.shapes))
                log(f"mjx {kind}: {record['steps_per_second']:,.0f} steps/s "
                    f"({record['physics_steps_per_second']:,.0f} physics), compile "
                    f"{record['compile_seconds']:.1f} s")
            except Exception as e:  # an out-of-memory size (or any failure) is recorded, not fatal
                record["error"] = f"{type(e).__name__}: {str(e)[:2000]}"
                record["out_of_memory"] = _is_oom(e)
                log(f"mjx {kind}: {sims} sims failed: {record['error'][:300]}")
            memory = _memory(device)
            if memory:
                # JAX's peak is the process's since it started and cannot be reset: it measures
                # this record only where this record raised it.
                record.update(memory)
                record["peak_set_here"] = memory["peak_bytes_in_use"] > peak
                if record["peak_set_here"] and "error" not in record:
                    record["peak_bytes_per_sim"] = memory["peak_bytes_in_use"] / sims
                peak = max(peak, memory["peak_bytes_in_use"])
            report["results"].append(record)
            write_report(report, args)
            jax.clear_caches()  # drop this size's executables before the next, larger one
        for variant in (args.variants if sims == min(sizes) else ()):
            log(f"mjx bare, variant {variant}: {sims} sims ...")
            record = {"backend": "mjx", "kind": f"bare:{variant}", "sims": sims,
                      "device": device.device_kind, "devices": 1,
                      "substeps": scene.physics.substeps, "steps": args.mjx_steps,
                      "shapes": [scene.shapes[0]], "compilation_cache": cache_dir is not None}
            try:
                record.update(mjx_bare(scene, sims, args, variant))
                log(f"mjx bare:{variant}: {record['physics_steps_per_second']:,.0f} physics steps/s")
            except Exception as e:
                record["error"] = f"{type(e).__name__}: {str(e)[:2000]}"
                log(f"mjx bare:{variant}: failed: {record['error'][:300]}")
            report["results"].append(record)
            write_report(report, args)
            jax.clear_caches()
    if args.training is not None:
        log(f"mjx training: the {args.training} preset's episodes and generation ...")
        try:
            records = mjx_training(args.training, args)
        except Exception as e:
            records = [{"backend": "mjx", "kind": f"training:{args.training}", "sims": 0,
                        "error": f"{type(e).__name__}: {str(e)[:2000]}"}]
            log(f"mjx training: failed: {records[0]['error'][:300]}")
        report["results"].extend(records)
        write_report(report, args)


def mjx_training(preset: str, args) -> list:
    """Two records at an evolve.py preset's own size, side by side: its episodes alone
    (MjxBackend.episodes with its policy, rules, P agents x E shared episodes of its length, the
    genomes of its strategy's first ask) and its whole generation (training.make_generation:
    ask, those episodes, score, tell), each timed as the bench's other kinds are (first call,
    then the median of --repeats). Rates in control steps of the episodes."""
    import jax
    from shaper import settings, training
    config = settings.preset_config(preset).replace(backend="mjx")
    trainer = training.Trainer(config)
    backend, policy = trainer.backend, trainer.policy
    agents, episodes, steps = (config.strategy.population, config.episodes_per_agent,
                               config.episode_steps)
    sims, substeps = agents * episodes, trainer.scene.physics.substeps
    state = trainer.init()
    k_ask, keys = trainer.generation_keys(0)
    params, _ = trainer.strategy.ask(k_ask, state.strategy)
    base = {"backend": "mjx", "sims": sims, "population": agents, "episodes": episodes,
            "steps": steps, "substeps": substeps, "preset": preset,
            "device": jax.devices()[0].device_kind, "devices": len(jax.devices()),
            "shapes": list(trainer.scene.shapes)}
    phases, compiled = compile_phases(backend, policy, params, keys, steps)
    call = lambda: backend.episodes(policy, params, keys, steps)
    record = dict(base, kind=f"training:{preset}:episodes",
                  **_time_first_and_steady(call, sims * steps, substeps, args.repeats))
    record["compile_seconds"] += sum(phases.values())
    record.update(phases, **_evidence(record.pop("last")))
    if args.profile:
        record["profile"] = profiled(call, compiled, steps)
    records = [record]
    generation, states = training.make_generation([trainer], backend), [state]

    def one_generation():
        states[0] = generation(states)[0][0]
        return states[0]

    record = dict(base, kind=f"training:{preset}:generation",
                  **_time_first_and_steady(one_generation, sims * steps, substeps, args.repeats))
    record.pop("last")
    records.append(record)
    for r in records:
        log(f"mjx {r['kind']}: {r['steps_per_second']:,.0f} steps/s "
            f"({r['physics_steps_per_second']:,.0f} physics), compile {r['compile_seconds']:.1f} s")
    return records


# ----------------------------------------------------------------------------- report

def summary(results) -> dict:
    """Relative costs of the cpu studies: shapes and substeps, at the same population."""
    out = {}
    cpu = [r for r in results if r["backend"] == "cpu"]
    by = {(r["population"], tuple(r["shapes"]), r["substeps"], r["threads"], r["loop"]): r
          for r in cpu}
    from shaper import scene as scene_lib
    default = scene_lib.Physics().substeps
    for (p, shapes, sub, t, loop), r in by.items():
        full = by.get((p, scene_lib.SHAPES, default, t, loop))
        if full is None or r is full:
            continue
        if shapes == STUDY_SHAPES and sub == default:
            out[f"five_shapes_time_factor_p{p}_t{t}_{loop}"] = (
                r["steps_per_second"] / full["steps_per_second"])
        if shapes == scene_lib.SHAPES and sub != default:
            out[f"substeps_{sub}_over_{default}_steps_per_second_p{p}_t{t}_{loop}"] = (
                r["steps_per_second"] / full["steps_per_second"])
    return out


def print_table(results):
    head = (f"{'backend':<7} {'kind':<7} {'sims':>6} {'thr':>3} {'shp':>3} {'sub':>3} "
            f"{'steps/s':>12} {'physics/s':>12} {'ceiling/s':>12} {'ratio':>6} {'path':<13} "
            f"{'compile s':>9} {'B/sim':>9}")
    print(head)
    print("-" * len(head))
    for r in results:
        if "error" in r:
            print(f"{r['backend']:<7} {r['kind']:<7} {r['sims']:>6}  error: {r['error'][:80]}")
            continue
        num = lambda k, f="{:,.0f}": f.format(r[k]) if r.get(k) is not None else "-"
        r = {**r, "bytes_per_sim": r.get("peak_bytes_per_sim", r.get("executable_bytes_per_sim")),
             "kind": r.get("loop", r["kind"])}
        print(f"{r['backend']:<7} {r['kind']:<7} {r['sims']:>6} {r.get('threads', '-'):>3} "
              f"{len(r['shapes']):>3} {r['substeps']:>3} {num('steps_per_second'):>12} "
              f"{num('physics_steps_per_second'):>12} {num('ceiling_steps_per_second'):>12} "
              f"{num('ratio', '{:.0%}'):>6} {r.get('ceiling_path', '-'):<13} "
              f"{num('compile_seconds', '{:.1f}'):>9} {num('bytes_per_sim'):>9}")
    print("steps: control steps (1/120 s) of one simulation, summed over simulations; "
          "physics = steps x substeps; B/sim: device memory per simulation (peak where JAX "
          "reports one, else the executable's needs)", flush=True)


def main(argv=None) -> int:
    args = parse_args(argv)
    cache_dir = configure_cache(args)
    backend = args.backend
    if backend == "auto":
        backend = "all" if has_gpu() else "cpu"
    machine = machine_info()
    settings = {**{k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()},
                "backend": backend, "compilation_cache_dir": cache_dir,
                "score_table": SCORE_TABLE, "policy": "28-100-3 linear, genomes uniform in [-1, 1]",
                "ceiling_state": "model defaults, ctrl 0 (no rules, no relaunches)",
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    log(f"{machine['cpu_count']} cpus ({machine['usable_cores']} usable), jax on "
        f"{machine['device_kind']}, load average {machine['load_average']}; backend {backend}")
    report = {"machine": machine, "settings": settings, "results": [], "summary": {}}
    if backend in ("cpu", "all"):
        resolve_native(args)
        report["settings"].update(loops=list(args.loops), ceiling_paths=list(args.ceiling_paths))
        run_cpu(args, report)
    if backend in ("mjx", "all"):
        run_mjx(args, cache_dir, report)
    machine["load_average_after"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    report["summary"] = summary(report["results"])
    print_table(report["results"])
    for k, v in report["summary"].items():
        print(f"{k}: {v:.3f}")
    write_report(report, args, final=True)
    return 0


def write_report(report, args, final: bool = False):
    """Write the JSON (after every record too, so a run cut short keeps what it measured)."""
    if not args.json:
        return
    path = pathlib.Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    report["complete"] = final
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    tmp.replace(path)
    if final:
        log(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
