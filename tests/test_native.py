"""The cpu backend's two loops: the native one (one XLA program, C MuJoCo through a custom
call) gives bitwise the episodes of the Python loop over mujoco.batch."""

import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shaper import policy as policy_lib
from shaper import rules, scene, scoring, settings
from shaper.sim import cpu, native

from helpers import aimed, lowerings, outcomes

CONTACT = scoring.table_weights("contact")
SCENE = scene.load()

# Skipped only where the native loop cannot be had on purpose: no compiler, or SHAPER_NATIVE=0.
# Where a compiler is, a build that fails fails these tests with the compiler's message.
HAS_COMPILER = bool(os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++"))
needs_native = pytest.mark.skipif(not HAS_COMPILER or os.environ.get("SHAPER_NATIVE") == "0",
                                  reason="no C++ compiler, or SHAPER_NATIVE=0")


def agents(n, seed=0, poison=()):
    pc = policy_lib.PolicyConfig()
    params = policy_lib.init_population(pc, jax.random.key(seed), n)
    for agent in poison:
        params = params.at[agent].set(jnp.nan)
    return policy_lib.make_policy(pc), params


def both(scn, config, policy, params, keys, steps, record=True, **kw):
    return {loop: cpu.CpuBackend(scn, config, loop=loop, **kw).run(policy, params, keys, steps,
                                                                    record=record)
            for loop in ("batch", "native")}


def assert_same(a, b):
    (ra, ta), (rb, tb) = a, b
    np.testing.assert_array_equal(np.asarray(ra.counts), np.asarray(rb.counts))
    for name in ("qpos", "events", "shape", "aim"):
        assert ta[name].dtype == tb[name].dtype, name
        np.testing.assert_array_equal(ta[name], tb[name], err_msg=name)
    for x, y in zip(jax.tree.leaves(ta["placement"]), jax.tree.leaves(tb["placement"])):
        np.testing.assert_array_equal(x, y)


@pytest.mark.slow
@needs_native
def test_native_loop_gives_the_batch_loops_episodes_bitwise():
    # Random networks, every shape, relaunches, a poisoned agent revived every step.
    policy, params = agents(4, seed=1, poison=(2,))
    keys = jax.random.split(jax.random.key(7), 2)
    runs = both(SCENE, rules.RulesConfig(), policy, params, keys, 700)
    assert_same(runs["batch"], runs["native"])
    result, trace = runs["native"]
    c = outcomes(result)
    assert c["launches"] > 8 and c["arm_contact"] > 0          # flights ended, arms touched them
    assert len(np.unique(trace["shape"])) > 1
    assert np.all(np.asarray(result.count("nan")[2]) == 1)      # the poisoned agent, once each
    assert np.all(np.asarray(result.count("nan"))[[0, 1, 3]] == 0)


# Every preset's rules, inputs, network and physics, and the inputs no preset uses (each
# observation, frame and scaling is met at least once): the two loops compile the rules into
# different XLA programs, and arithmetic XLA rewrites differently in each (the intercept inputs'
# constant arrays did) would show here as episodes that drift apart.
LOOP_CASES = {**{name: dict(settings.PRESETS[name]) for name in sorted(settings.PRESETS)},
              "intercept-cannon-program": dict(observation="intercept", frame="cannon",
                                               obs_scaling="program"),
              "paper-cannon-metric": dict(observation="paper", frame="cannon",
                                          obs_scaling="metric")}


@pytest.mark.slow
@needs_native
@pytest.mark.parametrize("case", sorted(LOOP_CASES))
def test_native_loop_gives_the_batch_loops_episodes_under_every_presets_rules(case):
    # Random networks of the preset's kind (the original's world-angle controller with its
    # drag, hits that go on, goal box sides and no time-out; defend's tanh network in the
    # cannon's frame with the intercept inputs), 8 agents x 4 episodes.
    run = settings.RunConfig.of(**LOOP_CASES[case])
    pc = run.policy_config()
    params = policy_lib.init_population(pc, jax.random.key(5), 8)
    keys = jax.random.split(jax.random.key(7), 4)
    steps = 900 if case == "original" else 300
    runs = both(scene.load(run.physics), run.rules, policy_lib.make_policy(pc), params, keys,
                steps)
    assert_same(runs["batch"], runs["native"])
    c = outcomes(runs["native"][0])
    assert c["launches"] >= 32 and c["arm_contact"] >= 1
    if case == "original":
        assert c["launches"] >= 40 and c["timeout"] == 0


@pytest.mark.slow
@needs_native
def test_native_loop_with_each_agents_own_keys():
    policy, params = agents(3, seed=2)
    keys = jax.random.split(jax.random.key(3), 6).reshape(3, 2)
    runs = both(SCENE, rules.RulesConfig(), policy, params, keys, 400)
    assert_same(runs["batch"], runs["native"])


@pytest.mark.slow
@needs_native
def test_native_physics_blow_ups_read_as_the_batch_loops(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)   # MuJoCo logs its warnings to ./MUJOCO_LOG.TXT
    # At 1e12 m/s^2 MuJoCo finds the polygon's acceleration out of range and resets the
    # simulation at once: the clock falls behind, and the rules see a blow-up.
    scn = scene.load(scene.Physics(gravity=1e12), shapes=("arrow",))
    policy, params = agents(2)
    keys = jax.random.split(jax.random.key(0), 1)
    runs = both(scn, aimed(5.0, 9.0, 0.5), policy, params, keys, 20)
    assert_same(runs["batch"], runs["native"])
    result, trace = runs["native"]
    assert np.all(np.asarray(result.count("nan")) == 1)
    assert np.all(np.asarray(result.score(CONTACT)) == scoring.NAN_SCORE)
    assert np.isnan(trace["qpos"]).all()          # from the first control step on


def test_blow_up_threshold_is_off_the_clock_grid():
    # A clock on time is never a blow-up, one a physics step behind always is, over a whole
    # episode in float32 (the rules' dtype) and float64 (the batch loop's clock).
    for substeps in (1, 2, 4):
        ts = scene.CONTROL_DT / substeps
        t = np.arange(7200)
        for dtype in (np.float32, np.float64):
            on_time = ((t + 1) * substeps * ts).astype(dtype)
            behind = ((t + 1) * substeps * ts - ts).astype(dtype)
            assert not cpu.blown_up(on_time, t, ts).any()
            assert cpu.blown_up(behind, t, ts).all()
            on_time_jax = jnp.asarray(on_time, jnp.float32)
            assert not np.asarray(cpu.blown_up(on_time_jax, jnp.asarray(t), ts)).any()


@pytest.mark.slow
@needs_native
def test_native_results_do_not_depend_on_threads_length_or_recording():
    policy, params = agents(3, seed=4)
    keys = jax.random.split(jax.random.key(5), 2)
    one = cpu.CpuBackend(SCENE, rules.RulesConfig(), threads=1, loop="native")
    two = cpu.CpuBackend(SCENE, rules.RulesConfig(), threads=2, loop="native")
    recorded, _ = one.run(policy, params, keys, 300, record=True)
    for backend in (one, two):
        r = backend.run(policy, params, keys, 100)
        with lowerings() as longer:   # one compiled program for any length
            r = backend.run(policy, params, keys, 300)
        assert longer == []
        np.testing.assert_array_equal(np.asarray(r.counts), np.asarray(recorded.counts))
    assert set(two.timings) == {"physics", "rules"} and two.timings["physics"] > 0


def test_auto_falls_back_to_the_batch_loop_and_native_says_why(monkeypatch):
    monkeypatch.setattr(native, "available", lambda: "no C++ compiler found")
    assert cpu.CpuBackend(SCENE, loop="auto").loop == "batch"
    with pytest.raises(native.NativeUnavailable, match="no C\\+\\+ compiler"):
        cpu.CpuBackend(SCENE, loop="native")
    with pytest.raises(ValueError, match="loop='fast'.*auto"):
        cpu.CpuBackend(SCENE, loop="fast")


@needs_native
def test_native_library_builds_once_and_says_why_a_build_fails(tmp_path, monkeypatch):
    # A fresh cache: the library is compiled, then found again without compiling.
    monkeypatch.setenv("SHAPER_NATIVE_CACHE", str(tmp_path))
    lib = native.build()
    assert lib.exists() and lib.parent == tmp_path
    monkeypatch.setattr(subprocess, "run", lambda *a, **k: pytest.fail("compiled again"))
    assert native.build() == lib
    assert [p.name for p in tmp_path.iterdir()] == [lib.name]   # no temporary left behind
    monkeypatch.undo()
    # A compiler that fails: its message, no library and no temporary left.
    broken = tmp_path / "broken"
    monkeypatch.setenv("SHAPER_NATIVE_CACHE", str(broken))
    monkeypatch.setenv("CXX", "false")
    with pytest.raises(native.NativeUnavailable, match="compiling native.cc failed"):
        native.build()
    assert list(broken.iterdir()) == []
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.raises(native.NativeUnavailable, match="no-such-compiler"):
        native.build()


@needs_native
def test_native_step_rejects_what_it_cannot_do():
    ids = SCENE.ids
    stepper = native.Stepper([SCENE.model, *SCENE.shape_models], 2, 1, SCENE.physics.substeps,
                             [*ids.polygon_qpos, *ids.polygon_dof, ids.cannon_mocap])
    width = native.state_width(SCENE.model)
    out = np.zeros((2, native.OUT_WIDTH), np.float32)
    out[1, native.OUT_SLICES["relaunch"]] = 1.0
    out[1, native.OUT_SLICES["shape"]] = 99.0
    step = jax.jit(lambda h, o: native.step(h, o, width))
    with pytest.raises(Exception, match="simulation 1: shape 99.* not one of the 5 shapes"):
        jax.block_until_ready(step(jnp.int32(stepper.id), out))
    with pytest.raises(Exception, match="no native context 12345"):
        jax.block_until_ready(step(jnp.int32(12345), out))
    with pytest.raises(ValueError, match=r"mocap shapes \(3, 2, 3\)"):
        stepper.start(np.zeros((3, 2, 3)), np.zeros((2, 2, 4)))


def test_the_packed_layout_is_one_list():
    # OUT_FIELDS gives the slices, in order and without gaps, and the compiler's macros.
    at = 0
    for name, width in native.OUT_FIELDS:
        assert native.OUT_SLICES[name] == slice(at, at + width)
        at += width
    assert at == native.OUT_WIDTH
    flags = native.layout_flags()
    assert f"-DSHAPER_OUT_CANNON_QUAT={native.OUT_SLICES['cannon_quat'].start}" in flags
    assert "-DSHAPER_OUT_CANNON_QUAT_WIDTH=4" in flags
    fields = {name: jnp.zeros(width) for name, width in native.OUT_FIELDS}
    assert native.pack_out(fields).shape == (native.OUT_WIDTH,)
    with pytest.raises(ValueError, match="cannon_quat: 3 values, the layout has 4"):
        native.pack_out(dict(fields, cannon_quat=jnp.zeros(3)))


@needs_native
def test_native_cc_checks_the_layout_it_is_built_with(tmp_path, monkeypatch):
    monkeypatch.setenv("SHAPER_NATIVE_CACHE", str(tmp_path))
    fields = tuple((n, 3 if n == "cannon_quat" else w) for n, w in native.OUT_FIELDS)
    monkeypatch.setattr(native, "OUT_FIELDS", fields)
    at, slices = 0, {}
    for name, width in fields:
        slices[name], at = slice(at, at + width), at + width
    monkeypatch.setattr(native, "OUT_SLICES", slices)
    monkeypatch.setattr(native, "OUT_WIDTH", at)
    with pytest.raises(native.NativeUnavailable, match="cannon_quat is a quaternion"):
        native.build()


def test_the_state_row_is_one_list(monkeypatch):
    # STATE_FIELDS gives the slices, in order and without gaps, for the model's sizes, and
    # native.cc's X-macro; a field added to it moves the width and the macro with it.
    m = SCENE.model
    slices = native.state_slices(m)
    assert list(slices) == [name for name, _ in native.STATE_FIELDS]
    assert (slices["qpos"], slices["qvel"]) == (slice(0, m.nq), slice(m.nq, m.nq + m.nv))
    assert slices["time"] == slice(native.state_width(m) - 1, native.state_width(m))
    assert native.state_width(m) == m.nq + m.nv + m.nsensordata + 1
    monkeypatch.setattr(native, "STATE_FIELDS", native.STATE_FIELDS + (("qacc", "nv"),))
    width = m.nq + m.nv + m.nsensordata + 1
    assert native.state_slices(m)["qacc"] == slice(width, width + m.nv)
    assert native.state_width(m) == width + m.nv
    assert native.layout_flags()[-1] == (
        "-DSHAPER_STATE_FIELDS(ARRAY,SCALAR)=ARRAY(qpos,nq) ARRAY(qvel,nv) "
        "ARRAY(sensordata,nsensordata) SCALAR(time) ARRAY(qacc,nv)")
    monkeypatch.setattr(native, "STATE_FIELDS", (("qpos", "nq"), ("time", 2)))
    with pytest.raises(ValueError, match="state field time: size 2"):
        native.layout_flags()


# A fresh process (the custom call is registered once a process) with one field added to
# STATE_FIELDS and nothing else changed: the library is built anew, its rows carry the field as
# MuJoCo computes it, and both loops still give the same episodes.
ADDED_FIELD = """
import json, sys
import jax, mujoco, numpy as np
from shaper.sim import native
default = native.build().name
native.STATE_FIELDS = native.STATE_FIELDS + (("qacc", "nv"),)
from shaper import policy as policy_lib, rules, scene
from shaper.sim import cpu
scn = scene.load()
m, ids = scn.model, scn.ids
stepper = native.Stepper([m, *scn.shape_models], 1, 1, scn.physics.substeps,
                         [*ids.polygon_qpos, *ids.polygon_dof, ids.cannon_mocap])
d = mujoco.MjData(m)
stepper.start(d.mocap_pos[None], d.mocap_quat[None])
out = np.zeros((1, native.OUT_WIDTH), np.float32)
row = np.asarray(jax.jit(lambda h, o: native.step(h, o, stepper.state_width))(
    np.int32(stepper.id), out))[0]
mujoco.mj_step(m, d, scn.physics.substeps)
pc = policy_lib.PolicyConfig()
params = policy_lib.init_population(pc, jax.random.key(1), 2)
keys = jax.random.split(jax.random.key(2), 2)
runs = {loop: cpu.CpuBackend(scn, loop=loop, threads=1).run(
    policy_lib.make_policy(pc), params, keys, 200, record=True) for loop in ("batch", "native")}
(rb, tb), (rn, tn) = runs["batch"], runs["native"]
print(json.dumps({
    "library": native.build().name, "default": default,
    "width": stepper.state_width, "nv": m.nv,
    "qacc": bool(np.array_equal(row[native.state_slices(m)["qacc"]], d.qacc.astype(np.float32))),
    "moved": bool(np.abs(d.qacc).max() > 0),
    "same": bool(np.array_equal(rb.counts, rn.counts) and np.array_equal(tb["qpos"], tn["qpos"])),
}))
"""


@pytest.mark.slow
@needs_native
def test_a_field_added_to_the_state_row_is_one_edit(tmp_path):
    import json
    env = dict(os.environ, SHAPER_NATIVE_CACHE=str(tmp_path))
    done = subprocess.run([sys.executable, "-c", ADDED_FIELD], capture_output=True,
                          text=True, env=env, cwd=tmp_path, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    got = json.loads(done.stdout.splitlines()[-1])
    assert got["library"] != got["default"]       # the cache is keyed by the layout
    assert got["width"] == native.state_width(SCENE.model) + got["nv"]
    assert got["qacc"] and got["moved"]            # the C++ row holds the new field, MuJoCo's
    assert got["same"]                              # the batch loop reads the same field list
