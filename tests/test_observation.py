"""The policy's inputs: named layouts, the 'intercept' predictions, and the scripted interceptor."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shaper import evaluate, launch as launch_lib, observation as observation_lib
from shaper import policy as policy_lib, report as report_lib, rules, scene, settings

SCENE = scene.load()
CONSTS = rules.make_consts(SCENE)
G = float(CONSTS.gravity)


def view(pos=(0.0, 0.0), vel=(0.0, 0.0), joints=(0.0, 0.0, 0.0)):
    return rules.View(polygon_pos=jnp.array(pos, jnp.float32), polygon_angle=jnp.float32(0.0),
                      polygon_vel=jnp.array(vel, jnp.float32), polygon_angvel=jnp.float32(0.0),
                      joint_angle=jnp.array(joints, jnp.float32), joint_vel=jnp.zeros(3),
                      touching=jnp.zeros(len(scene.OBJECTS), bool), finite=jnp.bool_(True))


def observed(config, v, flight_steps=0):
    ep, _, _, _ = launch_lib.reset_episode(config, CONSTS, jax.random.key(0))
    ep = ep.replace(flight_steps=jnp.int32(flight_steps))
    obs = np.asarray(observation_lib.observe(config, CONSTS, ep, v))
    return dict(zip(rules.observation_names(config), obs))


@pytest.mark.slow
@pytest.mark.parametrize("observation", tuple(rules.OBSERVATIONS))
@pytest.mark.parametrize("scaling", ("program", "metric"))
def test_every_input_has_a_name(observation, scaling):
    config = rules.RulesConfig(observation=observation, obs_scaling=scaling)
    names = rules.observation_names(config)
    ep, _, _, _ = launch_lib.reset_episode(config, CONSTS, jax.random.key(0))
    obs = observation_lib.observe(config, CONSTS, ep, view(pos=(-3.0, 1.0), vel=(6.0, 2.0)))
    assert obs.shape == (len(names),) and len(set(names)) == len(names)
    if observation == "sincos":   # each of the polygon's and links' 4 angles as 2 inputs
        assert len(names) == 32 and "link2_angle_cos" in names and "link2_angle" not in names
    elif observation == "sincos_intercept":
        assert names[:32] == rules.OBSERVATIONS["sincos"] and len(names) == 42
    elif observation == "sincos_goal":
        assert names == rules.OBSERVATIONS["sincos_intercept"] + rules.GOAL_INPUTS
    else:
        assert names[:28] == rules.OBSERVATIONS["paper"]
    assert np.all(np.isfinite(np.asarray(obs)))


def test_crossing_predicts_the_parabola():
    # From 2 m left of the base at 4 m/s: it crosses the base's vertical after 0.5 s.
    approaching, t, z = observation_lib.crossing(CONSTS, view(pos=(-2.0, 1.0), vel=(4.0, 1.0)), jnp.zeros(2))
    assert bool(approaching)
    np.testing.assert_allclose([float(t), float(z)], [0.5, 1.0 + 0.5 - 0.5 * G * 0.25], rtol=1e-6)
    # Moving away: not approaching, the height now.
    approaching, t, z = observation_lib.crossing(CONSTS, view(pos=(-2.0, 1.0), vel=(-4.0, 1.0)), jnp.zeros(2))
    assert not bool(approaching) and float(t) == 0.0 and float(z) == 1.0


def test_intercept_inputs():
    config = rules.RulesConfig(observation="intercept", obs_scaling="metric")
    # Dropped from 3 m above the base: already within 0.75 of the arm's 3.5 m reach at the
    # first sample, straight up from the base (the links' angle pi).
    obs = observed(config, view(pos=(0.0, 2.5), vel=(0.0, 0.0)), flight_steps=600)
    assert abs(abs(obs["intercept_angle"]) - 1.0) < 1e-5        # metric: angle / pi
    assert obs["flight_age"] == pytest.approx(600 / 120 / config.flight_timeout)
    # Fired at the arm from the left at 8 m/s, level: crosses at 0.5 s, 2.5 m up.
    obs = observed(config, view(pos=(-4.0, 2.5 + 0.5 * G * 0.25), vel=(8.0, 0.0)))
    assert obs["approaching"] == 1.0
    assert obs["crossing_time"] == pytest.approx(0.5 / rules.INTERCEPT_HORIZON, rel=1e-5)
    assert obs["crossing_z"] == pytest.approx(2.5 / rules.ARENA_HALF[1], rel=1e-5)
    # It comes within reach on the left of the base, above it: between straight left
    # (-pi/2, clockwise from hanging down) and straight up.
    assert -1.0 < obs["intercept_angle"] < -0.5


def test_goal_inputs_say_where_the_flight_meets_the_box_mouth():
    config = rules.RulesConfig(observation="sincos_goal", obs_scaling="metric",
                               cannon_side="left")
    # The mouth of a left cannon's box: the middle of its side towards the arm.
    mouth = np.array([4.5 - 0.95, 2.5])
    # From the base's height 3.55 m left of the mouth at 7.1 m/s: 0.5 s to its vertical line.
    z0 = 1.0
    obs = observed(config, view(pos=(0.0, z0), vel=(7.1, 3.0)))
    np.testing.assert_allclose([obs["goal_dx"], obs["goal_dz"]],
                               (mouth - [0.0, z0]) / rules.ARENA_HALF, rtol=1e-6)
    assert obs["goal_approaching"] == 1.0
    z = z0 + 3.0 * 0.5 - 0.5 * G * 0.25
    assert obs["goal_crossing_z"] == pytest.approx((z - mouth[1]) / rules.ARENA_HALF[1], rel=1e-5)
    # Moving away from it: not approaching, its height now against the mouth's.
    obs = observed(config, view(pos=(0.0, z0), vel=(-7.1, 3.0)))
    assert obs["goal_approaching"] == 0.0
    assert obs["goal_crossing_z"] == pytest.approx((z0 - mouth[1]) / rules.ARENA_HALF[1], rel=1e-5)


@pytest.mark.parametrize("scaling", ("program", "metric"))
def test_link_angles_read_back_from_the_inputs(scaling):
    config = rules.RulesConfig(observation="intercept", obs_scaling=scaling)
    # Wound past 2 pi, where the "program" angle inputs clip: the end points still tell.
    for joints in ((0.4, -1.1, 0.3), (2.5 * math.pi, 0.2, -0.1)):
        obs = observed(config, view(joints=joints))
        got = np.asarray(observation_lib.input_link_angles(config, obs.__getitem__))
        want = np.angle(np.exp(1j * np.cumsum(joints)))
        np.testing.assert_allclose(np.angle(np.exp(1j * (got - want))), 0.0, atol=1e-4)


def test_network_inputs_follow_the_observation():
    config = settings.RunConfig.of(observation="intercept")
    pc = config.policy_config()
    assert pc.inputs == len(rules.OBSERVATIONS["intercept"])
    assert pc.n_genes == pc.inputs * 100 + 100 * 3
    assert settings.RunConfig.of(observation="paper").policy_config().n_genes == 3100
    assert settings.RunConfig().rules.observation == "sincos"          # new runs: 32 inputs
    assert settings.RunConfig().policy_config().n_genes == 32 * 100 + 300
    # A run's config.json keeps the inputs it trained with; one from before the setting had
    # the paper's.
    paper = settings.RunConfig.of(observation="paper")
    assert settings.RunConfig.from_json(paper.to_json()).rules.observation == "paper"
    old = json.loads(json.dumps({settings.short_name(n): v for n, v in paper.flat().items()}))
    del old["observation"]   # a flat config.json, as written then
    assert settings.RunConfig.from_json(old).rules.observation == "paper"
    with pytest.raises(settings.UsageError, match="observation='radar'"):
        settings.RunConfig.of(observation="radar")


def test_interceptor_stands_in_the_way():
    config = rules.RulesConfig(observation="intercept")
    icpt = policy_lib.Interceptor(config)
    # Hanging arm, a flight that will cross above the base: the shoulder turns at full rate.
    obs = jnp.asarray(list(observed(config, view(pos=(-4.0, 1.0), vel=(8.0, 1.0))).values()))
    ctrl = np.asarray(icpt(None, obs))
    assert abs(ctrl[0]) == pytest.approx(4.0) and np.allclose(ctrl[1:], 0.0, atol=1e-5)
    # Standing up already, elbow bent: the shoulder holds, the elbow straightens; also with
    # the shoulder wound a full turn further (the "program" angle input clips there).
    up = observed(config, view(pos=(-4.0, 1.0), vel=(8.0, 1.0), joints=(math.pi, 0.2, 0.0)))
    ctrl = np.asarray(icpt(None, jnp.asarray(list(up.values()))))
    assert abs(ctrl[0]) < 1e-3 and ctrl[1] == pytest.approx(-8.0 * 0.2, rel=1e-2)
    wound = observed(config, view(pos=(-4.0, 1.0), vel=(8.0, 1.0), joints=(3 * math.pi, 0.2, 0.0)))
    np.testing.assert_allclose(icpt(None, jnp.asarray(list(wound.values()))), ctrl, atol=1e-3)
    with pytest.raises(ValueError, match="observation='sincos'"):
        policy_lib.Interceptor(rules.RulesConfig())


@pytest.mark.slow
def test_interceptor_flies_beside_the_champion():
    rc = settings.RunConfig.of(observation="intercept")
    result = evaluate.evaluate(evaluate.EvalConfig(flights=40, episode_steps=1200, random_genomes=1), None,
                               physics=rc.physics, rules_config=rc.rules,
                               policy_config=rc.policy_config())
    report = report_lib.to_json(result)["policies"]
    assert set(report) == {"random", "still", "interceptor"}
    # It stands in the way: far fewer flights reach the target wall than past a still arm.
    assert report["interceptor"]["outcomes"]["target_wall"] < 0.6 * report["still"]["outcomes"]["target_wall"]


def test_interceptor_turns_through_the_far_side():
    # From hanging down to straight up: counter-clockwise (through the right) for a flight
    # from the left, clockwise for one from the right; never through the flight's own side.
    config = rules.RulesConfig(observation="intercept")
    icpt = policy_lib.Interceptor(config)
    obs = lambda x, vx: jnp.asarray(list(observed(config, view(pos=(x, 1.0), vel=(vx, 1.0))).values()))
    assert float(icpt(None, obs(-4.0, 8.0))[0]) == pytest.approx(4.0)
    assert float(icpt(None, obs(4.0, -8.0))[0]) == pytest.approx(-4.0)


def test_residual_policy_adds_the_network_to_the_interceptor():
    rc = settings.RunConfig.of(observation="intercept", base_policy="interceptor", output_scale=0.5)
    pc = rc.policy_config()
    net = policy_lib.make_policy(pc)
    icpt = policy_lib.Interceptor(rc.rules)
    obs = jnp.asarray(list(observed(rc.rules, view(pos=(-4.0, 1.0), vel=(8.0, -2.0),
                                                               joints=(0.3, 0.1, 0.0))).values()))
    np.testing.assert_allclose(net(jnp.zeros(pc.n_genes), obs), icpt(None, obs), atol=1e-6)
    genome = policy_lib.init_population(pc, jax.random.key(0), 1)[0]
    plain = policy_lib.make_policy(settings.RunConfig.of(observation="intercept", output_scale=0.5).policy_config())
    expected = np.clip(np.asarray(plain(genome, obs)) + np.asarray(icpt(None, obs)), -4.0, 4.0)
    np.testing.assert_allclose(net(genome, obs), expected, atol=1e-5)
    with pytest.raises(settings.UsageError, match="base-policy='interceptor'.*observation intercept"):
        settings.RunConfig.of(base_policy="interceptor")


@pytest.mark.slow
@pytest.mark.parametrize("scaling", ("program", "metric"))
def test_sincos_angles_do_not_jump_as_a_link_winds(scaling):
    """Winding the shoulder 1.5 turns: the paper's angle input clips after one turn ("program"),
    so one pose has several inputs, or jumps by 2 at half a turn ("metric"); sine and cosine
    change smoothly and repeat with the pose."""
    shoulder = np.linspace(0.0, 3 * math.pi, 361)       # 1.5 turns in 1.5-degree steps
    views = jax.vmap(lambda a: view(joints=(0.0, 0.0, 0.0)).replace(
        joint_angle=jnp.stack([a, 0.0, 0.0])))(jnp.asarray(shoulder, jnp.float32))

    def inputs(observation, names):
        config = rules.RulesConfig(observation=observation, obs_scaling=scaling)
        ep, _, _, _ = launch_lib.reset_episode(config, CONSTS, jax.random.key(0))
        obs = np.asarray(jax.jit(jax.vmap(lambda v: observation_lib.observe(config, CONSTS, ep, v)))(views))
        order = rules.observation_names(config)
        return obs[:, [order.index(n) for n in names]]

    paper = inputs("paper", ["link1_angle"])[:, 0]
    new = inputs("sincos", ["link1_angle_sin", "link1_angle_cos"])
    step = lambda x: np.abs(np.diff(x, axis=0)).max()
    scale = 0.1 if scaling == "program" else 1.0        # "program" divides inputs by 10
    one_turn = 240                                      # index of 2 pi
    if scaling == "program":
        assert np.all(paper[one_turn:] == paper[one_turn])   # clipped: blind past one turn
        assert not np.isclose(paper[60], paper[60 + one_turn])   # the same pose, other inputs
    else:
        assert step(paper) > 1.9 * scale                    # the jump from +1 to -1 at pi
    # Sine and cosine: steps no larger than the angle's own (1.5 degrees), the same inputs
    # for the same pose, and the link's other inputs as before.
    assert step(new) <= scale * np.deg2rad(1.5) + 1e-6
    np.testing.assert_allclose(new[60], new[60 + one_turn], atol=1e-6)
    np.testing.assert_allclose(np.hypot(*new.T), scale, rtol=1e-5)
    ends = ["link1_end_x", "link1_end_z"]
    np.testing.assert_allclose(inputs("sincos", ends), inputs("paper", ends), atol=1e-7)


def _mirrored(ep, v):
    """The episode and view mirrored left to right: the cannon on the other side."""
    flip = jnp.array([-1.0, 1.0])
    ep = ep.replace(fires_right=~ep.fires_right, cannon_pos=ep.cannon_pos * flip,
                    goal_centre=ep.goal_centre * flip, launch=ep.launch.replace(angle=math.pi - ep.launch.angle))
    v = v.replace(polygon_pos=v.polygon_pos * flip, polygon_vel=v.polygon_vel * flip,
                  polygon_angle=-v.polygon_angle, polygon_angvel=-v.polygon_angvel,
                  joint_angle=-v.joint_angle, joint_vel=-v.joint_vel)
    return ep, v


@pytest.mark.parametrize("scaling", ("program", "metric"))
def test_the_cannon_frame_sees_a_mirrored_episode_as_it_is(scaling):
    ep, _, _, _ = launch_lib.reset_episode(rules.RulesConfig(), CONSTS, jax.random.key(3))
    ep = ep.replace(fires_right=jnp.bool_(True))
    v = view(pos=(-3.0, 1.0), vel=(6.0, 2.0), joints=(0.4, -1.1, 2.5)).replace(
        polygon_angle=jnp.float32(0.7), polygon_angvel=jnp.float32(-3.0),
        joint_vel=jnp.array([1.0, -2.0, 0.5]))
    ep2, v2 = _mirrored(ep, v)
    for observation in ("sincos_goal", "sincos_intercept", "intercept", "paper"):
        cannon = rules.RulesConfig(observation=observation, obs_scaling=scaling, frame="cannon")
        world = dataclasses.replace(cannon, frame="world")
        np.testing.assert_allclose(observation_lib.observe(cannon, CONSTS, ep2, v2),
                                   observation_lib.observe(cannon, CONSTS, ep, v), atol=2e-6)
        # The world frame sees the two apart, and the cannon frame is the world's when the
        # cannon fires right.
        assert not np.allclose(observation_lib.observe(world, CONSTS, ep2, v2), observation_lib.observe(world, CONSTS, ep, v))
        np.testing.assert_array_equal(observation_lib.observe(cannon, CONSTS, ep, v), observation_lib.observe(world, CONSTS, ep, v))
    ctrl = jnp.array([1.0, -2.0, 3.0])
    np.testing.assert_array_equal(observation_lib.world_command(cannon, ep2, ctrl), -ctrl)
    np.testing.assert_array_equal(observation_lib.world_command(cannon, ep, ctrl), ctrl)
    np.testing.assert_array_equal(observation_lib.world_command(world, ep2, ctrl), ctrl)


def test_the_interceptor_commands_alike_in_either_frame():
    # The interceptor's rule is itself mirror-symmetric: read in the cannon's frame and its
    # command mirrored back, it gives the world frame's command.
    world = rules.RulesConfig(observation="sincos_intercept")
    cannon = dataclasses.replace(world, frame="cannon")
    ep, _, _, _ = launch_lib.reset_episode(world, CONSTS, jax.random.key(1))
    ep = ep.replace(fires_right=jnp.bool_(False))
    rng = np.random.default_rng(0)
    for _ in range(20):
        v = view(pos=(rng.uniform(1, 5), rng.uniform(-2, 2)), vel=(rng.uniform(-9, -5), rng.uniform(-2, 4)),
                 joints=tuple(rng.uniform(-3, 3, 3)))
        commands = [observation_lib.world_command(c, ep, policy_lib.Interceptor(c)(None, observation_lib.observe(c, CONSTS, ep, v)))
                    for c in (world, cannon)]
        np.testing.assert_allclose(*commands, atol=1e-3)


def test_frame_is_checked():
    with pytest.raises(ValueError, match="frame='flipped'"):
        rules.RulesConfig(frame="flipped")
    with pytest.raises(settings.UsageError, match="frame='flipped'"):
        settings.RunConfig.of(frame="flipped")
