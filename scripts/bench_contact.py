#!/usr/bin/env python3
"""Time the links' contact test alone (shaper/sim/collision.py) against MJX's own, and against
an older version of the module where one is given, on the same random planar placements.

    python scripts/bench_contact.py                               # the mend against MJX's own
    git show 60c41a5:shaper/sim/collision.py > /tmp/collision_3d.py
    python scripts/bench_contact.py --against /tmp/collision_3d.py  # and the 3-D mend before it

Each placement: a shape at a random angle, a capsule of a link's radius and a random length
through a random point within 0.25 m of the shape's centre, at a random angle, all in the
plane y = 0. One jitted vmap over every placement; the median of --repeats timed calls after a
warm-up. With --against, also how the two agree on each placement's deepest contact where
both find one: in how many the depth, the normal or the point differ.
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import statistics
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))


def placements(scene, n: int, seed: int):
    """(shape (n,), polygon pose (n, 12), capsule pose (n, 12), capsule size (n, 3)), poses as
    xpos (3) and xmat (9) in the world; the polygon's geom frame as MuJoCo puts each mesh."""
    import mujoco
    import numpy as np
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
    import jax
    import jax.numpy as jnp
    from mujoco.mjx._src.collision_types import ConvexInfo, GeomInfo

    def one(shape, poly, cap, size):
        mesh = jax.tree.map(lambda x: x[shape], convex)
        info = ConvexInfo(pos=poly[:3], mat=poly[3:].reshape(3, 3), size=jnp.zeros(3),
                          vert=mesh.vert, face=mesh.face, face_normal=mesh.face_normal,
                          edge=mesh.edge, edge_face_normal=mesh.edge_face_normal)
        return fn(GeomInfo(pos=cap[:3], mat=cap[3:].reshape(3, 3), size=size), info)
    return jax.jit(jax.vmap(one))


def timed(f, args, repeats: int):
    import jax
    out = jax.block_until_ready(f(*args))            # compiles
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def deepest(out):
    """Each placement's deepest contact: (dist, pos, normal)."""
    import numpy as np
    dist, pos, normal = (np.asarray(x) for x in out)
    k = dist.argmin(-1)
    rows = np.arange(len(k))
    return dist[rows, k], pos[rows, k], normal[rows, k]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--placements", type=int, default=96_000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--against", type=pathlib.Path,
                   help="another version of shaper/sim/collision.py to time and compare")
    args = p.parse_args(argv)
    if args.placements < 1 or args.repeats < 1:
        p.error(f"--placements {args.placements} and --repeats {args.repeats}: each must be 1 or more")
    if args.against is not None and not args.against.is_file():
        p.error(f"--against {str(args.against)!r}: no such file (a collision.py to compare)")
    import jax.numpy as jnp
    import numpy as np
    from mujoco.mjx._src import collision_convex
    from shaper import scene as scene_lib
    from shaper.sim import collision
    from shaper.sim import mjx as sim_mjx

    scene = scene_lib.load()
    convex = sim_mjx.shape_convex(scene)
    data = tuple(jnp.asarray(x) for x in placements(scene, args.placements, args.seed))
    tests = {"mend": collision.capsule_contacts, "mjx_own": collision_convex._capsule_convex}
    if args.against is not None:
        spec = importlib.util.spec_from_file_location("collision_against", args.against)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        # A collision.py from before the mend's contacts were public names them _capsule_convex.
        tests["against"] = (getattr(module, "capsule_contacts", None)
                            or getattr(module, "_capsule_convex"))
    results = {}
    for name, fn in tests.items():
        seconds, out = timed(contacts_fn(fn, convex), data, args.repeats)
        results[name] = out
        print(f"{name:8s} {1e3 * seconds:8.1f} ms for {args.placements:,} placements "
              f"({(np.asarray(out[0]) < 0).any(-1).sum():,} in contact)")
    if "against" in results:
        (d0, p0, n0), (d1, p1, n1) = deepest(results["mend"]), deepest(results["against"])
        both = (d0 < 0) & (d1 < 0)
        in_plane = both & (np.abs(n1[:, 1]) < 0.5)
        print(f"deepest contacts: mend {(d0 < 0).sum():,}, against {(d1 < 0).sum():,}, both "
              f"{both.sum():,}; against's normal along y in {(both & ~in_plane).sum():,}")
        for label, a, b in (("depth", d0, d1), ("normal", n0, n1), ("point", p0, p1)):
            diff = np.abs(a - b).reshape(len(a), -1).max(-1)[in_plane]
            print(f"  where against's normal is in the plane ({in_plane.sum():,}): {label} differs "
                  f"by over 1e-4 in {(diff > 1e-4).sum():,}, at most {diff.max(initial=0.0):.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
