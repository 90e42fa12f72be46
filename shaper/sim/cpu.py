"""The same episodes with C MuJoCo: mujoco.batch.Batch steps every simulation on a thread pool.

Only the stepping lives here. After each control step one jitted call of
`episode.control_step` (vmapped over agents and episodes) decides events, scores, relaunches
and the next commands, and this module writes them back into the batch's live arrays.
The episode state crosses that call packed into one float array, the physics state (qpos,
qvel, sensordata) into another and the per-step outputs into a third: on a small CPU the cost
of a jitted call grows with the number of arrays it moves.
"""

from __future__ import annotations

import functools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from mujoco import batch as mj_batch

from shaper import rules
from shaper import scene as scene_lib
from shaper.sim import episode as episode_lib

# Layout of the packed per-step output of one simulation.
_OUT = {"ctrl": 3, "relaunch": 1, "revive": 1, "polygon_qpos": 3, "polygon_qvel": 3,
        "cannon_quat": 4, "shape": 1, "aim": 1, "events": len(rules.EVENTS)}
_SLICES, _at = {}, 0
for _name, _size in _OUT.items():
    _SLICES[_name] = slice(_at, _at + _size)
    _at += _size

# XLA's CPU compiler by default schedules a program for concurrency: its runtime then hands
# independent kernels to a thread pool, a cross-thread handoff for each of the rules' ~60 tiny
# kernels (16-256 simulations) while MuJoCo's threads want the same cores. Run in sequence,
# the per-step call takes about half the time at 16 simulations (BENCHMARKS.md). Scheduling
# changes no arithmetic: results are bitwise the same.
_COMPILER_OPTIONS = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}


def default_threads() -> int:
    """The cores this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


class CpuBackend:
    """Runs episodes of a scene with C MuJoCo on `threads` threads (default: all cores)."""

    name = "cpu"

    def __init__(self, scene: scene_lib.Scene, config: rules.RulesConfig = rules.RulesConfig(),
                 threads: int | None = None):
        threads = default_threads() if threads is None else int(threads)
        if threads < 1:
            raise ValueError(f"threads={threads!r}: must be >= 1")
        self.scene, self.config, self.threads = scene, config, threads
        self.consts = rules.make_consts(scene)
        self._batches = {}
        self._steps = {}
        # Seconds the last run spent in each part of its control steps (see `_run`): what
        # scripts/bench.py reports as where the time goes.
        self.timings = {}
        episode, pool, _, _ = rules.reset_episode(config, self.consts, jax.random.key(0))
        _, self._unravel_episode = ravel_pytree(episode)
        _, self._unravel_launch = ravel_pytree(jax.tree.map(lambda x: x[0], pool))
        self._shape_offsets = scene.geometry.shape_offsets()

    @property
    def device(self):
        """Where the rules run and results land: the host CPU, even where JAX has a GPU."""
        return jax.devices("cpu")[0]

    @property
    def placement(self):
        """Where a generation's states live: with the results, on the host CPU."""
        return self.device

    def _batch(self, nsim: int):
        """One Batch per simulation count, made once and reused across generations."""
        if nsim not in self._batches:
            b = mj_batch.Batch(self.scene.model, nsim, nthread=self.threads, persistent=True)
            arrays = {name: b.bind(name) for name in
                      ("qpos", "qvel", "ctrl", "sensordata", "mocap_pos", "mocap_quat", "time")}
            arrays["geom_pos"] = b.expand("geom_pos")
            self._batches[nsim] = (b, arrays)
        return self._batches[nsim]

    # ------------------------------------------------------------------ jitted rules
    def _pack_out(self, reset: rules.Reset, episode: rules.Episode, events, ctrl):
        return jnp.concatenate([
            ctrl, reset.relaunch[None].astype(jnp.float32), reset.revive[None].astype(jnp.float32),
            reset.polygon_qpos, reset.polygon_qvel, reset.cannon_quat,
            episode.launch.shape[None].astype(jnp.float32), episode.launch.angle[None],
            events.astype(jnp.float32)])

    @functools.partial(jax.jit, static_argnums=(0, 1, 2, 3), compiler_options=_COMPILER_OPTIONS)
    def _start(self, policy, n_agents, shared, params, keys, qpos, qvel, sensordata):
        """Episode starts and every agent's first command. `shared`: keys (E,) are met by every
        agent; otherwise keys are (P, E), each agent's own."""
        reset = lambda k: rules.reset_episode(self.config, self.consts, k)
        if shared:
            episode, pool, reset, placement = jax.vmap(reset)(keys)
            tile = lambda x: jnp.broadcast_to(x[None], (n_agents,) + x.shape)
            episodes, resets = jax.tree.map(tile, (episode, reset))
        else:
            episodes, pool, resets, placement = jax.vmap(jax.vmap(reset))(keys)
        first = functools.partial(episode_lib.first_command, self.config, self.consts, policy)
        ctrl, episodes = _per_agent(first, params, (episodes, qpos, qvel, sensordata, resets))
        zeros = jnp.zeros(len(rules.EVENTS))
        out = jax.vmap(jax.vmap(lambda r, ep, c: self._pack_out(r, ep, zeros, c)))(resets, episodes, ctrl)
        packed = jax.vmap(jax.vmap(lambda ep: ravel_pytree(ep)[0]))(episodes)
        # The pool as one float array too: (E, L, launch size), (P, E, L, ...) unless shared.
        flat_launch = lambda launch: ravel_pytree(launch)[0]
        for _ in range(jax.tree.leaves(pool)[0].ndim):
            flat_launch = jax.vmap(flat_launch)
        return packed, flat_launch(pool), out, placement

    def _step_fn(self, policy, shared: bool):
        """The jitted control step of `policy`, made once per policy: a jit with static
        arguments would hash them (the policy's whole configuration) at every call."""
        key = (policy, shared)
        if key not in self._steps:
            self._steps[key] = jax.jit(functools.partial(self._step, policy, shared),
                                           compiler_options=_COMPILER_OPTIONS)
        return self._steps[key]

    def _step(self, policy, shared, params, table, packed, pool, state):
        """state: (P, E, nq + nv + nsensordata), the physics state in one float32 array: each
        array a jitted call takes costs a host-to-device copy of its own."""
        m = self.scene.model
        assert state.shape[-1] == m.nq + m.nv + m.nsensordata, state.shape
        # pool: (E, L, launch size) ((P, E, ...) unless shared). Unpacked into a Launch of (L,)
        # leaves per simulation, its slices fuse into the one gather of the current launch.
        def one(p, tab, flat, st, pool_flat):
            q, v, s = jnp.split(st, [m.nq, m.nq + m.nv])
            episode = self._unravel_episode(flat)
            launches = jax.vmap(self._unravel_launch)(pool_flat)
            episode, reset, events, ctrl = episode_lib.control_step(
                self.config, self.consts, policy, p, tab, episode, launches, q, v, s)
            return ravel_pytree(episode)[0], self._pack_out(reset, episode, events, ctrl)
        inner = jax.vmap(one, in_axes=(None, None, 0, 0, 0))
        return jax.vmap(inner, in_axes=(0, 0, 0, 0, None if shared else 0))(
            params, table, packed, state, pool)

    # ------------------------------------------------------------------ writing back
    def _write_back(self, b, arrays, out):
        """Write the rules' commands, relaunches and revivals into the batch's state."""
        ids = self.scene.ids
        arrays["ctrl"][:] = out[:, _SLICES["ctrl"]]
        revive = out[:, _SLICES["revive"]][:, 0] > 0
        if revive.any():
            sims = np.flatnonzero(revive)
            time = arrays["time"][sims].copy()
            b.reset(sims, stage=0)
            arrays["time"][sims] = time
        relaunch = out[:, _SLICES["relaunch"]][:, 0] > 0
        if relaunch.any():
            sims = np.flatnonzero(relaunch)
            rows = out[sims]
            arrays["qpos"][np.ix_(sims, ids.polygon_qpos)] = rows[:, _SLICES["polygon_qpos"]]
            arrays["qvel"][np.ix_(sims, ids.polygon_dof)] = rows[:, _SLICES["polygon_qvel"]]
            arrays["mocap_quat"][sims, ids.cannon_mocap] = rows[:, _SLICES["cannon_quat"]]
            shape = rows[:, _SLICES["shape"]][:, 0].astype(int)
            arrays["geom_pos"][np.ix_(sims, ids.shape_geoms)] = self._shape_offsets[shape]

    def run(self, policy, params, keys, table, steps: int, record: bool = False):
        """Same contract as MjxBackend.run: E episodes for each of P agents, under one score
        table (n_events,) or one per agent (P, n_events); keys (E,) are met by every agent,
        keys (P, E) are each agent's own (several runs batched into one call).

        The per-step rules run on the host CPU even where JAX has a GPU: each step's call is
        small, and a device round trip per step would cost more than it computes."""
        cpu_device = self.device
        with jax.default_device(cpu_device):
            # Committed to the CPU, whoever made them: a jitted call compiles again for an
            # argument that differs only in being committed to a device.
            params, keys, table = jax.device_put((params, keys, table), cpu_device)
            # Unflatten the genomes once, not at every control step.
            policy, params = episode_lib.prepared(policy, params)
            return self._run(policy, params, keys, table, steps, record)

    def _run(self, policy, params, keys, table, steps, record):
        n_agents = jax.tree.leaves(params)[0].shape[0]
        episode_lib.check_keys(keys, n_agents)
        shared = keys.ndim == 1
        n_eps = keys.shape[-1]
        nsim = n_agents * n_eps
        b, arrays = self._batch(nsim)
        ids = self.scene.ids
        table = episode_lib.per_agent_table(table, n_agents)
        dt = scene_lib.CONTROL_DT
        substeps = self.scene.physics.substeps
        nq = self.scene.model.nq
        shape = (n_agents, n_eps)
        view = lambda name: arrays[name].reshape(shape + arrays[name].shape[1:])

        b.reset(stage=0)
        arrays["time"][:] = 0.0
        arrays["geom_pos"][:] = self.scene.model.geom_pos
        # The first commands need the start state, which _start itself decides: the polygon's
        # part of the observation comes from the reset, the arm's from qpos0.
        packed, pool, out, placement = self._start(policy, n_agents, shared, params, keys,
                                                   view("qpos"), view("qvel"), view("sensordata"))
        if shared:
            place = lambda x: np.tile(np.asarray(x), (n_agents,) + (1,) * (np.ndim(x) - 1))
        else:
            place = lambda x: np.asarray(x).reshape((nsim,) + np.shape(x)[2:])
        arrays["mocap_pos"][:, ids.cannon_mocap] = place(placement.cannon_pos)
        arrays["mocap_pos"][:, ids.goal_mocap] = place(placement.goal_pos)
        arrays["mocap_quat"][:, ids.goal_mocap] = place(placement.goal_quat)
        out = np.asarray(out).reshape(nsim, -1)
        self._write_back(b, arrays, out)
        b.forward()
        trace = {"qpos": [], "events": [], "shape": [], "aim": []} if record else None
        step = self._step_fn(policy, shared)
        clock = time.perf_counter
        spent = {"physics": 0.0, "rules": 0.0, "write_back": 0.0}
        for t in range(int(steps)):
            t0 = clock()
            b.step(nstep=substeps)
            t1 = clock()
            state = np.concatenate([arrays["qpos"], arrays["qvel"], arrays["sensordata"]],
                                   axis=-1, dtype=np.float32)
            # C MuJoCo resets a simulation whose state blew up (and its clock with it): the
            # rules see that as the non-finite state it was.
            blown = arrays["time"] < (t + 0.5) * dt
            if blown.any():
                state[blown, :nq] = np.nan
            packed, out = step(params, table, packed, pool, state.reshape(shape + (-1,)))
            out = np.asarray(out).reshape(nsim, -1)
            t2 = clock()
            if record:
                trace["qpos"].append(np.where(blown[:, None], np.nan, arrays["qpos"]))
                trace["events"].append(out[:, _SLICES["events"]].astype(np.int32))
            self._write_back(b, arrays, out)
            if record:
                trace["shape"].append(out[:, _SLICES["shape"]][:, 0].astype(np.int32))
                trace["aim"].append(out[:, _SLICES["aim"]][:, 0])
            spent["physics"] += t1 - t0
            spent["rules"] += t2 - t1
            spent["write_back"] += clock() - t2
        # physics: Batch.step; rules: the jitted rules-and-policy call with its inputs and
        # outputs; write_back: commands and relaunches into the batch (and the trace).
        self.timings = spent
        episode = jax.vmap(jax.vmap(self._unravel_episode))(packed)
        result = episode_lib.Result(score=episode.score, counts=episode.counts)
        if not record:
            return result
        trace = {k: np.stack(v, 1).reshape(shape + (int(steps),) + np.shape(v[0])[1:])
                 for k, v in trace.items()}
        trace["placement"] = jax.tree.map(np.asarray, placement)
        return result, trace


def _per_agent(f, params, per_sim):
    """vmap `f(params_of_agent, *per_sim)` over agents (axis 0) and their episodes (axis 1)."""
    inner = jax.vmap(f, in_axes=(None,) + (0,) * len(per_sim))
    return jax.vmap(inner, in_axes=(0,) + (0,) * len(per_sim))(params, *per_sim)
