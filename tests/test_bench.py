"""scripts/bench.py (shaper.bench): the cpu part at tiny sizes writes the documented JSON with
positive rates; the MJX variants and start states it measures."""

import json
import pathlib
import subprocess
import sys

import pytest

from shaper import scene
from shaper.bench import choices
from shaper.bench import mjx as bench_mjx

from helpers import script_module

BENCH = pathlib.Path(__file__).resolve().parent.parent / "scripts" / "bench.py"


def _load_bench():
    return script_module("bench")


@pytest.mark.slow
def test_cpu_bench_writes_documented_json(tmp_path):
    out = tmp_path / "bench.json"
    # A subprocess: bench.py sets JAX's global compilation-cache options.
    # 5 s episodes: long enough that flights end and the next polygons are fired.
    run = subprocess.run([sys.executable, str(BENCH), "--backend", "cpu", "--steps", "600",
                          "--populations", "4", "--repeats", "1", "--threads", "1",
                          "--studies", "none", "--json", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "steps/s" in run.stdout and "ceiling" in run.stdout

    report = json.loads(out.read_text())
    assert set(report) >= {"machine", "settings", "results"} and report["complete"]
    machine = report["machine"]
    for key in ("cpu_count", "platform", "jax_devices", "versions"):
        assert key in machine
    assert set(machine["versions"]) >= {"mujoco", "mujoco-mjx", "jax"}
    assert report["settings"]["steps"] == 600 and report["settings"]["populations"] == [4]

    from shaper.sim import native
    loops = ["native", "batch"] if native.available() is None else ["batch"]
    assert [r["loop"] for r in report["results"]] == loops
    paths = set(choices.CEILING_PATHS) - (set() if "native" in loops else {"native"})
    for record in report["results"]:
        assert record["backend"] == "cpu"
        assert record["population"] == 4 and record["threads"] == 1
        assert record["substeps"] == scene.Physics().substeps
        for key in ("steps_per_second", "physics_steps_per_second", "ceiling_steps_per_second",
                    "ratio", "seconds"):
            assert record[key] > 0, key
        assert record["physics_steps_per_second"] == pytest.approx(record["substeps"] * record["steps_per_second"])
        assert record["ceiling_path"] in choices.CEILING_PATHS
        assert set(record["ceiling_by_path"]) == paths
        assert record["ceiling_steps_per_second"] == max(record["ceiling_by_path"].values())
        assert "ceiling_sims_not_at_end" not in record
        # Each episode counts its first launch; more means flights ended: the physics ran.
        assert record["launches"] > record["population"]
        # Where the time goes: the parts are timed inside the run and add up to less than it.
        parts = record["us_per_control_step"]
        expected = {"physics", "rules"} | ({"write_back"} if record["loop"] == "batch" else set())
        assert set(parts) == expected and min(parts.values()) > 0
        assert sum(parts.values()) * 600 / 1e6 <= record["seconds"] * 1.001
    # Both loops ran the same episodes.
    assert len({(r["launches"], r["nan_episodes"], r["score_total"]) for r in report["results"]}) == 1


def test_bad_arguments_exit_with_usage_error():
    bench = _load_bench()
    with pytest.raises(SystemExit) as e:
        bench.parse_args(["--populations", "0"])
    assert e.value.code == 2


def test_training_preset_is_checked(capsys):
    """--training names an evolve.py preset; another name is refused with the valid ones."""
    bench = _load_bench()
    assert bench.parse_args(["--backend", "mjx", "--training", "gpu"]).training == "gpu"
    with pytest.raises(SystemExit) as e:
        bench.parse_args(["--backend", "mjx", "--training", "gpus"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "'gpus'" in err and "gpu" in err and "defend" in err


def test_physics_variants_change_only_their_settings():
    """The MJX scene variants of the physics settings alone (choices.PHYSICS_VARIANTS): the
    solver's iterations and the servos' gain as named, everything else the scene's."""
    import numpy as np
    as_is = bench_mjx.variant_model(scene.load(), "as_is")
    before = bench_mjx.variant_model(scene.load(), "before")
    assert (as_is.opt.iterations, as_is.opt.ls_iterations) == (6, 6)
    assert (before.opt.iterations, before.opt.ls_iterations) == (4, 4)
    np.testing.assert_allclose(before.actuator_gainprm[:, 0], 2 * as_is.actuator_gainprm[:, 0])
    np.testing.assert_allclose(before.actuator_biasprm[:, 2], 2 * as_is.actuator_biasprm[:, 2])
    assert before.ngeom == as_is.ngeom
    assert np.isclose(before.opt.timestep, scene.CONTROL_DT / 2)
    assert np.isclose(as_is.opt.timestep, scene.CONTROL_DT / 3)
    with pytest.raises(ValueError, match="before"):
        bench_mjx.variant_model(scene.load(), "no_such_variant")


@pytest.mark.slow
def test_flight_starts_are_launched_and_seeded():
    """bare_flight's start states (shaper.bench.mjx.flight_starts, which bench_solver.py
    shares): every polygon launched and moving, every arm under a command within the actuators'
    range, the same states for the same seed and others for another."""
    import numpy as np
    from shaper.sim.mjx import MjxBackend
    scn = scene.load()
    backend = MjxBackend(scn)
    datas, shapes = bench_mjx.flight_starts(backend, 6, seed=0)
    again, _ = bench_mjx.flight_starts(backend, 6, seed=0)
    other, _ = bench_mjx.flight_starts(backend, 6, seed=1)
    speed = np.linalg.norm(np.asarray(datas.qvel)[:, scn.ids.polygon_dof[:2]], axis=-1)
    assert (speed > 1.0).all()
    ctrl = np.asarray(datas.ctrl)
    assert ctrl.shape == (6, scn.model.nu) and np.abs(ctrl).max() <= scn.physics.max_joint_rate
    assert set(np.asarray(shapes)) <= set(range(len(scn.shapes)))
    np.testing.assert_array_equal(np.asarray(again.qvel), np.asarray(datas.qvel))
    np.testing.assert_array_equal(np.asarray(again.ctrl), ctrl)
    assert not np.array_equal(np.asarray(other.ctrl), ctrl)


def test_cpu_records_in_process_print_and_summarise(tmp_path, capsys):
    # The measuring modules without the script: one tiny cpu record through the plan, the
    # table and the JSON; a training bench that cannot run says why in one record.
    from shaper import scene
    from shaper.bench import common, cpu, report, training
    settings = common.Settings(repeats=1, steps=24, populations=(4,), threads=(1,), studies=(),
                               loops=("native",), ceiling_paths=("native",))
    assert cpu.cpu_plan(settings) == [(4, scene.SHAPES, scene.Physics().substeps)]
    records = [r for batch in cpu.cpu_records(settings) for r in batch]
    assert [(r["backend"], r["population"], r["threads"], r["loop"]) for r in records] == \
        [("cpu", 4, 1, "native")]
    assert records[0]["steps_per_second"] > 0 and records[0]["physics_steps_per_second"] == \
        pytest.approx(3 * records[0]["steps_per_second"])
    report.print_table(records)
    assert "native" in capsys.readouterr().out
    path = tmp_path / "bench.json"
    report.write_report({"machine": common.machine_info(), "results": records,
                         "summary": report.summary(records)}, path, final=True)
    assert json.loads(path.read_text())["results"][0]["population"] == 4
    failed = training.training_or_error("no_such_preset", settings)
    assert failed[0]["kind"] == "training:no_such_preset" and "error" in failed[0]
