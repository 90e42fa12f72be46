"""Episode rules on the cpu backend: scripted scenarios give exactly the expected events."""

import json
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shaper import policy as policy_lib
from shaper import events as events_lib, launch, observation as observation_lib, rules, scene
from shaper import scoring
from shaper.sim import cpu

from helpers import FASTEST, Held, Spin, aimed, outcomes, polygon_xz

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "scripts"))
import physics_check  # noqa: E402

CONTACT = scoring.table_weights("contact")
# The largest ratio (with 1 m/s of slack) over the energy test's 200-odd contacts was 1.6, one contact; the
# others were under 0.8 (before the per-joint servo gains: 16).
BOUND_RATIO = 2.0
ARROW = scene.load(shapes=("arrow",))


def run(config, policy=policy_lib.Still(), params=None, episodes=1, steps=600, scn=ARROW,
        seed=0, record=True):
    backend = cpu.CpuBackend(scn, config)
    params = jnp.zeros((1, 1)) if params is None else params
    keys = jax.random.split(jax.random.key(seed), episodes)
    return backend.run(policy, params, keys, steps, record=record)


def flights_ended(counts):
    return sum(counts[o] for o in rules.OUTCOMES)


@pytest.mark.slow
def test_clear_shot_hits_target_once_per_flight():
    # Over the hanging arm (which fills z < 0 at x = 0) and under the goal box.
    result, trace = run(aimed(5.0, FASTEST, 0.5))
    c = outcomes(result)
    assert c["target_wall"] >= 4
    assert c["target_wall"] == flights_ended(c)
    assert c["launches"] == c["target_wall"] + 1   # the last flight is still in the air
    assert c["arm_contact"] == 0
    # One target event per flight: every event step is a distinct flight end.
    ev = trace["events"][0, 0, :, rules.EVENTS.index("target_wall")]
    assert ev.max() == 1
    assert float(result.score(CONTACT)[0, 0]) == -250.0 * c["target_wall"]


@pytest.mark.slow
def test_shot_into_goal_box():
    result, _ = run(aimed(30.0, 9.5, 0.0, aim_at_target=False), steps=300)
    c = outcomes(result)
    assert c["goal_box"] >= 1 and c["goal_box"] == flights_ended(c)


@pytest.mark.slow
def test_goal_box_mirrors_with_the_cannon():
    result, trace = run(aimed(30.0, 9.5, 0.0, side="right", aim_at_target=False), steps=300)
    assert outcomes(result)["goal_box"] >= 1
    np.testing.assert_allclose(trace["placement"].goal_pos[0], [-4.5, 0.0, 2.5])


@pytest.mark.slow
def test_shot_into_the_arm_counts_once_per_contact():
    once, trace = run(aimed(0.0, FASTEST, -0.8), steps=100)
    per_step, _ = run(aimed(0.0, FASTEST, -0.8, count_per_step=True), steps=100)
    arm = outcomes(once)["arm_contact"]
    assert arm >= 1
    # Each count is the start of a contact: never two in consecutive steps.
    ev = trace["events"][0, 0, :, rules.EVENTS.index("arm_contact")]
    assert not np.any(ev[1:] & ev[:-1])
    assert outcomes(per_step)["arm_contact"] >= arm
    assert float(once.score(CONTACT)[0, 0]) == 10.0 * arm - 250.0 * outcomes(once)["target_wall"]


@pytest.mark.slow
def test_return_shot_into_the_cannon():
    # Straight up out of the muzzle and back down onto the cannon.
    config = aimed(90.0, rules.RulesConfig().speed[0], -1.25, aim_at_target=False)
    result, _ = run(config, steps=400)
    c = outcomes(result)
    assert c["cannon"] >= 1 and c["cannon"] == flights_ended(c)
    assert float(result.score(CONTACT)[0, 0]) == 250.0 * c["cannon"]


def test_timeout_ends_a_stuck_flight():
    config = aimed(90.0, rules.RulesConfig().speed[0], -1.25, aim_at_target=False,
                   flight_timeout=0.5)
    result, _ = run(config, steps=300)
    c = outcomes(result)
    assert c["timeout"] >= 4 and c["cannon"] == 0
    # Under 'defend_hold' a flight that outlasts the time-out costs as much as the target wall;
    # under 'defend' it costs nothing (the trap that table leaves: RESULTS 2v).
    assert float(result.score(scoring.table_weights("defend_hold"))[0, 0]) == -500.0 * c["timeout"]
    assert float(result.score(scoring.table_weights("defend"))[0, 0]) == 0.0


@pytest.mark.slow
def test_fastest_launches_never_leave_the_arena():
    # >= 1,000 launches at top speed, from the full raw angle ranges, both sides, every shape,
    # with the arm spinning every joint at the limit. (The spun arm's folded links cage about
    # a tenth of the polygons near its base until their flight times out.)
    full = scene.load()
    config = rules.RulesConfig(speed=(FASTEST, FASTEST), aim_at_target=False)
    result, trace = run(config, Spin(4.0), jnp.zeros((4, 1)), episodes=11, steps=5400, scn=full)
    assert outcomes(result)["launches"] >= 1000
    xz = polygon_xz(full, trace["qpos"])
    g = full.geometry
    # Never outside the walls' outer faces (the 15 m x 8.5 m window)...
    assert np.all(np.abs(xz[..., 0]) < 7.5) and np.all(np.abs(xz[..., 1]) < 4.25)
    # ...and a polygon whose centre got past a wall's inner face ended its flight there, in that
    # control step or the next (contact sensors read the contacts at the start of the last
    # physics step). Swatted polygons reach 60-70 m/s, 0.3 m a physics step: they stop inside
    # the 0.5 m wall.
    past = ((xz[..., 0] < g.wall_left) | (xz[..., 0] > g.wall_right)
            | (xz[..., 1] < g.wall_floor) | (xz[..., 1] > g.wall_ceiling))
    walls = [rules.EVENTS.index(e) for e in ("target_wall", "safe_wall", "neutral_wall")]
    ended = trace["events"][..., walls].sum(-1) > 0
    ended[..., :-1] |= ended[..., 1:]
    assert past.sum() > 0 and np.all(ended[past])
    assert outcomes(result)["nan"] == 0


def _side_of_links(scn, qpos):
    """Signed distance of the polygon's centre to each link's line and where it projects
    along the link, (..., 3) each."""
    consts = rules.make_consts(scn)
    angle = qpos[..., scn.ids.arm_qpos]
    _, _, starts, ends = jax.vmap(lambda a: observation_lib.link_geometry(consts, a, a))(
        jnp.asarray(angle.reshape(-1, 3)))
    starts, ends = np.asarray(starts), np.asarray(ends)
    p = polygon_xz(scn, qpos).reshape(-1, 1, 2)
    d = ends - starts
    rel = p - starts
    length = np.linalg.norm(d, axis=-1)
    cross = (d[..., 0] * rel[..., 1] - d[..., 1] * rel[..., 0]) / length
    along = (rel * d).sum(-1) / length**2
    shape = qpos.shape[:-1] + (3,)
    return cross.reshape(shape), along.reshape(shape)


# The default physics, and at its step the Newton 6/6 and half gains of the default alone (the
# energy fix of README "Physics you can trust" was first measured at 2 substeps): both keep
# the links solid.
PHYSICS = {"default": scene.Physics(), "two_substeps": scene.Physics(substeps=2)}


@pytest.mark.slow
@pytest.mark.parametrize("physics", PHYSICS)
def test_no_pass_through_arm_links(physics):
    # The fastest links against the fastest launches, every shape: the straight arm swung at
    # the limit (its tip at 14 m/s) both ways, and the wrist alone. Folding joints are left
    # out: links pass through each other, and a polygon caught between two of them has no
    # way out but through one.
    full = scene.load(PHYSICS[physics])
    config = rules.RulesConfig(speed=(FASTEST, FASTEST))
    policies = jnp.array([[4.0, 0, 0], [-4.0, 0, 0], [0, 0, 4.0], [0, 0, -4.0]])
    result, trace = run(config, Held(), policies, episodes=4, steps=1200, scn=full)
    assert outcomes(result)["arm_contact"] >= 20
    cross, along = _side_of_links(full, trace["qpos"])
    relaunch = trace["events"][..., rules.EVENTS.index("launches")] > 0
    near = np.abs(cross) < 0.35                      # within reach of the link's surface
    inside = (along > 0.05) & (along < 0.95)         # alongside the link, not round its tip
    flip = np.sign(cross[..., 1:, :]) != np.sign(cross[..., :-1, :])
    crossing = flip & near[..., 1:, :] & near[..., :-1, :] & inside[..., 1:, :] & inside[..., :-1, :]
    crossing &= ~relaunch[..., 1:, None] & ~relaunch[..., :-1, None]
    assert crossing.sum() == 0


@pytest.mark.slow
@pytest.mark.parametrize("physics", PHYSICS)
def test_actuators_track_under_load(physics):
    # Each joint alone at the limit, either way, the others held: 90 % of the command (joint
    # rates relative to the parent link) within 4 control steps, with the arm's weight on it.
    # (Measured on 2026-12-17: from control step 2 at the default, 3 with the energy fix.)
    commands = jnp.concatenate([jnp.eye(3) * 4.0, -jnp.eye(3) * 4.0])
    arrow = scene.load(PHYSICS[physics], shapes=("arrow",))
    result, trace = run(aimed(5.0, FASTEST, 0.5), Held(), commands, steps=16, scn=arrow)
    q = trace["qpos"][:, 0][..., arrow.ids.arm_qpos]
    rate = np.diff(q, axis=1) / scene.CONTROL_DT
    moving = np.asarray(commands) != 0
    assert np.all(np.abs(rate[:, 4:][np.broadcast_to(moving[:, None], rate[:, 4:].shape)]) > 0.9 * 4.0), rate


@pytest.mark.slow
def test_same_key_same_events():
    config = rules.RulesConfig()
    pc = policy_lib.PolicyConfig()
    params = policy_lib.init_population(pc, jax.random.key(1), 2)
    a = run(config, policy_lib.make_policy(pc), params, episodes=2, steps=300, seed=4)
    b = run(config, policy_lib.make_policy(pc), params, episodes=2, steps=300, seed=4)
    np.testing.assert_array_equal(a[1]["events"], b[1]["events"])
    np.testing.assert_array_equal(a[1]["qpos"], b[1]["qpos"])
    np.testing.assert_array_equal(np.asarray(a[0].counts), np.asarray(b[0].counts))


@pytest.mark.slow
def test_agents_meet_the_same_launches():
    # Common random numbers: agents that fly the same way see the same flights.
    result, trace = run(rules.RulesConfig(), policy_lib.Still(), jnp.zeros((3, 1)), episodes=2,
                        steps=400, seed=2)
    np.testing.assert_array_equal(trace["qpos"][0], trace["qpos"][2])
    assert not np.array_equal(trace["qpos"][0, 0], trace["qpos"][0, 1])


@pytest.mark.slow
def test_nan_in_one_simulation_stays_there():
    pc = policy_lib.PolicyConfig()
    params = policy_lib.init_population(pc, jax.random.key(1), 3)
    poisoned = params.at[1].set(jnp.nan)
    pol = policy_lib.make_policy(pc)
    clean, _ = run(rules.RulesConfig(), pol, params, episodes=2, steps=200, seed=3)
    dirty, _ = run(rules.RulesConfig(), pol, poisoned, episodes=2, steps=200, seed=3)
    assert np.all(np.asarray(dirty.score(CONTACT)[1]) == scoring.NAN_SCORE)
    assert np.all(np.asarray(dirty.count("nan")[1]) == 1)
    for agent in (0, 2):
        np.testing.assert_array_equal(np.asarray(dirty.counts[agent]), np.asarray(clean.counts[agent]))
        assert np.all(np.asarray(dirty.count("nan")[agent]) == 0)


def test_observation_shape_and_scaling():
    scn = scene.load()
    consts = rules.make_consts(scn)
    for scaling in ("program", "metric"):
        config = rules.RulesConfig(obs_scaling=scaling, observation="paper")  # by index
        ep, _, reset, _ = launch.reset_episode(config, consts, jax.random.key(0))
        view = rules.View(polygon_pos=jnp.zeros(2), polygon_angle=jnp.float32(0.0),
                          polygon_vel=jnp.array([25.0, 0.0]), polygon_angvel=jnp.float32(0.0),
                          joint_angle=jnp.zeros(3), joint_vel=jnp.zeros(3),
                          touching=jnp.zeros(len(scene.OBJECTS), bool), finite=jnp.bool_(True))
        obs = np.asarray(observation_lib.observe(config, consts, ep, view))
        assert obs.shape == (28,)
        if scaling == "program":
            # The arena's centre is pixel (750, 425) of a 1500 x 850 window; 25 m/s = 2500 px/s.
            np.testing.assert_allclose(obs[:2], [0.05, 0.05], atol=1e-6)
            np.testing.assert_allclose(obs[4], 0.1, atol=1e-6)
            # Inputs beyond the window's range clip: twice the speed reads the same.
            fast = np.asarray(observation_lib.observe(config, consts, ep, view.replace(
                polygon_vel=jnp.array([50.0, 0.0]))))
            np.testing.assert_allclose(fast[4], 0.1, atol=1e-6)
            # The hanging arm's first link ends 1.75 m below the base.
            np.testing.assert_allclose(obs[11], (425 + 175) / 850 / 10, atol=1e-6)
        else:
            np.testing.assert_allclose(obs[:2], [0.0, 0.0], atol=1e-6)
            np.testing.assert_allclose(obs[4], 2.5, atol=1e-6)      # over 10 m/s, unclipped
        # The launch's power is the last input: its speed over the speed range.
        lo, hi = config.speed
        power = (float(ep.launch.speed) - lo) / (hi - lo)
        np.testing.assert_allclose(obs[-1], power / (10.0 if scaling == "program" else 1.0), atol=1e-6)


@pytest.mark.slow
def test_aimed_launches_reach_the_target_wall():
    # The launches' free flights, sampled (not the closed form that chose them): each reaches
    # the target wall's plane without touching the ceiling, the floor or the goal box first.
    scn = scene.load()
    consts = rules.make_consts(scn)
    config = rules.RulesConfig()
    ep, pool, _, _ = jax.vmap(lambda k: launch.reset_episode(config, consts, k))(
        jax.random.split(jax.random.key(0), 64))
    g, geo = float(consts.gravity), scn.geometry
    radius = np.asarray(consts.shape_radius)[np.asarray(pool.shape)]              # (64, L)
    (x0, z0), (vx, vz) = np.moveaxis(np.asarray(pool.position), -1, 0), np.moveaxis(
        np.asarray(pool.velocity), -1, 0)
    right = np.asarray(ep.fires_right)[:, None]
    wall = np.where(right, geo.wall_right - radius, geo.wall_left + radius)
    t = np.linspace(0.0, 1.0, 2000) * ((wall - x0) / vx)[..., None]             # (64, L, 2000)
    x = x0[..., None] + vx[..., None] * t
    z = z0[..., None] + vz[..., None] * t - 0.5 * g * t * t
    r = radius[..., None]
    in_arena = ((z < geo.wall_ceiling - r) & (z > geo.wall_floor + r)).all(-1)
    goal = np.asarray(ep.goal_centre)[:, None, None, :]
    half = np.asarray(geo.goal_half)
    in_goal = ((np.abs(x - goal[..., 0]) < half[0] + r) & (np.abs(z - goal[..., 1]) < half[1] + r)).any(-1)
    ok = (vx * np.where(right, 1.0, -1.0) > 0) & in_arena & ~in_goal
    assert ok.mean() > 0.999, ok.mean()


def test_bad_rules_config_named():
    with pytest.raises(ValueError, match="obs_scaling='pixels'"):
        rules.RulesConfig(obs_scaling="pixels")
    with pytest.raises(ValueError, match="middle"):
        rules.RulesConfig(cannon_side="middle")
    with pytest.raises(ValueError, match="no_such_table"):
        scoring.table_weights("no_such_table")


@pytest.mark.slow
def test_arm_contacts_make_no_energy_and_nothing_leaves_the_arena():
    # Random networks (their commands saturate at the joint-rate limit much of the time) on
    # the full scene: no recorded state has the polygon past a wall's outer face, and after an
    # arm contact the polygon is no faster than its incoming speed plus twice the link's, with
    # 1 m/s of slack for the finite differences and gravity (shaper/checks.py). Before the
    # per-joint servo gains, the same flights had contacts at 16x that bound (270 m/s out).
    from shaper import checks, evaluate
    full = scene.load()
    config = rules.RulesConfig()
    pc = policy_lib.PolicyConfig(inputs=len(rules.observation_names(config)))
    genomes = jnp.asarray(evaluate.random_genomes(pc, 7, 16))
    keys = jax.random.split(jax.random.key(11), 2)
    _, trace = cpu.CpuBackend(full, config).run(policy_lib.make_policy(pc), genomes, keys,
                                                900, record=True)
    assert checks.escapes(full, trace["qpos"]) == 0
    speeds = checks.contact_speeds(full, trace["qpos"], trace["events"], trace["shape"])
    # Enough contacts for the bound to mean something: 200 or more with mujoco 4.0.1, 196 with 4.1.0
    # (the same flights; the versions' contacts differ slightly).
    assert speeds.incoming.size >= 150
    ratio = speeds.ratio(slack=1.0)
    assert ratio.max() <= BOUND_RATIO, (ratio.max(), np.sort(ratio)[-5:])


def test_contact_speeds_flag_a_polygon_leaving_faster_than_the_bound():
    # A made-up trace: the arm hangs still, the polygon comes at link 1 at 2 m/s and, after the
    # contact step, leaves at 10 m/s: over the bound. The same exit with the polygon spinning
    # at 150 rad/s before the hit is within it (its spin energy counts as sqrt(I/m) x 150).
    from shaper import checks
    full = scene.load()
    T, dt = 12, scene.CONTROL_DT
    qpos = np.zeros((T, full.model.nq))
    x = np.where(np.arange(T) <= 6, -0.3 + 2.0 * dt * np.arange(T), 0.0)
    x[7:] = x[6] - 10.0 * dt * np.arange(1, T - 6)
    origin = full.geometry.polygon_origin
    qpos[:, full.ids.polygon_qpos[0]] = x - origin[0]
    qpos[:, full.ids.polygon_qpos[1]] = -1.0 - origin[1]
    events = np.zeros((T, len(rules.EVENTS)), np.int32)
    events[6, rules.EVENTS.index("arm_contact")] = 1
    speeds = checks.contact_speeds(full, qpos, events, np.zeros(T, int))
    assert speeds.link.tolist() == [0.0] and speeds.links.tolist() == [1]
    np.testing.assert_allclose(speeds.incoming, 2.0, rtol=1e-6)
    assert speeds.ratio(slack=1.0)[0] > 3
    qpos[:, full.ids.polygon_qpos[2]] = 150.0 * dt * np.arange(T)
    spinning = checks.contact_speeds(full, qpos, events, np.zeros(T, int))
    assert spinning.incoming[0] > 2.0 + 150 * np.sqrt(0.0005 / 0.12) * 0.99
    assert spinning.ratio()[0] < 1


@pytest.mark.slow
def test_physics_check_script_takes_the_physics_and_names_bad_values(tmp_path, capsys):
    out = tmp_path / "check.json"
    assert physics_check.main(["--agents", "2", "--episodes", "1", "--steps", "120",
                               "--ls-iterations", "4", "--joint-gain", "1.0", "--substeps", "2",
                               "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert (report["ls_iterations"], report["joint_gain"], report["substeps"]) == (4, 1.0, 2)
    assert report["solver_iterations"] == scene.Physics().solver_iterations
    assert report["escapes"] == 0 and report["contacts"] > 0
    # Every contact checked once, by the links it touched; none over the bound is more than
    # were checked, and the worst is the largest ratio's.
    links = report["one_link"]["contacts"] + report["two_or_more_links"]["contacts"]
    assert links == report["contacts"]
    assert report["over_1_with_1ms_slack"] <= report["over_1"] <= report["contacts"]
    worst = report["worst"]
    assert worst["outgoing"] / (worst["incoming"] + 2 * worst["link"]) == \
        pytest.approx(report["largest_ratio"], rel=1e-4)
    with pytest.raises(SystemExit):
        physics_check.main(["--joint-gain", "0", "--json", str(tmp_path / "bad.json")])
    assert "joint_gain=0.0" in capsys.readouterr().err
    assert not (tmp_path / "bad.json").exists()


def test_score_is_the_counts_points_or_the_nan_score():
    counts = np.zeros((2, 3, len(rules.EVENTS)), np.int32)
    counts[..., rules.EVENTS.index("arm_contact")] = 4
    counts[..., rules.EVENTS.index("target_wall")] = 1
    counts[1, 2, rules.EVENTS.index("nan")] = 1      # this episode blew up after scoring
    for xs in (counts, jnp.asarray(counts)):
        score = np.asarray(scoring.score(xs, CONTACT))
        assert score.dtype == (np.float64 if isinstance(xs, np.ndarray) else np.float32)
        expected = np.full((2, 3), 10.0 * 4 - 250.0)
        expected[1, 2] = scoring.NAN_SCORE
        np.testing.assert_array_equal(score, expected)
        # Points have no NaN rule: pooled counts of many episodes.
        assert float(scoring.points(xs.sum(axis=(0, 1)), CONTACT)) == 6 * (10.0 * 4 - 250.0)


def test_goal_approach_counts_each_level_once_a_flight_after_the_arm_touched():
    config = aimed(30.0, 9.5, 0.0)                      # a left cannon: the box on the right
    consts = rules.make_consts(ARROW)
    episode, pool, _, _ = launch.reset_episode(config, consts, jax.random.key(0))
    mouth = np.asarray(launch.goal_mouth(consts, episode))
    np.testing.assert_allclose(mouth, [4.5 - 0.95, 2.5])
    touch_arm = np.zeros(len(scene.OBJECTS), bool)
    touch_arm[scene.OBJECTS.index("link3")] = True
    touch_target = np.zeros(len(scene.OBJECTS), bool)
    touch_target[scene.OBJECTS.index("right_wall")] = True

    def step(episode, distance, touching=np.zeros(len(scene.OBJECTS), bool), vel=None):
        # Free flight (no hit) unless `vel` jumps; the polygon `distance` left of the mouth.
        free = episode.prev_vel - jnp.array([0.0, consts.gravity * consts.control_dt])
        v = rules.View(polygon_pos=jnp.asarray(mouth - [distance, 0.0], jnp.float32),
                       polygon_angle=jnp.float32(0), polygon_angvel=jnp.float32(0),
                       polygon_vel=free if vel is None else jnp.asarray(vel, jnp.float32),
                       joint_angle=jnp.zeros(3), joint_vel=jnp.zeros(3),
                       touching=jnp.asarray(touching), finite=jnp.bool_(True))
        episode, _, events = events_lib.advance(config, consts, episode, v, pool)
        return episode, int(events[rules.EVENTS.index("goal_approach")])

    episode, n = step(episode, 0.7)
    assert n == 0                                       # untouched: no approach counts
    episode, n = step(episode, 1.5, touch_arm)
    assert n == 1                                       # within 2 m once touched
    episode, n = step(episode, 0.7)
    assert n == 1                                       # within 1 m: one more level
    episode, n = step(episode, 0.7)
    assert n == 0                                       # a level counts once a flight
    episode, n = step(episode, 0.3)
    assert n == 1 and int(episode.counts[rules.EVENTS.index("goal_approach")]) == 3
    # A hit on the target wall ends the flight; the next starts untouched, at level 0.
    episode, n = step(episode, 0.3, touch_target, vel=(-5.0, 0.0))
    assert int(episode.flight) == 1 and not bool(episode.touched) and int(episode.approach) == 0
    episode, n = step(episode, 0.3)
    assert n == 0
    # The 'goal' table pays 50 for each level.
    counts = episode.counts
    unapproached = counts.at[rules.EVENTS.index("goal_approach")].set(0)
    goal = scoring.table_weights("goal")
    assert float(scoring.points(counts, goal)) - float(scoring.points(unapproached, goal)) == 3 * 50.0


def test_goal_approach_distances_are_checked():
    with pytest.raises(ValueError, match="goal_approach"):
        rules.RulesConfig(goal_approach=(1.0, 2.0))
    with pytest.raises(ValueError, match="goal_approach"):
        rules.RulesConfig(goal_approach=(float("inf"), 1.0))
