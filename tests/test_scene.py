"""The MJCF scene: loads everywhere with no edits, and is what the docs say it is."""

import copy
import os
import tempfile

import mujoco
import numpy as np
import pytest

from shaper import scene


def test_loads_from_path_without_warnings():
    model = mujoco.MjModel.from_xml_path(str(scene.MODEL_PATH))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("launch").id)
    for _ in range(240):
        mujoco.mj_step(model, data)
    assert all(w.number == 0 for w in data.warning)
    assert model.nu == 3 and model.nq == 6


def test_loads_in_mjx():
    from mujoco import mjx
    mx = mjx.put_model(scene.load().model)
    assert mx.nu == 3


def test_save_last_xml_round_trip():
    model = mujoco.MjModel.from_xml_path(str(scene.MODEL_PATH))
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "saved.xml")
        mujoco.mj_saveLastXML(path, model)
        again = mujoco.MjModel.from_xml_path(path)
    assert again.ngeom == model.ngeom and again.nsensor == model.nsensor
    np.testing.assert_allclose(again.geom_pos, model.geom_pos, atol=1e-6)
    for name in ("arrow", "triangle", "square", "pentagon", "quad"):
        assert again.mesh(name).vertnum == model.mesh(name).vertnum


def test_names_and_layout():
    s = scene.load()
    m = s.model
    g = s.geometry
    assert (g.wall_left, g.wall_right, g.wall_ceiling, g.wall_floor) == (-7.0, 7.0, 3.75, -3.75)
    np.testing.assert_allclose(g.link_lengths, [1.75, 1.25, 0.5])
    np.testing.assert_allclose(g.goal_centre, [4.5, 2.5])
    # The walls collide as planes whose normals point into the arena (half-spaces: nothing
    # passes them at any speed); the drawn boxes lie outside them and collide with nothing.
    centre = np.zeros(3)
    for wall in ("left_wall", "right_wall", "ceiling", "floor"):
        geom = m.geom(wall)
        assert geom.type[0] == mujoco.mjtGeom.mjGEOM_PLANE
        normal = np.zeros(9)
        mujoco.mju_quat2Mat(normal, geom.quat)
        assert np.dot(normal.reshape(3, 3)[:, 2], centre - geom.pos) > 3.0, wall
        visual = m.geom(f"{wall}_visual")
        assert visual.contype[0] == 0 and visual.conaffinity[0] == 0
    for side in ("goal_top", "goal_bottom", "goal_back"):
        assert m.geom(side).type[0] == mujoco.mjtGeom.mjGEOM_CAPSULE
    # The goal region's edges are the sides' inner faces.
    region, radius = m.site("goal_region").size, m.geom("goal_top").size[0]
    np.testing.assert_allclose(m.geom("goal_top").pos[2] - radius, region[2], atol=1e-9)
    np.testing.assert_allclose(m.geom("goal_back").pos[0] - radius, region[0], atol=1e-9)


def test_shape_models_differ_only_in_the_polygon_rows():
    """Each shape's model differs from the first only in the polygon's rows of the shape
    fields (and the unused bounding volume), so a simulation that copies those rows at a
    relaunch is that shape's model; and set_shape makes the first model into each other."""
    s = scene.load()
    rows = {field: row for field, (row, _) in s.shape_rows.items()}
    base = s.model
    for shaped in s.shape_models[1:]:
        for name in dir(base):
            a = getattr(base, name, None)
            if name.startswith("_") or not isinstance(a, np.ndarray) or name == "bvh_aabb":
                continue
            b = getattr(shaped, name)
            differ = (np.flatnonzero(np.any((a != b).reshape(len(a), -1), axis=1))
                      if a.ndim and a.size else [])
            if name in rows:
                assert set(differ) <= {rows[name]}, name
            else:
                assert len(differ) == 0, name
        copied = copy.copy(base)
        s.set_shape(copied, s.shape_models.index(shaped))
        for name in rows:
            np.testing.assert_array_equal(getattr(copied, name), getattr(shaped, name))
    assert len({int(m.geom_dataid[s.ids.polygon_geom]) for m in s.shape_models}) == len(scene.SHAPES)


def test_links_collide_only_with_the_polygon():
    m = scene.load().model
    polygon = {m.geom("polygon").id}
    for i in range(m.ngeom):
        for j in range(i + 1, m.ngeom):
            if m.geom_bodyid[i] == m.geom_bodyid[j]:
                continue
            can = (m.geom_contype[i] & m.geom_conaffinity[j]) or (m.geom_contype[j] & m.geom_conaffinity[i])
            if can:
                assert i in polygon or j in polygon, (m.geom(i).name, m.geom(j).name)


@pytest.mark.slow
@pytest.mark.parametrize("shape", scene.SHAPES)
def test_touch_sensors_see_the_shape_in_play(shape):
    """One contact sensor per object, matching any geom, reads exactly the contacts between
    that object and the polygon with each shape in play: every step of flights into the arm and
    the walls."""
    s = scene.load()
    m, ids = copy.copy(s.model), s.ids
    s.set_shape(m, scene.SHAPES.index(shape))
    d = mujoco.MjData(m)
    shape_id = ids.polygon_geom
    objects = {m.geom(o).id: k for k, o in enumerate(scene.OBJECTS)}
    seen = np.zeros(len(scene.OBJECTS), bool)
    rng = np.random.default_rng(0)
    for _ in range(12):
        mujoco.mj_resetData(m, d)
        d.qpos[ids.polygon_qpos] = [rng.uniform(-5, 5), rng.uniform(-2.5, 2.5), rng.uniform(0, 6)]
        d.qvel[ids.polygon_dof] = [rng.uniform(-12, 12), rng.uniform(-8, 8), 0.0]
        for _ in range(240):
            d.ctrl[:] = rng.uniform(-3, 3, 3)
            mujoco.mj_step(m, d)
            from_contacts = np.zeros(len(scene.OBJECTS), bool)
            for c in d.contact[:d.ncon]:
                assert shape_id in c.geom, (m.geom(c.geom[0]).name, m.geom(c.geom[1]).name)
                for g in c.geom:
                    if g in objects:
                        from_contacts[objects[g]] = True
            np.testing.assert_array_equal(d.sensordata[ids.touch_sensors] > 0, from_contacts)
            seen |= from_contacts
    assert seen.sum() >= 3, dict(zip(scene.OBJECTS, seen))


def test_physics_options():
    assert scene.load(scene.Physics(gravity=10.0)).model.opt.gravity[2] == -10.0
    fine = scene.load(scene.Physics().finer(4))
    assert np.isclose(fine.model.opt.timestep * fine.physics.substeps, scene.CONTROL_DT)
    one = scene.load(shapes=("square",))
    assert one.model.nsensor == len(scene.OBJECTS) and one.shapes == ("square",)
    assert one.model.geom_dataid[one.ids.polygon_geom] == one.model.mesh("square").id
    assert np.all(scene.load(scene.Physics(max_joint_rate=1.2)).model.actuator_ctrlrange == [-1.2, 1.2])
    tuned = scene.load(scene.Physics(solver_iterations=8, ls_iterations=6, joint_gain=0.25)).model
    assert (tuned.opt.iterations, tuned.opt.ls_iterations) == (8, 6)
    np.testing.assert_allclose(tuned.actuator_gainprm[:, 0], 0.5 * scene.load().model.actuator_gainprm[:, 0])


def _model_arrays(model) -> dict:
    """Every numeric array of a compiled model and every field of its options."""
    out = {f"opt.{name}": np.asarray(getattr(model.opt, name)) for name in dir(model.opt)
           if not name.startswith("_") and isinstance(getattr(model.opt, name), (int, float, np.ndarray))}
    for name in dir(model):
        value = getattr(model, name, None) if not name.startswith("_") else None
        if isinstance(value, np.ndarray) and value.dtype != object:
            out[name] = value
    return out


def test_the_model_file_alone_is_the_default_physics():
    # Loaded as it is in plain MuJoCo (any MuJoCo tool), models/shaper.xml is Physics(): its
    # options (timestep 1/360 s, Newton 6/6, gravity), its servos' gains and control range, and
    # everything else, bit for bit the scene that scene.py compiles for a default run.
    plain = mujoco.MjModel.from_xml_path(str(scene.MODEL_PATH))
    physics = scene.Physics()
    assert plain.opt.timestep == physics.timestep
    assert (plain.opt.iterations, plain.opt.ls_iterations) == (physics.solver_iterations,
                                                               physics.ls_iterations)
    assert plain.opt.gravity[2] == -physics.gravity
    np.testing.assert_array_equal(plain.actuator_ctrlrange, np.tile([-physics.max_joint_rate,
                                                                     physics.max_joint_rate], (3, 1)))
    ours = scene.load_model(physics, scene.SHAPES[0])   # the shape the XML has on the polygon
    mine, theirs = _model_arrays(ours), _model_arrays(plain)
    assert sorted(mine) == sorted(theirs)
    for name in mine:
        np.testing.assert_array_equal(mine[name], theirs[name], err_msg=name)


def test_joint_gain_is_a_share_of_the_full_servo_gains():
    # The XML's kv are half the full gains (scene.XML_JOINT_GAIN): joint_gain 1.0 (every run
    # before 2026-12-21, scene.PHYSICS_BEFORE) is still the full gains, bit for bit.
    full = scene.load_model(scene.Physics(**scene.PHYSICS_BEFORE))
    np.testing.assert_array_equal(full.actuator_gainprm[:, 0], [30000.0, 4000.0, 120.0])
    np.testing.assert_array_equal(full.actuator_biasprm[:, 2], [-30000.0, -4000.0, -120.0])
    assert full.opt.timestep == scene.CONTROL_DT / 2 and full.opt.iterations == 4


@pytest.mark.parametrize("bad", [dict(substeps=0), dict(max_joint_rate=0.0), dict(gravity=-1.0),
                                 dict(joint_gain=0.0), dict(solver_iterations=0),
                                 dict(ls_iterations=0)])
def test_bad_physics_named(bad):
    (name, value), = bad.items()
    with pytest.raises(ValueError, match=name):
        scene.Physics(**bad)


def test_unknown_shape_named():
    with pytest.raises(ValueError, match="circle"):
        scene.load(shapes=("circle",))
