"""The episode rules' settings and state: RulesConfig, the names it chooses among, and the
pytrees every stage of the rules passes on.

The rules are pure JAX functions of one simulation (callers vmap it) and of arrays that both
backends produce: qpos, qvel and sensordata of the scene. `shaper.sim.mjx` and
`shaper.sim.cpu` only step physics and write back what the rules decide. By job:
    shaper.launch       the cannon, the goal box and the launches: an episode's start
    shaper.events       what a control step's contacts count as, and the relaunch after an end
    shaper.observation  the policy's inputs, in its frame, and their inverses
    shaper.scoring      score tables: event counts -> an episode's score

Per control step a backend does (shaper.sim.episode.control_step):
    view = rules.make_view(consts, qpos, qvel, sensordata)     # after the physics substeps
    episode, reset, events = events.advance(config, consts, episode, view, pool)
    (apply `reset` to the physics state)
    obs = observation.observe(config, consts, episode, rules.with_reset(view, reset, consts))
An episode only counts events; `scoring.score(counts, table)` turns its counts into its score
under a milestone's table afterwards, outside the physics loop.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from shaper import pytree

from shaper import scene as scene_lib
from shaper.usage import Range, check_settings, setting

# Event counters of an episode, in this order.
EVENTS = ("arm_contact", "target_wall", "safe_wall", "neutral_wall", "goal_box", "cannon",
          "timeout", "nan", "launches", "goal_approach")
# The ways a flight can end; each completed flight ends in exactly one of them.
OUTCOMES = ("target_wall", "safe_wall", "neutral_wall", "goal_box", "cannon", "timeout")
# Outcomes that may instead score at every strong hit and let the flight go on (the original
# program's safe wall and cannon): RulesConfig.continuing.
CONTINUABLE = ("safe_wall", "cannon")
GOAL_RULES = ("region", "sides")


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
    # Free-flight predictions, gravity only (shaper.observation). `crossing`: whether the
    # polygon moves towards the vertical line through the arm's base (1 or 0), the time until
    # it crosses it (over INTERCEPT_HORIZON, at most 1; 1 if it does not) and the height where
    # it crosses (over the arena's half height, clipped; its height now if it does not approach).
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
# The grid of the intercept prediction (observation.interception_angle): Consts carries
# gravity's drop at each of its times.
INTERCEPT_DT = 1.0 / 60.0      # s between the predicted positions tested
INTERCEPT_SAMPLES = 91         # predictions from now to INTERCEPT_HORIZON
INTERCEPT_HORIZON = (INTERCEPT_SAMPLES - 1) * INTERCEPT_DT   # 1.5 s
# The sample times, and (Consts.intercept_drop) gravity's drop at each, are computed here in
# float32 and enter a program as literals: XLA rewrites arithmetic on constant arrays
# (reassociating `0.5 g t t`, folding it, hoisting it out of a loop) differently in different
# programs, so the cpu backend's two loops, whose rules are compiled into different programs,
# rounded it differently and drifted apart.
INTERCEPT_TIMES = np.arange(INTERCEPT_SAMPLES, dtype=np.float32) * np.float32(INTERCEPT_DT)
ARENA_HALF = (7.5, 4.25)  # m: the window's half width and half height
# The original program's window: 1500 x 850 px, 100 px a metre, the arena's centre at pixel
# (750, 425), y down; its inputs are then clipped to [-1, 1] and divided by
# observation.PROGRAM_SHRINK.
WINDOW_PX, CENTRE_PX, PX_PER_M = (1500.0, 850.0), (750.0, 425.0), 100.0
# The original's contact threshold: a collision impulse over 300 (pymunk units, mass x px/s)
# on its arrow of mass 12 (density 0.1 x 120 px^2).
ORIGINAL_HIT_IMPULSE = 300.0
ORIGINAL_ARROW_MASS = 12.0


def impulse_dv(impulse: float = ORIGINAL_HIT_IMPULSE, mass: float = ORIGINAL_ARROW_MASS) -> float:
    """The original's collision impulse (pymunk units: mass x px/s) on a polygon of `mass`
    (its units) as the velocity change it makes, in m/s: impulse / mass / 100 px per m. An
    impulse of 300 on the arrow (mass 12) changes its velocity by 25 px/s = 0.25 m/s. A change
    of velocity is the same on our polygon (0.12 kg: 0.03 N s), whatever its mass."""
    return impulse / mass / PX_PER_M


def original_pixel(x_px: float, y_px: float) -> tuple:
    """World (x, z) in metres of a pixel of the original's window (y down, centre (750, 425))."""
    return (x_px - CENTRE_PX[0]) / PX_PER_M, (CENTRE_PX[1] - y_px) / PX_PER_M


def observation_names(config: "RulesConfig") -> tuple:
    """The names of the policy's inputs under `config`, in order."""
    return OBSERVATIONS[config.observation]


@dataclasses.dataclass(frozen=True)
class RulesConfig:
    """Every tunable number of the episode rules, each declared once (usage.setting): its
    default, range or choices, and help. Defaults follow the original program."""

    cannon_side: str = setting("random", choices=("random", "left", "right"),
                               help="left (fires right), right (fires left) or random")
    cannon_x: float = setting(4.5, Range(0, 7, open_high=True, unit="m", note="inside the walls"),
                              "|x| of the cannon, m (px 300 or 1200)")
    cannon_height: tuple = setting((-1.25, 1.25), Range(-3.75, 3.75, unit="m"),
                                   "the cannon's z range, m (px y in [300, 550])")
    # Elevation above horizontal, degrees: the original's [-60, 20] firing right and
    # [160, 220] firing left, in pygame's y-down angles. Above the horizontal the cannon fires
    # along; past 90 it fires back over itself.
    elevation_right: tuple = setting((-20.0, 60.0), Range(-180, 180, unit="degrees"),
                                     "elevation range firing right, degrees above horizontal")
    elevation_left: tuple = setting((-20.0, 40.0), Range(-180, 180, unit="degrees"),
                                    "elevation range firing left, degrees above horizontal")
    speed: tuple = setting((7500.0 / 1200.0, 12500.0 / 1200.0),   # impulse / mass, px/s -> m/s
                           Range(0, 100, open_low=True, unit="m/s"), "launch speed range, m/s")
    aim_at_target: bool = setting(True, help="keep only launches whose free flight hits the "
                                             "target wall")
    # Elevations uniform over the whole degrees of the range, ends included (the original's
    # randint), not over the reals.
    whole_degrees: bool = setting(False, help="elevations in whole degrees (the original's)")
    launch_tries: int = setting(32, Range(1, 10_000, integer=True),
                                "launches drawn to find one aimed at the target wall")
    # Launches drawn per episode up front; flight n takes launch n (mod the pool), so every agent
    # meets the same sequence of launches whatever its earlier flights did.
    launch_pool: int = setting(256, Range(1, 100_000, integer=True),
                               "launches drawn per episode up front")
    flight_timeout: float = setting(10.0, Range(0, 3600, unit="s", note="0: none"),
                                    "s; 0: none (the original's: only a wall or the goal box "
                                    "ends a flight)")
    # A contact counts when the polygon's velocity changed by more than this beyond gravity in
    # one control step: impulse_dv() of the original's threshold, 300 on mass 12.
    contact_dv: float = setting(0.25, Range(0, 100, open_low=True, unit="m/s"),
                                "m/s of velocity change (beyond gravity) that counts as a hit")
    count_per_step: bool = setting(False, help="count arm contact at every control step (the "
                                               "original's)")
    # Outcomes of CONTINUABLE that score at every control step with a strong hit and do not end
    # the flight (the original: both). The default: each ends the flight, scored once.
    continuing: tuple = setting((), help="outcomes that score without ending the flight, of "
                                         "safe_wall/cannon")
    # "region": the goal box scores when the polygon's centre is inside its region. "sides":
    # when the polygon hits one of its three sides (a strong hit, from outside as well: the
    # original's). Either ends the flight.
    goal: str = setting("region", choices=GOAL_RULES,
                        help="region (the centre inside the goal box) or sides (a hit on one "
                             "of its sides, the original's)")
    # Distances (m, decreasing) from the goal box's mouth (the middle of its open side) that
    # count as levels of approach: after the arm touched the polygon in a flight, each level
    # the polygon's centre comes within counts one "goal_approach" event, once per flight (a
    # flight's count is the deepest level it reached). Only tables that pay for the event
    # ('goal') score it.
    goal_approach: tuple = setting((2.0, 1.0, 0.5),
                                   Range(0, 15, open_low=True, unit="m",
                                         note="from the goal box's mouth"),
                                   "m from the goal box's mouth, decreasing: levels of approach")
    obs_scaling: str = setting("program", choices=("program", "metric"),
                               help="program (the original's: pixels over the window, clipped, "
                                    "then /10, so inputs lie in [-0.1, 0.1]) or metric (metres "
                                    "over the arena's half sizes, inputs in [-1, 1])")
    # "sincos" (the default of new runs): the original's inputs with angles as sine and
    # cosine, 32; "paper": the original's 28; "intercept" adds 5 predictions to "paper"
    # (see OBSERVATIONS).
    observation: str = setting(
        "sincos", choices=tuple(OBSERVATIONS),
        help="the policy's inputs: sincos (the original's 28 with each angle as sine and "
             "cosine, 32), paper (the original's 28) or intercept (paper +5: where and when "
             "the flight crosses the arm's vertical, the direction where it comes within "
             "reach, its age) or sincos_intercept (sincos, the 5 predictions, the elbow's and "
             "wrist's joint angles), sincos_goal (sincos_intercept and the goal box's place)")
    frame: str = setting("world", choices=FRAMES,
                         help="world (the scene as it is) or cannon (mirrored when the cannon "
                              "fires left, so every flight comes from the left; commands "
                              "mirrored back)")

    def __post_init__(self):
        check_settings(self)
        object.__setattr__(self, "continuing", tuple(self.continuing))
        bad = [e for e in self.continuing if e not in CONTINUABLE]
        if bad or len(set(self.continuing)) != len(self.continuing):
            raise ValueError(f"continuing={self.continuing!r}: each at most once, of {CONTINUABLE}")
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
