#!/usr/bin/env python3
"""Train the arm with PPO through Brax on the MJX environment (shaper.env): the gradient baseline.

    python scripts/ppo.py                              # gpu preset where JAX sees a GPU, else a CPU smoke run
    python scripts/ppo.py --steps 100000000 --seed 1 --out runs/ppo-s1
    python scripts/evaluate.py --checkpoint runs/ppo-s1 # held out, like any champion

Needs the rl extra (pip install -e '.[rl]'). Writes a run directory (config.json, metrics.csv
with a row per evaluation, checkpoints/, champion.{npz,json}); see shaper/ppo.py. --steps is
the budget of simulated control steps, the same count as evolution's (population x episodes x
episode steps a generation). Bad settings print one line naming the value and exit 2.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from shaper.usage import script  # noqa: E402

# The stage settings with a flag of their own (each by its short name, as evolve.py's); any
# other physics, rules or policy setting is given with --set. Every flag's help, metavar and
# checks come from its setting's declaration (PPO's own in shaper.ppo.PPOConfig, the stages'
# in theirs).
STAGE_FLAGS = ("substeps", "gravity", "max_joint_rate", "observation", "frame", "obs_scaling",
               "hidden", "activation")


def default_used(name: str) -> str:
    """What a setting is when its flag is not given, per preset where they differ."""
    from shaper.ppo import PPOConfig, PRESETS
    show = lambda v: "/".join(map(str, v)) if isinstance(v, tuple) else str(v)
    values = {preset: show(PPOConfig().replace(**changes).get(name))
              for preset, changes in PRESETS.items()}
    if len(set(values.values())) == 1:
        return next(iter(values.values()))
    return "presets " + ", ".join(f"{preset} {v}" for preset, v in values.items())


def parse_args(argv=None):
    from shaper import ppo, settings
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", help="gpu or cpu (default: gpu if JAX sees one, else cpu)")
    # Every setting's flag defaults to None: only what is given overrides the preset. A
    # boolean's flag takes true or false, as it always has here.
    for name in ppo.OWN_SETTINGS + STAGE_FLAGS:
        stage, field = ppo.setting_key(name)
        options = settings.flag_options(settings.declaration(f"{stage}.{field}" if stage else field,
                                                             ppo.PPOConfig), default_used(name))
        if options.pop("action", None):
            options["metavar"] = "{true,false}"
        p.add_argument("--" + name.replace("_", "-"), dest=name, **options)
    p.add_argument("--set", action="append", default=[], metavar="SETTING=VALUE",
                   help="any physics, rules or policy setting, by its dotted name or its "
                        "flag's (repeatable), e.g. physics.joint_gain=0.5 or rules.count_per_step=true")
    p.add_argument("--out", help="run directory (default runs/ppo-<preset>-<time>)")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def convert(flag: str, text: str, default):
    """A flag's text as the type of its setting's `default` (settings.value_like)."""
    from shaper.settings import UsageError, value_like
    try:
        return value_like(default, text, flag)
    except ValueError:
        raise UsageError(f"{flag}={text!r}: not a valid value (like {default!r})") from None


def build_config(args):
    from shaper import ppo
    from shaper.settings import UsageError
    from shaper.sim import gpu_available
    preset = args.preset or ("gpu" if gpu_available() else "cpu")
    if preset not in ppo.PRESETS:
        raise UsageError(f"--preset={preset!r}: choose one of {tuple(ppo.PRESETS)}")
    default = ppo.PPOConfig()
    given = {name: convert("--" + name.replace("_", "-"), getattr(args, name), default.get(name))
             for name in ppo.OWN_SETTINGS + STAGE_FLAGS if getattr(args, name) is not None}
    for spec in args.set:
        name, sep, text = spec.partition("=")
        if not sep:
            raise UsageError(f"--set={spec!r}: write SETTING=VALUE, e.g. physics.joint_gain=0.5")
        name = name.strip().replace("-", "_")
        if ppo.setting_key(name) in {ppo.setting_key(g) for g in given}:
            raise UsageError(f"--set={spec!r}: {name} is given twice")
        given[name] = convert(f"--set={name}", text.strip(), default.get(name))
    return preset, default.replace(**ppo.PRESETS[preset]).replace(**given)


@script("ppo.py")
def main(argv=None) -> int:
    args = parse_args(argv)
    from shaper.cache import enable_compilation_cache
    enable_compilation_cache()
    from shaper import ppo
    from shaper.checkpoints import read_checkpoint
    from shaper.settings import UsageError
    why = ppo.missing_brax()
    if why:
        print(f"ppo.py: error: {why}", file=sys.stderr)
        return 2
    try:
        preset, config = build_config(args)
        out = pathlib.Path(args.out or f"runs/ppo-{preset}-{time.strftime('%Y%m%d-%H%M%S')}")
        ppo.prepare(out)
    except UsageError as e:
        print(f"ppo.py: error: {e}", file=sys.stderr)
        return 2
    import jax
    print(f"shaper ppo: {config.steps:,} steps, {config.num_envs} envs x {config.episode_steps}-step "
          f"episodes, table {config.table}, {config.evals} evaluations of {config.eval_envs} "
          f"episodes, on {jax.devices()[0].platform} -> {out}", flush=True)
    t0 = time.perf_counter()
    try:
        row = ppo.train(config, out, progress=not args.no_progress)
    except UsageError as e:
        print(f"ppo.py: error: {e}", file=sys.stderr)
        return 2
    print(f"{out}: {row['env_steps']:,} steps, eval reward {row['eval_reward']:.1f}, target wall "
          f"{100 * row['share_target_wall']:.1f} % of {row['flights']:.1f} flights an episode; "
          f"champion {out / 'champion.json'}")
    best = out / "checkpoints" / "best.json"
    if best.exists():
        _, info, _ = read_checkpoint(best)
        print(f"best evaluation {info['generation']} at {info['env_steps']:,} steps, eval reward "
              f"{info['score']:.1f}: {best}")
    print(f"done in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
