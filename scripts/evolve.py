#!/usr/bin/env python3
"""Evolve SHAPER arms: the paper's GA and milestone curriculum (or another strategy).

    python scripts/evolve.py                      # picks the backend and a preset that fits it
    python scripts/evolve.py --preset paper       # 16 agents, 700 generations of 7,200 steps
    python scripts/evolve.py --resume runs/x      # continue a killed run

Bad settings print one line naming the value and what is valid, exit with status 2 and
change no file.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    # Every flag defaults to None: only what is given overrides the preset (and, on --resume,
    # must agree with the run's own settings).
    add = lambda name, **kw: p.add_argument(name, default=None, **kw)
    add("--preset", choices=None, help="paper, cpu or gpu; default: gpu if JAX sees one, else cpu")
    add("--population", type=int, help="agents per generation")
    add("--parents", type=int, help="agents kept each generation (truncation selection)")
    add("--generations", type=int)
    add("--episode-steps", type=int, help="control steps per episode (120 a second)")
    add("--episodes-per-agent", type=int, help="episodes each agent's score averages over")
    add("--crossover", help="uniform, single_point or average")
    add("--strategy", help="ga, openes or cmaes")
    add("--schedule", help="generations per milestone, e.g. 300,300,100 (fixed schedule)")
    p.add_argument("--plateau", action="store_true",
                   help="switch milestones when the mean score plateaus (the paper's rule)")
    p.add_argument("--single", action="store_true", help="one score table for the whole run")
    add("--single-table", help="the table of --single: all, contact, safe_wall or goal_box")
    add("--window", type=int, help="the plateau rule's window in generations")
    add("--seed", type=int)
    add("--backend", help="auto, mjx or cpu")
    add("--threads", type=int, help="cpu backend threads (0: all cores)")
    add("--substeps", type=int, help="physics steps per 1/120 s control step")
    add("--gravity", type=float, help="m/s^2 (the original 5, the paper 10)")
    add("--max-joint-rate", type=float, help="rad/s")
    add("--checkpoint-every", type=int)
    add("--out", help="run directory (default runs/<preset>-<time>)")
    add("--resume", help="continue the run in this directory")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def build_config(args):
    from shaper import run
    given = {}
    for name in ("population", "parents", "generations", "episode_steps", "episodes_per_agent",
                 "crossover", "strategy", "window", "seed", "backend", "threads", "substeps",
                 "gravity", "max_joint_rate", "checkpoint_every", "single_table"):
        value = getattr(args, name)
        if value is not None:
            given[name] = value
    modes = [m for m, on in (("schedule", args.schedule is not None), ("plateau", args.plateau),
                             ("single", args.single)) if on]
    if len(modes) > 1:
        raise run.UsageError(f"--{' --'.join(modes)}: choose one of --schedule, --plateau, --single")
    if modes:
        given["curriculum"] = modes[0]
    if args.schedule is not None:
        from shaper.evolve.curriculum import parse_schedule
        try:
            given["schedule"] = parse_schedule(args.schedule)
        except ValueError as e:
            raise run.UsageError(f"--schedule={args.schedule!r}: {e}") from None
        given.setdefault("generations", sum(given["schedule"]))
    if args.single_table is not None and not args.single:
        given["curriculum"] = "single"
    if args.resume is not None:
        return None, given
    backend = given.get("backend", "auto")  # an unknown one is named by RunConfig below
    preset = args.preset or ("gpu" if backend in run.BACKENDS and run.resolve_backend(backend) == "mjx"
                             else "cpu")
    if preset not in run.PRESETS:
        raise run.UsageError(f"--preset={preset!r}: choose one of {tuple(run.PRESETS)}")
    settings = {**run.PRESETS[preset], **given}
    return preset, run.RunConfig(**settings)


def main(argv=None) -> int:
    args = parse_args(argv)
    from shaper.cache import enable_compilation_cache
    enable_compilation_cache()
    from shaper import run
    try:
        preset, config = build_config(args)
        if args.resume is not None:
            out = pathlib.Path(args.resume)
            stored = run.prepare_run_dir(out, None, resume=True)
            if config:  # flags given with --resume must match the run
                mismatch = {k: v for k, v in config.items() if getattr(stored, k) != v}
                if mismatch:
                    k, v = next(iter(mismatch.items()))
                    raise run.UsageError(f"--resume {str(out)!r}: the run has {k}={getattr(stored, k)!r}, "
                                         f"not {v!r}; resume with the run's own settings")
            config, resume = stored, True
        else:
            out = pathlib.Path(args.out or f"runs/{preset}-{time.strftime('%Y%m%d-%H%M%S')}")
            run.prepare_run_dir(out, config, resume=False)
            resume = False
    except run.UsageError as e:
        print(f"evolve.py: error: {e}", file=sys.stderr)
        return 2
    backend = run.resolve_backend(config.backend)
    print(f"shaper: {config.population} agents x {config.episodes_per_agent} episodes x "
          f"{config.episode_steps} steps, {config.generations} generations, strategy "
          f"{config.strategy}, curriculum {config.curriculum}, backend {backend}"
          f"{' (resuming)' if resume else ''} -> {out}", flush=True)
    t0 = time.perf_counter()
    trainer, state = run.train(config, out, resume=resume, progress=not args.no_progress)
    rows = run.read_metrics(out / "metrics.csv")
    last = rows[-1] if rows else {}
    print(f"done in {time.perf_counter() - t0:.0f} s: generation {last.get('generation')}, "
          f"best {float(last.get('best', 'nan')):.1f}, mean {float(last.get('mean', 'nan')):.1f} "
          f"({last.get('milestone')}); champion: {out / 'champion.json'}; plot: {out / 'scores.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
