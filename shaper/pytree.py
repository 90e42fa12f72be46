"""Frozen dataclasses that are JAX pytrees (every field a leaf), with `.replace`.

JAX's own register_dataclass, so the simulation and the GA need no flax."""

from __future__ import annotations

import dataclasses

import jax


def dataclass(cls):
    cls = dataclasses.dataclass(frozen=True)(cls)
    cls.replace = lambda self, **changes: dataclasses.replace(self, **changes)
    return jax.tree_util.register_dataclass(cls)
