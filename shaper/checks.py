"""Checks of the physics on recorded episodes: nothing leaves the arena, and no arm contact
makes energy from nowhere.

After an arm contact the polygon is never faster than its incoming speed plus twice the speed
of the link at the contact point (the bound for an elastic hit by a much heavier body), up to a
tolerance. Speeds come from the recorded positions of consecutive control steps (the trace
holds qpos, not qvel), so the check takes: the polygon's speed over the two steps before the
contact step (incoming) and the largest over the two after (outgoing). The trace does not hold
the contact point either: the link speed is the largest of every point of every link within the
polygon's reach (its bounding radius plus the link's) over the steps around the contact, or,
where none is within reach at a recorded step (the contact fell between two), of the link point
nearest the polygon's centre. The polygon's spin is energy a hit can turn into speed: its
incoming speed counts sqrt(I / m) x its spin on top (m |v|^2 + I w^2 is all the kinetic energy
it brings). Contacts within 3 steps of a relaunch are skipped (the finite differences would
span two flights). `links` counts the links within reach: with two or more the polygon may be
pinched between them, where one elastic hit is not the physics' bound (a closing pinch can
squeeze a body out faster than either side moves).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from shaper import rules
from shaper import scene as scene_lib

_ARM = rules.EVENTS.index("arm_contact")
_ENDS = [rules.EVENTS.index(e) for e in rules.OUTCOMES + ("nan",)]


# Points sampled along each link for the link speed within the polygon's reach.
_LINK_SAMPLES = np.linspace(0.0, 1.0, 41)


@dataclasses.dataclass(frozen=True)
class ContactSpeeds:
    """One row per arm contact checked: (C,) arrays, speeds in m/s; `links` (C,) int, the
    links within the polygon's reach at the contact (0: none at a recorded step)."""

    incoming: np.ndarray
    outgoing: np.ndarray
    link: np.ndarray
    links: np.ndarray

    def ratio(self, slack: float = 0.0) -> np.ndarray:
        """outgoing over (incoming + 2 link + slack): above 1 breaks the bound."""
        return self.outgoing / np.maximum(self.incoming + 2 * self.link + slack, 1e-9)


def polygon_positions(scene: scene_lib.Scene, qpos) -> np.ndarray:
    """World x, z of the polygon's centre, (..., 2), from qpos (..., nq)."""
    return scene.geometry.polygon_origin + np.asarray(qpos)[..., scene.ids.polygon_qpos[:2]]


def escapes(scene: scene_lib.Scene, qpos) -> int:
    """Recorded states with the polygon's centre past a wall's outer face (0.5 m behind its
    inner face): the polygon left the arena."""
    xz, g = polygon_positions(scene, qpos), scene.geometry
    out = ((xz[..., 0] < g.wall_left - 0.5) | (xz[..., 0] > g.wall_right + 0.5)
           | (xz[..., 1] < g.wall_floor - 0.5) | (xz[..., 1] > g.wall_ceiling + 0.5))
    return int(out.sum())


def _spin_length(scene: scene_lib.Scene) -> float:
    """sqrt(I / m) of the polygon (m): its spin times this is the speed of the same energy."""
    body = scene.ids.polygon_body
    return float(np.sqrt(scene.model.body_inertia[body, 1] / scene.model.body_mass[body]))


def _link_radius(scene: scene_lib.Scene) -> float:
    return float(max(scene.model.geom(name).size[0] for name in scene_lib.LINKS))


def contact_speeds(scene: scene_lib.Scene, qpos, events, shapes=None) -> ContactSpeeds:
    """Incoming, outgoing and link speeds of every arm contact in a trace: qpos (..., T, nq),
    events (..., T, len(EVENTS)) as the backends record them (after each control step's
    physics, before any relaunch); shapes (..., T), the shape in flight (the trace's "shape",
    an index into scene.shapes; None: the largest shape's reach everywhere)."""
    qpos = np.asarray(qpos, np.float64).reshape((-1,) + np.shape(qpos)[-2:])
    events = np.asarray(events).reshape((-1,) + np.shape(events)[-2:])
    radius = np.asarray(scene.geometry.shape_radius, np.float64) + _link_radius(scene)
    reach = (np.full(qpos.shape[:2], radius.max()) if shapes is None
             else radius[np.asarray(shapes).reshape(qpos.shape[:2])])
    dt, steps = scene_lib.CONTROL_DT, qpos.shape[1]
    pos = polygon_positions(scene, qpos)
    spin = np.diff(qpos[..., scene.ids.polygon_qpos[2]], axis=-1) / dt      # (S, T-1)
    angle = np.cumsum(qpos[..., scene.ids.arm_qpos], -1)
    step = scene.geometry.link_lengths[:, None] * np.stack([np.sin(angle), -np.cos(angle)], -1)
    ends = np.cumsum(step, -2)
    starts = ends - step                                   # (S, T, 3, 2)
    ended = events[..., _ENDS].sum(-1) > 0
    spin_length = _spin_length(scene)
    rows = []
    for sim, t in zip(*np.nonzero(events[..., _ARM])):
        if t < 3 or t + 3 >= steps or ended[sim, t - 3:t + 3].any():
            continue
        speed = lambda u: np.linalg.norm(pos[sim, u + 1] - pos[sim, u]) / dt
        r = reach[sim, t]
        link, near = 0.0, np.zeros(3, bool)
        # (steps t-2..t+2, 3 links, samples, 2): points along every link.
        points = (starts[sim, t - 2:t + 3, :, None] + _LINK_SAMPLES[:, None]
                  * step[sim, t - 2:t + 3, :, None])
        for i, u in enumerate(range(t - 2, t + 2)):
            moved = np.linalg.norm(points[i + 1] - points[i], axis=-1) / dt   # (3, samples)
            within = ((np.linalg.norm(points[i] - pos[sim, u], axis=-1) <= r)
                      | (np.linalg.norm(points[i + 1] - pos[sim, u + 1], axis=-1) <= r))
            if within.any():
                link = max(link, float(moved[within].max()))
            if u in (t - 1, t):
                near |= within.any(-1)
        if not near.any():      # the contact fell between recorded steps: the nearest point
            a, d = starts[sim, t - 1], step[sim, t - 1]    # (3, 2) each
            along = np.clip(((pos[sim, t - 1] - a) * d).sum(-1) / (d * d).sum(-1), 0.0, 1.0)
            k = int(np.argmin(np.linalg.norm(a + along[:, None] * d - pos[sim, t - 1], axis=-1)))
            point = lambda u: starts[sim, u, k] + along[k] * step[sim, u, k]
            link = max(np.linalg.norm(point(u + 1) - point(u)) / dt for u in range(t - 2, t + 2))
        incoming = speed(t - 2) + spin_length * abs(spin[sim, t - 2])
        rows.append((incoming, max(speed(t), speed(t + 1)), link, int(near.sum())))
    rows = np.array(rows).reshape(-1, 4)
    return ContactSpeeds(incoming=rows[:, 0], outgoing=rows[:, 1], link=rows[:, 2],
                         links=rows[:, 3].astype(np.int64))
