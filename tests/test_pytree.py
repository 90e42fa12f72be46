"""shaper.pytree: frozen dataclasses whose fields are JAX leaves, and weak types made strong."""

import dataclasses

import jax
import jax.numpy as jnp
import pytest

from shaper import pytree


@pytree.dataclass
class Pair:
    a: jax.Array
    b: jax.Array


def test_a_pytree_dataclass_maps_over_its_fields_and_replaces_without_mutating():
    pair = Pair(a=jnp.ones(2), b=jnp.zeros(3))
    assert len(jax.tree.leaves(pair)) == 2
    doubled = jax.jit(lambda p: jax.tree.map(lambda x: 2 * x + 1, p))(pair)
    assert isinstance(doubled, Pair)
    assert doubled.a.tolist() == [3.0, 3.0] and doubled.b.tolist() == [1.0, 1.0, 1.0]
    moved = pair.replace(b=jnp.ones(3))
    assert moved.b.tolist() == [1.0, 1.0, 1.0] and pair.b.tolist() == [0.0, 0.0, 0.0]
    with pytest.raises(dataclasses.FrozenInstanceError):
        pair.a = jnp.zeros(2)


def test_strong_drops_weak_types_so_a_jitted_call_does_not_trace_again():
    weak = Pair(a=jnp.asarray(1.0), b=jnp.arange(2))
    assert weak.a.weak_type
    strong = pytree.strong(weak)
    assert not strong.a.weak_type and strong.a.dtype == weak.a.dtype
    assert strong.b is weak.b                                     # strong already: kept as it is
    traces = []

    @jax.jit
    def step(p):
        traces.append(1)
        return p.a + p.b

    step(strong)
    step(pytree.strong(Pair(a=jnp.float32(2.0), b=jnp.arange(2))))
    assert len(traces) == 1
    step(weak)                                                    # a weak float: traced again
    assert len(traces) == 2
