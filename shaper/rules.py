"""The episode rules, defined once: launches, observation, events and milestone scores.

Everything here is a pure JAX function of one simulation (callers vmap it) and of arrays that
both backends produce: qpos, qvel and sensordata of the scene. `shaper.sim.mjx` and
`shaper.sim.cpu` only step physics and write back what these functions decide.

Per control step a backend does (shaper.sim.episode.control_step):
    view = make_view(consts, qpos, qvel, sensordata)     # after the physics substeps
    episode, reset, events = advance(config, consts, episode, view, pool)
    (apply `reset` to the physics state)
    obs = observe(config, consts, episode, with_reset(view, reset, consts))
An episode only counts events; `score(counts, table)` turns its counts into its score under a
milestone's table afterwards, outside the physics loop.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from shaper import pytree

from shaper import scene as scene_lib
from shaper.usage import Range, check_numbers

# Event counters of an episode, in this order.
EVENTS = ("arm_contact", "target_wall", "safe_wall", "neutral_wall", "goal_box", "cannon",
          "timeout", "nan", "launches", "goal_approach")
# The ways a flight can end; each completed flight ends in exactly one of them.
OUTCOMES = ("target_wall", "safe_wall", "neutral_wall", "goal_box", "cannon", "timeout")
# Outcomes that may instead score at every strong hit and let the flight go on (the original
# program's safe wall and cannon): RulesConfig.continuing.
CONTINUABLE = ("safe_wall", "cannon")
GOAL_RULES = ("region", "sides")

# Milestone score tables: points per event. -250 target wall and +250 cannon hold throughout.
TABLES = {
    "contact": {"arm_contact": 10.0, "target_wall": -250.0, "cannon": 250.0},
    "safe_wall": {"safe_wall": 50.0, "target_wall": -250.0, "cannon": 250.0},
    "goal_box": {"goal_box": 300.0, "target_wall": -250.0, "cannon": 250.0},
    # The original program's scores, all at once: the single-table baseline.
    "all": {"arm_contact": 10.0, "safe_wall": 50.0, "goal_box": 300.0,
            "target_wall": -250.0, "cannon": 250.0},
    # Ours, for the held-out goal (few target-wall flights): the target wall costs twice as
    # much, and arm contacts earn nothing (under 'all', touching a polygon many times pays).
    "defend": {"safe_wall": 50.0, "goal_box": 300.0, "target_wall": -500.0, "cannon": 250.0},
    # The goal box as the aim (issue 37): it pays most, the cannon little more than a safe
    # wall, and each level of approach to the box's mouth after the arm struck the polygon
    # (RulesConfig.goal_approach) pays a share of it, so that a flight steered nearly into the
    # box ranks above one batted anywhere else. The target wall costs as under 'defend'.
    "goal": {"goal_box": 500.0, "goal_approach": 50.0, "safe_wall": 50.0, "cannon": 100.0,
             "target_wall": -500.0},
    # The same without the approach levels: what the shaping adds.
    "goal_plain": {"goal_box": 500.0, "safe_wall": 50.0, "cannon": 100.0, "target_wall": -500.0},
    # 'goal' with the target wall at four times the goal box: under 'goal' a champion traded
    # 36 % goal box for 11 % target wall (held out), a trade this table makes a loss.
    "goal_strict": {"goal_box": 500.0, "goal_approach": 50.0, "safe_wall": 50.0, "cannon": 100.0,
                    "target_wall": -2000.0},
}
MILESTONES = ("contact", "safe_wall", "goal_box")
NAN_SCORE = -1.0e9  # the score of an episode whose physics blew up: worse than any real one



def _inputs(angle) -> tuple:
    """The policy's inputs, by name, in order, with `angle(name)` the names of one angle's
    inputs. Each link contributes angle, rate, start x, z, end x, z."""
    return ("polygon_x", "polygon_z", *angle("polygon_angle"), "polygon_spin", "polygon_vx",
            "polygon_vz",
            *(q for i in (1, 2, 3) for q in (*angle(f"link{i}_angle"), *(
                f"link{i}_{q}" for q in ("rate", "start_x", "start_z", "end_x", "end_z")))),
            "cannon_angle", "cannon_x", "cannon_z", "launch_power")


_PAPER_INPUTS = _inputs(lambda name: (name,))
OBSERVATIONS = {
    "paper": _PAPER_INPUTS,
    # The paper's inputs with the polygon's and each link's world angle as its sine and cosine:
    # the same for the same pose however often a link has wound round (the "paper" angle is
    # raw / 2 pi under "program" scaling, clipped after one turn, and wraps with a jump under
    # "metric"). The cannon's aim never winds and stays one input.
    "sincos": _inputs(lambda name: (f"{name}_sin", f"{name}_cos")),
    # Free-flight predictions, gravity only. `crossing`: whether the polygon moves towards the
    # vertical line through the arm's base (1 or 0), the time until it crosses it (over
    # INTERCEPT_HORIZON, at most 1; 1 if it does not) and the height where it crosses (over the
    # arena's half height, clipped; its height now if it does not approach).
    # `interception_angle`: the direction from the base of the point where the flight comes
    # within reach, scaled as the links' angles are (so a linear policy can steer a link
    # towards it). And the flight's age over its time-out.
    "intercept": _PAPER_INPUTS + ("approaching", "crossing_time", "crossing_z", "intercept_angle",
                                  "flight_age"),
    # "sincos" and the five predictions of "intercept" (the intercept direction as sine and
    # cosine), and the elbow's and wrist's own joint angles as sine and cosine: holding a joint
    # straight is then one weight, not a product of two links' angles.
    "sincos_intercept": _inputs(lambda name: (f"{name}_sin", f"{name}_cos")) + (
        "approaching", "crossing_time", "crossing_z", "intercept_angle_sin",
        "intercept_angle_cos", "flight_age", "elbow_sin", "elbow_cos", "wrist_sin", "wrist_cos"),
}
# "sincos_intercept" and where the goal box's mouth is from the polygon (GOAL_INPUTS): its
# offset over the arena's half sizes, whether the polygon moves towards the mouth's vertical
# line (1 or 0), and the height of its free flight there relative to the mouth (over the
# arena's half height, clipped; its height now if it does not approach). In the cannon's frame
# the mouth is always at the same place, so this says what a linear read of the polygon's
# position cannot: whether the flight, as it goes now, enters the box.
GOAL_INPUTS = ("goal_dx", "goal_dz", "goal_approaching", "goal_crossing_z")
OBSERVATIONS["sincos_goal"] = OBSERVATIONS["sincos_intercept"] + GOAL_INPUTS
# The frame the policy sees and commands in. "world": as the scene is. "cannon": mirrored
# left to right when the cannon fires left, so every flight comes from the left. The arena is
# its own mirror image (walls, goal box and cannon placed symmetrically), so a policy in the
# cannon's frame meets one task instead of two; its joint-rate commands are mirrored back.
FRAMES = ("world", "cannon")
INTERCEPT_DT = 1.0 / 60.0      # s between the predicted positions tested
INTERCEPT_SAMPLES = 91         # predictions from now to INTERCEPT_HORIZON
INTERCEPT_HORIZON = (INTERCEPT_SAMPLES - 1) * INTERCEPT_DT   # 1.5 s
INTERCEPT_REACH = 0.75         # of the arm's length: a point the arm's outer part covers
# The sample times, and (Consts.intercept_drop) gravity's drop at each, are computed here in
# float32 and enter a program as literals: XLA rewrites arithmetic on constant arrays
# (reassociating `0.5 g t t`, folding it, hoisting it out of a loop) differently in different
# programs, so the cpu backend's two loops, whose rules are compiled into different programs,
# rounded it differently and drifted apart.
INTERCEPT_TIMES = np.arange(INTERCEPT_SAMPLES, dtype=np.float32) * np.float32(INTERCEPT_DT)
ARENA_HALF = (7.5, 4.25)  # m: the window's half width and half height
# The original program's window: 1500 x 850 px, 100 px a metre, the arena's centre at pixel
# (750, 425), y down; its inputs are then clipped to [-1, 1] and divided by PROGRAM_SHRINK.
_WINDOW_PX, _CENTRE_PX, _PX_PER_M = (1500.0, 850.0), (750.0, 425.0), 100.0
PROGRAM_SHRINK = 10.0
# The original's contact threshold: a collision impulse over 300 (pymunk units, mass x px/s)
# on its arrow of mass 12 (density 0.1 x 120 px^2).
ORIGINAL_HIT_IMPULSE = 300.0
ORIGINAL_ARROW_MASS = 12.0


def impulse_dv(impulse: float = ORIGINAL_HIT_IMPULSE, mass: float = ORIGINAL_ARROW_MASS) -> float:
    """The original's collision impulse (pymunk units: mass x px/s) on a polygon of `mass`
    (its units) as the velocity change it makes, in m/s: impulse / mass / 100 px per m. An
    impulse of 300 on the arrow (mass 12) changes its velocity by 25 px/s = 0.25 m/s. A change
    of velocity is the same on our polygon (0.12 kg: 0.03 N s), whatever its mass."""
    return impulse / mass / _PX_PER_M


def original_pixel(x_px: float, y_px: float) -> tuple:
    """World (x, z) in metres of a pixel of the original's window (y down, centre (750, 425))."""
    return (x_px - _CENTRE_PX[0]) / _PX_PER_M, (_CENTRE_PX[1] - y_px) / _PX_PER_M


def observation_names(config: "RulesConfig") -> tuple:
    """The names of the policy's inputs under `config`, in order."""
    return OBSERVATIONS[config.observation]


def table_weights(name: str) -> np.ndarray:
    """Points per event of a named table, (len(EVENTS),)."""
    if name not in TABLES:
        raise ValueError(f"score table {name!r}: choose one of {tuple(TABLES)}")
    return np.array([TABLES[name].get(e, 0.0) for e in EVENTS], np.float32)


def points(counts, table):
    """Points of event counts (..., len(EVENTS)) under `table` (len(EVENTS),): (...,). No NaN
    rule: also for counts pooled over many episodes or flights. JAX arrays give float32 (an
    episode's points are whole multiples of the table's entries, exact there); numpy counts
    give float64 (pooled counts can pass float32's 2**24 of exact integers)."""
    if isinstance(counts, jax.Array):
        return counts.astype(jnp.float32) @ jnp.asarray(table, jnp.float32)
    return np.asarray(counts, np.float64) @ np.asarray(table, np.float64)


def score(counts, table):
    """The score of episodes from their event counts (..., len(EVENTS)) under `table`
    (len(EVENTS),): (...,), their points, or NAN_SCORE for an episode whose physics blew up
    (a "nan" count), whatever it scored before. JAX or numpy, as `points`."""
    xp = jnp if isinstance(counts, jax.Array) else np
    counts = counts if xp is jnp else np.asarray(counts)
    total = points(counts, table)
    return xp.where(counts[..., _E["nan"]] > 0, xp.asarray(NAN_SCORE, total.dtype), total)


# Every numeric setting of RulesConfig, checked by its __post_init__ (shaper.usage).
RULES_RANGES = {
    "cannon_x": Range(0, 7, open_high=True, unit="m", note="inside the walls"),
    "cannon_height": Range(-3.75, 3.75, unit="m"),
    # Above the horizontal the cannon fires along; past 90 it fires back over itself.
    "elevation_right": Range(-180, 180, unit="degrees"),
    "elevation_left": Range(-180, 180, unit="degrees"),
    "speed": Range(0, 100, open_low=True, unit="m/s"),
    "launch_tries": Range(1, 10_000, integer=True),
    "launch_pool": Range(1, 100_000, integer=True),
    "flight_timeout": Range(0, 3600, unit="s", note="0: none"),
    "contact_dv": Range(0, 100, open_low=True, unit="m/s"),
    "goal_approach": Range(0, 15, open_low=True, unit="m", note="from the goal box's mouth"),
}


@dataclasses.dataclass(frozen=True)
class RulesConfig:
    """Every tunable number of the episode rules. Defaults follow the original program."""

    cannon_side: str = "random"                # "left" (fires right), "right" (fires left) or "random"
    cannon_x: float = 4.5                      # |x| of the cannon: px 300 or 1200
    cannon_height: tuple = (-1.25, 1.25)       # z range: px y in [300, 550]
    # Elevation above horizontal, degrees: the original's [-60, 20] firing right and
    # [160, 220] firing left, in pygame's y-down angles.
    elevation_right: tuple = (-20.0, 60.0)
    elevation_left: tuple = (-20.0, 40.0)
    speed: tuple = (7500.0 / 1200.0, 12500.0 / 1200.0)  # impulse / mass, px/s -> m/s
    aim_at_target: bool = True                 # keep only launches whose free flight hits the target wall
    # Elevations uniform over the whole degrees of the range, ends included (the original's
    # randint), not over the reals.
    whole_degrees: bool = False
    launch_tries: int = 32
    # Launches drawn per episode up front; flight n takes launch n (mod the pool), so every agent
    # meets the same sequence of launches whatever its earlier flights did.
    launch_pool: int = 256
    flight_timeout: float = 10.0               # s; 0: none (the original's: only a wall or the goal box ends a flight)
    # A contact counts when the polygon's velocity changed by more than this beyond gravity in
    # one control step: impulse_dv() of the original's threshold, 300 on mass 12.
    contact_dv: float = 0.25                   # m/s
    count_per_step: bool = False               # the original counted arm contact every step
    # Outcomes of CONTINUABLE that score at every control step with a strong hit and do not end
    # the flight (the original: both). The default: each ends the flight, scored once.
    continuing: tuple = ()
    # "region": the goal box scores when the polygon's centre is inside its region. "sides":
    # when the polygon hits one of its three sides (a strong hit, from outside as well: the
    # original's). Either ends the flight.
    goal: str = "region"
    # Distances (m, decreasing) from the goal box's mouth (the middle of its open side) that
    # count as levels of approach: after the arm touched the polygon in a flight, each level
    # the polygon's centre comes within counts one "goal_approach" event, once per flight (a
    # flight's count is the deepest level it reached). Only tables that pay for the event
    # ('goal') score it.
    goal_approach: tuple = (2.0, 1.0, 0.5)
    obs_scaling: str = "program"               # "program" (pixels, y down, clip, /10) or "metric"
    # "sincos" (the default of new runs): the original's inputs with angles as sine and
    # cosine, 32; "paper": the original's 28; "intercept" adds 5 predictions to "paper"
    # (see OBSERVATIONS).
    observation: str = "sincos"
    frame: str = "world"                       # see FRAMES

    def __post_init__(self):
        if self.cannon_side not in ("random", "left", "right"):
            raise ValueError(f"cannon_side={self.cannon_side!r}: choose 'random', 'left' or 'right'")
        if self.obs_scaling not in ("program", "metric"):
            raise ValueError(f"obs_scaling={self.obs_scaling!r}: choose 'program' or 'metric'")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation={self.observation!r}: choose one of {tuple(OBSERVATIONS)}")
        if self.frame not in FRAMES:
            raise ValueError(f"frame={self.frame!r}: choose one of {FRAMES}")
        check_numbers(self, RULES_RANGES)
        object.__setattr__(self, "continuing", tuple(self.continuing))
        bad = [e for e in self.continuing if e not in CONTINUABLE]
        if bad or len(set(self.continuing)) != len(self.continuing):
            raise ValueError(f"continuing={self.continuing!r}: each at most once, of {CONTINUABLE}")
        if self.goal not in GOAL_RULES:
            raise ValueError(f"goal={self.goal!r}: choose one of {GOAL_RULES}")
        levels = tuple(float(d) for d in self.goal_approach)
        object.__setattr__(self, "goal_approach", levels)
        if any(a <= b for a, b in zip(levels, levels[1:])):
            raise ValueError(f"goal_approach={self.goal_approach!r}: the distances must decrease "
                             "(e.g. 2/1/0.5)")

    @property
    def timeout_steps(self) -> int | None:
        """Control steps of the flight time-out; None: no time-out."""
        if not self.flight_timeout:
            return None
        return int(round(self.flight_timeout * scene_lib.CONTROL_HZ))

    @property
    def flight_ends(self) -> tuple:
        """The OUTCOMES that end a flight under these rules, in OUTCOMES' order."""
        return tuple(o for o in OUTCOMES if o not in self.continuing
                     and (o != "timeout" or self.timeout_steps is not None))


@pytree.dataclass
class Consts:
    """The scene's numbers the rules need, as arrays (a pytree, so it can enter jit)."""

    polygon_origin: jax.Array   # (2,)
    polygon_qpos: jax.Array     # (3,) int
    polygon_dof: jax.Array      # (3,) int
    arm_qpos: jax.Array         # (3,) int
    arm_dof: jax.Array          # (3,) int
    touch: jax.Array            # (O,) int sensordata addresses
    walls: jax.Array            # (4,) left, right, ceiling, floor inner faces
    muzzle_offset: jax.Array
    goal_centre: jax.Array      # (2,) for a cannon on the left
    goal_half: jax.Array        # (2,)
    shape_radius: jax.Array     # (S,)
    link_lengths: jax.Array     # (3,)
    gravity: jax.Array
    control_dt: jax.Array
    intercept_drop: jax.Array   # (INTERCEPT_SAMPLES,) 0.5 g t^2 at INTERCEPT_TIMES
    # The physics' drag on the polygon (scene.Physics; static: 0 leaves it out of the program).
    drag: float = dataclasses.field(default=0.0, metadata=dict(static=True))
    drag_tail: float = dataclasses.field(default=0.5, metadata=dict(static=True))
    drag_moment: float = dataclasses.field(default=1.0, metadata=dict(static=True))
    spin_kept: float = dataclasses.field(default=1.0, metadata=dict(static=True))


def make_consts(scene: scene_lib.Scene) -> Consts:
    g, ids, physics = scene.geometry, scene.ids, scene.physics
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return Consts(
        drag=float(physics.drag), drag_tail=float(physics.drag_tail),
        drag_moment=float(physics.drag_moment), spin_kept=float(physics.spin_kept),
        polygon_origin=f32(g.polygon_origin), polygon_qpos=jnp.asarray(ids.polygon_qpos),
        polygon_dof=jnp.asarray(ids.polygon_dof), arm_qpos=jnp.asarray(ids.arm_qpos),
        arm_dof=jnp.asarray(ids.arm_dof), touch=jnp.asarray(ids.touch_sensors),
        walls=f32([g.wall_left, g.wall_right, g.wall_ceiling, g.wall_floor]),
        muzzle_offset=f32(g.muzzle_offset), goal_centre=f32(g.goal_centre),
        goal_half=f32(g.goal_half), shape_radius=f32(g.shape_radius),
        link_lengths=f32(g.link_lengths), gravity=f32(scene.physics.gravity),
        control_dt=f32(scene_lib.CONTROL_DT),
        intercept_drop=f32(_gravity_drop(scene.physics.gravity)))


def _gravity_drop(gravity: float) -> np.ndarray:
    """0.5 g t^2 at INTERCEPT_TIMES, float32, on the host: sample k's (k 0.5 g dt) times its
    time, the order XLA's simplifier gave the formula in the native loop's program, so that
    loop's episodes (every run trained with a compiler) stay as they were."""
    k = np.arange(INTERCEPT_SAMPLES, dtype=np.float32)
    return (k * (np.float32(0.5) * np.float32(gravity) * np.float32(INTERCEPT_DT))) * INTERCEPT_TIMES


_O = {name: i for i, name in enumerate(scene_lib.OBJECTS)}
_E = {name: i for i, name in enumerate(EVENTS)}
_LAUNCHES_ONE_HOT = np.eye(len(EVENTS), dtype=np.int32)[EVENTS.index("launches")]


@pytree.dataclass
class Launch:
    """One polygon launch."""

    shape: jax.Array        # int index into the scene's shapes
    angle: jax.Array        # direction of flight, radians counter-clockwise from +x
    speed: jax.Array        # m/s
    power: jax.Array        # speed scaled to [0, 1] over the speed range
    position: jax.Array     # (2,) start of the polygon's centre, world x, z
    velocity: jax.Array     # (2,)


@pytree.dataclass
class Episode:
    """Everything about one episode that changes; physics state lives with the backend."""

    fires_right: jax.Array  # bool: the cannon stands on the left and fires at the right wall
    cannon_pos: jax.Array   # (2,)
    goal_centre: jax.Array  # (2,)
    launch: Launch
    flight: jax.Array       # int32 index of the current flight in the episode's launch pool
    flight_steps: jax.Array  # int32 control steps since the launch
    prev_vel: jax.Array     # (2,) polygon velocity after the previous control step
    arm_latched: jax.Array  # bool: the current arm contact was already counted
    touched: jax.Array      # bool: the arm touched the polygon in this flight
    approach: jax.Array     # int32: the deepest goal_approach level reached in this flight
    counts: jax.Array       # (len(EVENTS),) int32
    alive: jax.Array        # bool: False once the physics produced NaN
    command_ok: jax.Array   # bool: the last command was finite (a non-finite one is a blow-up)


@pytree.dataclass
class View:
    """What the rules read of one simulation after a control step."""

    polygon_pos: jax.Array     # (2,)
    polygon_angle: jax.Array
    polygon_vel: jax.Array     # (2,)
    polygon_angvel: jax.Array
    joint_angle: jax.Array     # (3,)
    joint_vel: jax.Array       # (3,)
    touching: jax.Array        # (O,) bool, the shape in play touches each object
    finite: jax.Array          # bool: the state is finite


@pytree.dataclass
class Reset:
    """What a backend writes into its physics state after `advance`."""

    relaunch: jax.Array        # bool: put the polygon at `polygon_qpos` / `polygon_qvel`
    polygon_qpos: jax.Array    # (3,) slide x, slide z, angle
    polygon_qvel: jax.Array    # (3,)
    shape: jax.Array           # int: the shape of the new launch (the polygon's mesh)
    cannon_quat: jax.Array     # (4,) mocap_quat that aims the barrel
    revive: jax.Array          # bool: also zero the arm (after a blow-up)
    kick: jax.Array            # bool: add `polygon_dqvel` to the polygon's velocity (its drag)
    polygon_dqvel: jax.Array   # (3,) velocity change: slide x, slide z, angle


@pytree.dataclass
class Placement:
    """Per-episode placement of the mocap bodies."""

    cannon_pos: jax.Array      # (3,)
    goal_pos: jax.Array        # (3,)
    goal_quat: jax.Array       # (4,)


# ----------------------------------------------------------------------------- launches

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
        counts=jnp.zeros(len(EVENTS), jnp.int32).at[_E["launches"]].set(1),
        alive=jnp.bool_(True), command_ok=jnp.bool_(True))
    # The goal box's XML place serves a cannon on the left; a half turn about z mirrors it.
    goal_quat = jnp.where(fires_right, jnp.array([1.0, 0, 0, 0]), jnp.array([0.0, 0, 0, 1]))
    # The goal body sits at the region's centre minus the site's offset (0 in the XML).
    placement = Placement(cannon_pos=jnp.stack([cannon_x, 0.0, height]),
                          goal_pos=jnp.stack([goal_centre[0], 0.0, goal_centre[1]]),
                          goal_quat=goal_quat)
    return episode, pool, launch_reset(consts, launch, True), placement


# ----------------------------------------------------------------------------- observing

def make_view(consts: Consts, qpos, qvel, sensordata) -> View:
    """The rules' view of one simulation from its qpos (nq,), qvel (nv,), sensordata (ns,)."""
    pq, pd = qpos[consts.polygon_qpos], qvel[consts.polygon_dof]
    touching = sensordata[consts.touch] > 0  # (O,): the shape in play touches each object
    finite = jnp.isfinite(qpos).all() & jnp.isfinite(qvel).all()
    return View(polygon_pos=consts.polygon_origin + pq[:2], polygon_angle=pq[2],
                polygon_vel=pd[:2], polygon_angvel=pd[2],
                joint_angle=qpos[consts.arm_qpos], joint_vel=qvel[consts.arm_dof],
                touching=touching, finite=finite)


def with_reset(view: View, reset: Reset, consts: Consts) -> View:
    """The view after a backend applied `reset` (the polygon's new launch, a revived arm)."""
    pick = lambda new, old: jnp.where(reset.relaunch, new, old)
    zero_arm = lambda x: jnp.where(reset.revive, jnp.zeros_like(x), x)
    vel, angvel = view.polygon_vel, view.polygon_angvel
    if consts.drag or consts.spin_kept != 1:   # static: no kick, nothing in the program
        vel = jnp.where(reset.kick, vel + reset.polygon_dqvel[:2], vel)
        angvel = jnp.where(reset.kick, angvel + reset.polygon_dqvel[2], angvel)
    return view.replace(
        polygon_pos=pick(consts.polygon_origin + reset.polygon_qpos[:2], view.polygon_pos),
        polygon_angle=pick(reset.polygon_qpos[2], view.polygon_angle),
        polygon_vel=pick(reset.polygon_qvel[:2], vel),
        polygon_angvel=pick(reset.polygon_qvel[2], angvel),
        joint_angle=zero_arm(view.joint_angle), joint_vel=zero_arm(view.joint_vel),
        touching=view.touching & ~reset.relaunch)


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
    view, launch_angle, cannon_pos = in_frame(mirror, view, episode)
    angle, rate, starts, ends = link_geometry(consts, view.joint_angle, view.joint_vel)
    launch = episode.launch
    if config.obs_scaling == "program":
        px = lambda p: jnp.stack([(p[..., 0] * _PX_PER_M + _CENTRE_PX[0]) / _WINDOW_PX[0],
                                  (_CENTRE_PX[1] - p[..., 1] * _PX_PER_M) / _WINDOW_PX[1]], -1)
        heading = lambda a: -a                       # pygame angles turn clockwise (y down)
        turn = lambda a: heading(a) / (2 * math.pi)
        pvel = view.polygon_vel * jnp.array([_PX_PER_M, -_PX_PER_M]) / 2500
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
        flip_x = jnp.stack([jnp.where(mirror, -1.0, 1.0), 1.0])
        mouth = goal_mouth(consts, episode) * flip_x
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
    """(view, launch angle, cannon position) in the policy's frame: mirrored left to right
    where `mirror`, which turns x and every angle and rate about the y axis round."""
    sign = jnp.where(mirror, -1.0, 1.0)
    flip_x = jnp.stack([sign, jnp.ones_like(sign)])
    view = view.replace(polygon_pos=view.polygon_pos * flip_x, polygon_vel=view.polygon_vel * flip_x,
                        polygon_angle=view.polygon_angle * sign,
                        polygon_angvel=view.polygon_angvel * sign,
                        joint_angle=view.joint_angle * sign, joint_vel=view.joint_vel * sign)
    launch_angle = jnp.where(mirror, math.pi - episode.launch.angle, episode.launch.angle)
    return view, launch_angle, episode.cannon_pos * flip_x


def world_command(config: RulesConfig, episode: Episode, ctrl):
    """The policy's joint-rate command (3,) in its frame, as the world's arm takes it."""
    return jnp.where(mirrors(config, episode), -ctrl, ctrl)


def input_point(config: RulesConfig, x, z):
    """A point (x, z) in metres from its two observed inputs: the inverse of `observe`'s
    scaling of positions (exact for points inside the window, which "program" never clips)."""
    if config.obs_scaling == "program":
        x, z = x * PROGRAM_SHRINK, z * PROGRAM_SHRINK
        return ((x * _WINDOW_PX[0] - _CENTRE_PX[0]) / _PX_PER_M,
                (_CENTRE_PX[1] - z * _WINDOW_PX[1]) / _PX_PER_M)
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

def detect_events(config: RulesConfig, consts: Consts, episode: Episode, view: View):
    """This step's events, (len(EVENTS),) int32, the arm latch, and whether the flight ended.

    A contact event needs the polygon touching the object (a contact sensor) while its
    velocity changed by more than `contact_dv` beyond gravity in this step (grazing and
    resting do not count). Arm contact counts once when a contact starts, or every step with
    `count_per_step`. The goal box counts when the polygon's centre is inside its region, or
    with goal="sides" at a hit on one of its sides. Each outcome ends the flight (the first
    in order of precedence, if several), except those in `continuing`, which count at every
    step with a hit and let it go on."""
    touch = view.touching
    expected = episode.prev_vel - jnp.array([0.0, consts.gravity * consts.control_dt])
    strong = jnp.linalg.norm(view.polygon_vel - expected) > config.contact_dv
    hit = touch & strong
    arm_touch = touch[_O["link1"]] | touch[_O["link2"]] | touch[_O["link3"]]
    arm_hit = arm_touch & strong
    if config.count_per_step:
        arm_event, latched = arm_hit, jnp.bool_(False)
    else:
        arm_event = arm_hit & ~episode.arm_latched
        latched = arm_touch & (episode.arm_latched | arm_event)

    # Static indices and a select, not a gather by a traced index: XLA fuses these.
    right, left = hit[_O["right_wall"]], hit[_O["left_wall"]]
    target = jnp.where(episode.fires_right, right, left)
    safe = jnp.where(episode.fires_right, left, right)
    neutral = hit[_O["ceiling"]] | hit[_O["floor"]]
    cannon = hit[_O["cannon"]]
    if config.goal == "sides":
        goal = hit[_O["goal_top"]] | hit[_O["goal_bottom"]] | hit[_O["goal_back"]]
    else:
        inside = jnp.abs(view.polygon_pos - episode.goal_centre) < consts.goal_half
        goal = inside.all()
    if config.timeout_steps is None:
        timeout = jnp.bool_(False)
    else:
        timeout = episode.flight_steps + 1 >= config.timeout_steps
    nan = ~view.finite

    # One outcome per flight, in this order of precedence; the continuing ones fire on their own.
    happened = {"nan": nan, "goal_box": goal, "cannon": cannon, "target_wall": target,
                "safe_wall": safe, "neutral_wall": neutral, "timeout": timeout}
    ending = [name for name in happened if name not in config.continuing]
    outcome = jnp.stack([happened[name] for name in ending])
    first = jnp.argmax(outcome)
    ended = outcome.any()
    fired = {name: ended & (first == i) for i, name in enumerate(ending)}
    for name in config.continuing:
        fired[name] = happened[name] & ~nan
    fired["arm_contact"] = arm_event & ~nan
    fired["launches"] = jnp.bool_(False)   # advance() counts the relaunch
    # Approach to the goal box's mouth after the arm struck the polygon: each level newly
    # reached in this flight counts once (the step that ends the flight still counts).
    touched = episode.touched | arm_touch
    level = jnp.where(touched & ~nan, approach_level(config, consts, episode, view), 0)
    approach = jnp.maximum(episode.approach, level)
    fired["goal_approach"] = approach - episode.approach
    # One stack in EVENTS order (one fused op, where a chain of .at[].set was one op each).
    events = jnp.stack([fired[e] for e in EVENTS]).astype(jnp.int32)
    return events, Flight(latched & ~ended, touched, approach), ended


class Flight(NamedTuple):
    """What detect_events carries from one step of a flight to the next."""
    arm_latched: jax.Array   # bool: the current arm contact was already counted
    touched: jax.Array       # bool: the arm touched the polygon in this flight
    approach: jax.Array      # int32: the deepest goal_approach level reached


def goal_mouth(consts: Consts, episode: Episode):
    """The middle of the goal box's open side (2,), the side that faces the arm."""
    towards_arm = jnp.where(episode.fires_right, -1.0, 1.0)
    return episode.goal_centre + jnp.stack([towards_arm * consts.goal_half[0], 0.0])


def approach_level(config: RulesConfig, consts: Consts, episode: Episode, view: View):
    """How many of `config.goal_approach`'s distances the polygon's centre is within of the
    goal box's mouth (int32, 0 to their number)."""
    distance = jnp.linalg.norm(view.polygon_pos - goal_mouth(consts, episode))
    return (distance < jnp.asarray(config.goal_approach)).sum().astype(jnp.int32)


def drag_kick(consts: Consts, view: View):
    """The original program's drag on the flying polygon for one control step (its frame), as
    the change of the polygon's velocity, (3,): slide x, slide z, angle.

    An impulse J = (1 - |d|) x speed^2 x drag x mass against the flight direction f, d = f .
    heading (the polygon's local +x, at its angle), applied at the tail, `drag_tail` behind the
    centre along the heading: the velocity changes by J / mass, the spin by (tail x J) over
    the moment `drag_moment` x mass (the original arrow's, so it turns as fast as that arrow
    did), which turns the nose into the flight. Then the spin is scaled by `spin_kept` (the
    original halved it every frame). Zero at rest."""
    vel, spin = view.polygon_vel, view.polygon_angvel
    speed = jnp.linalg.norm(vel)
    flight = vel / jnp.maximum(speed, 1e-9)
    heading = jnp.stack([jnp.cos(view.polygon_angle), jnp.sin(view.polygon_angle)])
    along = jnp.dot(flight, heading)
    dv = -(1.0 - jnp.abs(along)) * speed * speed * consts.drag * flight    # J / mass
    tail = -consts.drag_tail * heading
    dspin = (tail[0] * dv[1] - tail[1] * dv[0]) / consts.drag_moment       # counter-clockwise
    new_spin = consts.spin_kept * (spin + dspin)
    return jnp.concatenate([dv, (new_spin - spin)[None]]).astype(jnp.float32)


def advance(config: RulesConfig, consts: Consts, episode: Episode, view: View, pool: Launch):
    """Count one control step's events into the episode and launch the next polygon of `pool`
    if the flight ended; otherwise, where the physics has drag (consts.drag, spin_kept), kick
    the flying polygon (drag_kick).

    Returns (episode, reset, events)."""
    view = view.replace(finite=view.finite & episode.command_ok)
    events, carried, ended = detect_events(config, consts, episode, view)
    events = jnp.where(episode.alive, events, 0)
    alive = episode.alive & view.finite
    relaunch = ended | ~alive
    flight = episode.flight + ended.astype(jnp.int32)
    new_launch = flight_launch(config, pool, flight)
    relaunched = relaunch & alive
    events = events + jnp.asarray(_LAUNCHES_ONE_HOT) * relaunched.astype(jnp.int32)
    launch = jax.tree.map(lambda new, old: jnp.where(relaunch, new, old), new_launch, episode.launch)
    vel, kick, dqvel = view.polygon_vel, False, None
    if consts.drag or consts.spin_kept != 1:   # static: without drag, none of this is traced
        kick = ~relaunch
        dqvel = jnp.where(kick, drag_kick(consts, view), 0.0)
        # The physics starts the next step from the kicked velocity: a hit is a change beyond it.
        vel = vel + dqvel[:2]
    episode = episode.replace(
        launch=launch, flight=flight,
        flight_steps=jnp.where(relaunch, 0, episode.flight_steps + 1),
        prev_vel=jnp.where(relaunch, new_launch.velocity, vel),
        arm_latched=carried.arm_latched & ~relaunch,
        touched=carried.touched & ~relaunch,
        approach=jnp.where(relaunch, 0, carried.approach),
        counts=episode.counts + events, alive=alive)
    reset = launch_reset(consts, new_launch, relaunch, revive=~alive, kick=kick, dqvel=dqvel)
    return episode, reset, events

