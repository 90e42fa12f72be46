"""shaper.bench.solver (scripts/bench_solver.py): counts MJX's Newton iterations without changing
the physics."""

import jax
import numpy as np
import pytest

from shaper import scene as scene_lib
from shaper.bench import solver as solver_lib

from helpers import script_module


def _load():
    return script_module("bench_solver")


@pytest.mark.slow
def test_the_counting_solve_changes_only_the_count():
    from shaper.sim.mjx import MjxBackend, step
    scene = scene_lib.load()
    backend = MjxBackend(scene)
    (_, _, _, data, shape), _ = backend.start(jax.random.key(3))
    model = backend.shaped(shape)
    data = data.replace(ctrl=jax.numpy.array([3.0, -3.0, 2.0]))   # the arm swings

    def steps(d):   # 60 physics steps, and each one's count
        def one(d, _):
            d = step(model, d)
            return d, d._impl.solver_niter
        return jax.lax.scan(one, d, None, length=60)
    from mujoco.mjx._src import solver
    original = solver.solve
    plain, plain_niter = jax.jit(steps)(data)
    with solver_lib.counting_solve():
        counted, niter = jax.jit(lambda d: steps(d))(data)   # a new function: traced again
    np.testing.assert_array_equal(np.asarray(plain.qpos), np.asarray(counted.qpos))
    np.testing.assert_array_equal(np.asarray(plain.qvel), np.asarray(counted.qvel))
    assert not np.asarray(plain_niter).any()           # MJX's own solve does not count
    niter = np.asarray(niter)
    assert niter.max() >= 1 and niter.max() <= scene.model.opt.iterations
    assert solver.solve is original                    # put back on leaving


@pytest.mark.slow
def test_a_looser_tolerance_stops_the_batch_sooner():
    records = solver_lib.count(scene_lib.load(), sims=8, steps=40, tolerances=(1e-8, 1e-5), seed=0)
    tight, loose = records
    assert 0 < tight["mean_per_physics_step"] <= tight["batch_most_per_physics_step"] <= 6
    assert loose["mean_per_physics_step"] <= loose["batch_most_per_physics_step"]
    assert loose["batch_most_per_physics_step"] < tight["batch_most_per_physics_step"]
    assert tight["end_moved_median_m"] == 0.0


def test_bad_tolerance_is_a_usage_error(capsys):
    with pytest.raises(SystemExit):
        _load().main(["--tolerances", "1e-8", "0"])
    assert "--tolerances [0.0]" in capsys.readouterr().err


@pytest.mark.slow
def test_a_lower_cap_holds_and_is_named(capsys):
    records = solver_lib.count(scene_lib.load(), sims=8, steps=40, tolerances=(1e-8,), seed=0,
                          solvers=[(6, 6), (2, 1)])
    assert [(r["iterations"], r["ls_iterations"]) for r in records] == [(6, 6), (2, 1)]
    assert records[1]["batch_most_per_physics_step"] <= 2
    with pytest.raises(SystemExit):
        _load().main(["--solvers", "6/0"])
    assert "'6/0': both counts must be >= 1" in capsys.readouterr().err
