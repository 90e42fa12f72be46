"""Sweeps: many runs of one base setting, stepped together, one directory each.

A sweep directory holds sweep.json (its run names and what varied) and one run directory per
run; `--vary SETTING=V1,V2` and `--seeds N` make the runs (sweep_configs)."""

from __future__ import annotations

import dataclasses
import itertools
import json
import pathlib

from shaper.rundir import atomic_write
from shaper.settings import RunConfig, UsageError, first_difference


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
    converted to the RunConfig field's type (tuples split on '/': 'schedule=300/300/100')."""
    fields = {f.name: f for f in dataclasses.fields(RunConfig)}
    name, sep, values = spec.partition("=")
    name = name.strip().replace("-", "_")
    if not sep or not values:
        raise UsageError(f"--vary={spec!r}: write SETTING=VALUE[,VALUE...], e.g. curriculum=schedule,single")
    if name not in fields or name in ("seed",):
        valid = sorted(set(fields) - {"seed"})
        raise UsageError(f"--vary={spec!r}: {name!r} is not a setting that can vary; "
                         f"use --seeds for seeds, or one of {valid}")
    default = fields[name].default
    def convert(text):
        try:
            if isinstance(default, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                return text.lower() in ("true", "1")
            if isinstance(default, tuple):
                return tuple(int(x) for x in text.split("/"))
            return type(default)(text)
        except ValueError:
            raise UsageError(f"--vary={spec!r}: {text!r} is not a valid {name} "
                             f"(like {default!r})") from None
    return name, [convert(v.strip()) for v in values.split(",")]


def sweep_configs(base: RunConfig, seeds, vary=()) -> dict:
    """{run name: RunConfig} of every combination of the `vary` settings and the seeds.
    A run name lists what differs from `base`, e.g. 'curriculum=single-seed=3'."""
    names = [n for n, _ in vary]
    if len(set(names)) != len(names):
        raise UsageError(f"--vary names a setting twice: {names}")
    runs = {}
    for combo in itertools.product(*[values for _, values in vary]):
        for seed in seeds:
            settings = dict(zip(names, combo), seed=int(seed))
            if settings.get("curriculum") == "schedule" and "schedule" in settings:
                settings.setdefault("generations", sum(settings["schedule"]))
            try:
                config = dataclasses.replace(base, **settings)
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
    return json.loads(path.read_text())["runs"]
