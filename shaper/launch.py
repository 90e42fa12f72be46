"""An episode's start and its launches: where the cannon and the goal box stand, the pool of
launches drawn up front from the episode's key (flight n takes launch n of the pool), and the
free flight (gravity only) that aims them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from shaper.rules import EVENTS, Consts, Episode, Launch, Placement, Reset, RulesConfig

_LAUNCHES = EVENTS.index("launches")


def _elevation_degrees(config: RulesConfig, fires_right):
    lo = jnp.where(fires_right, config.elevation_right[0], config.elevation_left[0])
    hi = jnp.where(fires_right, config.elevation_right[1], config.elevation_left[1])
    return lo, hi


def _elevation_range(config: RulesConfig, fires_right):
    lo, hi = _elevation_degrees(config, fires_right)
    return jnp.deg2rad(lo), jnp.deg2rad(hi)


def launch_start(consts: Consts, cannon_pos, angle, radius):
    """Start position of the polygon's centre: out of the muzzle by its own radius."""
    direction = jnp.stack([jnp.cos(angle), jnp.sin(angle)])
    return cannon_pos + direction * (consts.muzzle_offset + radius)


def flight_height(consts: Consts, z0, vz, t):
    """Height after t seconds of free flight (gravity only) from height z0 at vertical speed vz."""
    return z0 + vz * t - 0.5 * consts.gravity * t * t


def free_flight_hits_target(consts: Consts, fires_right, goal_centre, start, velocity, radius):
    """Whether a flight with no arm in the way reaches the target wall, missing the ceiling,
    the floor and the goal box (all kept `radius` away). Closed form of the parabola."""
    g = consts.gravity
    left, right, ceiling, floor = consts.walls
    sign = jnp.where(fires_right, 1.0, -1.0)
    wall_x = jnp.where(fires_right, right - radius, left + radius)
    vx, vz = velocity
    ok_dir = sign * vx > 1e-3
    safe_vx = jnp.where(ok_dir, vx, sign * 1.0)

    def z_range(x0, x1):
        """Lowest and highest z of the flight while x is between x0 and x1 (x0 nearer)."""
        t0 = jnp.clip((x0 - start[0]) / safe_vx, 0.0, None)
        t1 = jnp.clip((x1 - start[0]) / safe_vx, 0.0, None)
        z = lambda t: flight_height(consts, start[1], vz, t)
        t_apex = jnp.clip(vz / jnp.maximum(g, 1e-6), t0, t1)
        zs = jnp.stack([z(t0), z(t1), z(t_apex)])
        return zs.min(), zs.max()

    lo, hi = z_range(start[0], wall_x)
    in_arena = (hi < ceiling - radius) & (lo > floor + radius)
    gx = goal_centre[0] + jnp.array([-1.0, 1.0]) * (consts.goal_half[0] + radius)
    gx_near = jnp.where(fires_right, gx[0], gx[1])
    gx_far = jnp.where(fires_right, gx[1], gx[0])
    glo, ghi = z_range(gx_near, gx_far)
    gz = goal_centre[1] + jnp.array([-1.0, 1.0]) * (consts.goal_half[1] + radius + 0.1)
    misses_goal = (ghi < gz[0]) | (glo > gz[1])
    return ok_dir & in_arena & misses_goal


def draw_launch(config: RulesConfig, consts: Consts, key, fires_right, cannon_pos, goal_centre):
    """Draw one launch: shape, angle and speed from the original's ranges (the elevation in
    whole degrees with `config.whole_degrees`); with `config.aim_at_target`, the first of
    `launch_tries` candidates whose free flight reaches the target wall (a 10-degree shot at
    top speed if none does), else the first candidate as drawn."""
    n_shapes = consts.shape_radius.shape[0]
    k_shape, k_elev, k_speed = jax.random.split(key, 3)
    shape = jax.random.randint(k_shape, (), 0, n_shapes)
    radius = consts.shape_radius[shape]
    lo, hi = _elevation_range(config, fires_right)
    n = config.launch_tries
    if config.whole_degrees:
        lo_deg, hi_deg = _elevation_degrees(config, fires_right)
        degrees = jax.random.randint(k_elev, (n,), jnp.ceil(lo_deg).astype(jnp.int32),
                                     jnp.floor(hi_deg).astype(jnp.int32) + 1)
        elevation = jnp.deg2rad(degrees.astype(jnp.float32))
    else:
        elevation = jax.random.uniform(k_elev, (n,), minval=lo, maxval=hi)
    speed = jax.random.uniform(k_speed, (n,), minval=config.speed[0], maxval=config.speed[1])
    if config.aim_at_target:
        elevation = jnp.append(elevation, jnp.deg2rad(10.0))
        speed = jnp.append(speed, config.speed[1])
    angle = jnp.where(fires_right, elevation, jnp.pi - elevation)
    velocity = jnp.stack([jnp.cos(angle), jnp.sin(angle)], -1) * speed[:, None]
    start = jax.vmap(lambda a: launch_start(consts, cannon_pos, a, radius))(angle)
    if config.aim_at_target:
        ok = jax.vmap(lambda s, v: free_flight_hits_target(
            consts, fires_right, goal_centre, s, v, radius))(start, velocity)
        pick = jnp.argmax(ok.at[-1].set(True))
    else:
        pick = 0
    power = (speed[pick] - config.speed[0]) / (config.speed[1] - config.speed[0])
    return Launch(shape=shape, angle=angle[pick], speed=speed[pick], power=power,
                  position=start[pick], velocity=velocity[pick])


def flight_launch(config: RulesConfig, pool: Launch, flight):
    """The launch of flight number `flight` (0: the episode's first; an int or an (F,) array)
    of an episode's `pool` (leading axis config.launch_pool): the pool is reused in turn."""
    return jax.tree.map(lambda x: x[flight % config.launch_pool], pool)


def aim_quat(angle):
    """mocap_quat that turns the cannon's barrel (local +x) to `angle` about the hinge axis -y."""
    return jnp.stack([jnp.cos(angle / 2), 0.0, -jnp.sin(angle / 2), 0.0])


def launch_reset(consts: Consts, launch: Launch, relaunch, revive=False, kick=False,
                 dqvel=None) -> Reset:
    qpos = jnp.concatenate([launch.position - consts.polygon_origin, launch.angle[None]])
    qvel = jnp.concatenate([launch.velocity, jnp.zeros(1)])
    dqvel = jnp.zeros(3, jnp.float32) if dqvel is None else dqvel
    return Reset(relaunch=jnp.asarray(relaunch), polygon_qpos=qpos, polygon_qvel=qvel,
                 shape=launch.shape, cannon_quat=aim_quat(launch.angle),
                 revive=jnp.asarray(revive), kick=jnp.asarray(kick), polygon_dqvel=dqvel)


def reset_episode(config: RulesConfig, consts: Consts, key):
    """Start an episode: the cannon's side and height, the goal box's side, its launches.

    Returns (episode, pool, reset, placement); pool is a Launch with a leading
    (config.launch_pool,) axis, shared by every agent that meets this episode."""
    k_side, k_height, k_launch = jax.random.split(key, 3)
    fires_right = {"random": jax.random.bernoulli(k_side), "left": jnp.bool_(True),
                   "right": jnp.bool_(False)}[config.cannon_side]
    height = jax.random.uniform(k_height, minval=config.cannon_height[0],
                                maxval=config.cannon_height[1])
    cannon_x = jnp.where(fires_right, -config.cannon_x, config.cannon_x)
    cannon_pos = jnp.stack([cannon_x, height])
    goal_centre = consts.goal_centre * jnp.stack([jnp.where(fires_right, 1.0, -1.0), 1.0])
    pool = jax.vmap(lambda k: draw_launch(config, consts, k, fires_right, cannon_pos, goal_centre))(
        jax.random.split(k_launch, config.launch_pool))
    launch = jax.tree.map(lambda x: x[0], pool)
    episode = Episode(
        fires_right=fires_right, cannon_pos=cannon_pos, goal_centre=goal_centre,
        launch=launch, flight=jnp.int32(0), flight_steps=jnp.int32(0), prev_vel=launch.velocity,
        arm_latched=jnp.bool_(False), touched=jnp.bool_(False), approach=jnp.int32(0),
        counts=jnp.zeros(len(EVENTS), jnp.int32).at[_LAUNCHES].set(1),
        alive=jnp.bool_(True), command_ok=jnp.bool_(True))
    # The goal box's XML place serves a cannon on the left; a half turn about z mirrors it.
    goal_quat = jnp.where(fires_right, jnp.array([1.0, 0, 0, 0]), jnp.array([0.0, 0, 0, 1]))
    # The goal body sits at the region's centre minus the site's offset (0 in the XML).
    placement = Placement(cannon_pos=jnp.stack([cannon_x, 0.0, height]),
                          goal_pos=jnp.stack([goal_centre[0], 0.0, goal_centre[1]]),
                          goal_quat=goal_quat)
    return episode, pool, launch_reset(consts, launch, True), placement


def goal_mouth(consts: Consts, episode: Episode):
    """The middle of the goal box's open side (2,), the side that faces the arm."""
    towards_arm = jnp.where(episode.fires_right, -1.0, 1.0)
    return episode.goal_centre + jnp.stack([towards_arm * consts.goal_half[0], 0.0])
