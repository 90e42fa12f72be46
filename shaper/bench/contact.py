"""The links' contact test alone (shaper/sim/collision.py) on random planar placements, for
scripts/bench_contact.py: the placements, a jitted contact function over them, each placement's
deepest contact, and the timing rule of every bench (common.timed: compile, then the median of
the repeats)."""

from __future__ import annotations

import statistics

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from shaper.bench.common import timed


def placements(scene, n: int, seed: int):
    """(shape (n,), polygon pose (n, 12), capsule pose (n, 12), capsule size (n, 3)), poses as
    xpos (3) and xmat (9) in the world; the polygon's geom frame as MuJoCo puts each mesh."""
    rng = np.random.default_rng(seed)
    frames = []
    for model in scene.shape_models:                  # each mesh's frame in its body's
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        g = scene.ids.polygon_geom
        body = data.xmat[model.geom_bodyid[g]].reshape(3, 3)
        frames.append(body.T @ data.geom_xmat[g].reshape(3, 3))

    def turn(angle):                                  # (n, 3, 3) about y, as the scene's hinges turn
        c, s, o, i = np.cos(angle), np.sin(angle), np.zeros_like(angle), np.ones_like(angle)
        return np.stack([np.stack([c, o, s], -1), np.stack([o, i, o], -1),
                         np.stack([-s, o, c], -1)], -2)

    frames = np.stack(frames)
    shape = rng.integers(len(frames), size=n)
    centre = np.stack([rng.uniform(-2, 2, n), np.zeros(n), rng.uniform(-2, 2, n)], -1)
    poly = np.concatenate([centre, (turn(rng.uniform(-np.pi, np.pi, n)) @ frames[shape])
                           .reshape(n, 9)], -1)
    half = rng.uniform(0.2, 0.9, n)
    size = np.stack([np.full(n, 0.05), half, np.zeros(n)], -1)
    through = centre + np.stack([rng.uniform(-0.25, 0.25, n), np.zeros(n),
                                 rng.uniform(-0.25, 0.25, n)], -1)
    mat = turn(rng.uniform(-np.pi, np.pi, n)) @ np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)
    along = rng.uniform(-1, 1, n) * half
    cap = np.concatenate([through - along[:, None] * mat[:, :, 2], mat.reshape(n, 9)], -1)
    return shape, poly, cap, size


def contacts_fn(fn, convex):
    """jit(vmap) of a contact function (GeomInfo, ConvexInfo) -> (dist, pos, normal) over
    placements."""
    from mujoco.mjx._src.collision_types import ConvexInfo, GeomInfo

    def one(shape, poly, cap, size):
        mesh = jax.tree.map(lambda x: x[shape], convex)
        info = ConvexInfo(pos=poly[:3], mat=poly[3:].reshape(3, 3), size=jnp.zeros(3),
                          vert=mesh.vert, face=mesh.face, face_normal=mesh.face_normal,
                          edge=mesh.edge, edge_face_normal=mesh.edge_face_normal)
        return fn(GeomInfo(pos=cap[:3], mat=cap[3:].reshape(3, 3), size=size), info)
    return jax.jit(jax.vmap(one))


def deepest(out):
    """Each placement's deepest contact: (dist, pos, normal)."""
    dist, pos, normal = (np.asarray(x) for x in out)
    k = dist.argmin(-1)
    rows = np.arange(len(k))
    return dist[rows, k], pos[rows, k], normal[rows, k]


def time_contacts(fn, convex, data, repeats: int) -> tuple:
    """(median seconds of `repeats` calls after the compiling one, the contacts) of contact
    function `fn` (contacts_fn) over placements `data`."""
    f = contacts_fn(fn, convex)
    jax.block_until_ready(f(*data))                  # compiles
    times, out = timed(lambda: f(*data), repeats)
    return statistics.median(times), out
