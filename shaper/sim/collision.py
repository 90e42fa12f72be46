"""MJX's capsule-mesh contact, mended and made planar: the arm's links against the polygon.

MJX (mujoco-mjx 4.1.0, `collision_convex._capsule_convex`) finds the deepest contact of a
capsule and a convex mesh from the mesh's face normals alone. Its own TODO says what that
misses: once the capsule's segment is inside the mesh, the shallowest way out may be across an
edge, along the segment's normal, and face normals alone overestimate every in-plane way out of
a long segment. In this scene an arm link (a capsule up to 1.75 m long) that cuts 5 cm into a
polygon (a prism 0.2 m deep) then gets the prism's end cap as its contact: normal along y,
which no planar joint can follow, 0.15 m deep. The polygon passes on into the link and is
thrown out when the segment leaves it (docs/scene.md, "Physics you can trust": MJX's arm contacts over
the energy bound). In shallow cases the same test reports no contact at all.

The scene is planar (`check_planar`): every joint turns about y or slides in the x-z plane,
every capsule's segment lies in the plane y = 0, and every mesh is a prism along y that the
plane cuts in its middle. A capsule and a mesh then meet as a segment and a convex polygon, the
prism's cross-section, in the world's x-z plane, and `capsule_convex` solves that 2-D problem:
where the segment crosses the polygon, the separating axis of least overlap among the polygon's
sides' normals and the segment's normal (the complete set for a segment and a convex polygon),
as deep as that overlap plus the capsule's radius, at the part of the segment inside the polygon
(a side's axis) or at the polygon's corner deepest through the segment (the segment's normal);
where it does not, the nearest points of the segment and the polygon (an end of the segment over
a side, or a corner and its nearest point of the segment). No normal leaves the plane, however
deep the cut, and the work is a 3-D test's fraction (2-D dots over a polygon's corners and
sides, no edge-by-edge segment tests). `mended()` puts it in MJX's table of collision
functions for (capsule, mesh) pairs while a step is traced: shaper.sim.mjx traces every step
under it. tests/test_collision.py compares it with C MuJoCo's contacts.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco.mjx._src import collision_convex, collision_driver, math
from mujoco.mjx._src.types import GeomType

# The scene's plane: 3-D world vectors to their (x, z).
_PLANE = jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
# A mesh face whose unit normal has a y component this large is a prism's end cap, not a side.
_SIDE = 0.5


def _separating_axis(vert, side, normal, a, b):
    """The separating axis of least overlap of segment [a, b] and a convex polygon (its
    corners `vert` (V, 2), its sides' unit normals `normal` (F, 2) where `side`): (overlap,
    unit axis pointing from the polygon to the segment, whether it is a side's normal). Overlap
    > 0 means the segment crosses the polygon."""
    u = b - a
    length = jnp.sqrt(u @ u)
    across = jnp.array([-u[1], u[0]]) / jnp.maximum(length, 1e-12)
    axes = jnp.concatenate([normal, across[None]])                 # (F + 1, 2)
    valid = jnp.concatenate([side, (length > 1e-9)[None]])
    on_poly = vert @ axes.T                                        # (V, F + 1)
    on_seg = jnp.stack([a, b]) @ axes.T                            # (2, F + 1)
    plus = on_poly.max(0) - on_seg.min(0)      # overlap moving the segment along +axis
    minus = on_seg.max(0) - on_poly.min(0)     # ... and along -axis
    overlap = jnp.where(valid, jnp.minimum(plus, minus), jnp.inf)
    best = jnp.argmin(overlap)
    axis = jnp.where(plus[best] <= minus[best], 1.0, -1.0) * axes[best]
    return overlap[best], axis, best < normal.shape[0]


def _inside_contacts(vert, near, side, normal, offsets, a, b, radius, overlap, axis, by_side):
    """Contacts (2 depth, 2 pos, 2 normal from capsule to polygon) of a segment crossing the
    polygon, pushed out along `axis` by `overlap` + radius. near: (V, 2) each corner's nearest
    point of the segment; offsets: (F,) each side's distance from the polygon's origin along
    its normal."""
    lift = vert @ axis                                             # (V,) along the way out
    # Along a side's normal: the part of the segment inside the polygon, each end its own
    # contact (a link lying across a side keeps two points, as MJX's face contacts do).
    da = jnp.where(side, normal @ a - offsets, -1.0)               # > 0: outside that side
    db = jnp.where(side, normal @ b - offsets, -1.0)
    t = da / jnp.where(jnp.abs(da - db) > 1e-12, da - db, 1e-12)
    lo = jnp.max(jnp.where((da > 0) & (db <= 0), t, 0.0), initial=0.0)
    hi = jnp.min(jnp.where((db > 0) & (da <= 0), t, 1.0), initial=1.0)
    inside = a + jnp.stack([lo, hi])[:, None] * (b - a)            # (2, 2)
    side_depth = lift.max() - inside @ axis + radius
    # Along the segment's normal: where the polygon's corner deepest through the segment
    # comes nearest it.
    at = near[jnp.argmax(lift)]
    deepest = jnp.where(by_side, inside, jnp.stack([at, at]))
    depth = jnp.where(by_side, side_depth, jnp.array([overlap + radius, -1.0]))
    # Midway between the capsule's surface and the polygon's, as MuJoCo places contacts.
    pos = deepest - axis * radius + axis * (depth[:, None] / 2)
    return depth, pos, -jnp.stack([axis, axis])


def _outside_contacts(vert, near, side, normal, offsets, a, b, radius):
    """Contacts (2 dist, 2 pos, 2 normal from capsule to polygon) of a segment clear of the
    polygon: the nearest pair of points of the two, and a second pair elsewhere on the polygon
    where one is within the radius too (a link lying along a side keeps two points). Of a
    segment's and a disjoint convex polygon's nearest points, one is an end of the segment over
    a side, or one is a corner of the polygon."""
    ends = jnp.stack([a, b])
    height = ends @ normal.T - offsets                             # (2, F)
    foot = ends[:, None] - height[..., None] * normal              # (2, F, 2)
    # A foot is on its side where it is within every other side's half-plane.
    within = (jnp.einsum("efd,gd->efg", foot, normal) - offsets <= 1e-6) | ~side
    on_side = side & (height > 0) & within.all(-1)
    corner_gap = jnp.sqrt(((vert - near) ** 2).sum(-1))
    poly_pts = jnp.concatenate([foot.reshape(-1, 2), vert])
    seg_pts = jnp.concatenate([jnp.repeat(ends, normal.shape[0], axis=0), near])
    gap = jnp.concatenate([jnp.where(on_side, height, jnp.inf).reshape(-1), corner_gap])
    # From the capsule to the polygon: a side's inward normal, else along the gap.
    direction = jnp.concatenate([
        -jnp.broadcast_to(normal, height.shape + (2,)).reshape(-1, 2),
        (vert - near) / jnp.maximum(corner_gap, 1e-12)[:, None]])
    first = jnp.argmin(gap)
    apart = ((poly_pts - poly_pts[first]) ** 2).sum(-1) > (0.1 * radius) ** 2
    second = jnp.argmin(jnp.where(apart, gap, jnp.inf))
    pick = jnp.stack([first, second])
    gap = jnp.where(jnp.stack([True, apart[second]]), gap[pick], jnp.inf)
    normal_out = direction[pick]
    pos = (seg_pts[pick] + normal_out * radius + poly_pts[pick]) / 2
    return jnp.where(jnp.isfinite(gap), gap - radius, 1.0), pos, normal_out


def capsule_contacts(cap, convex):
    """Contacts of a capsule and a convex prism along y, both cut by the plane y = 0: (2,)
    dist, (2, 3) pos, (2, 3) normals from the capsule to the mesh, world frame (what
    `capsule_convex` hands MJX, with normals rather than contact frames)."""
    # The plane's coordinates, centred on the mesh (small numbers, as a mesh frame's).
    seg = cap.mat[:, 2] * cap.size[1]
    a = _PLANE @ (cap.pos - seg - convex.pos)
    b = _PLANE @ (cap.pos + seg - convex.pos)
    radius = cap.size[0]
    rot = _PLANE @ convex.mat                                      # (2, 3): mesh frame to plane
    vert = convex.vert @ rot.T                                     # (V, 2): each corner twice
    normal = convex.face_normal @ rot.T                            # (F, 2)
    side = jnp.abs(convex.face_normal @ convex.mat[1]) < _SIDE     # (F,) not an end cap
    offsets = (vert @ normal.T).max(0)                             # (F,) a convex mesh's sides support it
    # Each corner's nearest point of the segment (as math.closest_segment_point, without its
    # 1e-6 bias in the denominator, which turns some near-touching normals by about a degree).
    u = b - a
    near = a + jnp.clip(((vert - a) @ u) / jnp.maximum(u @ u, 1e-12), 0.0, 1.0)[:, None] * u
    overlap, axis, by_side = _separating_axis(vert, side, normal, a, b)
    in_depth, in_pos, in_normal = _inside_contacts(vert, near, side, normal, offsets, a, b,
                                                   radius, overlap, axis, by_side)
    out_dist, out_pos, out_normal = _outside_contacts(vert, near, side, normal, offsets, a, b,
                                                      radius)
    inside = overlap > 0
    dist = jnp.where(inside, -in_depth, out_dist)
    pos = jnp.where(inside, in_pos, out_pos) @ _PLANE + convex.pos
    return dist, pos, jnp.where(inside, in_normal, out_normal) @ _PLANE


@collision_convex.collider(ncon=2)
def capsule_convex(cap, convex):
    """The contacts of a capsule and a convex mesh, for MJX's collision driver."""
    dist, pos, n = capsule_contacts(cap, convex)
    return dist, pos, jax.vmap(math.make_frame)(n)


def check_planar(model: mujoco.MjModel, tol: float = 1e-6) -> None:
    """Raise ValueError, naming the part, unless `model` is as planar as `capsule_convex`
    needs: every joint a hinge about y or a slide in the x-z plane; in the model's reference
    pose every capsule's segment in the plane y = 0 and every mesh a prism along y whose
    corners lie at y = +-h, halved by that plane (so they stay so in every pose)."""
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    for j in range(model.njnt):
        kind, axis = model.jnt_type[j], data.xaxis[j]               # the world's axis
        name = model.joint(j).name or f"joint {j}"
        if kind == mujoco.mjtJoint.mjJNT_HINGE and np.abs(axis[[0, 2]]).max() <= tol:
            continue
        if kind == mujoco.mjtJoint.mjJNT_SLIDE and abs(axis[1]) <= tol:
            continue
        raise ValueError(f"joint {name!r} (type {int(kind)}, world axis "
                         f"{np.round(axis, 6).tolist()}): the MJX capsule-mesh contact needs "
                         "hinges about y and slides in the x-z plane")
    for g in range(model.ngeom):
        name = model.geom(g).name or f"geom {g}"
        mat = data.geom_xmat[g].reshape(3, 3)
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            y = data.geom_xpos[g, 1], mat[1, 2] * model.geom_size[g, 1]
            if abs(y[0]) > tol or abs(y[1]) > tol:
                raise ValueError(f"capsule {name!r} at y = {y[0]:.3g}, axis y {y[1]:.3g}: the MJX "
                                 "capsule-mesh contact needs every capsule in the plane y = 0")
        elif model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            mesh = model.geom_dataid[g]
            start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
            y = (model.mesh_vert[start:start + count] @ mat.T)[:, 1] + data.geom_xpos[g, 1]
            h = np.abs(y).max()
            if np.abs(np.abs(y) - h).max() > tol * max(h, 1.0):
                raise ValueError(f"mesh geom {name!r}: corners at y from {y.min():.3g} to "
                                 f"{y.max():.3g}; the MJX capsule-mesh contact needs a prism "
                                 "along y halved by the plane y = 0 (corners at y = +-h)")


@contextlib.contextmanager
def mended():
    """Within the block, MJX collides (capsule, mesh) pairs with `capsule_convex`. MJX looks
    its collision functions up while it traces a step, so a step traced inside the block keeps
    the mend wherever it runs; the table is restored on leaving (MJX's own function for code
    traced outside)."""
    table, key = collision_driver._COLLISION_FUNC, (GeomType.CAPSULE, GeomType.MESH)
    own = table[key]
    table[key] = capsule_convex
    try:
        yield
    finally:
        table[key] = own
