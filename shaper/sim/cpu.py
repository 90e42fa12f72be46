"""The same episodes with C MuJoCo, stepped one of two ways.

Only the stepping lives here; after each control step `episode.control_step` (vmapped over
agents and episodes) decides events, relaunches and the next commands.

- `loop="native"`: the whole episode is one XLA program, a `lax.fori_loop` (`lax.scan` when
  recording) whose body steps C MuJoCo through a custom call (shaper/sim/native.py: it writes
  the rules' output back and runs the substeps on XLA's own CPU threads) and then runs the
  rules. No Python and no jitted call per control step: at 16 simulations that per-call cost
  was as large as the rules.
- `loop="batch"`: a Python loop, `mujoco.batch.Batch` steps every simulation on a thread pool,
  one jitted call of the rules follows, and this module writes its output back into the
  batch's live arrays. Needs no compiler.

`loop="auto"` (the default) is native where it builds, else batch. Both give bitwise the same
episodes (tests/test_native.py). The episode state crosses the rules' call packed into one
float array, the physics state (native.STATE_FIELDS: qpos, qvel, sensordata, clock) into
another and the per-step outputs into a third: on a small CPU the cost of a jitted call grows with the number of
arrays it moves.
"""

from __future__ import annotations

import functools
import logging
import os
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.flatten_util import ravel_pytree
from mujoco import batch as mj_batch

from shaper import launch as launch_lib, rules
from shaper import scene as scene_lib
from shaper.sim import episode as episode_lib
from shaper.sim import native

LOOPS = ("auto", "native", "batch")

_SLICES = native.OUT_SLICES   # the packed per-step output of one simulation

# XLA's CPU compiler by default schedules a program for concurrency: its runtime then hands
# independent kernels to a thread pool, a cross-thread handoff for each of the rules' ~60 tiny
# kernels (16-256 simulations) while MuJoCo's threads want the same cores. Run in sequence,
# the per-step call takes about half the time at 16 simulations (BENCHMARKS.md). Scheduling
# changes no arithmetic: results are bitwise the same.
_COMPILER_OPTIONS = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}


def blown_up(clock, t, timestep):
    """C MuJoCo resets a simulation whose state blew up, and its clock with it: after control
    step t a clock half a physics step or more behind (t + 1) control steps marks one (numpy or
    JAX arrays). A clock can only sit on the physics steps' grid, so the threshold between two
    grid points is safe from rounding. (A reset in the very first physics step of an episode
    leaves the clock on time and is not seen.)"""
    return clock < (t + 1) * scene_lib.CONTROL_DT - 0.5 * timestep


@functools.cache
def _warn_fallback(why: str):
    """Once a process: the native loop is not to be had, the batch loop runs instead."""
    logging.getLogger(__name__).warning(
        "cpu backend: the native loop is unavailable (%s); stepping through mujoco.batch "
        "instead (same episodes, slower at small populations)", why)


def default_threads() -> int:
    """The cores this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


class CpuBackend:
    """Runs episodes of a scene with C MuJoCo on `threads` threads (default: all cores; the
    native loop uses XLA's own CPU threads, one per core, so no more than the cores).
    `loop`: "native", "batch" or "auto" (native where it builds), see the module's docstring."""

    name = "cpu"
    traceable = False    # C MuJoCo steps between the jitted calls (or inside its custom call)

    def __init__(self, scene: scene_lib.Scene, config: rules.RulesConfig = rules.RulesConfig(),
                 threads: int | None = None, loop: str = "auto"):
        threads = default_threads() if threads is None else int(threads)
        if threads < 1:
            raise ValueError(f"threads={threads!r}: must be >= 1")
        if loop not in LOOPS:
            raise ValueError(f"loop={loop!r}: choose one of {LOOPS}")
        if loop != "batch":
            why = native.available()
            if why is not None and loop == "native":
                raise native.NativeUnavailable(f"loop='native' cannot run here: {why}")
            if why is not None:
                _warn_fallback(why.splitlines()[0])
            loop = "native" if why is None else "batch"
        self.scene, self.config, self.threads, self.loop = scene, config, threads, loop
        self.consts = rules.make_consts(scene)
        # Where each field of the physics state row is (native.STATE_FIELDS, both loops).
        self.state_slices = native.state_slices(scene.model)
        self._batches = {}
        self._steppers = {}
        self._steps = {}
        self._episodes = {}
        # Seconds the last run spent in each part of its control steps: what scripts/bench.py
        # reports as where the time goes (see `_run_native` and `_run_batch`).
        self.timings = {}
        episode, pool, _, _ = launch_lib.reset_episode(config, self.consts, jax.random.key(0))
        _, self._unravel_episode = ravel_pytree(episode)
        _, self._unravel_launch = ravel_pytree(jax.tree.map(lambda x: x[0], pool))
        self._shape_rows = scene.shape_rows
        # The model's default state: where every simulation starts (mocap bodies included).
        self.default_data = mujoco.MjData(scene.model)

    @property
    def device(self):
        """Where the rules run and results land: the host CPU, even where JAX has a GPU."""
        return jax.devices("cpu")[0]

    @property
    def placement(self):
        """Where a generation's states live: with the results, on the host CPU."""
        return self.device

    def batch(self, nsim: int):
        """(mujoco.batch.Batch, {field: its live array}) for nsim simulations, made once and
        reused across generations (the batch loop's; scripts/bench.py times its bare step)."""
        if nsim not in self._batches:
            b = mj_batch.Batch(self.scene.model, nsim, nthread=self.threads, persistent=True)
            bound = ("ctrl", "mocap_pos", "mocap_quat", *(name for name, _ in native.STATE_FIELDS))
            arrays = {name: b.bind(name) for name in dict.fromkeys(bound)}
            # The polygon's shape fields, per simulation: a relaunch copies its shape's rows.
            arrays.update({f: b.expand(f) for f in self._shape_rows})
            self._batches[nsim] = (b, arrays)
        return self._batches[nsim]

    @property
    def _native_models(self):
        """The scene as compiled, then the scene with each shape in play."""
        return [self.scene.model, *self.scene.shape_models]

    def stepper(self, nsim: int) -> native.Stepper:
        """The native.Stepper of nsim simulations, made once and reused across generations
        (the native loop's; scripts/bench.py times its bare step)."""
        if nsim not in self._steppers:
            ids = self.scene.ids
            ids_ = [*ids.polygon_qpos, *ids.polygon_dof, ids.cannon_mocap]
            self._steppers[nsim] = native.Stepper(self._native_models, nsim, self.threads,
                                                  self.scene.physics.substeps, ids_)
        return self._steppers[nsim]

    def _rules_qpos(self, xp, state, t):
        """The rules' view of qpos from state rows (..., width) after control step t (xp: numpy
        or jax.numpy): NaN where the clock marks a blow-up."""
        nan = xp.array(xp.nan, dtype=state.dtype)
        at = self.state_slices
        blown = blown_up(state[..., at["time"]], t, self.scene.physics.timestep)
        return xp.where(blown, nan, state[..., at["qpos"]])

    # ------------------------------------------------------------------ jitted rules
    def _pack_out(self, reset: rules.Reset, episode: rules.Episode, events, ctrl):
        return native.pack_out({
            "ctrl": ctrl, "relaunch": reset.relaunch, "revive": reset.revive,
            "polygon_qpos": reset.polygon_qpos, "polygon_qvel": reset.polygon_qvel,
            "cannon_quat": reset.cannon_quat, "shape": episode.launch.shape, "kick": reset.kick,
            "polygon_dqvel": reset.polygon_dqvel,
            "aim": episode.launch.angle, "events": events})

    @functools.partial(jax.jit, static_argnums=(0, 1, 2, 3), compiler_options=_COMPILER_OPTIONS)
    def _start(self, policy, n_agents, shared, params, keys, qpos, qvel, sensordata):
        """Episode starts and every agent's first command. `shared`: keys (E,) are met by every
        agent; otherwise keys are (P, E), each agent's own."""
        reset = lambda k: launch_lib.reset_episode(self.config, self.consts, k)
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

    def _step(self, policy, shared, params, packed, pool, state, t):
        """After control step t. state: (P, E, native.state_width), the physics state rows
        (native.STATE_FIELDS) in one float32 array: each array a jitted call takes costs a
        host-to-device copy of its own."""
        at = self.state_slices
        assert state.shape[-1] == native.state_width(self.scene.model), state.shape
        # pool: (E, L, launch size) ((P, E, ...) unless shared). Unpacked into a Launch of (L,)
        # leaves per simulation, its slices fuse into the one gather of the current launch.
        def one(p, flat, st, pool_flat):
            v, s = st[at["qvel"]], st[at["sensordata"]]
            # The rules see a blown-up simulation as the non-finite state it was.
            q = self._rules_qpos(jnp, st, t)
            episode = self._unravel_episode(flat)
            launches = jax.vmap(self._unravel_launch)(pool_flat)
            episode, reset, events, ctrl = episode_lib.control_step(
                self.config, self.consts, policy, p, episode, launches, q, v, s)
            return ravel_pytree(episode)[0], self._pack_out(reset, episode, events, ctrl)
        inner = jax.vmap(one, in_axes=(None, 0, 0, 0))
        return jax.vmap(inner, in_axes=(0, 0, 0, None if shared else 0))(
            params, packed, state, pool)

    # ------------------------------------------------------------------ writing back
    def _write_back(self, b, arrays, out):
        """Write the rules' commands, revivals, relaunches and kicks (the polygon's drag) into
        the batch's state, in native.cc's order."""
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
            for field, (row, values) in self._shape_rows.items():
                arrays[field][sims, row] = values[shape]
        kick = out[:, _SLICES["kick"]][:, 0] > 0
        if kick.any():
            sims = np.flatnonzero(kick)
            at = np.ix_(sims, ids.polygon_dof)
            # float64 += float32, as native.cc adds it: the same bits.
            arrays["qvel"][at] = arrays["qvel"][at] + out[sims][:, _SLICES["polygon_dqvel"]].astype(np.float64)

    def episodes(self, policy, params, keys, steps: int):
        """Event counts (P, E, n_events), as MjxBackend.episodes; not traceable."""
        return self.run(policy, params, keys, steps).counts

    def run(self, policy, params, keys, steps: int, record: bool = False):
        """Same contract as MjxBackend.run: E episodes for each of P agents; keys (E,) are met
        by every agent, keys (P, E) are each agent's own (several runs batched into one call).

        The per-step rules run on the host CPU even where JAX has a GPU: each step's call is
        small, and a device round trip per step would cost more than it computes."""
        cpu_device = self.device
        with jax.default_device(cpu_device):
            # Committed to the CPU, whoever made them: a jitted call compiles again for an
            # argument that differs only in being committed to a device.
            params, keys = jax.device_put((params, keys), cpu_device)
            # Unflatten the genomes once, not at every control step.
            params = jax.vmap(policy.prepare)(params)
            return self._run(policy, params, keys, steps, record)

    def _run(self, policy, params, keys, steps, record):
        n_agents = jax.tree.leaves(params)[0].shape[0]
        episode_lib.check_keys(keys, n_agents)
        shared = keys.ndim == 1
        n_eps = keys.shape[-1]
        shape = (n_agents, n_eps)
        # The first commands need the start state, which _start itself decides: the polygon's
        # part of the observation comes from the reset, the arm's from qpos0 (every
        # simulation's state before its start is the model's default).
        view = lambda x: np.broadcast_to(x, shape + x.shape)
        d0 = self.default_data
        packed, pool, out, placement = self._start(policy, n_agents, shared, params, keys,
                                                   view(d0.qpos), view(d0.qvel), view(d0.sensordata))
        if shared:
            place = lambda x: np.tile(np.asarray(x), (n_agents,) + (1,) * (np.ndim(x) - 1))
        else:
            place = lambda x: np.asarray(x).reshape((n_agents * n_eps,) + np.shape(x)[2:])
        ids = self.scene.ids
        mocap = [np.array(view(x).reshape((-1,) + x.shape)) for x in (d0.mocap_pos, d0.mocap_quat)]
        mocap[0][:, ids.cannon_mocap] = place(placement.cannon_pos)
        mocap[0][:, ids.goal_mocap] = place(placement.goal_pos)
        mocap[1][:, ids.goal_mocap] = place(placement.goal_quat)
        out = np.asarray(out).reshape(n_agents * n_eps, -1)
        loop = self._run_native if self.loop == "native" else self._run_batch
        packed, trace, self.timings = loop(policy, shared, params, packed, pool, out,
                                           mocap, shape, int(steps), record)
        episode = jax.vmap(jax.vmap(self._unravel_episode))(packed)
        result = episode_lib.Result(counts=episode.counts)
        if not record:
            return result
        trace["placement"] = jax.tree.map(np.asarray, placement)
        return result, trace

    # ------------------------------------------------------------------ the native loop
    def _episode_fn(self, policy, shared, steps, record):
        """The jitted episode of `policy`: control steps of physics then rules. Compiled once
        for any number of steps; a recorded episode, whose trace has that length, once per
        length."""
        key = (policy, shared, steps if record else None)
        if key not in self._episodes:
            body = functools.partial(self._episode, policy, shared, steps if record else None)
            self._episodes[key] = jax.jit(body, compiler_options=_COMPILER_OPTIONS)
        return self._episodes[key]

    def _episode(self, policy, shared, record_steps, handle, steps, params, packed, pool, out):
        """`steps` control steps from the rules' first output `out`; with `record_steps`, that
        many, each one's trace row kept."""
        width = native.state_width(self.scene.model)
        shape = packed.shape[:2]

        def control_step(t, carry):
            packed, out = carry
            state = native.step(handle, out, width)
            packed, out = self._step(policy, shared, params, packed, pool,
                                     state.reshape(shape + state.shape[1:]), t)
            return state, (packed, out.reshape(state.shape[0], -1))

        if record_steps is None:
            body = lambda t, carry: control_step(t, carry)[1]
            return jax.lax.fori_loop(0, steps, body, (packed, out))[0], None

        def recorded(carry, t):
            state, (packed, out) = control_step(t, carry)
            return (packed, out), _trace_row(self._rules_qpos(jnp, state, t), out)

        steps = jnp.arange(record_steps, dtype=jnp.int32)
        (packed, _), trace = jax.lax.scan(recorded, (packed, out), steps)
        return packed, trace

    def _run_native(self, policy, shared, params, packed, pool, out, mocap, shape,
                    steps, record):
        """Returns (packed episodes, trace or None, seconds spent: physics, the custom call with
        its write-back; rules, all the rest of the program)."""
        stepper = self.stepper(out.shape[0])
        stepper.start(*mocap)
        episode = self._episode_fn(policy, shared, steps, record)
        t0 = time.perf_counter()
        packed, trace = episode(jnp.int32(stepper.id), jnp.int32(steps), params, packed, pool,
                                jnp.asarray(out))
        packed = jax.block_until_ready(packed)
        physics = stepper.physics_seconds
        spent = {"physics": physics, "rules": time.perf_counter() - t0 - physics}
        if record:
            trace = {k: np.moveaxis(np.asarray(v), 0, 1).reshape(shape + (steps,) + v.shape[2:])
                     for k, v in trace.items()}
        return packed, trace, spent

    # ------------------------------------------------------------------ the batch loop
    def _run_batch(self, policy, shared, params, packed, pool, out, mocap, shape,
                   steps, record):
        """Returns (packed episodes, trace or None, seconds spent: physics, `Batch.step`; rules,
        the jitted call with its inputs and outputs; write_back, into the batch and the
        trace)."""
        nsim = out.shape[0]
        b, arrays = self.batch(nsim)
        b.reset(stage=0)
        arrays["time"][:] = 0.0
        for field in self._shape_rows:
            arrays[field][:] = getattr(self.scene.model, field)
        arrays["mocap_pos"][:] = mocap[0]
        arrays["mocap_quat"][:] = mocap[1]
        self._write_back(b, arrays, out)
        b.forward()
        rows = []
        step = self._step_fn(policy, shared)
        substeps = self.scene.physics.substeps
        state_fields = native.STATE_FIELDS
        clock = time.perf_counter
        spent = {"physics": 0.0, "rules": 0.0, "write_back": 0.0}
        for t in range(steps):
            t0 = clock()
            b.step(nstep=substeps)
            t1 = clock()
            state = np.concatenate([arrays[name].reshape(nsim, -1) for name, _ in state_fields],
                                   axis=-1, dtype=np.float32)
            packed, out = step(params, packed, pool, state.reshape(shape + (-1,)), t)
            out = np.asarray(out).reshape(nsim, -1)
            t2 = clock()
            if record:
                rows.append(_trace_row(self._rules_qpos(np, state, t), out))
            self._write_back(b, arrays, out)
            spent["physics"] += t1 - t0
            spent["rules"] += t2 - t1
            spent["write_back"] += clock() - t2
        trace = None
        if record:
            trace = {k: np.stack([r[k] for r in rows], 1).reshape(shape + (steps,) + rows[0][k].shape[1:])
                     for k in rows[0]}
        return packed, trace, spent


def _trace_row(qpos, out):
    """What a recorded run keeps of one control step (numpy or JAX arrays): the rules' view of
    qpos (NaN where blown up), the events, and the shape and aim in flight."""
    return {"qpos": qpos, "events": out[:, _SLICES["events"]].astype(np.int32),
            "shape": out[:, _SLICES["shape"]][:, 0].astype(np.int32),
            "aim": out[:, _SLICES["aim"]][:, 0]}


def _per_agent(f, params, per_sim):
    """vmap `f(params_of_agent, *per_sim)` over agents (axis 0) and their episodes (axis 1)."""
    inner = jax.vmap(f, in_axes=(None,) + (0,) * len(per_sim))
    return jax.vmap(inner, in_axes=(0,) + (0,) * len(per_sim))(params, *per_sim)
