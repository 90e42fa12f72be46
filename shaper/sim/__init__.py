"""Physics backends behind one seam. Both run the same episodes: `episode.control_step` holds
everything but the stepping, and each backend only advances physics and writes back what it
decides.

- `shaper.sim.mjx`: mjx.step under jax.lax.scan and vmap (for GPUs).
- `shaper.sim.cpu`: C MuJoCo through mujoco.batch.Batch on a thread pool (for CPUs).

`make_backend(name, scene, rules_config)` builds either; `Backend` is what both offer.
"""

from __future__ import annotations

from typing import Protocol

import jax

from shaper import rules
from shaper import scene as scene_lib

BACKENDS = ("auto", "mjx", "cpu")


class Backend(Protocol):
    """Episodes of P agents x E episodes, the same on every backend.

    policy: the policy (shaper.policy), static; params: its parameters, a pytree with a
    leading (P,) axis; keys: (E,) episode keys met by every agent, or (P, E), each agent's own
    (the runs of a sweep batched into one call)."""

    name: str
    scene: scene_lib.Scene
    config: rules.RulesConfig
    # Whether `episodes` can run inside jax.jit: then a whole generation is one program.
    traceable: bool

    @property
    def placement(self):
        """Where a generation's states live (a device or a sharding), as `episodes` leaves its
        results."""

    def episodes(self, policy, params, keys, steps: int) -> jax.Array:
        """Event counts (P, E, len(rules.EVENTS)) of `steps` control steps."""

    def run(self, policy, params, keys, steps: int, record: bool = False):
        """A Result (shaper.sim.episode) of the counts, and with `record` also the per-step
        trace (see MjxBackend.run)."""


def gpu_available() -> bool:
    try:
        return any(d.platform == "gpu" for d in jax.devices())
    except RuntimeError:
        return False


def resolve(name: str) -> str:
    """The backend `name` stands for: "auto" is mjx where JAX sees a GPU, else cpu."""
    if name not in BACKENDS:
        raise ValueError(f"backend={name!r}: choose one of {BACKENDS}")
    if name == "auto":
        return "mjx" if gpu_available() else "cpu"
    return name


def engine(backend) -> dict:
    """What steps `backend`'s physics, as a run directory records it: {"backend": "cpu",
    "loop": "native" or "batch"} (the cpu backend's loop) or {"backend": "mjx"}."""
    out = {"backend": getattr(backend, "name", type(backend).__name__)}
    if getattr(backend, "loop", None):
        out["loop"] = backend.loop
    return out


def make_backend(name: str, scene: scene_lib.Scene, config: rules.RulesConfig,
                 threads: int | None = None) -> Backend:
    """The backend `name` ("auto", "mjx" or "cpu") for `scene` under the rules `config`.
    threads: the cpu backend's (None: all cores)."""
    name = resolve(name)
    # Each backend only when asked for: mujoco.mjx is slow to import and not needed on a CPU.
    if name == "mjx":
        from shaper.sim.mjx import MjxBackend
        return MjxBackend(scene, config)
    from shaper.sim.cpu import CpuBackend
    return CpuBackend(scene, config, threads=threads)
