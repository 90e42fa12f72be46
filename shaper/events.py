"""What a control step's contacts count as, and what follows a flight's end: the events
(EVENTS) of one step, the goal box's approach levels, the original program's drag, and the
relaunch from the episode's pool (`advance`, the rules' one step).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from shaper import scene as scene_lib
from shaper.launch import flight_launch, goal_mouth, launch_reset
from shaper.rules import EVENTS, Consts, Episode, Launch, RulesConfig, View

_O = {name: i for i, name in enumerate(scene_lib.OBJECTS)}
_LAUNCHES_ONE_HOT = np.eye(len(EVENTS), dtype=np.int32)[EVENTS.index("launches")]


def detect_events(config: RulesConfig, consts: Consts, episode: Episode, view: View):
    """This step's events, (len(EVENTS),) int32, what the flight carries to its next step
    (Flight: the arm latch, the arm's touch, the approach level), and whether it ended.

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
