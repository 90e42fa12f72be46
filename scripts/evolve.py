#!/usr/bin/env python3
"""Evolve SHAPER arms: the paper's GA and milestone curriculum (or another strategy).

    python scripts/evolve.py                      # picks the backend and a preset that fits it
    python scripts/evolve.py --preset paper       # 16 agents, 700 generations of 7,200 steps
    python scripts/evolve.py --resume runs/x      # continue a killed run (or sweep)
    python scripts/evolve.py --resume runs/x --generations 800   # ... or extend a finished one
    python scripts/evolve.py --start-from runs/x --substeps 6 --out runs/y   # a new run from
                                                  # runs/x's champion, under other settings
    python scripts/evolve.py --preset paper --seeds 5 --vary curriculum=schedule,single --out runs/fig8
                                                  # a sweep: 10 runs stepped together, one
                                                  # directory each under runs/fig8

Bad settings print one line naming the value and what is valid, exit with status 2 and
change no file.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from shaper.usage import script  # noqa: E402


def default_used(name: str) -> str | None:
    """What a setting is when its flag is not given: the preset's value (RunConfig's where the
    preset sets none), per preset where they differ. None for what is not a setting."""
    from shaper import settings
    try:
        dotted = settings.setting_name(name)
    except settings.UsageError:
        return None
    def show(v):
        if isinstance(v, tuple):
            return (",".join if dotted == "curriculum.schedule" else "/".join)(map(str, v)) or "empty"
        return "none" if v is None else str(v)
    values = {preset: show(settings.preset_config(preset).get(dotted))
              for preset in settings.PRESETS}
    if len(set(values.values())) == 1:
        return next(iter(values.values()))
    return "presets " + ", ".join(f"{preset} {v}" for preset, v in values.items())


# Settings whose flags say more than the setting: --schedule (the mode too, and the
# generations), --plateau and --single (the mode). Every other setting has its own flag,
# made from its declaration (settings.flag_options).
OWN_FLAGS = ("curriculum.mode", "curriculum.schedule")


def setting_flags() -> dict:
    """{dest: dotted name} of the flags made from the settings' declarations."""
    from shaper import settings
    return {settings.short_name(n): n for n in settings.NAMES if n not in OWN_FLAGS}


def parse_args(argv=None):
    from shaper import settings
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])

    # Every flag defaults to None: only what is given overrides the preset (and, on --resume,
    # must agree with the run's own settings). Its help shows what is used when it is not given.
    p.add_argument("--preset", help="one of " + ", ".join(settings.PRESETS) + "; default: gpu "
                   "where the backend is mjx on a GPU, else defend")
    p.add_argument("--schedule", help="generations per milestone, e.g. 300,300,100 (fixed "
                   f"schedule; default: {default_used('schedule')})")
    p.add_argument("--plateau", action="store_true",
                   help="switch milestones when the mean score plateaus (the paper's rule); "
                        f"default: curriculum {default_used('curriculum')}")
    p.add_argument("--single", action="store_true", help="one score table for the whole run "
                   "(--single-table)")
    p.add_argument("--seeds", type=int, help="a sweep over this many seeds, from --seed on")
    p.add_argument("--vary", action="append", default=[], metavar="SETTING=V1,V2",
                   help="a sweep over these values of a setting (repeatable; every combination "
                        "runs, times --seeds), e.g. curriculum.mode=schedule,single or "
                        "strategy.eta0=0.05,0.5 (dotted names, or the flags' own)")
    p.add_argument("--set", action="append", default=[], metavar="SETTING=VALUE",
                   help="any setting, by its dotted name or its flag's (repeatable), e.g. "
                        "strategy.mutation=swap or rules.count_per_step=true")
    p.add_argument("--out", help="run directory (default runs/<preset>-<time>)")
    p.add_argument("--resume", help="continue the run (or sweep) in this directory, from its "
                   "newest intact checkpoint; with --generations, extend it")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--final-flights", type=int, default=1000,
                   help="held-out flights the champion flies at the end, for the summary's "
                        "target-wall share (0: none; scripts/evaluate.py does the full evaluation)")
    groups = {}
    for dest, name in setting_flags().items():
        stage = name.partition(".")[0] if "." in name else "run"
        if stage not in groups:
            groups[stage] = p.add_argument_group(f"{stage} settings")
        groups[stage].add_argument(settings.flag_of(name), dest=dest, **settings.flag_options(
            settings.declaration(name), default_used(name)))
    return p.parse_args(argv)


def build_config(args):
    from shaper import settings
    given = {}   # by dotted name
    for dest, name in setting_flags().items():
        value = getattr(args, dest)
        if isinstance(value, str):
            try:
                value = settings.parse_value(name, value.strip())
            except ValueError:
                like = settings.default_of(name)
                like = "/".join(map(str, like)) if isinstance(like, tuple) else like
                raise settings.UsageError(f"{settings.flag_of(name)}={value!r}: not a valid "
                                          f"value (like {like!r})") from None
        if value is not None:
            given[name] = value
    for spec in args.set:
        name, sep, text = spec.partition("=")
        if not sep:
            raise settings.UsageError(f"--set={spec!r}: write SETTING=VALUE, e.g. strategy.eta0=0.05")
        dotted = settings.setting_name(name)
        if dotted in given:
            raise settings.UsageError(f"--set={spec!r}: {dotted} is given twice")
        try:
            given[dotted] = settings.parse_value(dotted, text.strip())
        except ValueError:
            raise settings.UsageError(f"--set={spec!r}: {text!r} is not a valid {name}") from None
    modes = [m for m, on in (("schedule", args.schedule is not None), ("plateau", args.plateau),
                             ("single", args.single)) if on]
    if len(modes) > 1:
        raise settings.UsageError(f"--{' --'.join(modes)}: choose one of --schedule, --plateau, --single")
    if modes:
        given["curriculum.mode"] = modes[0]
    if args.schedule is not None:
        from shaper.evolve.curriculum import parse_schedule
        try:
            given["curriculum.schedule"] = parse_schedule(args.schedule)
        except ValueError as e:
            raise settings.UsageError(f"--schedule={args.schedule!r}: {e}") from None
        given.setdefault("generations", sum(given["curriculum.schedule"]))
    if args.single_table is not None and not args.single:
        given["curriculum.mode"] = "single"
    if args.resume is not None:
        return None, given
    backend = given.get("backend", "auto")  # an unknown one is named by RunConfig below
    preset = args.preset or default_preset(backend)
    if preset not in settings.PRESETS:
        raise settings.UsageError(f"--preset={preset!r}: choose one of {tuple(settings.PRESETS)}")
    return preset, settings.preset_config(preset).replace(**given)


def default_preset(backend: str) -> str:
    """The bare run's preset: `gpu` where the backend is mjx on a GPU, else `defend` (what
    defends, learned in about 7 minutes on 2 cores: docs/history.md section 2d). An unknown
    backend is named later, by RunConfig."""
    from shaper import sim
    on_gpu = sim.gpu_available() and backend in sim.BACKENDS and sim.resolve(backend) == "mjx"
    return "gpu" if on_gpu else "defend"


def refresh_plot(out: pathlib.Path):
    """The run's scores.png, redrawn after the generations that checkpoint."""
    from shaper import plots
    plots.scores_png(out, out / "scores.png")


@script("evolve.py")
def main(argv=None) -> int:
    args = parse_args(argv)
    from shaper.cache import enable_compilation_cache
    enable_compilation_cache()
    from shaper import metrics, settings, sim, sweeps, training
    if args.final_flights < 0:
        raise settings.UsageError(f"--final-flights={args.final_flights}: must be >= 0 (0: none)")
    preset, config = build_config(args)
    if args.resume is not None:
        out = pathlib.Path(args.resume)
        names = sweeps.read_sweep(out)
        if args.vary or args.seeds is not None:
            raise settings.UsageError(f"--resume {str(out)!r}: --vary and --seeds belong to "
                                      "the sweep's start; resume it with no settings")
        # The run's directory and preset are its own (config.json): a resume goes on in
        # place with them, so another --out or a --preset is refused, not ignored.
        if args.out is not None and pathlib.Path(args.out).resolve() != out.resolve():
            raise settings.UsageError(f"--resume {str(out)!r} --out {args.out!r}: a resume "
                                      "writes the run's own directory; drop --out")
        if args.preset is not None:
            raise settings.UsageError(f"--resume {str(out)!r} --preset {args.preset!r}: a run's "
                                      "preset is in its config.json; resume with the run's own "
                                      "settings (drop --preset)")
        outs = [out / n for n in names] if names else [out]
        given, configs, resume = config, [None] * len(outs), True   # each run's own
    else:
        out = pathlib.Path(args.out or f"runs/{preset}-{time.strftime('%Y%m%d-%H%M%S')}")
        names = []
        if args.seeds is not None or args.vary:
            if args.seeds is not None and args.seeds < 1:
                raise settings.UsageError(f"--seeds={args.seeds}: must be an integer >= 1")
            vary = [sweeps.parse_vary(v) for v in args.vary]
            seeds = range(config.seed, config.seed + (args.seeds or 1))
            sweep = sweeps.sweep_configs(config, seeds, vary)
            names, configs = list(sweep), list(sweep.values())
            if out.exists() and any(out.iterdir()):
                raise settings.UsageError(f"--out {str(out)!r} exists and is not empty: "
                                          "choose a new directory for the sweep")
            outs = [out / n for n in names]
        else:
            configs, outs = [config], [out]
        resume = False
    # Checks and locks all before writing. Flags given with --resume must be the run's
    # own, but --generations may extend it.
    runs = training.open_runs(configs, outs, resume=resume, settings=given if resume else None,
                              refresh_plot=refresh_plot)
    configs = [r.config for r in runs]
    if names and not resume:
        sweeps.write_sweep(out, dict(zip(names, configs)), vary)
    c = configs[0]
    backend = sim.resolve(c.backend)
    what = (f"{len(configs)} runs of " if len(configs) > 1 else "")
    start = (f", starting from {c.start_from!r} ({c.start_genome})"
             if c.start_from is not None and not resume else "")
    print(f"shaper: {what}{c.strategy.population} agents x {c.episodes_per_agent} episodes x "
          f"{c.episode_steps} steps, {c.generations} generations, strategy "
          f"{c.strategy.name}, curriculum {c.curriculum.mode}, backend {backend}{start}"
          f"{' (resuming)' if resume else ''} -> {out}", flush=True)
    t0 = time.perf_counter()
    try:
        training.train_runs(runs, progress=not args.no_progress)
    except training.RunFailed as e:
        print(f"evolve.py: error: {e}", file=sys.stderr)
        return 1
    for o in outs:
        rows = metrics.read_metrics(o / "metrics.csv")
        last = rows[-1] if rows else {}
        share = metrics.outcome_share(last) if last else float("nan")
        target = (f"{share:.1%} of its flights to the target wall" if not math.isnan(share)
                  else "no flight of its last generation completed")
        print(f"{o}: generation {last.get('generation')}, best {float(last.get('best', 'nan')):.1f}, "
              f"mean {float(last.get('mean', 'nan')):.1f} ({last.get('milestone')}), {target}; "
              f"champion {o / 'champion.json'}, plot {o / 'scores.png'}")
    print(f"done in {time.perf_counter() - t0:.0f} s", flush=True)
    from shaper import results
    for o in outs:
        t1 = time.perf_counter()
        record = results.choose_champion(o, backend=backend)
        if record:
            print(f"{o}: {results.choice_line(record)} ({time.perf_counter() - t1:.0f} s)",
                  flush=True)
    if args.final_flights:
        from shaper import evaluate, report
        for o in outs:
            if not (o / "champion.json").exists():
                continue
            config = evaluate.closing_config(args.final_flights, backend)
            t1 = time.perf_counter()
            stats = report.policy_stats(evaluate.evaluate_checkpoint(o, config), "champion")
            if not stats["flights"]:
                print(f"{o}: champion held out: no flight completed", flush=True)
                continue
            share = lambda e: (f"{stats['outcomes'][e]:.1%} [{stats['intervals'][e][0]:.1%}-"
                               f"{stats['intervals'][e][1]:.1%}] {e.replace('_', ' ')}")
            print(f"{o}: champion held out on {stats['flights']} flights: "
                  + ", ".join(map(share, ("target_wall", "goal_box", "cannon", "safe_wall")))
                  + f" (evaluate.py --flights {args.final_flights}: "
                  f"{time.perf_counter() - t1:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
