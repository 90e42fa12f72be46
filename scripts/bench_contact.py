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
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))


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
    from shaper.bench.contact import deepest, placements, time_contacts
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
        seconds, out = time_contacts(fn, convex, data, args.repeats)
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
