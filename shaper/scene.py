"""The scene: load models/shaper.xml once, apply physics settings, look up everything by name.

Nothing downstream uses a raw index into qpos, sensordata or geom arrays: it uses `SceneIds`.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib

import mujoco
import numpy as np

from shaper.usage import Range, UsageError, check_settings, setting

MODEL_PATH = pathlib.Path(__file__).resolve().parent.parent / "models" / "shaper.xml"

CONTROL_HZ = 120
CONTROL_DT = 1.0 / CONTROL_HZ

SHAPES = ("arrow", "triangle", "square", "pentagon", "quad")   # the polygon's meshes
# What a polygon can touch, in the order of the contact sensors (touch_<object>).
OBJECTS = ("left_wall", "right_wall", "ceiling", "floor", "cannon", "link1", "link2", "link3",
           "goal_top", "goal_bottom", "goal_back")
LINKS = ("link1", "link2", "link3")
ARM_JOINTS = ("shoulder", "elbow", "wrist")
POLYGON_JOINTS = ("polygon_x", "polygon_z", "polygon_angle")
# What differs between the scene compiled with each shape's mesh on the polygon geom (the
# compiler re-centres a mesh on its centroid and principal axes, so the geom's pose moves with
# it); every simulation copies these rows of its launch's shape. tests/test_scene.py checks
# that nothing else differs.
SHAPE_GEOM_FIELDS = ("geom_dataid", "geom_pos", "geom_quat", "geom_size", "geom_rbound",
                     "geom_aabb", "geom_sameframe")
SHAPE_DOF_FIELDS = ("dof_length",)      # of the polygon's hinge
# The polygon body's bounding volume (bvh_aabb) differs too: unused, as the midphase is off.

# The fastest joint rate accepted (rad/s). Random policies on 5 s episodes first blew up (NaN)
# between 500 and 1,000 rad/s; 20 keeps a margin of 25 (measured in the commit that set it,
# with the servos of before 2026-12-16: kv 40,000 on every joint; not measured again since).
MAX_JOINT_RATE = 20.0


def _check_shapes(shapes) -> tuple:
    shapes = tuple(shapes)
    unknown = [s for s in shapes if s not in SHAPES]
    if unknown or not shapes:
        raise ValueError(f"shapes={shapes!r}: choose one or more of {SHAPES}")
    return shapes


# The original program's arrow, turned by its drag (Physics.drag): its moment of inertia about
# its body's origin per unit of mass, 118 px^2 (pymunk's moment_for_poly of the vertices
# (-30, 0), (0, 3), (10, 0), (0, -3)), in m^2. The scene's polygon has 0.0005 / 0.12 = 0.0042.
ORIGINAL_ARROW_MOMENT = 0.0118


@dataclasses.dataclass(frozen=True)
class Physics:
    """Physics and scene settings. `substeps` physics steps make one 1/120 s control step.
    Each is declared once (usage.setting): its default, range and help."""

    # 3 physics steps per control step, Newton 6/6 and the velocity servos at half their full
    # gains, all as models/shaper.xml says (since 2026-12-21; PHYSICS_BEFORE for what ran
    # before): the physics under which no contact with one link gains energy on C MuJoCo or on
    # MJX (of 512 random networks' pinches between links, one on C MuJoCo), nothing escapes,
    # and every outcome share stays within 1.6 points of a 4x finer step (docs/scene.md, "Physics you
    # can trust").
    substeps: int = setting(3, Range(1, 100, integer=True),
                            "physics steps per 1/120 s control step")
    # Finite, but no upper bound: tests/test_native.py blows the physics up on purpose at 1e12.
    # The original's 500 px/s^2.
    gravity: float = setting(5.0, Range(0, unit="m/s^2", note="its magnitude"),
                             "downwards, m/s^2 (the original 5, the paper 10)")
    max_joint_rate: float = setting(
        4.0, Range(0, MAX_JOINT_RATE, open_low=True, unit="rad/s",
                   note="faster arms break the physics"),
        "rad/s, the velocity actuators' control range")
    joint_gain: float = setting(0.5, Range(0, 100, open_low=True, note="1: the servos' full gains"),
                                "the velocity servos' kv as a share of their full gains "
                                "(XML_JOINT_GAIN)")
    solver_iterations: int = setting(6, Range(1, 1000, integer=True), "Newton iterations")
    ls_iterations: int = setting(6, Range(1, 1000, integer=True),
                                 "the Newton solver's line-search iterations")
    # The original program's drag on a flying polygon, once per control step (its frame, 1/120
    # s): an impulse of (1 - |d|) x speed^2 x drag x mass against the flight, at the point
    # `drag_tail` behind the centre along the polygon's heading (its local +x: the arrow's
    # nose), d the cosine between flight and heading; then the spin is scaled by `spin_kept`.
    # The rules compute it (events.drag_kick) and every backend adds it to the polygon's
    # velocity. The original's 0.0002 per px is 0.02 per m; 0: no drag (the default).
    drag: float = setting(0.0, Range(0, 100, unit="per m", note="0: none"),
                          "the original's drag on a flying polygon, per m (original 0.02)")
    drag_tail: float = setting(0.5, Range(0, 10, unit="m"),
                               "m behind the polygon's centre where the drag pushes (the "
                               "original's 50 px)")
    drag_moment: float = setting(ORIGINAL_ARROW_MOMENT, Range(0, 100, open_low=True, unit="m^2"),
                                 "m^2 per kg: what the drag's tail impulse turns")
    spin_kept: float = setting(1.0, Range(0, 1, open_low=True, note="1: no spin damping"),
                               "share of the polygon's spin kept each control step "
                               "(original 0.5)")
    shapes: tuple = setting(SHAPES, help="the polygon shapes launches draw from, e.g. "
                                         "arrow/square")

    def __post_init__(self):
        check_settings(self)
        object.__setattr__(self, "shapes", _check_shapes(self.shapes))

    @property
    def timestep(self) -> float:
        return CONTROL_DT / self.substeps

    def finer(self, factor: int = 4) -> "Physics":
        """The same settings with a `factor` times finer physics step."""
        return dataclasses.replace(self, substeps=self.substeps * factor)


# models/shaper.xml's options and servo gains are Physics()'s, so the file alone, in any MuJoCo
# tool, is the project's physics (tests/test_scene.py); load_spec overrides what a run sets.
# Its kv are written at this share of the servos' full gains (kv 30,000 / 4,000 / 120, the
# XML's own until 2026-12-21): Physics.joint_gain is a share of the full gains, so config.json
# files mean what they meant (1.0 before then), and scaling by a power of two keeps every
# gain's bits (joint_gain g gives kv x g exactly as before).
XML_JOINT_GAIN = 0.5

# The physics before 2026-12-21: 2 substeps, Newton 4/4, the servos at the XML's gains. Arm
# contacts there gained energy now and then (docs/scene.md). A config.json that lacks one of these
# settings ran with it (settings.RunConfig.from_json fills them in).
PHYSICS_BEFORE = {"substeps": 2, "solver_iterations": 4, "ls_iterations": 4, "joint_gain": 1.0}


@dataclasses.dataclass(frozen=True)
class SceneIds:
    """Indices of named model elements, looked up once."""

    polygon_body: int
    polygon_qpos: np.ndarray      # (3,) qpos addresses of polygon_x, polygon_z, polygon_angle
    polygon_dof: np.ndarray       # (3,) dof addresses of the same
    arm_qpos: np.ndarray          # (3,)
    arm_dof: np.ndarray           # (3,)
    link_start_sites: np.ndarray  # (3,) site ids of link{i}_start
    link_end_sites: np.ndarray    # (3,) site ids of link{i}_end
    polygon_geom: int             # the one geom of the polygon, whose mesh is the shape in play
    shape_meshes: np.ndarray      # (S,) mesh ids of the scene's shapes, in their order
    touch_sensors: np.ndarray     # (O,) sensordata addresses, one per object
    cannon_mocap: int
    goal_mocap: int


@dataclasses.dataclass(frozen=True)
class Geometry:
    """Numbers of the arena read from the model (metres, world x and z)."""

    polygon_origin: np.ndarray    # (2,) the polygon body's XML position: slide joints measure from it
    wall_left: float              # inner faces
    wall_right: float
    wall_ceiling: float
    wall_floor: float
    muzzle_offset: float          # muzzle distance from the cannon's centre
    cannon_radius: float
    goal_centre: np.ndarray       # (2,) for a cannon on the left; mirrored in x otherwise
    goal_half: np.ndarray         # (2,) half sizes of the goal region
    shape_radius: np.ndarray      # (S,) bounding radius in the plane of each shape
    link_lengths: np.ndarray      # (3,)


@dataclasses.dataclass(frozen=True)
class Scene:
    """The scene compiled with its first shape in play (`model`) and with each shape in play
    (`shape_models[s]`: the same sizes, only the polygon geom's mesh and the rows of
    SHAPE_*_FIELDS differ)."""

    model: mujoco.MjModel
    physics: Physics
    shapes: tuple
    ids: SceneIds
    geometry: Geometry
    shape_models: tuple

    @functools.cached_property
    def shape_rows(self) -> dict:
        """{field: (row, (S, ...) values)}: the polygon's row of every SHAPE_*_FIELDS field and
        its values with each shape in play (what a simulation copies at a relaunch). Made once."""
        return {field: (row, np.stack([getattr(m, field)[row] for m in self.shape_models]))
                for field, row in _shape_field_rows(self.ids).items()}

    def set_shape(self, model: mujoco.MjModel, shape: int):
        """Put shape index `shape` in play in `model` (a copy of this scene's model), in place."""
        for field, (row, values) in self.shape_rows.items():
            getattr(model, field)[row] = values[int(shape)]


def _shape_field_rows(ids: "SceneIds") -> dict:
    """{field: the polygon's row in it} for the fields that differ with the shape in play."""
    return {**{f: ids.polygon_geom for f in SHAPE_GEOM_FIELDS},
            **{f: int(ids.polygon_dof[2]) for f in SHAPE_DOF_FIELDS}}


def _inner_face(model, name: str, axis: int) -> float:
    """Where a wall's plane (normal along `axis`, into the arena) crosses that axis."""
    return float(model.geom(name).pos[axis])


def load_spec(physics: Physics = Physics(), path: str | pathlib.Path = MODEL_PATH) -> mujoco.MjSpec:
    """The scene's MjSpec with `physics` applied (the polygon as written: the first shape)."""
    spec = mujoco.MjSpec.from_file(str(path))
    spec.option.timestep = physics.timestep
    spec.option.gravity = [0.0, 0.0, -physics.gravity]
    spec.option.iterations = physics.solver_iterations
    spec.option.ls_iterations = physics.ls_iterations
    scale = physics.joint_gain / XML_JOINT_GAIN
    for act in spec.actuators:
        act.ctrlrange = [-physics.max_joint_rate, physics.max_joint_rate]
        act.gainprm[0] *= scale
        act.biasprm[2] *= scale
    return spec


def load_model(physics: Physics = Physics(), shape: str = SHAPES[0],
               path: str | pathlib.Path = MODEL_PATH) -> mujoco.MjModel:
    """Compile the scene with `physics` applied and `shape`'s mesh on the polygon."""
    _check_shapes((shape,))
    spec = load_spec(physics, path)
    spec.geom("polygon").meshname = shape
    return spec.compile()


def load(physics: Physics = Physics(), shapes=None) -> Scene:
    """Load the scene and look up what the rules and backends need. `shapes`: the polygon
    shapes launches draw from (default: physics.shapes, all five unless set; fewer for speed
    studies); the scene's physics then names them. UsageError naming the model file if it is
    missing, does not parse or compile, or lacks an element the code names."""
    if not MODEL_PATH.is_file():
        raise UsageError(f"the model {str(MODEL_PATH)!r} does not exist: restore models/shaper.xml")
    if shapes is not None:    # checked by Physics, outside the model's errors below
        physics = dataclasses.replace(physics, shapes=shapes)
    try:
        return _load(physics)
    except UsageError:
        raise
    except (ValueError, KeyError, AttributeError, IndexError) as e:
        # MuJoCo's parse and compile errors (ValueError), a missing name (KeyError), a
        # missing geom or mesh in the spec (None.meshname): the file is not the scene's.
        why = " ".join(str(e).split())
        raise UsageError(f"the model {str(MODEL_PATH)!r} does not load as the scene: "
                         f"{type(e).__name__}: {why}") from None


def _load(physics: Physics) -> Scene:
    shapes = physics.shapes
    shape_models = tuple(load_model(physics, s, MODEL_PATH) for s in shapes)
    model = shape_models[0]

    def qadr(name):
        return int(model.joint(name).qposadr[0])

    def dadr(name):
        return int(model.joint(name).dofadr[0])

    touch = np.array([int(model.sensor(f"touch_{o}").adr[0]) for o in OBJECTS])
    ids = SceneIds(
        polygon_body=model.body("polygon").id,
        polygon_qpos=np.array([qadr(j) for j in POLYGON_JOINTS]),
        polygon_dof=np.array([dadr(j) for j in POLYGON_JOINTS]),
        arm_qpos=np.array([qadr(j) for j in ARM_JOINTS]),
        arm_dof=np.array([dadr(j) for j in ARM_JOINTS]),
        link_start_sites=np.array([model.site(f"{l}_start").id for l in LINKS]),
        link_end_sites=np.array([model.site(f"{l}_end").id for l in LINKS]),
        polygon_geom=model.geom("polygon").id,
        shape_meshes=np.array([model.mesh(s).id for s in shapes]),
        touch_sensors=touch,
        cannon_mocap=int(model.body("cannon").mocapid[0]),
        goal_mocap=int(model.body("goal_box").mocapid[0]),
    )
    goal_pos = model.body("goal_box").pos
    region = model.site("goal_region")
    radius = []
    for s, m in zip(shapes, shape_models):
        mesh, geom = m.mesh(s), m.geom("polygon")
        verts = m.mesh_vert[mesh.vertadr[0]: mesh.vertadr[0] + mesh.vertnum[0]]
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, geom.quat)
        in_body = verts @ rot.reshape(3, 3).T + geom.pos   # the mesh frame is the compiler's
        radius.append(float(np.max(np.hypot(in_body[:, 0], in_body[:, 2]))))
    geometry = Geometry(
        polygon_origin=model.body("polygon").pos[[0, 2]].copy(),
        wall_left=_inner_face(model, "left_wall", 0),
        wall_right=_inner_face(model, "right_wall", 0),
        wall_ceiling=_inner_face(model, "ceiling", 2),
        wall_floor=_inner_face(model, "floor", 2),
        muzzle_offset=float(model.site("muzzle").pos[0]),
        cannon_radius=float(model.geom("cannon").size[0]),
        goal_centre=(goal_pos[[0, 2]] + region.pos[[0, 2]]).copy(),
        goal_half=region.size[[0, 2]].copy(),
        shape_radius=np.array(radius),
        link_lengths=np.array([np.linalg.norm(model.site(f"{l}_end").pos) for l in LINKS]),
    )
    return Scene(model=model, physics=physics, shapes=shapes, ids=ids, geometry=geometry,
                 shape_models=shape_models)
