"""Checks of the physics on recorded episodes: nothing leaves the arena, and no arm contact
makes energy from nowhere.

After an arm contact the polygon is never faster than its incoming speed plus twice the speed
of the link at the contact point (the bound for an elastic hit by a much heavier body), up to a
tolerance. Speeds come from the recorded positions of consecutive control steps (the trace
holds qpos, not qvel), so the check takes: the polygon's speed over the two steps before the
contact step (incoming) and the largest over the two after (outgoing); the link point nearest
the polygon's centre, and its largest speed over the steps around the contact. Contacts within
3 steps of a relaunch are skipped (the finite differences would span two flights).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from shaper import rules
from shaper import scene as scene_lib

_ARM = rules.EVENTS.index("arm_contact")
_ENDS = [rules.EVENTS.index(e) for e in rules.OUTCOMES + ("nan",)]


@dataclasses.dataclass(frozen=True)
class ContactSpeeds:
    """One row per arm contact checked: (C,) arrays in m/s."""

    incoming: np.ndarray
    outgoing: np.ndarray
    link: np.ndarray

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


def contact_speeds(scene: scene_lib.Scene, qpos, events) -> ContactSpeeds:
    """Incoming, outgoing and link speeds of every arm contact in a trace: qpos (..., T, nq),
    events (..., T, len(EVENTS)) as the backends record them (after each control step's
    physics, before any relaunch)."""
    qpos = np.asarray(qpos, np.float64).reshape((-1,) + np.shape(qpos)[-2:])
    events = np.asarray(events).reshape((-1,) + np.shape(events)[-2:])
    dt, steps = scene_lib.CONTROL_DT, qpos.shape[1]
    pos = polygon_positions(scene, qpos)
    angle = np.cumsum(qpos[..., scene.ids.arm_qpos], -1)
    step = scene.geometry.link_lengths[:, None] * np.stack([np.sin(angle), -np.cos(angle)], -1)
    ends = np.cumsum(step, -2)
    starts = ends - step                                   # (S, T, 3, 2)
    ended = events[..., _ENDS].sum(-1) > 0
    rows = []
    for sim, t in zip(*np.nonzero(events[..., _ARM])):
        if t < 3 or t + 3 >= steps or ended[sim, t - 3:t + 3].any():
            continue
        speed = lambda u: np.linalg.norm(pos[sim, u + 1] - pos[sim, u]) / dt
        a, d = starts[sim, t - 1], step[sim, t - 1]        # (3, 2) each
        along = np.clip(((pos[sim, t - 1] - a) * d).sum(-1) / (d * d).sum(-1), 0.0, 1.0)
        k = int(np.argmin(np.linalg.norm(a + along[:, None] * d - pos[sim, t - 1], axis=-1)))
        point = lambda u: starts[sim, u, k] + along[k] * step[sim, u, k]
        link = max(np.linalg.norm(point(u + 1) - point(u)) / dt for u in range(t - 2, t + 2))
        rows.append((speed(t - 2), max(speed(t), speed(t + 1)), link))
    rows = np.array(rows).reshape(-1, 3)
    return ContactSpeeds(incoming=rows[:, 0], outgoing=rows[:, 1], link=rows[:, 2])
