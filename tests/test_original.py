"""`--preset original`: the original pymunk program's rules, each a setting of its stage, on
scripted flights and as pure functions (mjx agreement: tests/test_mjx.py)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shaper import evaluate, events as events_lib, launch, policy as policy_lib, rules, scene
from shaper import report as report_lib, scoring, settings, stats, sweeps
from shaper.evolve import ga
from shaper.sim import cpu, episode

from helpers import outcomes

ORIGINAL = settings.RunConfig.of(**settings.PRESETS["original"])
RULES = ORIGINAL.rules
PHYSICS = ORIGINAL.physics
SCENE = scene.load(PHYSICS)              # the original's arrow alone, with its drag
CONSTS = rules.make_consts(SCENE)
ALL = scoring.table_weights("all")         # the original program's scores, all at once
_E = {e: i for i, e in enumerate(rules.EVENTS)}


def scripted(elevation, speed, **changes):
    """The original's rules with every launch at this elevation (whole degrees) and speed."""
    return dataclasses.replace(RULES, elevation_right=(elevation, elevation), speed=(speed, speed),
                               **changes)


def fly(config, steps=400, loop="auto", scn=SCENE):
    backend = cpu.CpuBackend(scn, config, loop=loop)
    keys = jax.random.split(jax.random.key(0), 1)
    return backend.run(policy_lib.Still(), jnp.zeros((1, 1)), keys, steps, record=True)


# ------------------------------------------------------------------------- scoring by the rules

def touching(*objects):
    return jnp.array([o in objects for o in scene.OBJECTS])


def one_step(config, objects, dv, before=jnp.array([3.0, 0.0]), pos=(6.9, 0.0), episode_=None):
    """advance() of one control step in which the polygon touched `objects` and its velocity
    changed by `dv` (2,) beyond gravity. Returns (episode before, after, reset, events)."""
    if episode_ is None:
        episode_, pool, _, _ = launch.reset_episode(config, CONSTS, jax.random.key(0))
        episode_ = episode_.replace(prev_vel=before)
    _, pool, _, _ = launch.reset_episode(config, CONSTS, jax.random.key(0))
    gravity = jnp.array([0.0, -float(CONSTS.gravity) * float(CONSTS.control_dt)])
    view = rules.View(polygon_pos=jnp.array(pos), polygon_angle=jnp.float32(0.0),
                      polygon_vel=episode_.prev_vel + gravity + jnp.asarray(dv, jnp.float32),
                      polygon_angvel=jnp.float32(0.0), joint_angle=jnp.zeros(3),
                      joint_vel=jnp.zeros(3), touching=touching(*objects), finite=jnp.bool_(True))
    after, reset, events = events_lib.advance(config, CONSTS, episode_, view, pool)
    return episode_, after, reset, dict(zip(rules.EVENTS, np.asarray(events).tolist()))


@pytest.mark.slow
def test_the_hit_threshold_is_the_originals_impulse_of_300():
    # 300 (mass x px/s) on the arrow's mass 12 is 25 px/s, 0.25 m/s at 100 px a metre.
    assert rules.impulse_dv() == pytest.approx(0.25)
    assert RULES.contact_dv == pytest.approx(300 / 12 / 100)
    for impulse, hit in ((299.0, False), (301.0, True)):
        dv = [-rules.impulse_dv(impulse), 0.0]          # the target (right) wall stops it
        before, after, reset, events = one_step(RULES, ["right_wall"], dv)
        assert events["target_wall"] == int(hit), impulse
        assert float(scoring.points(after.counts - before.counts, ALL)) == (-250.0 if hit else 0.0)
        assert bool(reset.relaunch) == hit and int(after.flight) == int(hit)


@pytest.mark.slow
def test_a_safe_wall_hit_scores_at_every_step_and_the_flight_goes_on():
    dv = [rules.impulse_dv(301.0), 0.0]
    ep = None
    for step in range(3):     # three steps pressed into the safe (left) wall: +50 each
        before, ep, reset, events = one_step(RULES, ["left_wall"], dv, before=jnp.array([-3.0, 0.0]),
                                             pos=(-6.9, 0.0), episode_=ep)
        assert events["safe_wall"] == 1 and float(scoring.points(ep.counts - before.counts, ALL)) == 50.0
        assert not bool(reset.relaunch) and int(ep.flight) == 0
    # Under the default rules the first hit ends the flight.
    _, after, reset, events = one_step(rules.RulesConfig(cannon_side="left"), ["left_wall"], dv,
                                       before=jnp.array([-3.0, 0.0]), pos=(-6.9, 0.0))
    assert events["safe_wall"] == 1 and bool(reset.relaunch)


def test_cannon_arm_and_goal_side_hits():
    dv = [0.0, rules.impulse_dv(301.0)]
    _, after, reset, events = one_step(RULES, ["cannon", "link2"], dv)
    assert events["cannon"] == 1 and events["arm_contact"] == 1 and not bool(reset.relaunch)
    assert float(scoring.points(after.counts, ALL)) == 250.0 + 10.0
    for side in ("goal_top", "goal_bottom", "goal_back"):   # from outside the region as well
        _, after, reset, events = one_step(RULES, [side], dv, pos=(0.0, 0.0))
        assert events["goal_box"] == 1 and bool(reset.relaunch) and float(scoring.points(after.counts, ALL)) == 300.0
    # A weak touch of a side scores nothing, and the region counts only under the default rules.
    _, _, _, events = one_step(RULES, ["goal_back"], [0.0, rules.impulse_dv(299.0)])
    assert events["goal_box"] == 0
    _, _, _, events = one_step(RULES, [], [0.0, 0.0], pos=tuple(CONSTS.goal_centre.tolist()))
    assert events["goal_box"] == 0
    _, _, _, events = one_step(rules.RulesConfig(cannon_side="left"), [], [0.0, 0.0],
                               pos=tuple(CONSTS.goal_centre.tolist()))
    assert events["goal_box"] == 1


def test_no_flight_timeout():
    assert RULES.timeout_steps is None and "timeout" not in RULES.flight_ends
    assert RULES.flight_ends == ("target_wall", "neutral_wall", "goal_box")
    ep, _, _, _ = launch.reset_episode(RULES, CONSTS, jax.random.key(0))
    ep = ep.replace(flight_steps=jnp.int32(100_000))
    _, after, reset, events = one_step(RULES, [], [0.0, 0.0], episode_=ep)
    assert events["timeout"] == 0 and not bool(reset.relaunch)


# ------------------------------------------------------------------------- scripted flights

@pytest.mark.slow
@pytest.mark.parametrize("loop", ["native", "batch"])
def test_a_safe_wall_hit_goes_on_flying(loop):
    # Up and back out of the cannon onto the safe (left) wall; then down to the floor.
    config = scripted(160, 7.0)
    result, trace = fly(config, steps=240, loop=loop)
    ev = trace["events"][0, 0]
    safe = np.flatnonzero(ev[:, _E["safe_wall"]])
    ends = np.flatnonzero(ev[:, [_E[e] for e in RULES.flight_ends]].sum(-1))
    assert len(safe) >= 1 and len(ends) == 1
    assert ev[ends[0], _E["neutral_wall"]] == 1 and ends[0] > safe[-1] + 30   # it flew on
    assert ev[:ends[0], _E["launches"]].sum() == 0                            # one flight
    assert float(result.score(ALL)[0, 0]) == 50.0 * len(safe)
    # The same launch under the default rules ends at the safe wall, scored once.
    default = dataclasses.replace(config, continuing=(), goal="region", flight_timeout=10.0)
    c = outcomes(fly(default, steps=240, loop=loop)[0])
    assert c["safe_wall"] >= 1 and c["neutral_wall"] == 0


@pytest.mark.slow
def test_a_cannon_hit_goes_on_too():
    result, trace = fly(scripted(89, 4.0), steps=330)
    c = outcomes(result)
    assert c["cannon"] >= 1 and c["launches"] == 1 + c["neutral_wall"]
    assert float(result.score(ALL)[0, 0]) == 250.0 * c["cannon"] + 50.0 * c["safe_wall"]


@pytest.mark.slow
def test_the_fixed_cannon_and_whole_degree_launches():
    keys = jax.random.split(jax.random.key(3), 16)
    ep, pool, _, placement = jax.vmap(lambda k: launch.reset_episode(RULES, CONSTS, k))(keys)
    # Pixel (300, 325) of the original's window, firing right, in every episode.
    assert rules.original_pixel(300, 325) == (-4.5, 1.0)
    np.testing.assert_allclose(np.asarray(ep.cannon_pos), np.tile([-4.5, 1.0], (16, 1)), atol=1e-6)
    assert bool(np.all(ep.fires_right))
    degrees = np.rad2deg(np.asarray(pool.angle, np.float64))
    np.testing.assert_allclose(degrees, np.round(degrees), atol=1e-4)
    # randint(-60, 20) in pygame's y-down angles: elevations -20..60, both ends included.
    assert set(np.round(degrees).astype(int).ravel()) == set(range(-20, 61))
    speed = np.asarray(pool.speed)
    assert speed.min() >= 7500 / 1200 and speed.max() <= 12500 / 1200
    # No aiming filter: many raw launches would miss the target wall in free flight.
    radius = CONSTS.shape_radius[pool.shape]
    hits = jax.vmap(jax.vmap(lambda fr, gc, s, v, r: launch.free_flight_hits_target(
        CONSTS, fr, gc, s, v, r), in_axes=(None, None, 0, 0, 0)))(
        ep.fires_right, ep.goal_centre, pool.position, pool.velocity, radius)
    assert 0.1 < float(np.mean(hits)) < 0.7
    # The default rules draw over the reals and keep only launches that reach the target.
    _, default_pool, _, _ = launch.reset_episode(rules.RulesConfig(), CONSTS, keys[0])
    default_degrees = np.rad2deg(np.asarray(default_pool.angle, np.float64))
    assert np.abs(default_degrees - np.round(default_degrees)).max() > 0.1


# ------------------------------------------------------------------------- drag

def kick(angle, vel, spin=0.0):
    view = rules.View(polygon_pos=jnp.zeros(2), polygon_angle=jnp.float32(angle),
                      polygon_vel=jnp.asarray(vel, jnp.float32), polygon_angvel=jnp.float32(spin),
                      joint_angle=jnp.zeros(3), joint_vel=jnp.zeros(3),
                      touching=touching(), finite=jnp.bool_(True))
    return np.asarray(events_lib.drag_kick(CONSTS, view))


def test_drag_is_the_originals_formula():
    # Nose first: no drag, and the spin halves.
    np.testing.assert_allclose(kick(0.0, [8.0, 0.0], spin=2.0), [0.0, 0.0, -1.0], atol=1e-6)
    # Broadside at 8 m/s, flying +x with the nose up: 0.02 x 64 = 1.28 m/s off the speed; the
    # tail (0.5 m below) is pushed back (-x), turning the nose clockwise, into the flight;
    # the spin it gives is halved: 0.5 x (0.5 x 1.28 / 0.0118).
    dvx, dvz, dspin = kick(np.pi / 2, [8.0, 0.0])
    assert dvx == pytest.approx(-1.28, rel=1e-5) and dvz == pytest.approx(0.0, abs=1e-6)
    assert dspin == pytest.approx(-0.5 * 0.5 * 1.28 / 0.0118, rel=1e-4)
    # 300 px/s at 30 degrees off the heading, in the original's pixels: (1 - cos 30) x 300^2 x
    # 0.0002 px/s per frame.
    a = np.deg2rad(30.0)
    dv = kick(0.0, [3.0 * np.cos(a), 3.0 * np.sin(a)])[:2]
    assert np.linalg.norm(dv) * 100 == pytest.approx((1 - np.cos(a)) * 300 ** 2 * 0.0002, rel=1e-4)


@pytest.mark.slow
def test_drag_turns_a_flying_arrow_into_its_flight_on_both_loops():
    # A flat, fast shot: without drag the arrow keeps its launch angle while gravity bends the
    # flight down; with drag it turns after the flight (lagging, as the original's did: the
    # drag grows with the square of the angle off the flight) and loses speed. Both loops
    # apply it bitwise alike.
    config = scripted(30, 9.0)
    plain = scene.load(dataclasses.replace(PHYSICS, drag=0.0, spin_kept=1.0))
    runs = {loop: fly(config, steps=80, loop=loop)[1] for loop in ("native", "batch")}
    np.testing.assert_array_equal(runs["native"]["qpos"], runs["batch"]["qpos"])
    _, bare = fly(config, steps=80, scn=plain)
    ids = SCENE.ids

    def heading_and_flight(qpos):
        step = np.diff(qpos[:, ids.polygon_qpos[:2]], axis=0)
        return (qpos[1:, ids.polygon_qpos[2]], np.arctan2(step[:, 1], step[:, 0]),
                np.linalg.norm(step, axis=1) / scene.CONTROL_DT)

    heading, flight, speed = heading_and_flight(runs["native"]["qpos"][0, 0])
    bare_heading, bare_flight, bare_speed = heading_and_flight(bare["qpos"][0, 0])
    assert np.abs(bare_heading - np.deg2rad(30)).max() < 1e-3                 # unturned
    lag, bare_lag = heading - flight, bare_heading - bare_flight
    assert bare_lag[-1] > 0.3 and 0 < lag[-1] < 0.9 * bare_lag[-1]
    assert np.all(np.diff(heading[5:]) < 0)                                  # turning down
    assert speed[-1] < bare_speed[-1] - 0.05


# ------------------------------------------------------------------------- the controller

def test_world_angle_controller_is_the_originals():
    pc = ORIGINAL.policy_config()
    assert pc.command == "world_angle" and pc.angle_rate == 1.2
    names = rules.observation_names(RULES)
    obs = np.zeros(len(names), np.float32)
    world = [0.3, -0.2, 7.0]      # link 3 is more than one turn round: its input clips
    for i, a in enumerate(world):
        obs[names.index(f"link{i + 1}_angle")] = np.clip(-a / (2 * np.pi), -1, 1) / 10
    out = np.array([0.2, -0.1, 0.0], np.float32)
    rates = np.asarray(policy_lib.world_angle_rates(pc, jnp.asarray(out), jnp.asarray(obs)))
    # Targets: pymunk's y-down angles, 1.1 x output, are the negative of ours.
    target = -1.1 * out
    expected = np.clip(1.4005 * (target - np.array([0.3, -0.2, 2 * np.pi])), -1.2, 1.2)
    np.testing.assert_allclose(rates, expected, rtol=1e-5)
    # Large outputs aim at +-pi at most.
    rates = policy_lib.world_angle_rates(pc, jnp.array([50.0, -50.0, 0.0]), jnp.zeros(len(names)))
    np.testing.assert_allclose(np.asarray(rates), [-1.2, 1.2, 0.0])


@pytest.mark.slow
def test_world_angle_controller_holds_the_links_at_their_targets():
    pc = ORIGINAL.policy_config()
    out = jnp.array([0.8, -0.5, 1.2])      # world targets -0.88, 0.55, -1.32 rad

    @dataclasses.dataclass(frozen=True)
    class Fixed(policy_lib.Policy):     # the controller at fixed network outputs
        def apply(self, prepared, obs):
            return policy_lib.world_angle_rates(pc, out, obs)

    policy = Fixed()
    backend = cpu.CpuBackend(SCENE, dataclasses.replace(RULES, elevation_right=(60, 60)))
    _, trace = backend.run(policy, jnp.zeros((1, 1)), jax.random.split(jax.random.key(0), 1),
                           600, record=True)
    world = np.cumsum(trace["qpos"][0, 0][:, SCENE.ids.arm_qpos], axis=-1)
    # Within 0.1 rad: the velocity servos sag under the links' weight (the wrist's kv 120 at
    # the default half gain against its 6 N m gives 0.1 rad/s, 0.08 rad at the controller's
    # gain).
    np.testing.assert_allclose(world[-1], -1.1 * np.asarray(out), atol=0.1)
    joints = trace["qpos"][0, 0][:, SCENE.ids.arm_qpos]
    rate = np.abs(np.diff(joints, axis=0)) / scene.CONTROL_DT
    # Each joint's command is capped at 1.2 rad/s; a falling link's servo lets it run faster
    # by its gravity torque over kv (0.14 rad/s here at the default half gains).
    assert 1.1 < rate.max() < 1.2 + 0.16


def test_controller_setting_is_checked():
    with pytest.raises(ValueError, match="command='sideways'"):
        policy_lib.PolicyConfig(command="sideways")
    with pytest.raises(ValueError, match="command_rules"):
        policy_lib.PolicyConfig(command="world_angle")
    with pytest.raises(settings.UsageError, match="command"):
        settings.RunConfig.of(command="world_angle", base_policy="interceptor", observation="intercept")


# ------------------------------------------------------------------------- the GA's operators

def test_single_point_crossover_is_the_originals_default_here():
    assert ORIGINAL.strategy_config().crossover == "single_point"
    a, b = jnp.zeros(50), jnp.ones(50)
    child = np.asarray(ga.single_point_crossover(jax.random.key(4), a, b))
    cut = int(np.argmax(child))
    assert 1 <= cut <= 49 and np.all(child[:cut] == 0) and np.all(child[cut:] == 1)


@pytest.mark.slow
def test_upward_swap_mutation_nudges_only_the_swapped_genes_in_0_gamma():
    x = jnp.linspace(-0.9, 0.9, 400)
    key, eta, gamma = jax.random.key(5), 0.1, 0.05
    swapped = np.asarray(ga.upward_swap_mutation(key, x, eta, 0.0))   # the same swap, no nudge
    y = np.asarray(ga.upward_swap_mutation(key, x, eta, gamma))
    nudge = y - swapped
    moved = swapped != np.asarray(x)
    assert moved.sum() >= 0.8 * eta * 400 and (nudge != 0).sum() <= round(eta * 400)
    assert np.all(nudge >= 0) and np.all(nudge < gamma) and np.all(nudge[~moved & (nudge != 0)] >= 0)
    assert np.all(nudge[moved] > 0)                    # every swapped gene nudged up
    # The GA's "swap_up" step is this alone: no uniform noise on the others.
    z = np.asarray(ga.mutate(key, x, eta, gamma, "swap_up"))
    assert (z != np.asarray(x)).sum() <= round(eta * 400)
    # The paper's swap nudges both ways.
    both = np.asarray(ga.swap_mutation(key, x, eta, gamma)) - swapped
    assert both.min() < 0 < both.max()


@pytest.mark.slow
def test_the_originals_ga_breeds_clipped_children():
    cfg = ORIGINAL.strategy_config()
    assert (cfg.mutation, cfg.normalisation) == ("swap_up", "clip")
    g = ga.GA(cfg, n_genes=64)
    state = g.init(jax.random.key(0), jnp.full((16, 64), 0.999))
    state = g.tell(state.population, jnp.arange(16.0), state)
    children, _ = g.ask(jax.random.key(1), state)
    assert float(jnp.max(children)) == 1.0 and float(jnp.min(children)) >= 0.999


# ------------------------------------------------------------------------- settings

def test_every_rule_is_a_checked_setting():
    for bad, match in ((dict(continuing=("floor",)), "continuing"), (dict(goal="inside"), "goal"),
                       (dict(flight_timeout=-1.0), "flight.timeout"),
                       (dict(contact_dv=0.0), "contact.dv"), (dict(drag=-0.1), "drag"),
                       (dict(spin_kept=0.0), "spin.kept"), (dict(shapes=("circle",)), "shapes"),
                       (dict(normalisation="wrap"), "normalisation"),
                       (dict(mutation="swap_down"), "mutation"),
                       (dict(cannon_side="top"), "cannon.side")):
        with pytest.raises(settings.UsageError, match=match):
            settings.RunConfig.of(**bad)


def test_defaults_are_todays_rules():
    c = settings.RunConfig()
    assert c.rules == rules.RulesConfig() and c.physics == scene.Physics()
    assert c.strategy_config() == ga.GAConfig(crossover="uniform")
    assert c.policy_config().command == "rate"


def test_presets_still_load_old_config_files(tmp_path):
    # A config.json written before these settings existed (section 2c's champion's) loads with
    # today's rules; so does a paper-preset config without them.
    for path in ("docs/champion-2c/champion.json", "docs/residual-champion/champion.json"):
        old = json.loads(open(path).read())["run"]
        assert "continuing" not in old and "drag" not in old
        config = settings.RunConfig.from_json(old)
        assert config.rules == dataclasses.replace(
            rules.RulesConfig(), observation=config.rules.observation,
            obs_scaling=config.rules.obs_scaling, frame=config.rules.frame,
            count_per_step=config.rules.count_per_step)
        assert config.physics.drag == 0.0 and config.policy_config().command == "rate"
        # They ran with the physics defaults of their day, not today's.
        assert config.physics == dataclasses.replace(
            scene.Physics(**scene.PHYSICS_BEFORE), shapes=config.physics.shapes)
    paper = settings.RunConfig.of(**settings.PRESETS["paper"])
    # A file that names every physics setting keeps them all.
    assert settings.RunConfig.from_json(paper.to_json()).physics == scene.Physics()
    # config.json by short names, as written before the settings were nested by stage
    flat = json.loads(json.dumps({settings.short_name(n): v for n, v in paper.flat().items()}))
    for new in ("normalisation", "drag", "spin_kept", "shapes", "cannon_side", "cannon_height",
                "aim_at_target", "whole_degrees", "flight_timeout", "contact_dv", "continuing",
                "goal", "command"):
        flat.pop(new)
    assert settings.RunConfig.from_json(flat) == paper
    assert settings.RunConfig.from_json(paper.to_json()) == paper
    # The original preset's own file round-trips, tuples included.
    assert settings.RunConfig.from_json(json.loads(json.dumps(ORIGINAL.to_json()))) == ORIGINAL


def test_sweeps_vary_the_new_settings():
    name, values = sweeps.parse_vary("continuing=safe_wall/cannon,safe_wall")
    assert values == [("safe_wall", "cannon"), ("safe_wall",)]
    assert sweeps.parse_vary("cannon_height=1/1")[1] == [(1.0, 1.0)]


# ------------------------------------------------------------------------- evaluation

def test_split_flights_reads_continuing_hits():
    events = np.zeros((1, 12, len(rules.EVENTS)), np.int64)
    events[0, 2, _E["safe_wall"]] = events[0, 3, _E["safe_wall"]] = 1
    events[0, 4, _E["cannon"]] = 1
    events[0, 6, _E["neutral_wall"]] = 1
    events[0, 9, _E["safe_wall"]] = 1      # the next flight, unfinished
    f = evaluate.split_flights(events, ending=evaluate.flight_ends(RULES))
    assert f["end"][0].tolist() == [evaluate.ENDS.index("neutral_wall")]
    assert f["hits"][0, 0, evaluate.ENDS.index("safe_wall")] == 2
    assert f["hits"][0, 0, evaluate.ENDS.index("cannon")] == 1
    # Under the default rules each of those hits is a flight of its own.
    assert len(np.flatnonzero(evaluate.split_flights(events)["end"][0] >= 0)) == 5


@pytest.mark.slow
def test_evaluation_flies_the_fixed_cannon_only(tmp_path):
    pc = ORIGINAL.policy_config()
    config = evaluate.EvalConfig(flights=20, episode_steps=600, random_genomes=1)
    result = evaluate.evaluate(config, champion=np.zeros(pc.n_genes, np.float32), physics=PHYSICS,
                               rules_config=RULES, policy_config=pc)
    report = report_lib.to_json(result)
    assert bool(np.all(result.fires_right)) and report["cannon_sides"] == ["left"]
    assert report["flight_ends"] == ["target_wall", "neutral_wall", "goal_box", "nan"]
    assert not [g for g in report_lib.missing_coverage(report) if "cannon" in g]
    for p in report["policies"].values():
        assert p["outcomes"]["safe_wall"] == 0 and p["outcomes"]["timeout"] == 0
        assert set(p["hits"]) == {"safe_wall", "cannon"}
        # Whole episodes: every flight ended, and the one in the air at the end, launched.
        e = p["per_episode"]
        assert e["episodes"] == result.end.shape[1] * p["agents"]
        assert e["events"]["launches"] * e["episodes"] >= p["flights"] + e["episodes"] - 1e-6


# ------------------------------------------------------------------------- Holm

def test_holm_on_known_p_values():
    # Sorted 0.005, 0.01, 0.03, 0.04 -> 4 x 0.005, 3 x 0.01, 2 x 0.03, max(0.06, 0.04).
    assert stats.holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert stats.holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])
    assert stats.holm([0.02]) == [0.02] and stats.holm([]) == []
    # A p value significant alone (0.03 < 0.05) but not among four.
    assert [p < stats.ALPHA for p in stats.holm([0.01, 0.04, 0.03, 0.005])] == [True, False, False, True]
    with pytest.raises(ValueError):
        stats.holm([1.5])
