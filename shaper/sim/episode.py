"""The backend-independent part of one control step, and the episode's result."""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
from shaper import pytree

from shaper import rules

# policy(params, obs (28,)) -> joint-rate commands (3,), already in the control range.
Policy = Callable[[object, jax.Array], jax.Array]


@pytree.dataclass
class Result:
    """What E episodes of P agents did: scores (P, E) and counts (P, E, len(rules.EVENTS))."""

    score: jax.Array
    counts: jax.Array

    def count(self, event: str):
        return self.counts[..., rules.EVENTS.index(event)]


def check_keys(keys, n_agents: int):
    """Episode keys are (E,), met by every agent, or (P, E), each agent's own."""
    if keys.ndim not in (1, 2) or (keys.ndim == 2 and keys.shape[0] != n_agents):
        raise ValueError(f"episode keys of shape {keys.shape}: give (E,) keys shared by all "
                         f"agents or (P, E) keys with P = {n_agents} agents")


def per_agent_table(table, n_agents: int):
    """A score table (n_events,) for every agent, or one per agent: -> (P, n_events)."""
    table = jnp.asarray(table, jnp.float32)
    if table.ndim == 1:
        return jnp.broadcast_to(table, (n_agents,) + table.shape)
    if table.shape != (n_agents, len(rules.EVENTS)):
        raise ValueError(f"score table of shape {table.shape}: give ({len(rules.EVENTS)},) or "
                         f"({n_agents}, {len(rules.EVENTS)})")
    return table


def after_physics(config: rules.RulesConfig, consts: rules.Consts, table, episode: rules.Episode,
                  pool: rules.Launch, qpos, qvel, sensordata):
    """The rules after the physics of one control step: events, relaunch, and what the policy
    sees next (after the reset the backend will apply).

    Returns (episode, reset, events (len(rules.EVENTS),), obs)."""
    view = rules.make_view(consts, qpos, qvel, sensordata)
    episode, reset, events = rules.advance(config, consts, table, episode, view, pool)
    obs = rules.observe(config, consts, episode, rules.with_reset(view, reset, consts))
    return episode, reset, events, obs


def first_observation(config, consts, episode, qpos, qvel, sensordata, reset):
    """What the policy sees at an episode's start (after the start's `reset` is applied)."""
    view = rules.with_reset(rules.make_view(consts, qpos, qvel, sensordata), reset, consts)
    return rules.observe(config, consts, episode, view)


def checked_command(episode: rules.Episode, ctrl):
    """The command (3,) the physics gets: zero for a blown-up simulation. A non-finite command
    is a blow-up too (C MuJoCo would zero it, MJX would spread it: deciding here keeps both
    backends to one rule); the next step's view reports it. Returns (ctrl, episode)."""
    bad = ~jnp.isfinite(ctrl).all()
    ctrl = jnp.where(episode.alive & ~bad, ctrl, 0.0)
    return ctrl, episode.replace(command_ok=~bad)


def control_step(config: rules.RulesConfig, consts: rules.Consts, policy: Policy,
                 params, table, episode: rules.Episode, pool: rules.Launch, qpos, qvel, sensordata):
    """Rules after the physics of one control step, then the policy's next command.

    Returns (episode, reset, events (E,), ctrl (3,))."""
    episode, reset, events, obs = after_physics(config, consts, table, episode, pool,
                                                qpos, qvel, sensordata)
    ctrl, episode = checked_command(episode, policy(params, obs))
    return episode, reset, events, ctrl


def first_command(config, consts, policy, params, episode, qpos, qvel, sensordata, reset):
    """The policy's command for the first step of an episode."""
    obs = first_observation(config, consts, episode, qpos, qvel, sensordata, reset)
    return checked_command(episode, policy(params, obs))


def still_policy(params, obs):
    """A still arm: commands zero joint rates."""
    del params
    return jnp.zeros(3, obs.dtype)


def prepared(policy, params):
    """(policy, params) with every agent's genome prepared once (`policy.prepare`, (P, G) ->
    per-layer (P, ...)), for a call per control step that skips it; a policy without
    `prepare` as given. Traceable: both backends call it inside a jitted call."""
    if not hasattr(policy, "prepare"):
        return policy, params
    return Prepared(policy), jax.vmap(policy.prepare)(params)


@dataclasses.dataclass(frozen=True)
class Prepared:
    """A policy called with prepared parameters."""

    policy: object

    def __call__(self, layers, obs):
        return self.policy.apply(layers, obs)
