"""A training preset timed at its own size: its episodes alone and its whole generation."""

from __future__ import annotations

import jax

from shaper import settings as settings_lib
from shaper import training
from shaper.bench.common import Settings, log, time_first_and_steady
from shaper.bench.mjx import timed_episodes


def training_records(preset: str, settings: Settings) -> list:
    """Two records at an evolve.py preset's own size, side by side: its episodes alone
    (MjxBackend.episodes with its policy, rules, P agents x E shared episodes of its length, the
    genomes of its strategy's first ask) and its whole generation (training.make_generation:
    ask, those episodes, score, tell), each timed as the bench's other kinds are (first call,
    then the median of `settings.repeats`). Rates in control steps of the episodes."""
    config = settings_lib.preset_config(preset).replace(backend="mjx")
    trainer = training.Trainer(config)
    backend, policy = trainer.backend, trainer.policy
    agents, episodes, steps = (config.strategy.population, config.episodes_per_agent,
                               config.episode_steps)
    sims, substeps = agents * episodes, trainer.scene.physics.substeps
    state = trainer.init()
    k_ask, keys = trainer.generation_keys(0)
    params, _ = trainer.strategy.ask(k_ask, state.strategy)
    base = {"backend": "mjx", "sims": sims, "population": agents, "episodes": episodes,
            "steps": steps, "substeps": substeps, "preset": preset,
            "device": jax.devices()[0].device_kind, "devices": len(jax.devices()),
            "shapes": list(trainer.scene.shapes)}
    records = [dict(base, kind=f"training:{preset}:episodes",
                    **timed_episodes(backend, policy, params, keys, steps, settings.repeats,
                                     settings.profile))]
    generation, states = training.make_generation([trainer], backend), [state]

    def one_generation():
        states[0] = generation(states)[0][0]
        return states[0]

    record = dict(base, kind=f"training:{preset}:generation",
                  **time_first_and_steady(one_generation, sims * steps, substeps,
                                          settings.repeats))
    record.pop("last")
    records.append(record)
    for r in records:
        log(f"mjx {r['kind']}: {r['steps_per_second']:,.0f} steps/s "
            f"({r['physics_steps_per_second']:,.0f} physics), compile {r['compile_seconds']:.1f} s")
    return records


def training_or_error(preset: str, settings: Settings) -> list:
    """training_records, or where it fails one record that says why (the bench goes on)."""
    log(f"mjx training: the {preset} preset's episodes and generation ...")
    try:
        return training_records(preset, settings)
    except Exception as e:
        record = {"backend": "mjx", "kind": f"training:{preset}", "sims": 0,
                  "error": f"{type(e).__name__}: {str(e)[:2000]}"}
        log(f"mjx training: failed: {record['error'][:300]}")
        return [record]
