"""The scene: load models/shaper.xml once, apply physics settings, look up everything by name.

Nothing downstream uses a raw index into qpos, sensordata or geom arrays: it uses `SceneIds`.
"""

from __future__ import annotations

import dataclasses
import pathlib

import mujoco
import numpy as np

MODEL_PATH = pathlib.Path(__file__).resolve().parent.parent / "models" / "shaper.xml"

CONTROL_HZ = 120
CONTROL_DT = 1.0 / CONTROL_HZ

SHAPES = ("arrow", "triangle", "square", "pentagon", "quad")
# What a polygon can touch, in the order of the contact sensors (touch_<object>).
OBJECTS = ("left_wall", "right_wall", "ceiling", "floor", "cannon", "link1", "link2", "link3")
LINKS = ("link1", "link2", "link3")
ARM_JOINTS = ("shoulder", "elbow", "wrist")
POLYGON_JOINTS = ("polygon_x", "polygon_z", "polygon_angle")
PARKED_OFFSET = np.array([0.0, 0.0, -50.0])  # where shapes not in play sit, in the body frame
# The fastest joint rate accepted (rad/s). Random policies on 5 s episodes first blow up (NaN)
# between 500 and 1,000 rad/s; 20 keeps a margin of 25 (measured in the commit that set it).
MAX_JOINT_RATE = 20.0


@dataclasses.dataclass(frozen=True)
class Physics:
    """Physics settings. `substeps` physics steps make one 1/120 s control step."""

    substeps: int = 2
    gravity: float = 5.0          # m/s^2 downwards; the original's 500 px/s^2. The paper: 10.
    max_joint_rate: float = 4.0   # rad/s, the velocity actuators' control range
    joint_gain: float = 40000.0   # velocity actuators' kv: ~1 control step to track under load
    solver_iterations: int = 8
    ls_iterations: int = 8

    def __post_init__(self):
        if int(self.substeps) < 1:
            raise ValueError(f"substeps={self.substeps!r}: must be an integer >= 1")
        if not 0 < self.max_joint_rate <= MAX_JOINT_RATE:
            raise ValueError(f"max_joint_rate={self.max_joint_rate!r}: must be in (0, {MAX_JOINT_RATE:g}] "
                             "rad/s (faster arms break the physics)")
        if not self.gravity >= 0:
            raise ValueError(f"gravity={self.gravity!r}: give the magnitude, >= 0 m/s^2")

    @property
    def timestep(self) -> float:
        return CONTROL_DT / self.substeps

    def finer(self, factor: int = 4) -> "Physics":
        """The same settings with a `factor` times finer physics step."""
        return dataclasses.replace(self, substeps=self.substeps * factor)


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
    shape_geoms: np.ndarray       # (S,) geom ids of the shapes, in SHAPES order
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
    shape_home: np.ndarray        # (S, 3) geom_pos of each shape geom when it is in play
    link_lengths: np.ndarray      # (3,)

    def shape_offsets(self) -> np.ndarray:
        """geom_pos of every shape geom while shape s is in play, the others parked: (S, S, 3)."""
        in_play = np.eye(len(self.shape_home), dtype=bool)[..., None]
        return self.shape_home + np.where(in_play, 0.0, PARKED_OFFSET)


@dataclasses.dataclass(frozen=True)
class Scene:
    model: mujoco.MjModel
    physics: Physics
    shapes: tuple
    ids: SceneIds
    geometry: Geometry


def _inner_face(model, name: str, axis: int, sign: float) -> float:
    g = model.geom(name)
    return float(g.pos[axis] - sign * g.size[axis])


def load_model(physics: Physics = Physics(), shapes=SHAPES,
               path: str | pathlib.Path = MODEL_PATH) -> mujoco.MjModel:
    """Compile the scene with `physics` applied. `shapes` may drop shapes (for speed studies)."""
    unknown = [s for s in shapes if s not in SHAPES]
    if unknown or not shapes:
        raise ValueError(f"shapes={tuple(shapes)!r}: choose one or more of {SHAPES}")
    spec = mujoco.MjSpec.from_file(str(path))
    for name in SHAPES:
        if name not in shapes:
            spec.delete(spec.geom(name))
    spec.option.timestep = physics.timestep
    spec.option.gravity = [0.0, 0.0, -physics.gravity]
    spec.option.iterations = physics.solver_iterations
    spec.option.ls_iterations = physics.ls_iterations
    for act in spec.actuators:
        act.ctrlrange = [-physics.max_joint_rate, physics.max_joint_rate]
        act.gainprm[0] = physics.joint_gain
        act.biasprm[2] = -physics.joint_gain
    # The keyframe's qpos stays valid: only geoms are removed.
    return spec.compile()


def load(physics: Physics = Physics(), shapes=SHAPES) -> Scene:
    """Load the scene and look up what the rules and backends need."""
    shapes = tuple(shapes)
    model = load_model(physics, shapes)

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
        shape_geoms=np.array([model.geom(s).id for s in shapes]),
        touch_sensors=touch,
        cannon_mocap=int(model.body("cannon").mocapid[0]),
        goal_mocap=int(model.body("goal_box").mocapid[0]),
    )
    goal_pos = model.body("goal_box").pos
    region = model.site("goal_region")
    radius = []
    for s in shapes:
        mesh = model.mesh(s)
        verts = model.mesh_vert[mesh.vertadr[0]: mesh.vertadr[0] + mesh.vertnum[0]]
        radius.append(float(np.max(np.hypot(verts[:, 0], verts[:, 2]))))
    geometry = Geometry(
        polygon_origin=model.body("polygon").pos[[0, 2]].copy(),
        wall_left=_inner_face(model, "left_wall", 0, -1.0),
        wall_right=_inner_face(model, "right_wall", 0, 1.0),
        wall_ceiling=_inner_face(model, "ceiling", 2, 1.0),
        wall_floor=_inner_face(model, "floor", 2, -1.0),
        muzzle_offset=float(model.site("muzzle").pos[0]),
        cannon_radius=float(model.geom("cannon").size[0]),
        goal_centre=(goal_pos[[0, 2]] + region.pos[[0, 2]]).copy(),
        goal_half=region.size[[0, 2]].copy(),
        shape_radius=np.array(radius),
        shape_home=np.array([model.geom(s).pos - (PARKED_OFFSET if model.geom(s).pos[2] < PARKED_OFFSET[2] / 2
                                                  else 0.0) for s in shapes]),
        link_lengths=np.array([np.linalg.norm(model.site(f"{l}_end").pos) for l in LINKS]),
    )
    return Scene(model=model, physics=physics, shapes=shapes, ids=ids, geometry=geometry)
