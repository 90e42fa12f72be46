"""The mended capsule-mesh contact (shaper.sim.collision) against C MuJoCo's, capsule by capsule.

Random placements of each shape near a random point of a random capsule it can touch (the
arm's links, the goal box's sides), the arm in a random pose: C MuJoCo's contacts of every such
capsule with the polygon (mj_forward) against the mend's on the same geom poses. The mend
must find every contact C MuJoCo finds, at C MuJoCo's depth, with its normal. MJX's own function misses some and points others along y (README, "Physics you can
trust")."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco.mjx._src.collision_types import ConvexInfo, GeomInfo

from shaper import scene as scene_lib
from shaper.sim import collision
from shaper.sim import mjx as sim_mjx

SCENE = scene_lib.load()
PLACEMENTS = 150          # per shape
# The capsules the polygon collides with: the links (radius 0.05 m) and the goal box's sides.
CAPSULES = ("link1", "link2", "link3", "goal_top", "goal_bottom", "goal_back")
# C MuJoCo's contacts this deep or deeper must be found; the mend's this deep must be C's too.
CLEAR = 2e-3


def placements(model, ids, capsules, rng, n):
    """(n, nq) qpos: the arm in a random pose, the polygon within 0.25 m (x and z) of a random
    point of a random capsule, at a random angle."""
    data = mujoco.MjData(model)
    origin = SCENE.geometry.polygon_origin
    out = []
    for _ in range(n):
        data.qpos[:] = model.qpos0
        data.qpos[ids.arm_qpos] = rng.uniform(-np.pi, np.pi, 3)
        mujoco.mj_kinematics(model, data)
        g = capsules[rng.integers(len(capsules))]
        axis = data.geom_xmat[g].reshape(3, 3)[:, 2] * model.geom_size[g, 1]
        point = data.geom_xpos[g] + rng.uniform(-1, 1) * axis
        xz = point[[0, 2]] + rng.uniform(-0.25, 0.25, 2)
        data.qpos[ids.polygon_qpos] = (*(xz - origin), rng.uniform(-np.pi, np.pi))
        out.append(data.qpos.copy())
    return np.array(out)


def c_contacts(model, qpos, capsules, polygon):
    """Per placement and capsule: C MuJoCo's deepest contact (dist, normal from capsule to
    polygon), dist +inf where there is none; and every capsule's geom pose."""
    data = mujoco.MjData(model)
    n, k = len(qpos), len(capsules)
    dist = np.full((n, k), np.inf)
    normal = np.zeros((n, k, 3))
    pose = np.zeros((n, k + 1, 12))     # capsules then the polygon: xpos (3) and xmat (9)
    for i, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        for c in data.contact[:data.ncon]:
            pair = {int(c.geom1), int(c.geom2)}
            for k, g in enumerate(capsules):
                if pair == {g, polygon} and c.dist < dist[i, k]:
                    sign = 1.0 if c.geom1 == g else -1.0   # frame[:3]: geom1 to geom2
                    dist[i, k], normal[i, k] = c.dist, sign * np.array(c.frame[:3])
        for k, g in enumerate((*capsules, polygon)):
            pose[i, k] = np.concatenate([data.geom_xpos[g], data.geom_xmat[g]])
    return dist, normal, pose


@pytest.fixture(scope="module")
def compared():
    """{shape: (C's dist, C's normal, the mend's dist, the mend's normal)}, each (n, capsules)."""
    rng = np.random.default_rng(0)
    ids = SCENE.ids
    capsules = [SCENE.model.geom(name).id for name in CAPSULES]
    size = jnp.asarray(SCENE.model.geom_size[capsules])
    convex = sim_mjx.shape_convex(SCENE)

    @jax.jit
    def mend(shape, pose):
        """The mend's deepest contact of each capsule with the polygon: (K,) dist, (K, 3) normal."""
        mesh = jax.tree.map(lambda x: x[shape], convex)
        info = ConvexInfo(pos=pose[-1, :3], mat=pose[-1, 3:].reshape(3, 3), size=jnp.zeros(3),
                          vert=mesh.vert, face=mesh.face, face_normal=mesh.face_normal,
                          edge=mesh.edge, edge_face_normal=mesh.edge_face_normal)

        def one(p, size):
            cap = GeomInfo(pos=p[:3], mat=p[3:].reshape(3, 3), size=size)
            dist, _, n = collision.capsule_contacts(cap, info)
            k = jnp.argmin(dist)
            return dist[k], n[k]
        return jax.vmap(one)(pose[:-1], size)

    out = {}
    for s, (name, model) in enumerate(zip(SCENE.shapes, SCENE.shape_models)):
        qpos = placements(model, ids, capsules, rng, PLACEMENTS)
        c_dist, c_normal, pose = c_contacts(model, qpos, capsules, ids.polygon_geom)
        m_dist, m_normal = jax.vmap(mend, in_axes=(None, 0))(s, jnp.asarray(pose))
        out[name] = (c_dist, c_normal, np.asarray(m_dist), np.asarray(m_normal))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("shape", scene_lib.SHAPES)
def test_finds_what_c_mujoco_finds(compared, shape):
    c_dist, _, m_dist, _ = compared[shape]
    assert (c_dist < 0).sum() >= 20, "too few contacts to compare"
    missed = (c_dist < -CLEAR) & ~(m_dist < 0)
    extra = (m_dist < -CLEAR) & ~(c_dist < 0)
    assert not missed.any(), f"{missed.sum()} of C MuJoCo's contacts missed"
    assert not extra.any(), f"{extra.sum()} contacts C MuJoCo does not have"


@pytest.mark.parametrize("shape", scene_lib.SHAPES)
def test_depth_and_normal_as_c_mujoco(compared, shape):
    c_dist, c_normal, m_dist, m_normal = compared[shape]
    both = (c_dist < 0) & (m_dist < 0)
    # A polygon cut deeper than its half-depth (0.1 m) ties with the end caps, and C MuJoCo
    # then pushes along y, which the planar joints cannot follow; the mend stays in the plane
    # at any depth. Elsewhere its depth and normal must be C's.
    planar = both & (np.abs(c_normal[..., 1]) < 0.5)
    assert planar.sum() >= 10
    err = np.abs(c_dist - m_dist)[planar]
    assert np.median(err) < 1e-3 and np.quantile(err, 0.9) < 5e-3, (np.median(err), err.max())
    cos = np.einsum("...d,...d", c_normal, m_normal)[planar]
    assert np.quantile(cos, 0.1) > np.cos(np.radians(10)), np.degrees(np.arccos(np.clip(cos, -1, 1)))
    # Where C goes along y, the mend's normals stay in the plane (next test).


@pytest.mark.parametrize("shape", scene_lib.SHAPES)
def test_normals_stay_in_the_plane(compared, shape):
    _, _, m_dist, m_normal = compared[shape]
    assert (np.abs(m_normal[..., 1])[m_dist < 0] < 1e-6).all()


def _square_prism(angle, centre):
    """ConvexInfo of a 0.2 m square prism along y, turned `angle` about y, at `centre`: the
    fields the mend reads (corners and face normals; faces and edges are not read)."""
    corners = np.array([(x, y, z) for x in (-0.1, 0.1) for y in (-0.1, 0.1) for z in (-0.1, 0.1)])
    normals = np.array([(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)], float)
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return ConvexInfo(pos=f32(centre), mat=f32(rot), size=f32(np.zeros(3)), vert=f32(corners),
                      face=f32(np.zeros((6, 4, 3))), face_normal=f32(normals),
                      edge=jnp.zeros((12, 2), int), edge_face_normal=f32(np.zeros((12, 2, 3))))


@pytest.mark.slow
@pytest.mark.parametrize("depth", [0.03, 0.08, 0.14])
def test_a_corner_through_a_link_is_pushed_back_where_it_is(depth):
    """A square's corner driven `depth` down through a link (a capsule along x, z = 0,
    x from 0 to 1) at x = 0.3: one contact, at the corner, pushing the square up by the depth
    plus the radius, and none at another corner."""
    corner_x = 0.3
    square = _square_prism(np.radians(45), (corner_x, 0.0, 0.1 * np.sqrt(2) - depth))
    link = GeomInfo(pos=jnp.array([0.5, 0.0, 0.0]), size=jnp.array([0.05, 0.5, 0.0]),
                    mat=jnp.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]))
    dist, pos, normal = map(np.asarray, collision.capsule_contacts(link, square))
    active = dist < 0
    assert active.sum() == 1
    k = int(np.argmax(active))
    assert dist[k] == pytest.approx(-(depth + 0.05), abs=1e-5)
    np.testing.assert_allclose(normal[k], [0, 0, 1], atol=1e-5)   # from the link to the square
    assert pos[k][0] == pytest.approx(corner_x, abs=1e-5)
    assert pos[k][1] == 0


def test_check_planar_names_what_is_not_planar():
    collision.check_planar(SCENE.model)
    spec = mujoco.MjSpec.from_string("""<mujoco><worldbody>
        <body><joint name="tilt" type="hinge" axis="1 0 0"/>
          <geom type="capsule" fromto="0 0 0 1 0 0" size="0.05"/></body>
        </worldbody></mujoco>""")
    with pytest.raises(ValueError, match="'tilt'"):
        collision.check_planar(spec.compile())
    # A hinge written about y in a body turned about x turns about the world's z.
    spec = mujoco.MjSpec.from_string("""<mujoco><worldbody>
        <body euler="90 0 0"><joint name="turned" type="hinge" axis="0 1 0"/>
          <geom type="sphere" size="0.05"/></body>
        </worldbody></mujoco>""")
    with pytest.raises(ValueError, match="'turned'"):
        collision.check_planar(spec.compile())
    spec = mujoco.MjSpec.from_string("""<mujoco><worldbody>
        <geom name="off" type="capsule" fromto="0 0.2 0 1 0.2 0" size="0.05"/>
        </worldbody></mujoco>""")
    with pytest.raises(ValueError, match="'off'"):
        collision.check_planar(spec.compile())


@pytest.mark.slow
def test_backend_steps_use_the_mend(monkeypatch):
    """shaper.sim.mjx traces its steps with the mend, and leaves MJX's table as it was."""
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver
    from mujoco.mjx._src.types import GeomType
    key = (GeomType.CAPSULE, GeomType.MESH)
    own = collision_driver._COLLISION_FUNC[key]
    seen = []
    real = collision.capsule_convex

    def spy(*args):
        seen.append(True)
        return real(*args)
    spy.ncon = real.ncon
    monkeypatch.setattr(collision, "capsule_convex", spy)
    model = SCENE.shape_models[0]
    jax.make_jaxpr(sim_mjx.step)(mjx.put_model(model), mjx.put_data(model, mujoco.MjData(model)))
    assert seen, "the mend was not traced"
    assert collision_driver._COLLISION_FUNC[key] is own
