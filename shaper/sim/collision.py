"""MJX's capsule-mesh contact, mended: the arm's links against the polygon.

MJX (mujoco-mjx 4.1.0, `collision_convex._capsule_convex`) finds the deepest contact of a
capsule and a convex mesh from the mesh's face normals alone. Its own TODO says what that
misses: once the capsule's segment is inside the mesh, the shallowest way out may be across an
edge, along the segment's normal, and face normals alone overestimate every in-plane way out of
a long segment. In this scene an arm link (a capsule up to 1.75 m long) that cuts 5 cm into a
polygon (a prism 0.2 m deep) then gets the prism's end cap as its contact: normal along y,
which no planar joint can follow, 0.15 m deep. The polygon passes on into the link and is
thrown out when the segment leaves it (README, "Physics you can trust": MJX's arm contacts over
the energy bound). In shallow cases the same test reports no contact at all. C MuJoCo finds
the right contact in both.

`capsule_convex` takes, where the segment is inside the mesh, the separating axis of least
overlap among the mesh's face normals and the cross products of the segment with the mesh's
edges (the complete set of axes for a segment and a convex polytope), as deep as that overlap
plus the capsule's radius; where it is outside, the nearest points of the segment and the mesh
(an end of the segment over a face, or the segment and an edge). `mended()` puts it in MJX's
table of collision functions for (capsule, mesh) pairs while a step is traced: shaper.sim.mjx
traces every step under it. tests/test_collision.py compares it with C MuJoCo's contacts.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
from mujoco.mjx._src import collision_convex, collision_driver, math
from mujoco.mjx._src.types import GeomType


def _segment_sat(cap_pts, convex, edges):
    """The separating axis of least overlap of a segment (2, 3) and a convex mesh, in the mesh's
    frame: (overlap, unit axis pointing from the mesh to the segment, index of the axis: a face's
    below the number of faces, else that number plus an edge's). Overlap > 0 on every axis
    means the segment is inside the mesh. edges: (E, 2, 3) the mesh's edges' end points."""
    u = cap_pts[1] - cap_pts[0]
    cross = jnp.cross(u, edges[:, 1] - edges[:, 0])               # (E, 3)
    size = jnp.linalg.norm(cross, axis=-1)
    # An edge parallel to the segment gives no axis: the face normals cover that direction.
    valid = jnp.concatenate([jnp.ones(convex.face_normal.shape[0], bool),
                             size > 1e-9 * jnp.maximum(jnp.linalg.norm(u), 1e-9)])
    axes = jnp.concatenate([convex.face_normal, cross / jnp.maximum(size, 1e-12)[:, None]])
    on_mesh = convex.vert @ axes.T                                # (V, A)
    on_seg = cap_pts @ axes.T                                     # (2, A)
    # Overlap moving the segment along +axis (out past the mesh's far side) and along -axis.
    plus = on_mesh.max(0) - on_seg.min(0)
    minus = on_seg.max(0) - on_mesh.min(0)
    overlap = jnp.where(valid, jnp.minimum(plus, minus), jnp.inf)
    best = jnp.argmin(overlap)
    axis = jnp.where(plus[best] <= minus[best], 1.0, -1.0) * axes[best]
    return overlap[best], axis, best


def _inside_contact(convex, edges, offsets, cap_pts, radius, overlap, axis, best):
    """Contacts (2 dist, 2 pos, 2 normal; mesh frame, normal from capsule to mesh) of a
    capsule whose segment is inside the mesh, pushed out along `axis` by `overlap` + radius.
    offsets: (F,) each face plane's distance from the mesh's origin along its normal."""
    top = (convex.vert @ axis).max()      # the mesh's extent along the way out
    # Along a face normal: the part of the segment inside the mesh, each end its own contact
    # (a link lying in a face keeps two points, as MJX's face contacts do).
    a, b = cap_pts[0], cap_pts[1]
    da = convex.face_normal @ a - offsets                          # > 0: outside that face
    db = convex.face_normal @ b - offsets
    # Where the segment a + t (b - a) crosses each face plane; it is inside for t in [lo, hi].
    t = da / jnp.where(jnp.abs(da - db) > 1e-12, da - db, 1e-12)
    lo = jnp.max(jnp.where((da > 0) & (db <= 0), t, 0.0), initial=0.0)
    hi = jnp.min(jnp.where((db > 0) & (da <= 0), t, 1.0), initial=1.0)
    inside = a + jnp.stack([lo, hi])[:, None] * (b - a)           # (2, 3)
    face_depth = top - inside @ axis + radius                    # (2,)
    # Across an edge: the segment's points are level along the axis; the contact is where the
    # edge that gives the axis comes nearest the segment.
    faces = convex.face_normal.shape[0]
    is_face = best < faces
    edge = edges[jnp.maximum(best - faces, 0)]
    _, on_seg = math.closest_segment_to_segment_points(edge[0], edge[1], a, b)
    deepest = jnp.where(is_face, inside, jnp.stack([on_seg, on_seg]))
    depth = jnp.where(is_face, face_depth, jnp.array([overlap + radius, -1.0]))
    # Midway between the capsule's surface and the mesh's, as MuJoCo places contacts.
    pos = deepest - axis * radius + axis * (depth[:, None] / 2)
    return -depth, pos, -jnp.stack([axis, axis])


def _in_face(foot, convex, offsets):
    """(2, F) whether each foot point (2, F, 3), the segment's ends dropped onto each face's
    plane, lies in that face: within every face plane's half-space (a convex mesh's face is
    its plane's part within all the others; padding repeats a face, which changes nothing).
    Reads the face normals and offsets only, not the faces' corners."""
    beyond = jnp.einsum("efd,gd->efg", foot, convex.face_normal) - offsets   # (2, F, F)
    return (beyond <= 1e-6).all(-1)


def _outside_contacts(convex, edges, offsets, cap_pts, radius):
    """Contacts (2 dist, 2 pos, 2 normal from capsule to mesh; mesh frame) of a capsule whose
    segment is outside the mesh: the nearest pair of points of the segment and the mesh,
    and a second pair elsewhere on the mesh where one is within the radius too (a link lying
    along a face keeps two points). Of two disjoint convex sets' nearest points one is an end
    of the segment on a face, or the two lie on the segment and on an edge of the mesh."""
    a, b = cap_pts[0], cap_pts[1]
    on_mesh, on_seg = jax.vmap(math.closest_segment_to_segment_points,
                               in_axes=(0, 0, None, None))(edges[:, 0], edges[:, 1], a, b)
    ends = jnp.stack([a, b])                                      # (2, 3)
    height = ends @ convex.face_normal.T - offsets                # (2, F)
    foot = ends[:, None] - height[..., None] * convex.face_normal  # (2, F, 3)
    on_face = (height > 0) & _in_face(foot, convex, offsets)
    mesh_pts = jnp.concatenate([on_mesh, foot.reshape(-1, 3)])
    seg_pts = jnp.concatenate([on_seg, jnp.repeat(ends, height.shape[1], axis=0)])
    gap = jnp.concatenate([jnp.linalg.norm(on_mesh - on_seg, axis=-1),
                           jnp.where(on_face, height, jnp.inf).reshape(-1)])
    # From the capsule to the mesh: a face's inward normal, else along the gap.
    face_dir = -jnp.broadcast_to(convex.face_normal, height.shape + (3,)).reshape(-1, 3)
    edge_dir = (on_mesh - on_seg) / jnp.maximum(gap[:edges.shape[0], None], 1e-12)
    direction = jnp.concatenate([edge_dir, face_dir])
    first = jnp.argmin(gap)
    apart = jnp.linalg.norm(mesh_pts - mesh_pts[first], axis=-1) > 0.1 * radius
    second = jnp.argmin(jnp.where(apart, gap, jnp.inf))
    pick = jnp.stack([first, second])
    gap = gap[pick]
    normal = direction[pick]
    # Midway between the capsule's surface and the mesh's, as MuJoCo places contacts.
    pos = (seg_pts[pick] + normal * radius + mesh_pts[pick]) / 2
    dist = jnp.where(jnp.isfinite(gap), gap - radius, 1.0)
    return dist, pos, normal


def _capsule_convex(cap, convex):
    """Contacts of a capsule and a convex mesh: (2,) dist, (2, 3) pos, (2, 3) normals from the
    capsule to the mesh, world frame."""
    centre = convex.mat.T @ (cap.pos - convex.pos)                  # the mesh's frame
    seg = (convex.mat.T @ cap.mat[:, 2]) * cap.size[1]
    cap_pts = jnp.stack([centre - seg, centre + seg])
    radius = cap.size[0]
    # What both cases read of the mesh, once: its edges' end points and its face planes, each
    # plane's offset the mesh's extent along its normal (a convex mesh's faces support it).
    # Neither reads the faces' corners: where each simulation has its own mesh data
    # (shaper.sim.mjx), those are the largest of it to read at every step.
    edges = jnp.take(convex.vert, convex.edge, axis=0)             # (E, 2, 3)
    offsets = (convex.vert @ convex.face_normal.T).max(0)          # (F,)
    overlap, axis, best = _segment_sat(cap_pts, convex, edges)
    in_dist, in_pos, in_normal = _inside_contact(convex, edges, offsets, cap_pts, radius,
                                                 overlap, axis, best)
    out_dist, out_pos, out_normal = _outside_contacts(convex, edges, offsets, cap_pts, radius)
    inside = overlap > 0
    dist = jnp.where(inside, in_dist, out_dist)
    pos = jnp.where(inside, in_pos, out_pos)
    normal = jnp.where(inside, in_normal, out_normal)
    return dist, convex.pos + pos @ convex.mat.T, normal @ convex.mat.T


@collision_convex.collider(ncon=2)
def capsule_convex(cap, convex):
    """The contacts of a capsule and a convex mesh, for MJX's collision driver."""
    dist, pos, n = _capsule_convex(cap, convex)
    return dist, pos, jax.vmap(math.make_frame)(n)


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
