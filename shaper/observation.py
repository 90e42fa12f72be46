"""The policy's inputs (rules.OBSERVATIONS): what it sees of the scene, in its frame (FRAMES),
scaled as the original program's window or in metres; free-flight predictions (`crossing`,
`interception_angle`); and the inverses a scripted policy reads its inputs back with.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from shaper.launch import flight_height, goal_mouth
from shaper.rules import (ARENA_HALF, CENTRE_PX, INTERCEPT_HORIZON, INTERCEPT_TIMES,
                          PX_PER_M, WINDOW_PX, Consts, Episode, RulesConfig, View,
                          observation_names)

# Under "program" scaling the inputs are clipped to [-1, 1] and divided by this (the original's).
PROGRAM_SHRINK = 10.0
INTERCEPT_REACH = 0.75         # of the arm's length: a point the arm's outer part covers


def link_geometry(consts: Consts, joint_angle, joint_vel):
    """World angles (3,), angular rates (3,), start and end points (3, 2) of the links.

    Zero angles hang the arm straight down from the base at the origin; positive is
    counter-clockwise."""
    angle = jnp.cumsum(joint_angle)
    rate = jnp.cumsum(joint_vel)
    step = consts.link_lengths[:, None] * jnp.stack([jnp.sin(angle), -jnp.cos(angle)], -1)
    ends = jnp.cumsum(step, axis=0)
    starts = ends - step
    return angle, rate, starts, ends


def observe(config: RulesConfig, consts: Consts, episode: Episode, view: View):
    """The policy's inputs, (len(observation_names(config)),) float32.

    "paper" (the original's 28): polygon x, z, angle, angular rate, vx, vz. Each link: angle,
    angular rate, start x, z, end x, z. Cannon: aim angle, x, z. Launch power in [0, 1].
    "sincos": the same with the polygon's and each link's angle as its sine and cosine (in the
    scaling's sense of rotation, so unclipped in [-1, 1]).
    "program" scaling is the original's: pixel positions over the window size with y down,
    angles over 2 pi, the polygon's velocity over 2500 px/s, link rates over 4; clipped to
    [-1, 1] and divided by 10. "metric" centres positions on the arena and scales them by its
    half sizes, velocities by 10 m/s, angles by pi, rates by the joint limit of 4 rad/s.
    "intercept" appends 5 inputs (see OBSERVATIONS): the angle scaled as the links' angles,
    the others in [-1, 1]; "program" clips and divides them by 10 too."""
    mirror = mirrors(config, episode)
    view, launch_angle, to_frame = in_frame(mirror, view, episode)
    cannon_pos = to_frame(episode.cannon_pos)
    angle, rate, starts, ends = link_geometry(consts, view.joint_angle, view.joint_vel)
    launch = episode.launch
    if config.obs_scaling == "program":
        px = lambda p: jnp.stack([(p[..., 0] * PX_PER_M + CENTRE_PX[0]) / WINDOW_PX[0],
                                  (CENTRE_PX[1] - p[..., 1] * PX_PER_M) / WINDOW_PX[1]], -1)
        heading = lambda a: -a                       # pygame angles turn clockwise (y down)
        turn = lambda a: heading(a) / (2 * math.pi)
        pvel = view.polygon_vel * jnp.array([PX_PER_M, -PX_PER_M]) / 2500
        spin, link_rate = -view.polygon_angvel, -rate / 4
    else:
        px = lambda p: p / jnp.array(ARENA_HALF)
        heading = lambda a: a
        turn = lambda a: jnp.angle(jnp.exp(1j * a)) / math.pi
        pvel = view.polygon_vel / 10
        spin, link_rate = view.polygon_angvel / 10, rate / 4
    names = observation_names(config)
    sincos = lambda a: jnp.stack([jnp.sin(heading(a)), jnp.cos(heading(a))], -1)
    rotation = sincos if "polygon_angle_sin" in names else (lambda a: turn(a)[..., None])
    links = jnp.concatenate([rotation(angle), link_rate[:, None],
                             px(starts), px(ends)], axis=1).reshape(-1)
    parts = [px(view.polygon_pos), rotation(view.polygon_angle), spin[None], pvel,
             links,
             jnp.stack([turn(launch_angle)]), px(cannon_pos), jnp.stack([launch.power])]
    if "crossing_z" in names:
        approaching, t, z = crossing(consts, view, base=starts[0])
        toward = interception_angle(consts, view, base=starts[0])
        # The flight's age over its time-out (over the default's 10 s where there is none).
        age = episode.flight_steps * consts.control_dt / _age_scale(config)
        parts.append(jnp.stack([approaching.astype(jnp.float32),
                                jnp.where(approaching, jnp.minimum(t / INTERCEPT_HORIZON, 1.0), 1.0),
                                jnp.clip(z / ARENA_HALF[1], -1.0, 1.0)]))
        parts.append(rotation(toward).reshape(-1))
        parts.append(jnp.minimum(age, 1.0)[None])
    if "elbow_sin" in names:
        parts.append(sincos(view.joint_angle[1:]).reshape(-1))
    if "goal_crossing_z" in names:
        mouth = to_frame(goal_mouth(consts, episode))
        approaching, _, z = crossing(consts, view, base=mouth)
        parts.append((mouth - view.polygon_pos) / jnp.array(ARENA_HALF))
        parts.append(jnp.stack([approaching.astype(jnp.float32),
                                jnp.clip((z - mouth[1]) / ARENA_HALF[1], -1.0, 1.0)]))
    obs = jnp.concatenate(parts).astype(jnp.float32)
    if config.obs_scaling == "program":
        obs = jnp.clip(obs, -1.0, 1.0) / PROGRAM_SHRINK
    return jnp.where(jnp.isfinite(obs), obs, 0.0)


def mirrors(config: RulesConfig, episode: Episode):
    """Whether the policy's frame is the world's mirror image in this episode (bool)."""
    return jnp.asarray(config.frame == "cannon") & ~episode.fires_right


def in_frame(mirror, view: View, episode: Episode):
    """(view, launch angle, to_frame) in the policy's frame: mirrored left to right where
    `mirror`, which turns x and every angle and rate about the y axis round; to_frame(p)
    takes a world point (2,) there (the cannon's, the goal box's mouth)."""
    sign = jnp.where(mirror, -1.0, 1.0)
    flip_x = jnp.stack([sign, jnp.ones_like(sign)])
    view = view.replace(polygon_pos=view.polygon_pos * flip_x, polygon_vel=view.polygon_vel * flip_x,
                        polygon_angle=view.polygon_angle * sign,
                        polygon_angvel=view.polygon_angvel * sign,
                        joint_angle=view.joint_angle * sign, joint_vel=view.joint_vel * sign)
    launch_angle = jnp.where(mirror, math.pi - episode.launch.angle, episode.launch.angle)
    return view, launch_angle, lambda point: point * flip_x


def world_command(config: RulesConfig, episode: Episode, ctrl):
    """The policy's joint-rate command (3,) in its frame, as the world's arm takes it."""
    return jnp.where(mirrors(config, episode), -ctrl, ctrl)


def input_point(config: RulesConfig, x, z):
    """A point (x, z) in metres from its two observed inputs: the inverse of `observe`'s
    scaling of positions (exact for points inside the window, which "program" never clips)."""
    if config.obs_scaling == "program":
        x, z = x * PROGRAM_SHRINK, z * PROGRAM_SHRINK
        return ((x * WINDOW_PX[0] - CENTRE_PX[0]) / PX_PER_M,
                (CENTRE_PX[1] - z * WINDOW_PX[1]) / PX_PER_M)
    return x * ARENA_HALF[0], z * ARENA_HALF[1]


def _age_scale(config: RulesConfig) -> float:
    """Seconds of flight age per unit of the "flight_age" input (before its cap at 1)."""
    return config.flight_timeout or RulesConfig.flight_timeout


def input_flight_age(config: RulesConfig, obs_of):
    """The flight's age in seconds from its observed "flight_age" input (`obs_of(name)` reads
    one): the inverse of `observe`'s scaling, exact up to the input's cap (the time-out, or
    10 s where there is none)."""
    age = obs_of("flight_age") * _age_scale(config)
    return age * PROGRAM_SHRINK if config.obs_scaling == "program" else age


def input_link_angles(config: RulesConfig, obs_of):
    """World angles (3,) of the links, in (-pi, pi], from their observed end points;
    `obs_of(name)` reads one input. (The observed angles themselves are not wrapped under
    "program", and clip once a link has turned 2 pi.)"""
    point = lambda link, end: input_point(config, obs_of(f"link{link}_{end}_x"),
                                          obs_of(f"link{link}_{end}_z"))
    angles = []
    for link in (1, 2, 3):
        (x0, z0), (x1, z1) = point(link, "start"), point(link, "end")
        angles.append(jnp.arctan2(x1 - x0, -(z1 - z0)))
    return jnp.stack(angles)


def input_world_angles(config: RulesConfig, obs_of):
    """World angles (3,) of the links, in the rules' convention (0 hanging down,
    counter-clockwise positive), from their observed angle inputs; `obs_of(name)` reads one.
    Under "program" scaling the "paper" inputs give each angle exactly while it is within one
    turn (|angle| <= 2 pi, where they clip), as the original's controller read them (unwrapped);
    "metric" and the sine and cosine inputs give it wrapped into (-pi, pi]."""
    names = observation_names(config)
    program = config.obs_scaling == "program"
    angles = []
    for link in (1, 2, 3):
        if f"link{link}_angle" in names:
            x = obs_of(f"link{link}_angle")
            angle = -x * PROGRAM_SHRINK * 2 * math.pi if program else x * math.pi
        else:
            heading = jnp.arctan2(obs_of(f"link{link}_angle_sin"), obs_of(f"link{link}_angle_cos"))
            angle = -heading if program else heading
        angles.append(angle)
    return jnp.stack(angles)


def crossing(consts: Consts, view: View, base):
    """Free flight (gravity only) of the polygon to the vertical line through `base` (2,):
    (whether it moves towards the line, seconds until it crosses it (0 if not), the height
    where it crosses (its height now if not))."""
    dx = base[0] - view.polygon_pos[0]
    vx, vz = view.polygon_vel[0], view.polygon_vel[1]
    approaching = dx * vx > 0
    t = jnp.where(approaching, dx / jnp.where(approaching, vx, 1.0), 0.0)
    return approaching, t, flight_height(consts, view.polygon_pos[1], vz, t)


def interception_angle(consts: Consts, view: View, base):
    """The world angle, seen from `base` (2,), of the point where the polygon's free flight
    (gravity only) first comes within INTERCEPT_REACH of the arm's length, sampled every
    INTERCEPT_DT up to INTERCEPT_HORIZON; in the links' convention (0 straight down,
    counter-clockwise positive). A flight that does not come near gives the angle of where it
    is now."""
    t = INTERCEPT_TIMES
    x = view.polygon_pos[0] + view.polygon_vel[0] * t
    z = view.polygon_pos[1] + view.polygon_vel[1] * t - consts.intercept_drop   # flight_height
    dx, dz = x - base[0], z - base[1]
    near = jnp.hypot(dx, dz) <= INTERCEPT_REACH * consts.link_lengths.sum()
    at = jnp.argmax(near)       # the first sample within reach; 0 (now) if none is
    return jnp.arctan2(dx[at], -dz[at])


# ----------------------------------------------------------------------------- events
