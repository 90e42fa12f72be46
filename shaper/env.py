"""The scene as a MuJoCo-Playground-style MJX environment, for gradient-based RL (Brax's PPO).

    env = ShaperEnv()                              # default_config(): 10 s episodes, 'defend'
    state = jax.jit(env.reset)(jax.random.key(0))
    state = jax.jit(env.step)(state, action)       # action (3,) in [-1, 1]

It follows Playground's API (`reset(rng) -> State`, `step(state, action) -> State`,
`observation_size`, `action_size`, `State(data, obs, reward, done, metrics, info)`) without
depending on the `playground` package. Nothing of the game is defined here: one control step
is the mjx backend's physics (`MjxBackend.physics_step`, its shape pick and reset application)
and the episode rules' step (`episode.after_physics`: `events.advance` and `observation.observe`;
`episode.checked_command`: the action, in the rules' frame, as the world's command), exactly
as `MjxBackend.run` flies an episode (tests/test_env.py checks event for event). The rules
only count events; the reward is their points (`scoring.points`).

- action: the joint-rate commands, (3,) in [-1, 1] (clipped), times the scene's joint-rate
  limit (`Physics.max_joint_rate`, 4 rad/s by default): -1 and 1 are the actuators' range.
- obs: the rules' observation (`RulesConfig.observation`, 32 inputs under "sincos").
- reward: this control step's events under the score table `EnvConfig.table`,
  `scoring.points(events, table weights)`: 'defend' scores -500 a target-wall flight, +50 a safe
  wall, +300 the goal box, +250 the cannon, summed over an episode it is the episode's score.
- done: 1 after `episode_steps` control steps, or once the physics blew up (NaN; the step's
  reward is then 0 and the episode is over).
- metrics: this step's count of each event of `rules.EVENTS` (float32); Brax's wrappers sum
  them over an episode (its outcome counts).
- info: the episode rules' state ("episode": rules.Episode, "pool": its launches, "shape": the
  polygon's mesh in play, "step": control steps done). Keys other code adds pass through.

Brax's own training wrappers (`brax.envs.wrappers.training.wrap`) expect a `pipeline_state`
field, and their auto-reset (like Playground's) restores only the physics state and the
observation, not what the state's info carries, and replays each environment's first episode
forever. `wrap_for_brax_training` is the adapter for `brax.training.agents.ppo.train`
(`wrap_env_fn=`): batched, Brax's episode bookkeeping, and a reset that draws a fresh episode.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from mujoco import mjx

from shaper import pytree
from shaper import rules, scoring
from shaper import scene as scene_lib
from shaper.sim import episode as episode_lib
from shaper.sim.mjx import MjxBackend


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Every setting of the environment."""

    episode_steps: int = 1200                  # control steps (120 a second): 10 s
    table: str = "defend"                      # the score table of the reward (scoring.TABLES)
    physics: scene_lib.Physics = scene_lib.Physics()
    rules: rules.RulesConfig = rules.RulesConfig()
    shapes: tuple | None = None                # the polygon shapes launches draw from (None: physics.shapes)

    def __post_init__(self):
        if not (isinstance(self.episode_steps, int) and self.episode_steps >= 1):
            raise ValueError(f"episode_steps={self.episode_steps!r}: must be an integer >= 1")
        scoring.table_weights(self.table)        # names the valid tables


def default_config() -> EnvConfig:
    return EnvConfig()


@pytree.dataclass
class State:
    """One simulation's state, as Playground's: everything that changes travels here."""

    data: mjx.Data
    obs: jax.Array        # (observation_size,)
    reward: jax.Array     # float32
    done: jax.Array       # float32, 1 at the episode's end
    metrics: dict         # {event: float32 count of this step}
    info: dict            # the rules' state: episode, pool, shape, step


class ShaperEnv:
    """One simulation of the scene under the episode rules (vmap it for many)."""

    def __init__(self, config: EnvConfig | None = None):
        self.config = config or default_config()
        scene = scene_lib.load(self.config.physics, self.config.shapes)
        # The mjx backend of the same scene and rules: its physics step, shape pick and reset
        # application are the environment's (its agents' mesh is unused here).
        self.backend = MjxBackend(scene, self.config.rules)
        self.consts = self.backend.consts
        self._weights = jnp.asarray(scoring.table_weights(self.config.table))
        # reset and step jitted once per environment: every program that vmaps them (PPO's
        # training epoch, its evaluation, its resets) then reuses one trace of the MJX step
        # instead of tracing it again (tens of seconds each on a small CPU).
        self.jit_reset = jax.jit(self.reset)
        self.jit_step = jax.jit(self.step)

    @property
    def observation_size(self) -> int:
        return len(rules.observation_names(self.config.rules))

    @property
    def action_size(self) -> int:
        return len(scene_lib.ARM_JOINTS)

    @property
    def max_joint_rate(self) -> float:
        return float(self.config.physics.max_joint_rate)

    def command(self, action):
        """The joint-rate command (3,) in rad/s of an action (3,) in [-1, 1]."""
        return jnp.clip(action, -1.0, 1.0) * self.max_joint_rate

    def reset(self, rng) -> State:
        """A new episode from key `rng`: the cannon's place, the launches, the first flight."""
        (episode, pool, reset, data, shape), _ = self.backend.start(rng)
        data = self.backend.current(data, shape)   # a State's data is current, as Playground's
        obs = episode_lib.first_observation(self.config.rules, self.consts, episode,
                                            data.qpos, data.qvel, data.sensordata, reset)
        info = {"episode": episode, "pool": pool, "shape": shape, "step": jnp.int32(0)}
        return State(data=data, obs=obs, reward=jnp.float32(0.0), done=jnp.float32(0.0),
                     metrics=self._metrics(jnp.zeros(len(rules.EVENTS), jnp.int32)), info=info)

    def step(self, state: State, action) -> State:
        """One control step (1/120 s): the command held for the physics substeps, then the
        rules (events, relaunch) and the next observation."""
        info = state.info
        ctrl, episode = episode_lib.checked_command(self.config.rules, info["episode"],
                                                    self.command(action))
        data = self.backend.physics_step(state.data, info["shape"], ctrl)
        episode, reset, events, obs = episode_lib.after_physics(
            self.config.rules, self.consts, episode, info["pool"],
            data.qpos, data.qvel, data.sensordata)
        data, shape = self.backend.apply_reset(data, reset, info["shape"])
        steps = info["step"] + 1
        done = (steps >= self.config.episode_steps) | ~episode.alive
        reward = scoring.points(events, self._weights)
        info = dict(info, episode=episode, shape=shape, step=steps)
        return state.replace(data=data, obs=obs, reward=reward, done=done.astype(jnp.float32),
                             metrics=self._metrics(events), info=info)

    @staticmethod
    def _metrics(events) -> dict:
        return {e: events[i].astype(jnp.float32) for i, e in enumerate(rules.EVENTS)}


# ---------------------------------------------------------------------------- Brax training

class BraxTraining:
    """`env` batched for `brax.training.agents.ppo.train`, as Brax's own training wrappers
    (vmap, episode, auto-reset) do, with two differences: the episode's length is the
    environment's own, and a finished episode is followed by a fresh one (a new key, new
    launches), not by a replay of the environment's first.

    Adds to info what Brax's PPO and evaluator read: steps, truncation (1 where an episode
    ended at its length rather than in a blow-up: PPO then does not take the end for a
    terminal state), episode_done, episode_metrics (sums over the episode so far, as Brax's
    EpisodeWrapper keeps them)."""

    def __init__(self, env: ShaperEnv):
        self.env = env

    @property
    def observation_size(self) -> int:
        return self.env.observation_size

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def unwrapped(self) -> ShaperEnv:
        return self.env

    def _fresh(self, keys):
        """New episodes from keys (n, 2): (states, the keys for the episodes after them)."""
        keys = jax.vmap(jax.random.split)(keys)
        return jax.vmap(self.env.jit_reset)(keys[:, 0]), keys[:, 1]

    def reset(self, rng) -> State:
        """rng: (n, 2) keys (or (n,) typed ones), one per environment."""
        state, next_keys = self._fresh(rng)
        zeros = jnp.zeros(rng.shape[:1])
        state.info.update(next_key=next_keys, steps=zeros, truncation=zeros, episode_done=zeros,
                          episode_metrics={"sum_reward": zeros, "length": zeros,
                                           **{k: zeros for k in state.metrics}})
        return state

    def step(self, state: State, action) -> State:
        state = jax.vmap(self.env.jit_step)(state, action)
        info = dict(state.info)
        done, alive = state.done, info["episode"].alive
        kept = 1.0 - info["episode_done"]          # the sums restart after an episode's end
        sums = {k: v * kept for k, v in info["episode_metrics"].items()}
        sums["sum_reward"] = sums["sum_reward"] + state.reward
        sums["length"] = sums["length"] + 1.0
        for k, v in state.metrics.items():
            sums[k] = sums[k] + v
        ended_in_time = done * alive.astype(done.dtype)
        info.update(steps=info["step"].astype(done.dtype), truncation=ended_in_time,
                    episode_done=done, episode_metrics=sums)
        state = state.replace(info=info)
        # Episodes end together (all at their length), so a fresh start is drawn only then.
        return jax.lax.cond(done.any(), self._restart, lambda s: s, state)

    def _restart(self, state: State) -> State:
        """Put a fresh episode where one ended: physics, observation and the rules' state; the
        step's reward, done and the info Brax reads stay those of the step that ended."""
        fresh, next_keys = self._fresh(state.info["next_key"])
        done = state.done > 0
        pick = lambda new, old: jnp.where(done.reshape(done.shape + (1,) * (old.ndim - 1)), new, old)
        info = dict(state.info)
        for k in ("episode", "pool", "shape", "step"):
            info[k] = jax.tree.map(pick, fresh.info[k], info[k])
        info["next_key"] = pick(next_keys, info["next_key"])
        return state.replace(data=jax.tree.map(pick, fresh.data, state.data),
                             obs=pick(fresh.obs, state.obs), info=info)


def wrap_for_brax_training(env: ShaperEnv, episode_length: int | None = None,
                           action_repeat: int = 1, randomization_fn=None) -> BraxTraining:
    """`wrap_env_fn` for `brax.training.agents.ppo.train`. Its episode_length must be the
    environment's; action_repeat 1 and no randomization_fn (the scene has no domain
    randomization)."""
    if episode_length is not None and int(episode_length) != env.config.episode_steps:
        raise ValueError(f"episode_length={episode_length}: the environment's episodes are "
                         f"{env.config.episode_steps} steps (EnvConfig.episode_steps)")
    if action_repeat != 1 or randomization_fn is not None:
        raise ValueError("action_repeat must be 1 and randomization_fn None: one action is "
                         "one 1/120 s control step, and the scene is not randomised")
    return BraxTraining(env)
