"""What the run tests share: small settings, the run directory's files, evolve.py in a
subprocess or in this process, and damage done to a checkpoint."""

import pathlib
import subprocess
import sys

import numpy as np

from shaper import metrics
from helpers import script_module

ROOT = pathlib.Path(__file__).resolve().parent.parent
TINY = dict(population=6, parents=2, generations=4, episode_steps=120, curriculum="schedule",
            schedule=(2, 1, 1), window=2, checkpoint_every=2)
# Smaller still, for the run-directory tests: what they check does not need learning.
SMALL = dict(population=4, parents=2, generations=5, episode_steps=40, curriculum="single",
             window=2, checkpoint_every=2, backend="cpu")


def rows(path):
    """metrics.csv rows without the wall-clock columns."""
    skip = {"wall_seconds", "steps_per_second", "physics_steps_per_second"}
    return [{k: v for k, v in r.items() if k not in skip} for r in metrics.read_metrics(path / "metrics.csv")]


def final(path):
    with np.load(path / "checkpoints" / "latest.npz") as z:
        return {k: z[k] for k in z.files}


def assert_same_final(a, b):
    """The same latest checkpoint arrays, every one."""
    fa, fb = final(a), final(b)
    assert sorted(fa) == sorted(fb)
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


def evolve_script(*args, final_flights=0, **kw):
    """scripts/evolve.py in a subprocess; by default without the champion's closing held-out
    flights (what these tests check does not need them)."""
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "evolve.py"), *args,
                           "--final-flights", str(final_flights)],
                          capture_output=True, text=True, cwd=ROOT, **kw)


def evolve_module():
    """scripts/evolve.py as a module, to run its main() in this process (with a fake backend)."""
    return script_module("evolve")


def truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def garble(path):
    path.write_bytes(np.random.default_rng(0).bytes(max(path.stat().st_size, 64)))
