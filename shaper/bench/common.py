"""What every bench shares: its settings, the machine it ran on, the agents it runs (the paper's
network, random genomes) and the timing rule (first call, then the median of the repeats)."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import os
import pathlib
import platform
import statistics
import time

import jax
import numpy as np

from shaper import policy as policy_lib
from shaper import rules, scoring
from shaper.bench import choices
from shaper.sim.cpu import default_threads

SCORE_TABLE = "all"
# The paper's inputs (28-100-3), as BENCHMARKS.md measured them, whatever new runs default to.
BENCH_OBSERVATION = "paper"


@dataclasses.dataclass
class Settings:
    """What a bench measures (scripts/bench.py's flags of the same names). None: the default
    of the machine (threads: the usable cores; loops, ceiling_paths: every one that runs here;
    sizes: MJX's sizes for this device)."""

    repeats: int = 3
    seed: int = 0
    # cpu backend
    steps: int = 2400
    populations: tuple = choices.CPU_POPULATIONS
    threads: tuple | None = None
    studies: tuple = choices.STUDIES
    loops: tuple | None = None
    ceiling_paths: tuple | None = None
    rollout_chunk: int = 120
    # mjx backend
    sizes: tuple | None = None
    mjx_steps: int = 200
    mjx_episodes: int = 1
    mjx_kinds: tuple = ("bare", "episode")
    variants: tuple = ("no_contacts",)
    training: str | None = None
    profile: bool = False

    @classmethod
    def of(cls, namespace) -> Settings:
        """The settings of an object with these attributes (parsed flags); others ignored."""
        return cls(**{f.name: getattr(namespace, f.name) for f in dataclasses.fields(cls)
                      if hasattr(namespace, f.name)})


def log(msg: str):
    print(f"bench: {msg}", flush=True)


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


def load_average() -> list | None:
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def machine_info() -> dict:
    """The machine a bench ran on: cores, CPU, JAX's devices and the libraries' versions."""
    import mujoco
    devices = jax.devices()
    return {
        "cpu_count": os.cpu_count(),
        "usable_cores": default_threads(),
        "cpu_model": _cpu_model(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "load_average": load_average(),
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in devices],
        "device_kind": devices[0].device_kind,
        "versions": {"mujoco": mujoco.__version__, "mujoco-mjx": _version("mujoco-mjx"),
                     "jax": jax.__version__, "jaxlib": _version("jaxlib"),
                     "numpy": _version("numpy")},
    }


def has_gpu() -> bool:
    return jax.default_backend() != "cpu"


def make_agents(population: int, episodes: int, seed: int):
    """The paper's network, `population` random genomes (P, G) and `episodes` keys (E,)."""
    config = policy_lib.PolicyConfig(inputs=len(rules.OBSERVATIONS[BENCH_OBSERVATION]))
    k_pop, k_eps = jax.random.split(jax.random.key(seed))
    params = policy_lib.init_population(config, k_pop, population)
    keys = jax.random.split(k_eps, episodes)
    return policy_lib.make_policy(config), jax.block_until_ready(params), keys


def bench_rules() -> rules.RulesConfig:
    """The rules the bench's episodes run under: the paper's inputs."""
    return rules.RulesConfig(observation=BENCH_OBSERVATION)


def timed(fn, repeats: int):
    """Call fn() `repeats` times, blocking on what it returns. Returns (seconds, last return)."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return times, out


def time_first_and_steady(call, sim_steps: int, substeps: int, repeats: int) -> dict:
    """First call (compile + run) and the median of `repeats` more; rates from the median."""
    first = timed(call, 1)[0][0]
    times, out = timed(call, repeats)
    seconds = statistics.median(times)
    return {"first_call_seconds": first, "compile_seconds": max(first - seconds, 0.0),
            "seconds": seconds, "times": times, "steps_per_second": sim_steps / seconds,
            "physics_steps_per_second": sim_steps * substeps / seconds, "last": out}


def evidence(counts) -> dict:
    """What the timed episodes did, to show they ran: launches and blown-up episodes, from
    their event counts (P, E, len(EVENTS))."""
    counts = np.asarray(counts)
    return {"launches": int(counts[..., rules.EVENTS.index("launches")].sum()),
            "nan_episodes": int((counts[..., rules.EVENTS.index("nan")] > 0).sum()),
            "score_total": float(scoring.score(counts, scoring.table_weights(SCORE_TABLE)).sum())}
