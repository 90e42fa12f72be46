"""The mjx backend: the same episodes as the cpu backend, from the same rules.

MJX compiles the scene's episode in about a minute on a 2-core CPU: two compiled programs
serve every test here (the one-shape scene halves the compile)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shaper import policy as policy_lib
from shaper import rules, scene, scoring
from shaper.sim import cpu
from shaper.sim import mjx as sim_mjx

from helpers import aimed, lowerings, outcomes

# Every test compiles MJX episodes (the shared `mixed` fixture alone a minute on 2 cores).
pytestmark = pytest.mark.slow

ARROW = scene.load(shapes=("arrow",))
CONTACT = scoring.table_weights("contact")
STEPS = 240


_MJX = {}


def mjx_backend(config):
    """One backend per rules config, so its compiled episodes are reused."""
    if config not in _MJX:
        _MJX[config] = sim_mjx.MjxBackend(ARROW, config)
    return _MJX[config]


def both(config, policy, params, keys, steps=STEPS):
    c = cpu.CpuBackend(ARROW, config).run(policy, params, keys, steps, record=True)
    m = mjx_backend(config).run(policy, params, keys, steps, record=True)
    return c, m


@pytest.fixture(scope="module")
def mixed():
    """Agents: a still arm, a random network and a poisoned (NaN) network; 2 episodes each."""
    pc = policy_lib.PolicyConfig()
    genomes = policy_lib.init_population(pc, jax.random.key(2), 3)
    genomes = genomes.at[0].set(0.0).at[2].set(jnp.nan)
    keys = jax.random.split(jax.random.key(9), 2)
    return both(rules.RulesConfig(), policy_lib.make_policy(pc), genomes, keys)


def first_contact(events):
    arm = events[:, rules.EVENTS.index("arm_contact")]
    return int(np.argmax(arm)) if arm.any() else len(arm)


def test_trajectories_agree_until_first_contact(mixed):
    (_, tc), (_, tm) = mixed
    for agent in (0, 1):
        for ep in range(2):
            t = min(first_contact(tc["events"][agent, ep]), first_contact(tm["events"][agent, ep]))
            assert t > 5
            diff = np.abs(tc["qpos"][agent, ep, :t - 1] - tm["qpos"][agent, ep, :t - 1]).max()
            assert diff < 1e-3, (agent, ep, t, diff)


def test_contact_free_events_identical(mixed):
    (rc, tc), (rm, tm) = mixed
    # The still arm's episodes: whatever they hold, both backends agree step by step while
    # the arm is untouched.
    for ep in range(2):
        t = min(first_contact(tc["events"][0, ep]), first_contact(tm["events"][0, ep]))
        np.testing.assert_array_equal(tc["events"][0, ep, :t], tm["events"][0, ep, :t])


def test_nan_isolated_on_both(mixed):
    (rc, _), (rm, _) = mixed
    for r in (rc, rm):
        assert np.all(np.asarray(r.score(CONTACT)[2]) == scoring.NAN_SCORE)
        assert np.all(np.asarray(r.count("nan")[2]) == 1)
        assert np.all(np.asarray(r.count("nan")[:2]) == 0)
        assert np.all(np.isfinite(np.asarray(r.score(CONTACT)[:2])))


def test_scripted_goal_shot_same_events_on_both():
    config = aimed(30.0, 9.5, 0.0, aim_at_target=False)
    keys = jax.random.split(jax.random.key(0), 1)
    (rc, tc), (rm, tm) = both(config, policy_lib.Still(), jnp.zeros((1, 1)), keys)
    assert outcomes(rc)["goal_box"] >= 1
    np.testing.assert_array_equal(tc["events"], tm["events"])
    assert outcomes(rc) == outcomes(rm)


def test_mjx_deterministic(mixed):
    (_, _), (rm, tm) = mixed
    pc = policy_lib.PolicyConfig()
    genomes = policy_lib.init_population(pc, jax.random.key(2), 3)
    genomes = genomes.at[0].set(0.0).at[2].set(jnp.nan)
    keys = jax.random.split(jax.random.key(9), 2)
    again = mjx_backend(rules.RulesConfig()).run(
        policy_lib.make_policy(pc), genomes, keys, STEPS, record=True)
    np.testing.assert_array_equal(again[1]["events"], tm["events"])
    np.testing.assert_array_equal(np.asarray(again[0].counts), np.asarray(rm.counts))


def test_mjx_generations_trace_once():
    # Training on the mjx backend: each generation is one jitted call, and its second call
    # reuses the first's trace (a trace costs ~40 s on a small CPU, and tens of seconds on a
    # GPU host). It traced twice when the first states were placed unlike the call's outputs,
    # and again for the evosax strategies, whose fresh state holds weak-typed floats.
    from shaper import settings, training
    trainers = [training.Trainer(settings.RunConfig.of(
        backend="mjx", population=4, parents=2, generations=3, episode_steps=8,
        episodes_per_agent=1, curriculum="single", single_table="contact", strategy=name,
        **settings.GENTLE_MUTATION)) for name in ("ga", "openes", "sep_cmaes")]
    generation = training.make_generation(trainers, trainers[0].backend)
    states = [t.init() for t in trainers]
    with lowerings() as first:
        states, _ = generation(states)
    with lowerings() as later:
        for _ in range(2):
            states, stats = generation(states)
    assert [int(s.generation) for s in states] == [3, 3, 3]
    assert all(np.isfinite(np.asarray(st["fitness"])).all() for st in stats)
    # The generation is not traced again (a weak-typed leaf's conversion may be, once).
    assert "jit(one_generation)" in [f["fun_name"] for f in first]
    assert not [f for f in later if f["fun_name"] == "jit(one_generation)"]


def test_each_shape_collides_as_its_own_model():
    """A simulation's polygon picks its shape's convex data (padded to one size) and geom rows:
    its contacts are bitwise those of that shape's own MJX model, against a link, a wall
    plane, the floor and the goal box's capsules."""
    from mujoco import mjx
    import mujoco
    full = scene.load()
    backend = sim_mjx.MjxBackend(full)
    ids = full.ids
    spots = [(0.0, -1.0), (-6.95, 0.0), (0.0, -3.72), (4.5, 3.22)]
    contacts = jax.jit(lambda m, d: mjx.collision(m, mjx.kinematics(m, d))._impl.contact)
    for s, shaped_model in enumerate(full.shape_models):
        ref, shaped = mjx.put_model(shaped_model), backend.shaped(jnp.int32(s))
        d = mujoco.MjData(shaped_model)
        touching = 0
        for x, z in spots:
            d.qpos[ids.polygon_qpos] = [x - full.geometry.polygon_origin[0], z, 0.4 + s]
            dx = mjx.put_data(shaped_model, d)
            a, b = contacts(ref, dx), contacts(shaped, dx)
            for field in ("dist", "pos", "frame"):
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
            touching += int((a.dist < 0).any())
        assert touching >= 3, full.shapes[s]


def test_original_rules_and_drag_agree_on_both():
    """--preset original's rules (fixed cannon, raw whole-degree launches, hits that go on,
    goal box sides, no time-out) and its drag, which the rules write into each backend's
    physics as a velocity change: both backends fly the same until the first contact, and
    their events, the continuing hits included, agree step by step while the arm is untouched."""
    from shaper import settings
    original = settings.RunConfig.of(**settings.PRESETS["original"])
    scn = scene.load(original.physics)
    config = original.rules
    keys = jax.random.split(jax.random.key(4), 3)   # the second flies twice to the floor first
    rc, tc = cpu.CpuBackend(scn, config).run(policy_lib.Still(), jnp.zeros((1, 1)), keys, STEPS,
                                             record=True)
    rm, tm = sim_mjx.MjxBackend(scn, config).run(policy_lib.Still(), jnp.zeros((1, 1)), keys, STEPS,
                                                 record=True)
    fired = 0
    for ep in range(3):
        ec, em = tc["events"][0, ep], tm["events"][0, ep]
        t = min(first_contact(ec), first_contact(em))
        np.testing.assert_array_equal(ec[:t], em[:t])
        fired += ec[:t, :rules.EVENTS.index("launches")].sum()
        first = np.flatnonzero(ec[:, :rules.EVENTS.index("launches")].sum(-1))
        u = first[0] if len(first) else STEPS
        diff = np.abs(tc["qpos"][0, ep, :u] - tm["qpos"][0, ep, :u]).max()
        assert diff < 1e-3, (ep, u, diff)
    assert fired >= 2
    # The drag acted, well beyond that agreement: without it the same flight goes elsewhere.
    plain = scene.load(dataclasses.replace(original.physics, drag=0.0, spin_kept=1.0))
    _, tp = cpu.CpuBackend(plain, config).run(policy_lib.Still(), jnp.zeros((1, 1)), keys, 45, record=True)
    assert np.abs(tp["qpos"][0, 0, 35:45] - tc["qpos"][0, 0, 35:45]).max() > 1e-2
