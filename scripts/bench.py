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

The measuring is shaper.bench's (cpu.py, mjx.py, training.py; report.py the table and JSON);
this script parses the flags and prints.

mjx records: "bare" is jit(scan(vmap(step))) of the backend's step (shaper.sim.mjx.step: mjx.step
with the arm's contacts mended) over N copies of the scene's data, no rules;
"episode" is MjxBackend.run (policy and rules) for N = P agents x E episodes. compile_seconds
is the first call minus the steady-state median.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from shaper.bench.choices import (CEILING_PATHS, CPU_POPULATIONS, LOOPS, MJX_KINDS,  # noqa: E402
                                  MJX_SIZES_CPU, MJX_SIZES_GPU, MJX_VARIANTS, STUDIES)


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


def configure_cache(args) -> str | None:
    """JAX's persistent compilation cache with every compile stored (where JAX runs on a GPU:
    shaper.cache says why not on the CPU), or off with --no-cache."""
    import jax
    if args.no_cache:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    from shaper.cache import enable_compilation_cache
    return enable_compilation_cache(args.cache_dir, every_compile=True)


def main(argv=None) -> int:
    args = parse_args(argv)
    # The measuring modules load MuJoCo and JAX: after the flags, which parse without them.
    from shaper.bench.common import SCORE_TABLE, Settings, has_gpu, load_average, log, machine_info
    from shaper.bench.report import print_table, summary, write_report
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
    bench = Settings.of(args)
    if backend in ("cpu", "all"):
        from shaper.bench.cpu import cpu_records, resolve_native
        try:
            resolve_native(bench)
        except ValueError as e:
            raise SystemExit(str(e)) from None
        report["settings"].update(loops=list(bench.loops), ceiling_paths=list(bench.ceiling_paths))
        for records in cpu_records(bench):
            report["results"].extend(records)
            write_report(report, args.json)
    if backend in ("mjx", "all"):
        from shaper.bench.mjx import mjx_records
        from shaper.bench.training import training_or_error
        for record in mjx_records(bench, cache_dir):
            report["results"].append(record)
            write_report(report, args.json)
        if args.training is not None:
            report["results"].extend(training_or_error(args.training, bench))
            write_report(report, args.json)
    machine["load_average_after"] = load_average()
    report["summary"] = summary(report["results"])
    print_table(report["results"])
    for k, v in report["summary"].items():
        print(f"{k}: {v:.3f}")
    write_report(report, args.json, final=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
