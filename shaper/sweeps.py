"""Sweeps: many runs of one base setting, stepped together, one directory each.

A sweep directory holds sweep.json (its run names and what varied) and one run directory per
run; `--vary SETTING=V1,V2` and `--seeds N` make the runs (sweep_configs)."""

from __future__ import annotations

import itertools
import json
import pathlib

from shaper.files import atomic_write, read_json
from shaper.settings import RunConfig, UsageError, default_of, first_difference, parse_value, setting_name


def check_shared(configs):
    """Raise UsageError unless the runs can be stepped together through one batched call (they
    share settings.SHARED_SETTINGS)."""
    differ = first_difference(list(configs))
    if differ:
        name, a, b = differ
        raise UsageError(f"{name.replace('_', '-')}: runs stepped together must share it, "
                         f"but one has {a!r} and another {b!r}")


def parse_vary(spec: str) -> tuple:
    """'curriculum=schedule,single' -> ('curriculum', ['schedule', 'single']), each value
    converted to the setting's type (tuples split on '/': 'schedule=300/300/100'). A setting
    is named by its short name or its dotted one ('strategy.eta0=0.05,0.5'); the name is
    returned as given (it labels the runs)."""
    name, sep, values = spec.partition("=")
    name = name.strip()
    if not sep or not values:
        raise UsageError(f"--vary={spec!r}: write SETTING=VALUE[,VALUE...], e.g. curriculum=schedule,single")
    if name.replace("-", "_") == "seed":
        raise UsageError(f"--vary={spec!r}: use --seeds for seeds")
    try:
        field = setting_name(name)
    except UsageError as e:
        raise UsageError(f"--vary={spec!r}: {e}") from None

    def convert(text):
        try:
            return parse_value(field, text)
        except ValueError:
            raise UsageError(f"--vary={spec!r}: {text!r} is not a valid {name} "
                             f"(like {default_of(field)!r})") from None
    return name, [convert(v.strip()) for v in values.split(",")]


def sweep_configs(base: RunConfig, seeds, vary=()) -> dict:
    """{run name: RunConfig} of every combination of the `vary` settings and the seeds.
    A run name lists what differs from `base`, e.g. 'curriculum=single-seed=3'."""
    names = [n for n, _ in vary]
    fields = [setting_name(n) for n in names]
    if len(set(fields)) != len(fields):
        raise UsageError(f"--vary names a setting twice: {names}")
    runs = {}
    for combo in itertools.product(*[values for _, values in vary]):
        for seed in seeds:
            settings = dict(zip(names, combo), seed=int(seed))
            changes = dict(zip(fields, combo), seed=int(seed))
            if changes.get("curriculum.mode") == "schedule" and "curriculum.schedule" in changes:
                changes.setdefault("generations", sum(changes["curriculum.schedule"]))
            try:
                config = base.replace(**changes)
            except UsageError as e:
                raise UsageError(f"run {settings}: {e}") from None
            label = "-".join(f"{k}={'/'.join(map(str, v)) if isinstance(v, tuple) else v}"
                             for k, v in settings.items())
            runs[label] = config
    return runs


def write_sweep(out: pathlib.Path, runs: dict, vary=()):
    """sweep.json: the run names (subdirectories of `out`) and what varied, for --resume."""
    out.mkdir(parents=True, exist_ok=True)
    meta = {"runs": list(runs), "vary": {n: list(v) for n, v in vary}}
    atomic_write(out / "sweep.json", json.dumps(meta, indent=1).encode())


def read_sweep(out: pathlib.Path) -> list:
    path = pathlib.Path(out) / "sweep.json"
    if not path.exists():
        return []
    d = read_json(path, "sweep file")
    runs = d.get("runs") if isinstance(d, dict) else None
    if not (isinstance(runs, list) and all(isinstance(r, str) and r for r in runs)):
        raise UsageError(f"sweep file {str(path)!r} is damaged: it lists no runs")
    return runs
