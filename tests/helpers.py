"""Scripted policies and launches for tests, and a count of the programs JAX lowers."""

import contextlib
import dataclasses
import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from shaper import policy as policy_lib
from shaper import rules, scene

FASTEST = rules.RulesConfig().speed[1]


def aimed(elevation, speed, height, side="left", **kw):
    """Rules whose every launch has this elevation (degrees), speed and cannon height."""
    key = "elevation_right" if side == "left" else "elevation_left"
    return rules.RulesConfig(cannon_side=side, cannon_height=(height, height), speed=(speed, speed),
                             **{key: (elevation, elevation)}, **kw)


@dataclasses.dataclass(frozen=True)
class Spin(policy_lib.Policy):
    """Every joint at `rate` rad/s."""

    rate: float

    def apply(self, prepared, obs):
        del prepared
        return jnp.full(3, self.rate, obs.dtype)


@dataclasses.dataclass(frozen=True)
class Held(policy_lib.Policy):
    """Each agent's params are its joint-rate commands (3,), held the whole episode."""

    def apply(self, prepared, obs):
        return prepared.astype(obs.dtype)


def outcomes(result):
    """Completed flights per outcome, summed over agents and episodes."""
    counts = np.asarray(result.counts).reshape(-1, len(rules.EVENTS)).sum(0)
    return {name: int(counts[rules.EVENTS.index(name)]) for name in rules.EVENTS}


def polygon_xz(scn: scene.Scene, qpos):
    """World x, z of the polygon's centre from qpos (..., nq)."""
    return scn.geometry.polygon_origin + qpos[..., scn.ids.polygon_qpos[:2]]


# JAX reports each program it lowers: a call that missed its jit's cache (a fresh trace), also
# where the compiled program then comes from the persistent cache.
LOWERING_EVENT = "/jax/core/compile/jaxpr_to_mlir_module_duration"


@contextlib.contextmanager
def lowerings():
    """A list of the programs lowered while the block runs (one entry each)."""
    seen = []

    def listener(event, duration, **kw):
        if event == LOWERING_EVENT:
            seen.append(kw)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield seen
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


SCRIPTS = pathlib.Path(__file__).resolve().parent.parent / "scripts"


def script_module(name: str):
    """scripts/<name>.py loaded as a module (the scripts are no package), to call its parts."""
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
