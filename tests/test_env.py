"""The Playground-style environment: the same rules and physics as the mjx backend.

One fixed action sequence is flown through `ShaperEnv.step` and, replayed by a policy, through
`MjxBackend.run`: the same events at every step. Compiles the environment's and the backend's
episode once each (a minute or two on a 2-core CPU)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shaper import env as env_lib
from shaper import policy as policy_lib
from shaper import rules, scoring

STEPS = 600   # 5 s a episode
EPISODES = 4  # both cannon sides, several flights, arm contacts


def sweeping_actions(steps: int):
    """(steps, 3) actions in [-1, 1]: each joint swings at its own period, out of phase, so
    the arm sweeps through the polygons' paths (contacts, relaunches, several outcomes)."""
    t = np.arange(steps)[:, None] / 120.0
    return jnp.asarray(np.clip(1.5 * np.sin(2 * np.pi * t / np.array([1.3, 0.7, 0.45])
                                            + np.array([0.0, 1.0, 2.0])), -1, 1), jnp.float32)


@dataclasses.dataclass(frozen=True)
class Replay(policy_lib.Policy):
    """The command recorded with the observation nearest `obs` (the same one, if the backend
    flies the environment's trajectory): a policy that replays a fixed action sequence."""

    def apply(self, params, obs):
        at = jnp.argmin(jnp.abs(params["obs"] - obs).sum(-1))
        return params["ctrl"][at]


@pytest.fixture(scope="module")
def flown():
    """EPISODES episodes through the environment (vmapped), and each replayed by one agent of
    the backend on its own episode key."""
    env = env_lib.ShaperEnv(env_lib.EnvConfig(episode_steps=STEPS))
    keys = jax.random.split(jax.random.key(7), EPISODES)
    actions = sweeping_actions(STEPS)

    def rollout(key, actions):
        first = env.reset(key)
        def body(state, action):
            after = env.step(state, action)
            return after, (state.obs, after.metrics, after.reward, after.done)
        return first, jax.lax.scan(body, first, actions)

    first, (final, (obs, metrics, reward, done)) = jax.jit(
        jax.vmap(rollout, in_axes=(0, None)))(keys, actions)
    ctrl = jnp.broadcast_to(env.command(actions), (EPISODES, STEPS, 3))
    result, trace = env.backend.run(Replay(), {"obs": obs, "ctrl": ctrl}, keys[:, None],
                                    STEPS, record=True)
    events = np.stack([np.asarray(metrics[e]) for e in rules.EVENTS], -1).astype(int)
    return dict(env=env, first=first, final=final, obs=obs, events=events, reward=reward,
                done=done, result=result, trace=trace)


@pytest.mark.slow
def test_fixed_actions_same_events_as_backend(flown):
    backend_events = flown["trace"]["events"][:, 0]             # (episodes, steps, events)
    counts = backend_events.sum((0, 1))
    assert counts[rules.EVENTS.index("launches")] >= EPISODES   # flights ended and relaunched
    assert counts[rules.EVENTS.index("arm_contact")] >= 1       # the arm hit something
    np.testing.assert_array_equal(flown["events"], backend_events)
    np.testing.assert_array_equal(np.asarray(flown["final"].info["episode"].counts),
                                  np.asarray(flown["result"].counts[:, 0]))


@pytest.mark.slow
def test_reward_is_the_episode_score_step_by_step(flown):
    # The rewards of an episode sum to its score under the environment's table ('defend').
    np.testing.assert_allclose(np.sum(flown["reward"], axis=1),
                               np.asarray(flown["result"].score(scoring.table_weights("defend"))[:, 0]))
    weights = scoring.table_weights("defend")
    np.testing.assert_allclose(np.asarray(flown["reward"]), flown["events"] @ weights)


@pytest.mark.slow
def test_api_shapes_and_done(flown):
    env, first = flown["env"], flown["first"]
    assert env.observation_size == len(rules.observation_names(rules.RulesConfig())) == 32
    assert env.action_size == 3
    assert first.obs.shape == (EPISODES, env.observation_size)
    assert not np.asarray(first.reward).any() and not np.asarray(first.done).any()
    done = np.asarray(flown["done"])
    assert done[:, -1].all() and not done[:, :-1].any()       # at the episode's end only
    assert (np.asarray(flown["final"].info["step"]) == STEPS).all()
    # The action is the joint-rate command over the limit: 1 is 4 rad/s, beyond it clipped.
    np.testing.assert_allclose(np.asarray(env.command(jnp.array([0.5, -1.0, 3.0]))),
                               [2.0, -4.0, 4.0])


def test_config_checks():
    with pytest.raises(ValueError, match="score table"):
        env_lib.EnvConfig(table="nope")
    with pytest.raises(ValueError, match="episode_steps"):
        env_lib.EnvConfig(episode_steps=0)
