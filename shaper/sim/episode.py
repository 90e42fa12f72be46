"""The backend-independent part of one control step, and the episode's result."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from shaper import pytree
from shaper import events as events_lib, observation, rules, scoring

# A policy (shaper.policy.Policy) is static: `prepare(params)` once per agent and call (the
# backends vmap it), `apply(prepared, obs)` -> joint-rate commands (3,) in the control range.


@pytree.dataclass
class Result:
    """What E episodes of P agents did: their event counts (P, E, len(rules.EVENTS))."""

    counts: jax.Array

    def count(self, event: str):
        return self.counts[..., rules.EVENTS.index(event)]

    def score(self, table):
        """(P, E) scores under `table` (len(rules.EVENTS),): scoring.score of the counts."""
        return scoring.score(self.counts, table)


def check_keys(keys, n_agents: int):
    """Episode keys are (E,), met by every agent, or (P, E), each agent's own."""
    if keys.ndim not in (1, 2) or (keys.ndim == 2 and keys.shape[0] != n_agents):
        raise ValueError(f"episode keys of shape {keys.shape}: give (E,) keys shared by all "
                         f"agents or (P, E) keys with P = {n_agents} agents")


def after_physics(config: rules.RulesConfig, consts: rules.Consts, episode: rules.Episode,
                  pool: rules.Launch, qpos, qvel, sensordata):
    """The rules after the physics of one control step: events, relaunch, and what the policy
    sees next (after the reset the backend will apply).

    Returns (episode, reset, events (len(rules.EVENTS),), obs)."""
    view = rules.make_view(consts, qpos, qvel, sensordata)
    episode, reset, events = events_lib.advance(config, consts, episode, view, pool)
    obs = observation.observe(config, consts, episode, rules.with_reset(view, reset, consts))
    return episode, reset, events, obs


def first_observation(config, consts, episode, qpos, qvel, sensordata, reset):
    """What the policy sees at an episode's start (after the start's `reset` is applied)."""
    view = rules.with_reset(rules.make_view(consts, qpos, qvel, sensordata), reset, consts)
    return observation.observe(config, consts, episode, view)


def checked_command(config: rules.RulesConfig, episode: rules.Episode, action):
    """The command (3,) the physics gets from the policy's `action` (joint rates in its frame,
    observation.world_command): zero for a blown-up simulation. A non-finite command is a blow-up
    too (C MuJoCo would zero it, MJX would spread it: deciding here keeps both backends to one
    rule); the next step's view reports it. Returns (ctrl, episode)."""
    ctrl = observation.world_command(config, episode, action)
    bad = ~jnp.isfinite(ctrl).all()
    ctrl = jnp.where(episode.alive & ~bad, ctrl, 0.0)
    return ctrl, episode.replace(command_ok=~bad)


def control_step(config: rules.RulesConfig, consts: rules.Consts, policy, prepared,
                 episode: rules.Episode, pool: rules.Launch, qpos, qvel, sensordata):
    """Rules after the physics of one control step, then the policy's next command from the
    agent's `prepared` parameters.

    Returns (episode, reset, events (E,), ctrl (3,))."""
    episode, reset, events, obs = after_physics(config, consts, episode, pool,
                                                qpos, qvel, sensordata)
    ctrl, episode = checked_command(config, episode, policy.apply(prepared, obs))
    return episode, reset, events, ctrl


def first_command(config, consts, policy, prepared, episode, qpos, qvel, sensordata, reset):
    """The policy's command for the first step of an episode."""
    obs = first_observation(config, consts, episode, qpos, qvel, sensordata, reset)
    return checked_command(config, episode, policy.apply(prepared, obs))
