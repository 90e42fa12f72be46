"""Batched episodes with mjx.step: jax.lax.scan over control steps, vmap over agents and episodes."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from mujoco import mjx

from shaper import launch, rules
from shaper import scene as scene_lib
from shaper.sim import collision
from shaper.sim import episode as episode_lib


def step(m, d):
    """mjx.step with the arm's contacts mended (shaper.sim.collision): every physics step of
    this backend, its environment and its benchmarks."""
    with collision.mended():
        return mjx.step(m, d)


def forward(m, d):
    """mjx.forward under the same contacts as `step`."""
    with collision.mended():
        return mjx.forward(m, d)


def _pad_convex(convex, size):
    """A ConvexMesh padded to `size` (vert, face, face vertices, edge counts) by repeating
    its last vertex, face, face vertex and edge. MJX's convex tests take the first of equal
    candidates (argmax), so a repeat never changes a contact."""
    nv, nf, nfv, ne = size
    rep = lambda x, n, axis=0: jnp.concatenate(
        [x, jnp.repeat(jnp.take(x, jnp.array([-1]), axis=axis), n - x.shape[axis], axis=axis)], axis)
    face = rep(convex.face, nfv, axis=1)
    return convex.replace(vert=rep(convex.vert, nv), face=rep(face, nf),
                          face_normal=rep(convex.face_normal, nf), edge=rep(convex.edge, ne),
                          edge_face_normal=rep(convex.edge_face_normal, ne))


def shape_convex(scene: scene_lib.Scene):
    """MJX's convex data of every shape's mesh, padded to one size and stacked: a ConvexMesh
    with a leading (S,) axis, for a simulation to pick its launch's shape from."""
    convex = []
    for m, mesh in zip(scene.shape_models, scene.ids.shape_meshes):
        convex.append(mjx.put_model(m)._impl.mesh_convex[int(mesh)])
    size = tuple(max(getattr(c, f).shape[a] for c in convex)
                 for f, a in (("vert", 0), ("face", 0), ("face", 1), ("edge", 0)))
    return jax.tree.map(lambda *x: jnp.stack(x), *[_pad_convex(c, size) for c in convex])


# The fields of mjx.Data that mjx.step reads as state (the rest it computes from them): what a
# revived simulation takes back from the model's. Not native.STATE_FIELDS, the row the CPU
# loops report to the rules (qpos, qvel, sensordata, time: sensordata is computed, and the
# actuators, controls, warm start and mocap are not reported).
_REVIVED_FIELDS = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "mocap_pos", "mocap_quat",
                   "time")


def population_mesh(devices=None) -> Mesh:
    """A 1-D mesh named 'population' over `devices` (default: every device of every process;
    after jax.distributed.initialize that spans all hosts)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.array(devices), ("population",))


class MjxBackend:
    """Runs episodes of a scene on whatever devices JAX uses (GPUs where there are).

    The agents' axis is sharded over `mesh` (default: all devices); episodes of an agent stay
    on its device. With one device the sharding is a no-op, and results do not depend on the
    number of devices."""

    name = "mjx"
    traceable = True

    def __init__(self, scene: scene_lib.Scene, config: rules.RulesConfig = rules.RulesConfig(),
                 mesh: Mesh | None = None):
        self.scene, self.config = scene, config
        for model in scene.shape_models:     # what the mended contacts need (ValueError if not)
            collision.check_planar(model)
        self.mesh = population_mesh() if mesh is None else mesh
        self.consts = rules.make_consts(scene)
        self.model = mjx.put_model(scene.model)
        self.ids = scene.ids
        self._data0 = mjx.make_data(scene.model)
        # Every simulation's polygon is one mesh geom whose data it picks by the shape in play:
        # the convex data of its mesh and its rows of the model's shape fields. Fields MJX keeps
        # as numpy are read at trace time (among them the dataid that picks a mesh's collision
        # data) and fields it lacks are unused: those stay as compiled, and the convex data
        # under the dataid is swapped instead.
        self._convex = shape_convex(scene)
        self._polygon_mesh = int(scene.model.geom_dataid[scene.ids.polygon_geom])
        self._shape_rows = {f: (row, jnp.asarray(v)) for f, (row, v) in scene.shape_rows.items()
                            if isinstance(getattr(self.model, f, None), jax.Array)}

    @property
    def placement(self):
        """Where a generation's states live: replicated over the mesh, as the call returns them."""
        return NamedSharding(self.mesh, PartitionSpec())

    # ------------------------------------------------------------------ one simulation
    # Public: shaper.env steps one simulation with shaped, apply_reset, start and
    # physics_step, as `_run` steps a batch of them with batch_physics; the benches time the
    # bare physics with batch_physics, shape_rows and with_shape_rows.
    def shape_rows(self, shape):
        """What the polygon geom's shape `shape` (traced) changes in the model: the convex
        data of its mesh and its rows of the shape fields (empty for a one-shape scene)."""
        if len(self.scene.shapes) == 1:
            return {}
        rows = {f: getattr(self.model, f).at[row].set(values[shape])
                for f, (row, values) in self._shape_rows.items()}
        return {"convex": jax.tree.map(lambda x: x[shape], self._convex), **rows}

    def with_shape_rows(self, rows):
        """The model with a shape's rows (shape_rows) in play."""
        if not rows:
            return self.model
        rows = dict(rows)
        convex = list(self.model._impl.mesh_convex)
        convex[self._polygon_mesh] = rows.pop("convex")
        return self.model.tree_replace({"_impl.mesh_convex": tuple(convex), **rows})

    def shaped(self, shape):
        """The model with shape index `shape` (traced) in play on the polygon geom."""
        return self.with_shape_rows(self.shape_rows(shape))

    def apply_reset(self, data, reset: rules.Reset, shape):
        """Write the rules' `reset` into `data`: the relaunched polygon, the cannon's aim, a
        revived simulation, the polygon's drag. Returns (data, shape in play)."""
        ids = self.ids
        # A revived simulation starts over from the model's state: the fields mjx.step reads
        # as state (it derives all else from them). Selecting only these instead of all of
        # Data changed no measured rate (BENCHMARKS.md), but keeps the select small.
        data = data.replace(**{f: jnp.where(reset.revive, getattr(self._data0, f), getattr(data, f))
                               for f in _REVIVED_FIELDS})
        pq = jnp.asarray(ids.polygon_qpos)
        pd = jnp.asarray(ids.polygon_dof)
        qpos = data.qpos.at[pq].set(jnp.where(reset.relaunch, reset.polygon_qpos, data.qpos[pq]))
        polygon_qvel = data.qvel[pd]
        # The polygon's drag: a velocity change the rules computed (never with a relaunch).
        polygon_qvel = jnp.where(reset.kick, polygon_qvel + reset.polygon_dqvel, polygon_qvel)
        qvel = data.qvel.at[pd].set(jnp.where(reset.relaunch, reset.polygon_qvel, polygon_qvel))
        quat = data.mocap_quat.at[ids.cannon_mocap].set(
            jnp.where(reset.relaunch, reset.cannon_quat, data.mocap_quat[ids.cannon_mocap]))
        shape = jnp.where(reset.relaunch, reset.shape, shape)
        return data.replace(qpos=qpos, qvel=qvel, mocap_quat=quat), shape

    def start(self, key):
        """Episode start, shared by every agent that meets it: ((episode, pool, reset, data,
        shape), placement). `data` holds the start's state (the fields mjx.step reads) but not
        what mjx.forward derives from it (kinematics, contacts, sensors): mjx.step derives
        those itself, and the first view reads only qpos and qvel (a launch masks the touch
        sensors). Tracing a forward here was about 40 % of the episodes' trace, the most of a
        warm start's wait (BENCHMARKS.md); `current` computes it for callers that show the
        state (shaper.env)."""
        episode, pool, reset, placement = launch.reset_episode(self.config, self.consts, key)
        data = self._data0
        ids = self.ids
        data = data.replace(
            mocap_pos=data.mocap_pos.at[ids.cannon_mocap].set(placement.cannon_pos)
                                    .at[ids.goal_mocap].set(placement.goal_pos),
            mocap_quat=data.mocap_quat.at[ids.goal_mocap].set(placement.goal_quat))
        data, shape = self.apply_reset(data, reset, reset.shape)
        return (episode, pool, reset, data, shape), placement

    def current(self, data, shape):
        """`data` with what mjx.forward derives from its state (kinematics, contacts, sensors)
        under shape index `shape`'s model: a state as MuJoCo's tools expect to show it."""
        return forward(self.shaped(shape), data)

    def physics_step(self, data, shape, ctrl):
        """One control step's physics of one simulation: `ctrl` (3,) held for the scene's
        substeps, with the polygon of shape index `shape` (the environment's step; `batch_physics`
        is the same for a (P, E) batch)."""
        m = self.shaped(shape)
        data = data.replace(ctrl=ctrl)
        return jax.lax.fori_loop(0, self.scene.physics.substeps, lambda _, d: step(m, d), data)

    def batch_physics(self, shape, data):
        """One control step's physics of every simulation (leading axes (P, E)): the scene's
        substeps of mjx.step, each simulation with its shape's model. The loop over substeps
        holds the vmaps (a loop inside them is batched again, at tracing time), and each
        simulation's shape rows are picked once per control step. The physics needs no
        agent or episode axis: one vmap over the (P x E) simulations batches mjx.step once
        at tracing time, where two nested vmaps batched it twice."""
        batch, n = shape.shape, shape.size
        flat = lambda tree: jax.tree.map(lambda x: x.reshape((n,) + x.shape[len(batch):]), tree)
        rows = jax.vmap(self.shape_rows)(flat(shape))
        step_all = jax.vmap(lambda rows, d: step(self.with_shape_rows(rows), d))
        data = jax.lax.fori_loop(0, self.scene.physics.substeps, lambda _, d: step_all(rows, d),
                                 flat(data))
        return jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), data)

    def _rules_step(self, policy, record, params, pool, data, shape, episode):
        """One simulation's rules after its physics, and its next command."""
        episode, reset, events, ctrl = episode_lib.control_step(
            self.config, self.consts, policy, params, episode, pool,
            data.qpos, data.qvel, data.sensordata)
        trace = None
        if record:  # the same record as the cpu backend's: qpos before any relaunch
            trace = {"qpos": data.qpos, "events": events,
                     "shape": episode.launch.shape, "aim": episode.launch.angle}
        data, shape = self.apply_reset(data, reset, shape)
        return (data, shape, episode, ctrl), trace

    # ------------------------------------------------------------------ batched
    @functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
    def _run(self, policy, steps, record, params, keys):
        n_agents = jax.tree.leaves(params)[0].shape[0]
        if n_agents % self.mesh.size == 0:
            shard = NamedSharding(self.mesh, PartitionSpec("population"))
            params = jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, shard), params)
        # Unflatten the genomes once per call, not at every control step.
        params = jax.vmap(policy.prepare)(params)
        shared = keys.ndim == 1     # every agent meets the same episodes, else (P, E) its own
        if shared:
            starts, placement = jax.vmap(self.start)(keys)
        else:
            starts, placement = jax.vmap(jax.vmap(self.start))(keys)
        episode, pool, reset, data, shape = starts
        # The scan over control steps holds the vmaps over agents and episodes, not the other
        # way round: JAX then batches one control step once, where a scan inside vmaps is
        # batched again at every level (it made tracing most of a warm start's wait).
        # Agent-level values (params) are vmapped over P only; the launch pool of
        # shared episodes over E only.
        per_sim = lambda f, agent_args, sim_args: jax.vmap(
            jax.vmap(f, in_axes=(None,) * agent_args + (0,) + (0,) * sim_args),
            in_axes=(0,) * agent_args + (None if shared else 0,) + (0,) * sim_args)
        first = per_sim(lambda params, pool, episode, data, reset: episode_lib.first_command(
            self.config, self.consts, policy, params, episode, data.qpos, data.qvel,
            data.sensordata, reset), 1, 3)
        if shared:
            # The first command differs per agent: the carry is (P, E) from the start.
            grow = lambda x: jnp.broadcast_to(x[None], (n_agents,) + x.shape)
            episode, data, reset, shape = jax.tree.map(grow, (episode, data, reset, shape))
        ctrl, episode = first(params, pool, episode, data, reset)
        rules_step = per_sim(functools.partial(self._rules_step, policy, record), 1, 3)

        def control_step(carry, _):
            data, shape, episode, ctrl = carry
            data = self.batch_physics(shape, data.replace(ctrl=ctrl))
            return rules_step(params, pool, data, shape, episode)

        (_, _, episode, _), trace = jax.lax.scan(control_step, (data, shape, episode, ctrl), None,
                                                 length=steps)
        trace = jax.tree.map(lambda x: jnp.moveaxis(x, 0, 2), trace)   # (T, P, E) -> (P, E, T)
        return episode, trace, placement

    @functools.partial(jax.jit, static_argnums=(0, 1, 4))
    def episodes(self, policy, params, keys, steps: int):
        """Event counts (P, E, n_events) of E episodes for each of the P agents in `params`
        (see `run`). Jitted, and traceable: a generation calls it inside its own program."""
        episode_lib.check_keys(keys, jax.tree.leaves(params)[0].shape[0])
        episode, _, _ = self._run(policy, int(steps), False, params, keys)
        return episode.counts

    def run(self, policy, params, keys, steps: int, record: bool = False):
        """Run E episodes for each of the P agents in `params` (a pytree with a leading P axis).
        keys (E,): every agent meets the same launches; keys (P, E): each agent its own (the
        runs of a sweep batched into one call).

        Returns a Result with (P, E, n_events) counts, and with `record` also a trace, a dict of numpy
        arrays: qpos (P, E, T, nq) after each control step's physics (before any relaunch),
        events (P, E, T, len(EVENTS)), shape and aim (P, E, T) of the flight in play, and
        placement (rules.Placement of the (E,) or (P, E) episodes)."""
        episode_lib.check_keys(keys, jax.tree.leaves(params)[0].shape[0])
        episode, trace, placement = self._run(policy, int(steps), bool(record), params, keys)
        result = episode_lib.Result(counts=episode.counts)
        if not record:
            return result
        trace = jax.tree.map(np.asarray, trace)
        trace["placement"] = jax.tree.map(np.asarray, placement)
        return result, trace
