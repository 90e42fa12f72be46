"""The training loop: determinism, resume, bad input, and that it learns."""

import importlib.util
import json
import os
import pathlib
import signal
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from shaper import rules, rundir, settings, sweeps, training

from helpers import lowerings

ROOT = pathlib.Path(__file__).resolve().parent.parent
TINY = dict(population=6, parents=2, generations=4, episode_steps=120, curriculum="schedule",
            schedule=(2, 1, 1), window=2, checkpoint_every=2)
# Smaller still, for the run-directory tests: what they check does not need learning.
SMALL = dict(population=4, parents=2, generations=5, episode_steps=40, curriculum="single",
             window=2, checkpoint_every=2, backend="cpu")


def rows(path):
    """metrics.csv rows without the wall-clock columns."""
    skip = {"wall_seconds", "steps_per_second", "physics_steps_per_second"}
    return [{k: v for k, v in r.items() if k not in skip} for r in rundir.read_metrics(path / "metrics.csv")]


def final(path):
    with np.load(path / "checkpoints" / "latest.npz") as z:
        return {k: z[k] for k in z.files}


def assert_same_final(a, b):
    """The same latest checkpoint arrays, every one."""
    fa, fb = final(a), final(b)
    assert sorted(fa) == sorted(fb)
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


def test_same_seed_same_run(tmp_path):
    config = settings.RunConfig(**TINY)
    drawn = []
    training.train(config, tmp_path / "a", progress=False, refresh_plot=drawn.append)
    training.train(config, tmp_path / "b", progress=False)
    assert rows(tmp_path / "a") == rows(tmp_path / "b")
    a, b = final(tmp_path / "a"), final(tmp_path / "b")
    np.testing.assert_array_equal(a["population"], b["population"])
    champion = json.loads((tmp_path / "a" / "champion.json").read_text())
    assert champion["generation"] == 4 and champion["run"]["population"] == 6
    # A milestone switch saved the whole population.
    assert (tmp_path / "a" / "checkpoints" / "switch_00002.npz").exists()
    # The plot is refreshed after the checkpointed generations: 2 (a checkpoint and a switch),
    # 3 (a switch) and 4 (the last).
    assert drawn == [tmp_path / "a"] * 3
    other = settings.RunConfig(**{**TINY, "seed": 1})
    training.train(other, tmp_path / "c", progress=False)
    assert not np.array_equal(final(tmp_path / "c")["population"], a["population"])


@pytest.mark.parametrize("strategy", ["ga", "openes"])
def test_every_checkpoint_names_its_best_agent(tmp_path, strategy):
    # evaluate.py --checkpoint replays a checkpoint's best agent, also of a run cut short; an
    # evosax strategy keeps only its distribution, so the checkpoint saves the generation's
    # population and scores beside it. The last checkpoint's best is the run's champion.
    config = settings.RunConfig(**{**TINY, "strategy": strategy, "curriculum": "single"})
    training.train(config, tmp_path, progress=False)
    champion = rundir.load_champion(tmp_path)
    latest = rundir.load_champion(tmp_path / "checkpoints" / "latest.json")
    np.testing.assert_array_equal(latest.genome, champion.genome)
    early = rundir.load_champion(tmp_path / "checkpoints" / "gen_00002.json")
    assert early.generation == 2 and early.genome.shape == champion.genome.shape
    assert early.config == champion.config
    if strategy == "openes":   # a checkpoint from before populations were saved: the mean
        path = tmp_path / "checkpoints" / "latest.npz"
        with np.load(path) as z:
            kept = {k: z[k] for k in z.files if k not in ("population", "scores")}
        np.savez(path, **kept)
        np.testing.assert_array_equal(rundir.load_champion(path.with_suffix(".json")).genome,
                                      kept[rundir.ES_MEAN])


def test_resume_equals_uninterrupted(tmp_path):
    config = settings.RunConfig(**TINY)
    training.train(config, tmp_path / "whole", progress=False)
    training.train(config, tmp_path / "cut", progress=False, stop_after=3)
    # A kill between the metrics row and the checkpoint: the row of generation 3 is there
    # but the checkpoint is of generation 2. The resume drops the row and redoes it.
    ckpt = tmp_path / "cut" / "checkpoints"
    for ext in ("npz", "json"):
        (ckpt / f"gen_00002.{ext}").replace(ckpt / f"latest.{ext}")
    assert len(rows(tmp_path / "cut")) == 3
    training.train(config, tmp_path / "cut", resume=True, progress=False)
    assert rows(tmp_path / "cut") == rows(tmp_path / "whole")
    np.testing.assert_array_equal(final(tmp_path / "cut")["population"],
                                  final(tmp_path / "whole")["population"])


def _evolve(*args, final_flights=0, **kw):
    """scripts/evolve.py in a subprocess; by default without the champion's closing held-out
    flights (what these tests check does not need them)."""
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "evolve.py"), *args,
                           "--final-flights", str(final_flights)],
                          capture_output=True, text=True, cwd=ROOT, **kw)


def test_kill_9_then_resume(tmp_path):
    flags = ["--preset", "cpu", "--population", "6", "--parents", "2", "--generations", "6",
             "--episode-steps", "120", "--schedule", "2,2,2", "--window", "2", "--no-progress",
             "--backend", "cpu"]
    whole = tmp_path / "whole"
    assert _evolve(*flags, "--out", str(whole)).returncode == 0
    cut = tmp_path / "cut"
    proc = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "evolve.py"), *flags, "--out", str(cut)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline:
        meta = cut / "checkpoints" / "latest.json"
        if meta.exists() and json.loads(meta.read_text())["generation"] >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = json.loads((cut / "checkpoints" / "latest.json").read_text())["generation"]
    assert 2 <= done <= 6
    result = _evolve("--resume", str(cut), "--no-progress")
    assert result.returncode == 0, result.stderr
    assert rows(cut) == rows(whole)
    np.testing.assert_array_equal(final(cut)["population"], final(whole)["population"])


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
    result = _evolve(*flags, "--out", str(out))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and named in lines[0], result.stderr
    assert not out.exists()


def test_bad_resume_and_out_leave_files_alone(tmp_path):
    config = settings.RunConfig(**TINY)
    training.train(config, tmp_path / "a", progress=False)
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "a").rglob("*")}
    result = _evolve("--resume", str(tmp_path / "a"), "--population", "8")
    assert result.returncode == 2 and "population=6" in result.stderr
    result = _evolve("--out", str(tmp_path / "a"))
    assert result.returncode == 2 and "--resume" in result.stderr
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "a").rglob("*")} == before
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("mine")
    result = _evolve("--out", str(tmp_path / "notes"))
    assert result.returncode == 2 and "not a run" in result.stderr
    assert (tmp_path / "notes" / "todo.txt").read_text() == "mine"
    result = _evolve("--resume", str(tmp_path / "notes"))
    assert result.returncode == 2 and "not a run" in result.stderr


def test_learns_under_the_contact_table(tmp_path):
    # A few generations on short episodes, then the champion and the random first population
    # meet the same 24 held-out episodes: the champion scores above three quarters of the
    # random agents, a bar a random agent clears one time in four. (Chosen after an ad-hoc
    # check over seeds 0-4, where every champion cleared it; with 6 held-out
    # episodes and a margin of 100 over their mean, the outcome depended on the seed.)
    import jax
    # The paper's inputs: with 'sincos' (the default since) the bar was cleared by seed 1 and
    # not by seed 0 in a check on the new scene, so that claim is not made here.
    config = settings.RunConfig(population=16, parents=4, generations=20, episode_steps=600,
                           episodes_per_agent=2, curriculum="single", single_table="contact",
                           window=50, observation="paper", **settings.GENTLE_MUTATION)
    trainer, _ = training.train(config, tmp_path / "learn", progress=False)
    champion = rundir.load_champion(tmp_path / "learn")
    random_population = trainer.init().strategy.population
    keys = jax.random.split(jax.random.key(777), 24)
    table = trainer.tables[0]
    held_out = lambda genomes: np.asarray(trainer.backend.run(
        trainer.policy, genomes, keys, 600).score(table)).mean(axis=1)
    champion_score = held_out(champion.genome[None])[0]
    random_scores = held_out(random_population)
    assert champion_score > np.percentile(random_scores, 75), (champion_score, random_scores)


def test_runs_stepped_together_equal_runs_alone(tmp_path):
    # Two runs of different seeds, populations and curricula in one batched call: each one's
    # generations are exactly those it has alone, and a cut sweep resumes to the same end.
    a = settings.RunConfig(**TINY)
    b = settings.RunConfig(**{**TINY, "seed": 1, "population": 4, "curriculum": "single"})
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
    a = settings.RunConfig(**TINY)
    with pytest.raises(settings.UsageError, match="episode-steps"):
        training.train_many([a, settings.RunConfig(**{**TINY, "episode_steps": 60})],
                       [tmp_path / "a", tmp_path / "b"], progress=False)
    assert not (tmp_path / "a").exists()


def test_sweep_cli_names_runs_and_resumes(tmp_path):
    out = tmp_path / "sweep"
    flags = ["--preset", "cpu", "--population", "4", "--parents", "2", "--episode-steps", "60",
             "--schedule", "1,1,1", "--backend", "cpu", "--no-progress"]
    result = _evolve(*flags, "--seeds", "2", "--vary", "crossover=uniform,average", "--out", str(out))
    assert result.returncode == 0, result.stderr
    names = json.loads((out / "sweep.json").read_text())["runs"]
    assert names == ["crossover=uniform-seed=0", "crossover=uniform-seed=1",
                     "crossover=average-seed=0", "crossover=average-seed=1"]
    assert all((out / n / "champion.json").exists() for n in names)
    assert json.loads((out / names[3] / "config.json").read_text())["crossover"] == "average"
    result = _evolve("--resume", str(out), "--no-progress")   # all done: nothing to redo
    assert result.returncode == 0, result.stderr
    for bad, named in ((["--vary", "crossover=twopoint"], "crossover='twopoint'"),
                       (["--vary", "colour=red"], "'colour'"), (["--seeds", "0"], "--seeds=0")):
        result = _evolve(*flags, *bad, "--out", str(tmp_path / "bad"))
        assert result.returncode == 2 and named in result.stderr, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()


def test_cpu_generations_compile_once():
    # On the cpu backend a generation is an ask call, the episode's start and per-step calls
    # (the native loop: its one episode program) and a tell call. Each is compiled once:
    # generation 2 compiled all four again when the first generation's states were not
    # committed to a device and its outputs were.
    for name in ("ga", "openes"):
        trainer = training.Trainer(settings.RunConfig(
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


def _evolve_module():
    """scripts/evolve.py as a module, to run its main() in this process (with a fake backend)."""
    spec = importlib.util.spec_from_file_location("evolve", ROOT / "scripts" / "evolve.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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
    status = _evolve_module().main(["--preset", "cpu", "--population", "4", "--parents", "2",
                                    "--generations", "3", "--episode-steps", "20", "--single",
                                    "--backend", "cpu", "--no-progress", "--final-flights", "0",
                                    "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 1, err
    assert "generation 1" in err and "--max-joint-rate" in err, err
    assert [r["generation"] for r in rundir.read_metrics(out / "metrics.csv")] == ["1"]
    assert not (out / "checkpoints" / "latest.json").exists()


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _garble(path):
    path.write_bytes(np.random.default_rng(0).bytes(max(path.stat().st_size, 64)))


def test_damaged_checkpoint_resumes_from_the_newest_intact(tmp_path, capsys):
    # A run cut after generation 3 (latest: 3, gen_00002 on disk) whose latest checkpoint is
    # then damaged: the resume starts from gen_00002, says so, redoes generation 3 and ends
    # as the untouched run does.
    config = settings.RunConfig(**SMALL)
    training.train(config, tmp_path / "whole", progress=False)
    for name, damage, file in (("truncated", _truncate, "latest.npz"),
                               ("garbled", _garble, "latest.npz"),
                               ("garbled-json", _garble, "latest.json")):
        cut = tmp_path / name
        training.train(config, cut, progress=False, stop_after=3)
        damage(cut / "checkpoints" / file)
        capsys.readouterr()
        training.train(config, cut, resume=True, progress=False)
        err = capsys.readouterr().err
        assert "latest" in err and "resuming from gen_00002 (generation 2)" in err, err
        assert rows(cut) == rows(tmp_path / "whole"), name
        assert_same_final(cut, tmp_path / "whole")
    # Nothing intact: a UsageError naming the directory, and no file written.
    for path in (cut / "checkpoints").glob("*.npz"):
        _garble(path)
    before = (cut / "metrics.csv").read_bytes()
    with pytest.raises(settings.UsageError, match=f"no intact checkpoint in '{cut / 'checkpoints'}'"):
        training.train(config, cut, resume=True, progress=False)
    assert (cut / "metrics.csv").read_bytes() == before


def test_one_writer_per_run_dir(tmp_path):
    config = settings.RunConfig(**SMALL)
    out = tmp_path / "run"
    training.train(config, out, progress=False, stop_after=2)
    holder = rundir.RunLock(out)
    holder.acquire()
    with pytest.raises(settings.UsageError, match=f"pid {os.getpid()} on"):
        training.train(config, out, resume=True, progress=False)
    holder.release()
    # Another process holds it: evolve.py names it and exits 2. Killed with SIGKILL, it
    # leaves run.lock behind, which blocks nothing.
    take = ("import sys, time; from shaper import rundir; rundir.RunLock(sys.argv[1]).acquire(); "
            "print('locked', flush=True); time.sleep(300)")
    proc = subprocess.Popen([sys.executable, "-c", take, str(out)], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert proc.stdout.readline().strip() == "locked"
        result = _evolve("--resume", str(out), "--no-progress")
        assert result.returncode == 2 and f"pid {proc.pid} on" in result.stderr, result.stderr
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert (out / "run.lock").exists()
    training.train(config, out, resume=True, progress=False)
    assert rows(out)[-1]["generation"] == "5"
    # A sweep locks each of its runs: one held refuses them all and leaves none locked.
    holder = rundir.RunLock(tmp_path / "b")
    holder.acquire()
    with pytest.raises(settings.UsageError, match=f"'{tmp_path / 'b'}' is in use"):
        training.open_runs([config, config], [tmp_path / "a", tmp_path / "b"])
    holder.release()
    rundir.RunLock(tmp_path / "a").acquire()


def test_resume_extends_a_finished_run(tmp_path):
    # A finished 4-generation run resumed to 6 is the 6-generation run of the same seed.
    short = settings.RunConfig(**{**SMALL, "generations": 4})
    longer = settings.RunConfig(**{**SMALL, "generations": 6})
    training.train(short, tmp_path / "ext", progress=False)
    training.train(longer, tmp_path / "ext", resume=True, progress=False)
    training.train(longer, tmp_path / "fresh", progress=False)
    assert rows(tmp_path / "ext") == rows(tmp_path / "fresh")
    assert_same_final(tmp_path / "ext", tmp_path / "fresh")
    assert json.loads((tmp_path / "ext" / "config.json").read_text())["generations"] == 6
    assert json.loads((tmp_path / "ext" / "champion.json").read_text())["generation"] == 6
    np.testing.assert_array_equal(rundir.load_champion(tmp_path / "ext").genome,
                                  rundir.load_champion(tmp_path / "fresh").genome)
    # Shortening, or any other setting, is refused by name.
    for bad, named in (({"generations": 5}, "generations=5"), ({"generations": 8, "seed": 1}, "seed=0")):
        with pytest.raises(settings.UsageError, match=named):
            training.train(settings.RunConfig(**{**SMALL, **bad}), tmp_path / "ext", resume=True, progress=False)
    # In schedule mode the last milestone grows: 2,1,1 extended by 2 is the run of 2,1,3.
    sched = dict(SMALL, curriculum="schedule", schedule=(2, 1, 1), generations=4)
    training.train(settings.RunConfig(**sched), tmp_path / "sched", progress=False)
    result = _evolve("--resume", str(tmp_path / "sched"), "--generations", "6", "--no-progress")
    assert result.returncode == 0, result.stderr
    stored = json.loads((tmp_path / "sched" / "config.json").read_text())
    assert (stored["generations"], stored["schedule"]) == (6, [2, 1, 3])
    training.train(settings.RunConfig(**{**sched, "schedule": (2, 1, 3), "generations": 6}),
              tmp_path / "sched-fresh", progress=False)
    assert rows(tmp_path / "sched") == rows(tmp_path / "sched-fresh")
    assert_same_final(tmp_path / "sched", tmp_path / "sched-fresh")


def test_checkpoints_keep_the_generations_best_agents(tmp_path):
    # Not the whole population: its best CHECKPOINT_AGENTS, best first; the champion is the first.
    config = settings.RunConfig(**{**TINY, "population": rundir.CHECKPOINT_AGENTS + 4, "parents": 4,
                              "generations": 2, "curriculum": "single", "strategy": "openes"})
    training.train(config, tmp_path, progress=False)
    kept = final(tmp_path)
    assert kept["population"].shape == (rundir.CHECKPOINT_AGENTS, config.policy_config().n_genes)
    assert np.all(np.diff(kept["scores"]) <= 0)
    np.testing.assert_array_equal(rundir.load_champion(tmp_path).genome, kept["population"][0])
    # An evolution strategy's mean replays too; a GA has none, and says so.
    mean = rundir.load_champion(tmp_path, genome="mean")
    np.testing.assert_array_equal(mean.genome, kept[rundir.ES_MEAN])
    ga = settings.RunConfig(**{**TINY, "generations": 1, "curriculum": "single"})
    training.train(ga, tmp_path / "ga", progress=False)
    with pytest.raises(settings.UsageError, match="keeps no distribution mean"):
        rundir.load_champion(tmp_path / "ga", genome="mean")


def test_summary_names_the_target_share_and_the_champions_held_out_flights(tmp_path):
    result = _evolve("--preset", "cpu", "--population", "4", "--parents", "2",
                     "--episode-steps", "240", "--generations", "1", "--single", "--backend", "cpu",
                     "--no-progress", "--out", str(tmp_path / "r"), final_flights=20)
    assert result.returncode == 0, result.stderr
    share = re.search(r"generation 1, .*, (\d+\.\d)% of its flights to the target wall", result.stdout)
    row = rundir.read_metrics(tmp_path / "r" / "metrics.csv")[-1]
    assert share and float(share.group(1)) == pytest.approx(100 * rundir.outcome_share(row), abs=0.05)
    held = re.search(r"champion held out: (\d+\.\d)% \[(\d+\.\d)%-(\d+\.\d)%\] of (\d+) flights",
                     result.stdout)
    assert held, result.stdout
    share, lo, hi = map(float, held.groups()[:3])
    assert lo <= share <= hi and int(held.group(4)) >= 1


def test_settings_by_dotted_name_and_help_shows_the_defaults_used():
    assert sweeps.parse_vary("strategy.eta0=0.05,0.5") == ("strategy.eta0", [0.05, 0.5])
    assert settings.setting_name("curriculum.mode") == "curriculum"
    assert settings.setting_name("rules.goal") == "goal" and settings.setting_name("policy.command") == "command"
    assert settings.setting_name("max-joint-rate") == settings.setting_name("physics.max_joint_rate")
    runs = sweeps.sweep_configs(settings.RunConfig(**TINY), [0], [sweeps.parse_vary("strategy.eta0=0.05,0.5")])
    assert {name: c.eta0 for name, c in runs.items()} == {"strategy.eta0=0.05-seed=0": 0.05,
                                                          "strategy.eta0=0.5-seed=0": 0.5}
    with pytest.raises(settings.UsageError, match="twice"):
        sweeps.sweep_configs(settings.RunConfig(**TINY), [0], [sweeps.parse_vary("eta0=0.1"),
                                                               sweeps.parse_vary("strategy.eta0=0.2")])
    evolve = _evolve_module()
    _, config = evolve.build_config(evolve.parse_args(
        ["--preset", "paper", "--set", "strategy.mutation=swap", "--set", "rules.count_per_step=true"]))
    assert config.mutation == "swap" and config.count_per_step and config.population == 16
    shown = _evolve("--help").stdout
    assert "(default: presets paper 16, cpu 32, gpu 1024, defend 64, original 16)" in " ".join(shown.split())
    assert "None" not in shown


def test_bare_run_picks_the_preset_of_its_backend(monkeypatch):
    # On a CPU the bare run is `defend` (what learns to defend in minutes there); where the
    # backend is mjx on a GPU, `gpu`. Asking for mjx without a GPU is not a GPU run.
    from shaper import sim
    evolve = _evolve_module()
    monkeypatch.setattr(sim, "gpu_available", lambda: False)
    preset, config = evolve.build_config(evolve.parse_args([]))
    assert preset == "defend" and config == settings.RunConfig(**settings.PRESETS["defend"])
    assert evolve.build_config(evolve.parse_args(["--backend", "mjx"]))[0] == "defend"
    monkeypatch.setattr(sim, "gpu_available", lambda: True)
    preset, config = evolve.build_config(evolve.parse_args([]))
    assert preset == "gpu" and config.population == 1024
    assert evolve.build_config(evolve.parse_args(["--backend", "cpu"]))[0] == "defend"
