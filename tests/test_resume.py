"""A run directory that survives: resume after a kill or damage, one writer, extending a
finished run, and the checkpoints a resume reads."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from shaper import checkpoints, metrics, plots, rundir, settings, training

from helpers import script_module
from run_helpers import (ROOT, SMALL, TINY, assert_same_final, evolve_module, evolve_script, final, garble,
                         rows, truncate)


@pytest.mark.slow
def test_resume_equals_uninterrupted(tmp_path):
    config = settings.RunConfig.of(**TINY)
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


@pytest.mark.slow
def test_kill_9_then_resume(tmp_path):
    flags = ["--preset", "cpu", "--population", "6", "--parents", "2", "--generations", "6",
             "--episode-steps", "120", "--schedule", "2,2,2", "--window", "2", "--no-progress",
             "--backend", "cpu"]
    whole = tmp_path / "whole"
    assert evolve_script(*flags, "--out", str(whole)).returncode == 0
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
    result = evolve_script("--resume", str(cut), "--no-progress")
    assert result.returncode == 0, result.stderr
    assert rows(cut) == rows(whole)
    np.testing.assert_array_equal(final(cut)["population"], final(whole)["population"])


@pytest.mark.slow
def test_bad_resume_and_out_leave_files_alone(tmp_path):
    config = settings.RunConfig.of(**TINY)
    training.train(config, tmp_path / "a", progress=False)
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "a").rglob("*")}
    result = evolve_script("--resume", str(tmp_path / "a"), "--population", "8")
    assert result.returncode == 2 and "population=6" in result.stderr
    result = evolve_script("--out", str(tmp_path / "a"))
    assert result.returncode == 2 and "--resume" in result.stderr
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "a").rglob("*")} == before
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("mine")
    result = evolve_script("--out", str(tmp_path / "notes"))
    assert result.returncode == 2 and "not a run" in result.stderr
    assert (tmp_path / "notes" / "todo.txt").read_text() == "mine"
    result = evolve_script("--resume", str(tmp_path / "notes"))
    assert result.returncode == 2 and "not a run" in result.stderr


@pytest.mark.slow
def test_damaged_checkpoint_resumes_from_the_newest_intact(tmp_path, capsys):
    # A run cut after generation 3 (latest: 3, gen_00002 on disk) whose latest checkpoint is
    # then damaged: the resume starts from gen_00002, says so, redoes generation 3 and ends
    # as the untouched run does.
    config = settings.RunConfig.of(**SMALL)
    training.train(config, tmp_path / "whole", progress=False)
    for name, damage, file in (("truncated", truncate, "latest.npz"),
                               ("garbled", garble, "latest.npz"),
                               ("garbled-json", garble, "latest.json")):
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
        garble(path)
    before = (cut / "metrics.csv").read_bytes()
    with pytest.raises(settings.UsageError, match=f"no intact checkpoint in '{cut / 'checkpoints'}'"):
        training.train(config, cut, resume=True, progress=False)
    assert (cut / "metrics.csv").read_bytes() == before


@pytest.mark.slow
def test_resume_on_the_other_cpu_loop_is_said_and_on_another_backend_refused(tmp_path, capsys):
    # The defend preset's rules and inputs (the intercept predictions, the cannon's frame) at
    # SMALL's size: its generations ran on the native loop (where a compiler is, else the
    # batch loop), the resume goes on with the other one, says so, and ends as the run left
    # alone. Each checkpoint and the champion name the engine that made them.
    from shaper import scene, sim
    from shaper.sim import cpu
    config = settings.RunConfig.of(**{**settings.PRESETS["defend"], **SMALL,
                                      "episodes_per_agent": 2})
    training.train(config, tmp_path / "whole", progress=False)
    ran = json.loads((tmp_path / "whole" / "checkpoints" / "latest.json").read_text())["engine"]
    assert ran["backend"] == "cpu" and ran["loop"] in ("native", "batch")
    assert json.loads((tmp_path / "whole" / "champion.json").read_text())["engine"] == ran
    cut = tmp_path / "cut"
    training.train(config, cut, progress=False, stop_after=3)
    other = "batch" if ran["loop"] == "native" else "native"
    if other == "native" and cpu.native.available() is not None:
        pytest.skip("the native loop cannot be had here")
    backend = cpu.CpuBackend(scene.load(config.physics), config.rules, loop=other)
    capsys.readouterr()
    training.train(config, cut, resume=True, progress=False, backend=backend)
    err = capsys.readouterr().err
    assert f"ran on the cpu backend's {ran['loop']} loop, these run on its {other} loop" in err, err
    assert rows(cut) == rows(tmp_path / "whole")
    assert_same_final(cut, tmp_path / "whole")
    assert json.loads((cut / "checkpoints" / "latest.json").read_text())["engine"] == sim.engine(backend)
    # A checkpoint made on another backend (mjx, where backend 'auto' found a GPU): refused
    # before anything is written.
    meta = cut / "checkpoints" / "latest.json"
    meta.write_text(json.dumps({**json.loads(meta.read_text()), "engine": {"backend": "mjx"}}))
    before = {p: p.stat().st_mtime_ns for p in cut.rglob("*") if p.name != "run.lock"}
    with pytest.raises(settings.UsageError, match="ran on the mjx backend, here backend='cpu' is cpu"):
        training.train(config.replace(generations=6), cut, resume=True, progress=False)
    assert {p: p.stat().st_mtime_ns for p in cut.rglob("*") if p.name != "run.lock"} == before


@pytest.mark.slow
def test_one_writer_per_run_dir(tmp_path):
    config = settings.RunConfig.of(**SMALL)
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
        result = evolve_script("--resume", str(out), "--no-progress")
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


@pytest.mark.slow
def test_resume_extends_a_finished_run(tmp_path):
    # A finished 4-generation run resumed to 6 is the 6-generation run of the same seed.
    short = settings.RunConfig.of(**{**SMALL, "generations": 4})
    longer = settings.RunConfig.of(**{**SMALL, "generations": 6})
    training.train(short, tmp_path / "ext", progress=False)
    training.train(longer, tmp_path / "ext", resume=True, progress=False)
    training.train(longer, tmp_path / "fresh", progress=False)
    assert rows(tmp_path / "ext") == rows(tmp_path / "fresh")
    assert_same_final(tmp_path / "ext", tmp_path / "fresh")
    assert json.loads((tmp_path / "ext" / "config.json").read_text())["generations"] == 6
    assert json.loads((tmp_path / "ext" / "champion.json").read_text())["generation"] == 6
    np.testing.assert_array_equal(checkpoints.load_champion(tmp_path / "ext").genome,
                                  checkpoints.load_champion(tmp_path / "fresh").genome)
    # Shortening, or any other setting, is refused by name.
    for bad, named in (({"generations": 5}, "generations=5"), ({"generations": 8, "seed": 1}, "seed=0")):
        with pytest.raises(settings.UsageError, match=named):
            training.train(settings.RunConfig.of(**{**SMALL, **bad}), tmp_path / "ext", resume=True, progress=False)
    # In schedule mode the last milestone grows: 2,1,1 extended by 2 is the run of 2,1,3.
    sched = dict(SMALL, curriculum="schedule", schedule=(2, 1, 1), generations=4)
    training.train(settings.RunConfig.of(**sched), tmp_path / "sched", progress=False)
    result = evolve_script("--resume", str(tmp_path / "sched"), "--generations", "6", "--no-progress")
    assert result.returncode == 0, result.stderr
    stored = json.loads((tmp_path / "sched" / "config.json").read_text())
    assert (stored["generations"], stored["curriculum"]["schedule"]) == (6, [2, 1, 3])
    training.train(settings.RunConfig.of(**{**sched, "schedule": (2, 1, 3), "generations": 6}),
              tmp_path / "sched-fresh", progress=False)
    assert rows(tmp_path / "sched") == rows(tmp_path / "sched-fresh")
    assert_same_final(tmp_path / "sched", tmp_path / "sched-fresh")


@pytest.mark.slow
def test_checkpoints_keep_the_generations_best_agents(tmp_path):
    # Not the whole population: its best CHECKPOINT_AGENTS, best first; the champion is the first.
    config = settings.RunConfig.of(**{**TINY, "population": checkpoints.CHECKPOINT_AGENTS + 4, "parents": 4,
                              "generations": 2, "curriculum": "single", "strategy": "openes"})
    training.train(config, tmp_path, progress=False)
    kept = final(tmp_path)
    assert kept["population"].shape == (checkpoints.CHECKPOINT_AGENTS, config.policy_config().n_genes)
    assert np.all(np.diff(kept["scores"]) <= 0)
    np.testing.assert_array_equal(checkpoints.load_champion(tmp_path).genome, kept["population"][0])
    # An evolution strategy's mean replays too; a GA has none, and says so.
    mean = checkpoints.load_champion(tmp_path, genome="mean")
    np.testing.assert_array_equal(mean.genome, kept[checkpoints.ES_MEAN])
    ga = settings.RunConfig.of(**{**TINY, "generations": 1, "curriculum": "single"})
    training.train(ga, tmp_path / "ga", progress=False)
    with pytest.raises(settings.UsageError, match="keeps no distribution mean"):
        checkpoints.load_champion(tmp_path / "ga", genome="mean")


@pytest.mark.slow
def test_torn_metrics_row_is_dropped_and_redone(tmp_path, capsys):
    # A kill or a full disk mid-row leaves a torn last line of metrics.csv: `1` (the start of
    # row 10,...) or a tail of NULs. The resume drops it, redoes the generation and plots.
    config = settings.RunConfig.of(**{**SMALL, "generations": 3, "episode_steps": 30})
    training.train(config, tmp_path / "whole", progress=False)
    for name, tail in (("one", b"1"), ("nul", b"\0" * 256)):
        cut = tmp_path / name
        training.train(config, cut, progress=False, stop_after=2)
        with open(cut / "metrics.csv", "ab") as f:
            f.write(tail)
        capsys.readouterr()
        training.train(config, cut, resume=True, progress=False,
                       refresh_plot=lambda out: plots.scores_png(out, out / "scores.png"))
        assert "dropped 1 damaged row(s) of metrics.csv" in capsys.readouterr().err
        assert rows(cut) == rows(tmp_path / "whole"), name
        assert (cut / "scores.png").exists()


def test_the_lock_is_checked_before_the_slow_setup(tmp_path, monkeypatch):
    holder = rundir.RunLock(tmp_path / "run")
    holder.acquire()

    def no_setup(*args, **kw):
        raise AssertionError("the trainer was set up before the lock was checked")
    monkeypatch.setattr(training, "Trainer", no_setup)
    with pytest.raises(settings.UsageError, match="is in use"):
        training.open_runs([settings.RunConfig.of(**SMALL)], [tmp_path / "run"])
    holder.release()


def test_resume_refuses_out_and_preset(tmp_path, capsys):
    main = evolve_module().main
    for flags, named in ((["--out", str(tmp_path / "other")], "drop --out"),
                         (["--preset", "cpu"], "drop --preset")):
        assert main(["--resume", str(tmp_path / "run"), *flags, "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and named in err[0], err


@pytest.mark.slow
def test_full_disk_names_the_file_and_keeps_the_checkpoints(tmp_path, monkeypatch, capsys):
    import errno
    out = tmp_path / "run"
    real = checkpoints.atomic_write

    def full_at_generation_2(path, data):
        if path.name == "latest.npz" and (out / "checkpoints" / "latest.json").exists():
            raise OSError(errno.ENOSPC, "No space left on device", str(path) + ".tmp")
        real(path, data)
    monkeypatch.setattr(checkpoints, "atomic_write", full_at_generation_2)
    status = evolve_module().main(["--preset", "cpu", "--population", "4", "--parents", "2",
                                    "--generations", "2", "--episode-steps", "30", "--single",
                                    "--backend", "cpu", "--no-progress", "--final-flights", "0",
                                    "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1, err
    assert "latest.npz.tmp': No space left on device" in err[0] and "--resume" in err[0], err
    assert checkpoints.load_champion(out / "checkpoints" / "latest.json").generation == 1
    monkeypatch.setattr(checkpoints, "atomic_write", real)
    assert evolve_module().main(["--resume", str(out), "--no-progress", "--final-flights", "0"]) == 0
    assert [r["generation"] for r in rows(out)] == ["1", "2"]


@pytest.mark.slow
def test_resume_keeps_rows_written_before_a_newer_event(tmp_path):
    # metrics.csv of a run from before goal_approach: no such column. A resume keeps every
    # row (the newer event counted none in them) and the run goes on to its end.
    short = settings.RunConfig.of(**{**SMALL, "generations": 2})
    longer = settings.RunConfig.of(**{**SMALL, "generations": 3})
    training.train(short, tmp_path / "old", progress=False)
    path = tmp_path / "old" / "metrics.csv"
    lines = path.read_text().splitlines()
    column = lines[0].split(",").index("n_goal_approach")
    drop = lambda line: ",".join(c for i, c in enumerate(line.split(",")) if i != column)
    path.write_text("\n".join(map(drop, lines)) + "\n")
    training.train(longer, tmp_path / "old", resume=True, progress=False)
    kept = metrics.read_metrics(path)
    assert [int(r["generation"]) for r in kept] == [1, 2, 3]
    assert [r["n_goal_approach"] for r in kept[:2]] == ["0", "0"]


def test_champion_script_keeps_a_checkpoints_mean_and_refuses_to_overwrite(tmp_path, capsys):
    # scripts/champion.py: a cut run gets the champion it should have, the genome chosen.
    champion_script = script_module("champion").main
    config = settings.RunConfig.of(**{**TINY, "population": 6, "parents": 2, "generations": 2,
                                      "curriculum": "single", "strategy": "openes"})
    training.train(config, tmp_path / "run", progress=False)
    kept = final(tmp_path / "run")
    out = tmp_path / "kept"
    gen1 = str(tmp_path / "run" / "checkpoints" / "latest.json")
    assert champion_script(["--checkpoint", gen1, "--genome", "mean", "--out", str(out)]) == 0
    mean = checkpoints.load_champion(out)
    np.testing.assert_array_equal(mean.genome, kept[checkpoints.ES_MEAN])
    assert (mean.generation, mean.config) == (2, config)
    assert json.loads((out / "champion.json").read_text())["chosen"] == "mean"
    before = (out / "champion.npz").read_bytes()
    # Again without --replace: refused, the champion untouched; with it, the best agent.
    assert champion_script(["--checkpoint", gen1, "--genome", "best", "--out", str(out)]) == 2
    assert "--replace" in capsys.readouterr().err
    assert (out / "champion.npz").read_bytes() == before
    assert champion_script(["--checkpoint", str(tmp_path / "run"), "--genome", "best",
                            "--out", str(out), "--replace"]) == 0
    np.testing.assert_array_equal(checkpoints.load_champion(out).genome, kept["population"][0])


@pytest.mark.parametrize("name", ["champion", "evaluate"])
def test_scripts_offer_the_genomes_load_champion_takes(name, capsys):
    # The scripts name the genome choices without importing shaper.checkpoints (and JAX) to
    # parse their flags; they must be the ones load_champion accepts.
    with pytest.raises(SystemExit):
        script_module(name).parse_args(["--checkpoint", "x", "--out", "y", "--genome", "other"])
    err = capsys.readouterr().err
    assert "choose from " + ", ".join(repr(g) for g in checkpoints.GENOMES) + ")" in err


@pytest.mark.slow
def test_a_final_learning_rate_switches_with_the_last_milestone_and_resumes(tmp_path):
    # The two-stage goal recipe in one run: the rate in metrics.csv (the next generation's)
    # changes with the switch to the last table, and Adam's state with its rate survives a cut.
    config = settings.RunConfig.of(strategy="openes", population=6, generations=4,
                                   episode_steps=60, curriculum="schedule",
                                   milestones=("goal", "goal_strict"), schedule=(2, 2),
                                   learning_rate=0.05, final_learning_rate=0.01,
                                   checkpoint_every=1, backend="cpu")
    training.train(config, tmp_path / "whole", progress=False)
    training.train(config, tmp_path / "cut", progress=False, stop_after=2)
    training.train(config, tmp_path / "cut", resume=True, progress=False)
    whole = rows(tmp_path / "whole")
    assert [r["milestone"] for r in whole] == ["goal", "goal", "goal_strict", "goal_strict"]
    assert [round(float(r["learning_rate"]), 4) for r in whole] == [0.05, 0.01, 0.01, 0.01]
    assert rows(tmp_path / "cut") == whole
    assert_same_final(tmp_path / "cut", tmp_path / "whole")
