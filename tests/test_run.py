"""The training loop: determinism, bad input, sweeps, settings, and that it learns."""

import json
import re

import numpy as np
import pytest

from shaper import checkpoints, files, metrics, rules, scene, settings, sweeps, training

from helpers import lowerings
from run_helpers import ROOT, TINY, evolve_module, evolve_script, final, rows


@pytest.mark.slow
def test_same_seed_same_run(tmp_path):
    config = settings.RunConfig.of(**TINY)
    drawn = []
    training.train(config, tmp_path / "a", progress=False, refresh_plot=drawn.append)
    training.train(config, tmp_path / "b", progress=False)
    assert rows(tmp_path / "a") == rows(tmp_path / "b")
    a, b = final(tmp_path / "a"), final(tmp_path / "b")
    np.testing.assert_array_equal(a["population"], b["population"])
    champion = json.loads((tmp_path / "a" / "champion.json").read_text())
    assert champion["generation"] == 4 and champion["run"]["strategy"]["population"] == 6
    # A milestone switch saved the whole population.
    assert (tmp_path / "a" / "checkpoints" / "switch_00002.npz").exists()
    # The plot is refreshed after the checkpointed generations: 2 (a checkpoint and a switch),
    # 3 (a switch) and 4 (the last).
    assert drawn == [tmp_path / "a"] * 3
    other = settings.RunConfig.of(**{**TINY, "seed": 1})
    training.train(other, tmp_path / "c", progress=False)
    assert not np.array_equal(final(tmp_path / "c")["population"], a["population"])


@pytest.mark.slow
@pytest.mark.parametrize("strategy", ["ga", "openes"])
def test_every_checkpoint_names_its_best_agent(tmp_path, strategy):
    # evaluate.py --checkpoint replays a checkpoint's best agent, also of a run cut short; an
    # evosax strategy keeps only its distribution, so the checkpoint saves the generation's
    # population and scores beside it. The last checkpoint's best is the run's champion.
    config = settings.RunConfig.of(**{**TINY, "strategy": strategy, "curriculum": "single"})
    training.train(config, tmp_path, progress=False)
    champion = checkpoints.load_champion(tmp_path)
    latest = checkpoints.load_champion(tmp_path / "checkpoints" / "latest.json")
    np.testing.assert_array_equal(latest.genome, champion.genome)
    early = checkpoints.load_champion(tmp_path / "checkpoints" / "gen_00002.json")
    assert early.generation == 2 and early.genome.shape == champion.genome.shape
    assert early.config == champion.config
    if strategy == "openes":   # a checkpoint from before populations were saved: the mean
        path = tmp_path / "checkpoints" / "latest.npz"
        with np.load(path) as z:
            kept = {k: z[k] for k in z.files if k not in ("population", "scores")}
        np.savez(path, **kept)
        np.testing.assert_array_equal(checkpoints.load_champion(path.with_suffix(".json")).genome,
                                      kept[checkpoints.ES_MEAN])


@pytest.mark.slow
@pytest.mark.parametrize("flags, named", [
    (["--population", "1"], "population=1"),
    # The GA's own settings (the bare run's preset on a CPU is OpenAI-ES, which has no parents).
    (["--strategy", "ga", "--population", "8", "--parents", "8"], "parents=8"),
    (["--generations", "0"], "generations=0"),
    (["--strategy", "ga", "--crossover", "twopoint"], "crossover='twopoint'"),
    (["--strategy", "pso"], "strategy='pso'"),
    (["--schedule", "300,x"], "300,x"),
    (["--backend", "tpu"], "backend='tpu'"),
    # Every agent of every generation blew up at this rate: refused, with the valid range.
    (["--max-joint-rate", "1e9"], "--max-joint-rate=1000000000.0: must be in (0, 20]"),
])
def test_bad_input_one_line_exit_2(tmp_path, flags, named):
    out = tmp_path / "run"
    result = evolve_script(*flags, "--out", str(out))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and named in lines[0], result.stderr
    assert not out.exists()


@pytest.mark.slow
def test_learns_under_the_contact_table(tmp_path):
    # A few generations on short episodes of the recipe that defends (OpenAI-ES on a tanh
    # network, RESULTS.md section 2c), then the champion and random networks of its kind meet
    # the same 24 held-out episodes: the champion scores above three quarters of them, a bar a
    # random network clears one time in four. Checked over seeds 0-2 (mujoco 4.1.0): champions
    # -44, -65 and -129 against a 75th percentile of -366. (The paper's linear network and GA
    # cleared it for seeds 1 and 2 but not 0, so that claim is not made here.)
    import jax
    from shaper import policy as policy_lib
    config = settings.RunConfig.of(population=16, generations=20, episode_steps=600,
                                episodes_per_agent=2, curriculum="single", single_table="contact",
                                strategy="openes", sigma=0.1, learning_rate=0.05,
                                observation="sincos_intercept", frame="cannon",
                                obs_scaling="metric", activation="tanh", hidden=(32,), biases=True)
    trainer, _ = training.train(config, tmp_path / "learn", progress=False)
    champion = checkpoints.load_champion(tmp_path / "learn")
    random_networks = policy_lib.init_population(trainer.policy_config, jax.random.key(5), 16)
    keys = jax.random.split(jax.random.key(777), 24)
    table = trainer.tables[0]
    held_out = lambda genomes: np.asarray(trainer.backend.run(
        trainer.policy, genomes, keys, 600).score(table)).mean(axis=1)
    champion_score = held_out(champion.genome[None])[0]
    random_scores = held_out(random_networks)
    assert champion_score > np.percentile(random_scores, 75), (champion_score, random_scores)


@pytest.mark.slow
def test_runs_stepped_together_equal_runs_alone(tmp_path):
    # Two runs of different seeds, populations and curricula in one batched call: each one's
    # generations are exactly those it has alone, and a cut sweep resumes to the same end.
    a = settings.RunConfig.of(**TINY)
    b = settings.RunConfig.of(**{**TINY, "seed": 1, "population": 4, "curriculum": "single"})
    training.train_many([a, b], [tmp_path / "sa", tmp_path / "sb"], progress=False)
    training.train(a, tmp_path / "a", progress=False)
    training.train(b, tmp_path / "b", progress=False)
    for x in "ab":
        assert rows(tmp_path / f"s{x}") == rows(tmp_path / x)
        np.testing.assert_array_equal(final(tmp_path / f"s{x}")["population"],
                                      final(tmp_path / x)["population"])
    assert not np.array_equal(final(tmp_path / "sa")["scores"][:4], final(tmp_path / "sb")["scores"])
    cut = [tmp_path / "ca", tmp_path / "cb"]
    training.train_many([a, b], cut, progress=False, stop_after=2)
    training.train_many([None, None], cut, resume=True, progress=False)
    assert rows(cut[1]) == rows(tmp_path / "b")


def test_runs_that_cannot_share_a_call_are_refused(tmp_path):
    a = settings.RunConfig.of(**TINY)
    with pytest.raises(settings.UsageError, match="episode-steps"):
        training.train_many([a, settings.RunConfig.of(**{**TINY, "episode_steps": 60})],
                       [tmp_path / "a", tmp_path / "b"], progress=False)
    assert not (tmp_path / "a").exists()


@pytest.mark.slow
def test_sweep_cli_names_runs_and_resumes(tmp_path):
    out = tmp_path / "sweep"
    flags = ["--preset", "cpu", "--population", "4", "--parents", "2", "--episode-steps", "60",
             "--schedule", "1,1,1", "--backend", "cpu", "--no-progress"]
    result = evolve_script(*flags, "--seeds", "2", "--vary", "crossover=uniform,average", "--out", str(out))
    assert result.returncode == 0, result.stderr
    names = json.loads((out / "sweep.json").read_text())["runs"]
    assert names == ["crossover=uniform-seed=0", "crossover=uniform-seed=1",
                     "crossover=average-seed=0", "crossover=average-seed=1"]
    assert all((out / n / "champion.json").exists() for n in names)
    assert json.loads((out / names[3] / "config.json").read_text())["strategy"]["crossover"] == "average"
    result = evolve_script("--resume", str(out), "--no-progress")   # all done: nothing to redo
    assert result.returncode == 0, result.stderr
    for bad, named in ((["--vary", "crossover=twopoint"], "crossover='twopoint'"),
                       (["--vary", "colour=red"], "'colour'"), (["--seeds", "0"], "--seeds=0")):
        result = evolve_script(*flags, *bad, "--out", str(tmp_path / "bad"))
        assert result.returncode == 2 and named in result.stderr, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()


@pytest.mark.slow
def test_cpu_generations_compile_once():
    # On the cpu backend a generation is an ask call, the episode's start and per-step calls
    # (the native loop: its one episode program) and a tell call. Each is compiled once:
    # generation 2 compiled all four again when the first generation's states were not
    # committed to a device and its outputs were.
    for name in ("ga", "openes"):
        trainer = training.Trainer(settings.RunConfig.of(
            backend="cpu", population=4, parents=2, generations=3, episode_steps=8,
            episodes_per_agent=1, curriculum="single", single_table="contact", strategy=name,
            **settings.GENTLE_MUTATION))
        generation = training.make_generation([trainer], trainer.backend)
        with lowerings() as first:
            states, _ = generation([trainer.init()])
        with lowerings() as later:
            for _ in range(2):
                states, _ = generation(states)
        assert int(states[0].generation) == 3
        assert first and later == []


@pytest.mark.slow
def test_generation_of_nan_scores_stops_the_run(tmp_path, monkeypatch, capsys):
    # A backend whose every episode blew up: the run writes that generation's metrics row,
    # no checkpoint, and stops with the generation named and what to check; exit status 1.
    from shaper.sim.cpu import CpuBackend
    real_run = CpuBackend.run

    def nan_run(self, *args, **kw):
        result = real_run(self, *args, **kw)
        counts = np.array(result.counts)
        counts[..., rules.EVENTS.index("nan")] = 1
        return result.replace(counts=counts)

    monkeypatch.setattr(CpuBackend, "run", nan_run)
    out = tmp_path / "run"
    status = evolve_module().main(["--preset", "cpu", "--population", "4", "--parents", "2",
                                    "--generations", "3", "--episode-steps", "20", "--single",
                                    "--backend", "cpu", "--no-progress", "--final-flights", "0",
                                    "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 1, err
    assert "generation 1" in err and "--max-joint-rate" in err, err
    assert [r["generation"] for r in metrics.read_metrics(out / "metrics.csv")] == ["1"]
    assert not (out / "checkpoints" / "latest.json").exists()


@pytest.mark.slow
def test_summary_names_the_target_share_and_the_champions_held_out_flights(tmp_path):
    result = evolve_script("--preset", "cpu", "--population", "4", "--parents", "2",
                     "--episode-steps", "240", "--generations", "1", "--single", "--backend", "cpu",
                     "--no-progress", "--out", str(tmp_path / "r"), final_flights=20)
    assert result.returncode == 0, result.stderr
    share = re.search(r"generation 1, .*, (\d+\.\d)% of its flights to the target wall", result.stdout)
    row = metrics.read_metrics(tmp_path / "r" / "metrics.csv")[-1]
    assert share and float(share.group(1)) == pytest.approx(100 * metrics.outcome_share(row), abs=0.05)
    held = re.search(r"champion held out on (\d+) flights: (.*) \(evaluate", result.stdout)
    assert held and int(held.group(1)) >= 1, result.stdout
    # Each end its own share with its interval, the target wall first.
    ends = re.findall(r"(\d+\.\d)% \[(\d+\.\d)%-(\d+\.\d)%\] ([a-z ]+)", held.group(2))
    assert [e[3] for e in ends] == ["target wall", "goal box", "cannon", "safe wall"]
    for share, lo, hi, _ in ends:
        assert float(lo) <= float(share) <= float(hi)


def test_settings_nest_the_stages_own_and_resolve_their_links_once():
    # A run's settings hold each stage's own config, with that stage's defaults and checks;
    # the links between stages are resolved from them, not copied.
    config = settings.RunConfig.of(substeps=4, **{"curriculum.window": 7, "strategy.population": 8,
                                                   "rules.observation": "intercept"})
    assert config.physics == scene.Physics(substeps=4)
    assert config.strategy_config().plateau_window == 7 == config.curriculum.least_generations
    assert config.replace(window=9).curriculum.least_generations == 9   # follows the window
    assert config.policy_config().inputs == len(rules.OBSERVATIONS["intercept"])
    assert config.policy_config().rate_scale == config.physics.max_joint_rate
    assert config.get("population") == config.get("strategy.population") == 8
    for stage, cls in settings.STAGES.items():
        assert getattr(settings.RunConfig(), stage) == cls()
    # config.json nests the stages; the flat files of earlier runs still load.
    saved = config.to_json()
    assert saved["physics"]["substeps"] == 4 and "substeps" not in saved
    assert settings.RunConfig.from_json(saved) == config
    flat = {settings.short_name(n): v for n, v in config.flat().items()}
    assert settings.RunConfig.from_json(json.loads(json.dumps(flat))) == config
    with pytest.raises(settings.UsageError, match=r"unknown settings \['bogus'\]"):
        settings.RunConfig.from_json({**saved, "bogus": 1})
    # A stage's own check names the run's flag.
    with pytest.raises(settings.UsageError, match=r"^--parents=8: must be an integer with"):
        config.replace(parents=8)
    with pytest.raises(settings.UsageError, match=r"^--window=0: must be an integer >= 1"):
        config.replace(**{"curriculum.window": 0})


def test_settings_by_dotted_name_and_help_shows_the_defaults_used():
    assert sweeps.parse_vary("strategy.eta0=0.05,0.5") == ("strategy.eta0", [0.05, 0.5])
    assert settings.setting_name("curriculum") == "curriculum.mode"
    assert settings.setting_name("goal") == "rules.goal" and settings.setting_name("base-policy") == "policy.base"
    assert settings.setting_name("max-joint-rate") == settings.setting_name("physics.max_joint_rate")
    runs = sweeps.sweep_configs(settings.RunConfig.of(**TINY), [0], [sweeps.parse_vary("strategy.eta0=0.05,0.5")])
    assert {name: c.strategy.eta0 for name, c in runs.items()} == {"strategy.eta0=0.05-seed=0": 0.05,
                                                          "strategy.eta0=0.5-seed=0": 0.5}
    with pytest.raises(settings.UsageError, match="twice"):
        sweeps.sweep_configs(settings.RunConfig.of(**TINY), [0], [sweeps.parse_vary("eta0=0.1"),
                                                               sweeps.parse_vary("strategy.eta0=0.2")])
    evolve = evolve_module()
    _, config = evolve.build_config(evolve.parse_args(
        ["--preset", "paper", "--set", "strategy.mutation=swap", "--set", "rules.count_per_step=true"]))
    assert config.strategy.mutation == "swap" and config.rules.count_per_step
    assert config.strategy.population == 16
    shown = evolve_script("--help").stdout
    assert "(default: presets paper 16, cpu 32, gpu 512, defend 64, goal_cpu 64, goal_gpu 512, goal_strict_cpu 64, goal_strict_gpu 512, original 16)" in " ".join(shown.split())
    assert "None" not in shown


def test_bare_run_picks_the_preset_of_its_backend(monkeypatch):
    # On a CPU the bare run is `defend` (what learns to defend in minutes there); where the
    # backend is mjx on a GPU, `gpu`. Asking for mjx without a GPU is not a GPU run.
    from shaper import sim
    evolve = evolve_module()
    monkeypatch.setattr(sim, "gpu_available", lambda: False)
    preset, config = evolve.build_config(evolve.parse_args([]))
    assert preset == "defend" and config == settings.RunConfig.of(**settings.PRESETS["defend"])
    assert evolve.build_config(evolve.parse_args(["--backend", "mjx"]))[0] == "defend"
    monkeypatch.setattr(sim, "gpu_available", lambda: True)
    preset, config = evolve.build_config(evolve.parse_args([]))
    assert preset == "gpu" and config.strategy.population == 512
    assert evolve.build_config(evolve.parse_args(["--backend", "cpu"]))[0] == "defend"


@pytest.mark.parametrize("model", [None, "<mujoco><worldbody>", "<mujoco><worldbody/></mujoco>"])
def test_missing_or_malformed_model_is_one_line(tmp_path, monkeypatch, capsys, model):
    # Missing, not XML, or a scene without the bodies the code names (a renamed body).
    path = tmp_path / "shaper.xml"
    if model is not None:
        path.write_text(model)
    monkeypatch.setattr(scene, "MODEL_PATH", path)
    out = tmp_path / "run"
    status = evolve_module().main(["--population", "4", "--episode-steps", "30", "--backend", "cpu",
                                   "--no-progress", "--final-flights", "0", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and f"the model '{path}'" in err[0], err
    assert not out.exists()   # the lock it took is given back with its directory


def test_unwritable_out_is_one_line(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    for out, named in ((tmp_path / "file" / "run", "is a file, not a directory"),
                       (tmp_path / "file", "exists and is not a run directory")):
        assert evolve_module().main(["--population", "4", "--no-progress", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and named in err[0], err


def test_goal_gpu_preset_is_docs_champion_3substeps_recipe():
    # Every setting that shapes learning is docs/champion-3substeps's run's (its config.json);
    # only how long it runs and settings its single table leaves unused may differ.
    kept = files.read_config(ROOT / "docs" / "champion-3substeps" / "config.json")
    preset = settings.preset_config("goal_gpu")
    # validation_flights came later: it chooses the champion the run's was chosen by hand.
    unused = {"generations", "curriculum.milestones", "validation_flights"}
    differ = [n for n in settings.NAMES if n not in unused and preset.get(n) != kept.get(n)]
    assert differ == []
    assert preset.generations == 240 <= kept.generations
    assert (preset.validation_flights, kept.validation_flights) == (1000, 0)


def test_docs_champion_is_the_goal_gpu_preset_trained_on_at_6_substeps():
    # docs/champion went on from docs/champion-3substeps's genome: the goal_gpu preset but for
    # the start, the finer step, the smaller learning rate and how long it ran; and the network
    # its start was trained with, so the start loads into it.
    kept = files.read_config(ROOT / "docs" / "champion" / "config.json")
    preset = settings.preset_config("goal_gpu")
    fine = dict(start_from="docs/champion-3substeps", substeps=6, learning_rate=0.01, seed=2,
                generations=80, checkpoint_every=5)
    differ = {n for n in settings.NAMES if preset.get(n) != kept.get(n)}
    assert differ == {settings.setting_name(n) for n in fine} | {"validation_flights"}
    for name, value in fine.items():
        assert kept.get(settings.setting_name(name)) == value, name
    assert kept.start_genome == "best"   # champion-3substeps's champion file: its mean
    from shaper import checkpoints
    assert checkpoints.load_start(kept) is not None


@pytest.mark.parametrize("preset, kept, differ", [("goal_strict_gpu", "goal-strict-gpu", {"seed"}),
                                                  ("goal_strict_cpu", "goal-strict-cpu", set())])
def test_goal_strict_presets_are_their_kept_runs_and_the_goal_recipe_with_a_last_stage(
        preset, kept, differ):
    # docs/goal-strict-{gpu,cpu} are the presets' runs (the gpu one at --seed 2); each preset is
    # its goal preset but for the last stage: the goal_strict table, learning rate 0.01.
    run = files.read_config(ROOT / "docs" / kept / "config.json")
    config = settings.preset_config(preset)
    assert {n for n in settings.NAMES if config.get(n) != run.get(n)} == differ
    goal = settings.preset_config(preset.replace("_strict", ""))
    assert {n for n in settings.NAMES if config.get(n) != goal.get(n)} - {"generations"} == {
        "curriculum.mode", "curriculum.milestones", "curriculum.schedule",
        "strategy.final_learning_rate"}
    assert config.curriculum.milestones == ("goal", "goal_strict")
    assert config.generations == sum(config.curriculum.schedule)
    assert (config.strategy.learning_rate, config.strategy.final_learning_rate) == (0.05, 0.01)


def test_goal_cpu_preset_is_docs_goal_cpus_run():
    # docs/goal-cpu is the preset's run (400 generations, resumed to 490), setting for setting.
    kept = files.read_config(ROOT / "docs" / "goal-cpu" / "config.json")
    preset = settings.preset_config("goal_cpu")
    differ = [n for n in settings.NAMES if preset.get(n) != kept.get(n)]
    # validation_flights came later: it chooses the champion docs/goal-cpu chose by hand.
    assert differ == ["validation_flights"] and preset.generations == 490
    assert (preset.validation_flights, kept.validation_flights) == (1000, 0)
