"""shaper.profiling: kernels charged to the source that made them."""

import jax
import jax.numpy as jnp

from shaper import profiling


def heavy(x):
    """Most of the work: matrix products (each an op of its own, never fused into another)."""
    for _ in range(4):
        x = jnp.tanh(x @ x)
    return x


def light(x):
    return x + 1.0


def program(x):
    def body(c, _):
        return light(heavy(c)), None
    return jax.lax.scan(body, x, None, length=20)[0]


def test_sources_name_each_op_by_its_function_and_line():
    compiled = jax.jit(program).lower(jnp.ones((64, 64))).compile()
    names = profiling.sources(compiled.as_text())
    wheres = {where for _, where in names.values()}
    assert any(w.startswith("test_profiling.py:heavy:") for w in wheres), wheres
    assert {cat for cat, _ in names.values()} <= {"other:test_profiling", "(none)"}


def test_profile_charges_the_heavy_function_and_sums_to_the_kernels():
    x = jnp.full((256, 256), 0.01)
    compiled = jax.jit(program).lower(x).compile()
    record = profiling.profile_call(lambda: compiled(x), compiled.as_text(), steps=20)
    assert record["kernels"] > 0 and record["kernel_seconds"] > 0
    # Every kernel is charged once: the sources sum to the kernel time, control flow not twice.
    assert abs(sum(record["by_source"].values()) - record["kernel_seconds"]) < 1e-9
    top = record["top_ops"][0]
    assert top["source"] == "other:test_profiling" and ":heavy:" in top["where"], record["top_ops"][:3]
    assert record["steps"] == 20 and sum(record["kernels_by_source"].values()) == record["kernels"]
    if jax.devices()[0].platform == "cpu":   # ops overlap on threads: no idle time to speak of
        assert record["gap_per_step_us"] is None and "idle" not in profiling.format_profile(record)
    assert "kernels a step" in profiling.format_profile(record)


def test_categories_and_mjx_scopes():
    assert profiling.category("/x/site-packages/mujoco/mjx/_src/solver.py") == "mjx:solver"
    assert profiling.category("/work/main/shaper/sim/collision.py") == "shaper:sim/collision"
    assert profiling.category("/work/main/shaper/rules.py") == "shaper:rules"
    scope = profiling.mjx_scope
    assert scope("jit(episodes)/jit(_run)/while/body/closed_call/vmap(step)/forward/"
                 "fwd_position/vmap()/mul") == "forward/fwd_position"
    assert scope("jit(step)/step/forward/solve/while/body/add") == "forward/solve"
    assert scope("jit(step)/step/implicit/jit(_cholesky)/dot") == "implicit"
    assert scope("jit(_run)/while/body/closed_call/vmap(vmap())/gt") is None
