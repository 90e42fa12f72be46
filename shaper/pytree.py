"""Frozen dataclasses that are JAX pytrees (every field a leaf), with `.replace`.

JAX's own register_dataclass, so the simulation and the GA need no flax."""

from __future__ import annotations

import dataclasses

import jax


def dataclass(cls):
    cls = dataclasses.dataclass(frozen=True)(cls)
    cls.replace = lambda self, **changes: dataclasses.replace(self, **changes)
    return jax.tree_util.register_dataclass(cls)


def strong(tree):
    """`tree` with JAX's weak types dropped (a weak float32 becomes a float32).

    A jitted call traces again for an argument whose only difference is a weak type, so state
    fed back into one (evosax's init makes weak floats, its tell strong ones) is passed strong
    every time."""
    return jax.tree.map(
        lambda x: jax.lax.convert_element_type(x, x.dtype)
        if getattr(x, "weak_type", False) else x, tree)
