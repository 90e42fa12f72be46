"""A run that starts from a trained genome (start_from): an evolution strategy's mean, or
every agent of the GA, is that genome; a genome of another network or a path that holds none
is refused before anything is written; a resume needs no start file; and the physics and the
episodes may differ from the start's."""

import json
import shutil

import numpy as np
import pytest

from shaper import checkpoints, files, settings, sweeps, training

from run_helpers import SMALL, evolve_module, final, rows

ES = dict(SMALL, strategy="openes", hidden=(8,))
GA = dict(SMALL, strategy="ga", hidden=(8,))


def saved_champion(run_dir, config) -> np.ndarray:
    """A champion.{npz,json} of `config`'s network in `run_dir`, untrained: a genome (G,) of
    normal draws, unlike any random start (uniform in [-1, 1])."""
    genome = np.random.default_rng(7).normal(size=config.policy_config().n_genes).astype(np.float32)
    run_dir.mkdir(parents=True)
    checkpoints.save_genome(run_dir / "champion", config, genome, score=0.0, generation=1,
                            table="contact")
    return genome


def first_states(configs, outs) -> list:
    """The states fresh runs of `configs` start from, their directories written as evolve.py
    writes them (open_runs, then RunDir.open), no generation run."""
    runs = training.open_runs(configs, outs)
    try:
        return [r.open() for r in runs]
    finally:
        for r in runs:
            r.lock.release()


@pytest.mark.parametrize("strategy", ["openes", "cmaes", "sep_cmaes"])
def test_an_evolution_strategy_starts_with_the_genome_as_its_mean(tmp_path, strategy):
    config = settings.RunConfig.of(**{**ES, "strategy": strategy})
    genome = saved_champion(tmp_path / "champion", config)
    started = config.replace(start_from=str(tmp_path / "champion"))
    state, = first_states([started], [tmp_path / "run"])
    np.testing.assert_array_equal(np.asarray(state.strategy.inner.mean), genome)
    fresh, = first_states([config], [tmp_path / "fresh"])
    assert not np.allclose(np.asarray(fresh.strategy.inner.mean), genome)
    # config.json says where the run started from, and replays it.
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert (saved["start_from"], saved["start_genome"]) == (str(tmp_path / "champion"), "best")
    assert files.read_config(tmp_path / "run" / "config.json") == started


def test_the_ga_starts_with_every_agent_the_genome(tmp_path):
    config = settings.RunConfig.of(**GA)
    genome = saved_champion(tmp_path / "champion", config)
    state, = first_states([config.replace(start_from=str(tmp_path / "champion"))], [tmp_path / "run"])
    population = np.asarray(state.strategy.population)
    assert population.shape == (config.strategy.population, genome.size)
    np.testing.assert_array_equal(population, np.broadcast_to(genome, population.shape))
    fresh, = first_states([config], [tmp_path / "fresh"])
    assert not np.array_equal(np.asarray(fresh.strategy.population)[0], genome)


def test_every_run_of_a_sweep_starts_from_the_genome(tmp_path):
    config = settings.RunConfig.of(**ES)
    genome = saved_champion(tmp_path / "champion", config)
    base = config.replace(start_from=str(tmp_path / "champion"))
    sweep = sweeps.sweep_configs(base, [0, 1], [sweeps.parse_vary("sigma=0.05,0.2")])
    assert len(sweep) == 4
    states = first_states(list(sweep.values()), [tmp_path / name for name in sweep])
    for state in states:
        np.testing.assert_array_equal(np.asarray(state.strategy.inner.mean), genome)


def test_the_flags_set_and_vary_name_the_start():
    evolve = evolve_module()
    _, config = evolve.build_config(evolve.parse_args(
        ["--preset", "defend", "--start-from", "runs/a", "--start-genome", "mean"]))
    assert (config.start_from, config.start_genome) == ("runs/a", "mean")
    _, config = evolve.build_config(evolve.parse_args(["--preset", "defend", "--set", "start_from=runs/b"]))
    assert config.start_from == "runs/b" and config.start_genome == "best"
    _, bare = evolve.build_config(evolve.parse_args(["--preset", "defend", "--set", "start_from=none"]))
    assert bare.start_from is None
    assert settings.parse_value("start_from", "none") is None
    assert sweeps.parse_vary("start-from=runs/a,runs/b") == ("start-from", ["runs/a", "runs/b"])
    assert settings.RunConfig.from_json(config.to_json()) == config
    # A genome to pick needs a place to pick it from; a path is text.
    with pytest.raises(settings.UsageError, match=r"^--start-genome='mean': .*--start-from"):
        settings.RunConfig.of(start_genome="mean")
    with pytest.raises(settings.UsageError, match=r"^--start-genome='worst': choose one of \('best', 'mean'\)"):
        settings.RunConfig.of(start_from="runs/a", start_genome="worst")
    with pytest.raises(settings.UsageError, match=r"^--start-from=3: give a path"):
        settings.RunConfig.of(start_from=3)


@pytest.mark.parametrize("change, named", [
    ({"hidden": (16,)}, "its network has hidden=(8,) but this run asks for (16,)"),
    ({"activation": "tanh"}, "its network has activation='linear' but this run asks for 'tanh'"),
    ({"observation": "sincos_goal"}, "its network has observation='sincos' but this run asks for 'sincos_goal'"),
])
def test_a_genome_of_another_network_is_refused_before_anything_is_written(tmp_path, change, named):
    config = settings.RunConfig.of(**ES)
    assert config.rules.observation == "sincos" and config.policy.activation == "linear"
    saved_champion(tmp_path / "champion", config)
    other = config.replace(start_from=str(tmp_path / "champion"), **change)
    out = tmp_path / "run"
    with pytest.raises(settings.UsageError) as e:
        training.open_runs([other], [out])
    assert str(e.value).startswith(f"--start-from {str(tmp_path / 'champion')!r}: {named}"), e.value
    assert not out.exists()


def test_a_genome_not_finite_is_refused(tmp_path):
    config = settings.RunConfig.of(**ES)
    genome = saved_champion(tmp_path / "champion", config)
    genome[3] = np.nan
    checkpoints.save_genome(tmp_path / "champion" / "champion", config, genome)
    with pytest.raises(settings.UsageError, match=r"1 of its genome's \d+ weights are not finite"):
        training.open_runs([config.replace(start_from=str(tmp_path / "champion"))], [tmp_path / "run"])
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("where", ["missing", "not_a_run"])
def test_a_path_that_holds_no_champion_is_one_line_naming_it(tmp_path, capsys, where):
    start = tmp_path / where
    if where == "not_a_run":
        start.mkdir()
    out = tmp_path / "run"
    status = evolve_module().main(["--preset", "defend", "--population", "4", "--backend", "cpu",
                                   "--start-from", str(start), "--no-progress",
                                   "--final-flights", "0", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1, err
    assert err[0].startswith(f"evolve.py: error: --start-from {str(start)!r}: ") and (
        "give a run directory, its champion.json or a checkpoint .json" in err[0]), err
    assert not out.exists()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A run directory of an evolution strategy trained 2 generations at 2 substeps (its
    champion, its checkpoints with the distribution's mean)."""
    out = tmp_path_factory.mktemp("start") / "trained"
    training.train(settings.RunConfig.of(**{**ES, "generations": 2}, substeps=2), out, progress=False)
    return out


@pytest.mark.slow
def test_a_resume_of_a_started_run_needs_no_start_file(trained, tmp_path):
    start = tmp_path / "start"
    shutil.copytree(trained, start)
    config = settings.RunConfig.of(**{**ES, "generations": 3}, substeps=2, start_from=str(start),
                                   start_genome="mean")
    training.train(config, tmp_path / "whole", progress=False)
    training.train(config, tmp_path / "cut", progress=False, stop_after=1)
    start.rename(tmp_path / "moved")
    with pytest.raises(settings.UsageError, match="does not exist"):   # gone for a fresh run
        training.train(config, tmp_path / "again", progress=False)
    training.train(None, tmp_path / "cut", resume=True, progress=False)
    assert rows(tmp_path / "cut") == rows(tmp_path / "whole")
    np.testing.assert_array_equal(final(tmp_path / "cut")[checkpoints.ES_MEAN],
                                  final(tmp_path / "whole")[checkpoints.ES_MEAN])


@pytest.mark.slow
def test_a_start_trained_under_other_physics_and_episodes_goes_on(trained, tmp_path):
    # The point of a warm start: a champion of 2 substeps and 40-step episodes trains on at 4
    # substeps and 60 steps, starting from its mean.
    mean = checkpoints.load_champion(trained, "mean").genome
    config = settings.RunConfig.of(**{**ES, "episode_steps": 60, "generations": 2}, substeps=4,
                                   start_from=str(trained), start_genome="mean")
    state, = first_states([config], [tmp_path / "first"])
    np.testing.assert_array_equal(np.asarray(state.strategy.inner.mean), mean)
    training.train(config, tmp_path / "fine", progress=False)
    champion = checkpoints.load_champion(tmp_path / "fine")
    assert champion.config.physics.substeps == 4 and champion.config.episode_steps == 60
    assert champion.config.start_from == str(trained)
    assert [int(r["generation"]) for r in rows(tmp_path / "fine")] == [1, 2]
