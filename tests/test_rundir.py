"""A damaged or foreign run directory is refused in one line naming the file: a champion or
checkpoint whose genome is NaN or of another network, a truncated, missing or garbled file,
a torn metrics row; and the scripts say so with exit status 2."""

import json

import numpy as np
import pytest

from shaper import checkpoints, metrics, plots, rundir, settings, training

from helpers import script_module
from run_helpers import SMALL, truncate


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A finished two-generation run (its champion, checkpoints and metrics)."""
    out = tmp_path_factory.mktemp("run") / "run"
    training.train(settings.RunConfig.of(**{**SMALL, "generations": 2, "episode_steps": 30}),
                   out, progress=False)
    return out


def _copy(run, tmp_path):
    import shutil
    shutil.copytree(run, tmp_path / "run")
    return tmp_path / "run"


def _rewrite_genome(path, change):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["genome"] = change(arrays["genome"])
    np.savez(path, **arrays)


def test_champion_genome_not_finite_or_of_another_network_is_refused(run, tmp_path):
    d = _copy(run, tmp_path)
    n = checkpoints.load_champion(d).genome.size
    _rewrite_genome(d / "champion.npz", lambda g: np.full_like(g, np.nan))
    with pytest.raises(settings.UsageError,
                       match=rf"champion.npz': {n} of its genome's {n} weights are not finite"):
        checkpoints.load_champion(d)
    _rewrite_genome(d / "champion.npz", lambda g: np.zeros(100, np.float32))
    with pytest.raises(settings.UsageError) as e:
        checkpoints.load_champion(d)
    assert "champion.npz' holds a genome of 100 genes" in str(e.value)
    assert f"has {n}" in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("damage, named", [
    (lambda d: truncate(d / "champion.npz"), "champion.npz' is damaged: not a zip archive"),
    (lambda d: (d / "champion.npz").unlink(), "champion.npz' does not exist"),
    (lambda d: (d / "champion.json").write_text('{"score": 1,'), "champion.json' is damaged: not JSON"),
    (lambda d: (d / "champion.json").write_text('[1, 2]'), "champion.json' is damaged"),
    (lambda d: (d / "champion.json").write_text('{"run": {"physics": 3}}'), "champion.json"),
])
def test_damaged_champion_files_are_named(run, tmp_path, damage, named):
    d = _copy(run, tmp_path)
    damage(d)
    with pytest.raises(settings.UsageError, match=named):
        checkpoints.load_champion(d)


def test_scripts_refuse_a_damaged_champion_in_one_line(run, tmp_path, capsys):
    d = _copy(run, tmp_path)
    _rewrite_genome(d / "champion.npz", lambda g: np.full_like(g, np.inf))
    for name, argv in (("evaluate", ["--checkpoint", str(d), "--flights", "10", "--quiet"]),
                       ("render", ["--checkpoint", str(d), "--seconds", "0.1",
                                   "--out", str(tmp_path / "x.png")])):
        assert script_module(name).main(argv) == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"{name}.py: error: '{d / 'champion.npz'}'" in err[0], err
    truncate(d / "checkpoints" / "latest.npz")
    assert script_module("render").main(["--checkpoint", str(d / "checkpoints" / "latest.json"),
                                          "--grid", "2", "--grid-of", "agents", "--seconds", "0.1",
                                          "--out", str(tmp_path / "x.png")]) == 2
    assert "latest.npz' is damaged" in capsys.readouterr().err


def test_garbled_config_is_named_on_resume(run, tmp_path):
    d = _copy(run, tmp_path)
    (d / "config.json").write_text('{"physics": {')
    with pytest.raises(settings.UsageError, match=r"config.json' is damaged: not JSON"):
        rundir.prepare_run_dir(d, None, resume=True)
    (d / "config.json").write_text('{"physics": {"gravity": 1e999}}')
    with pytest.raises(settings.UsageError, match=r"config.json': --gravity=inf: must be a finite number"):
        rundir.prepare_run_dir(d, None, resume=True)


def test_torn_metrics_rows_are_left_out(run, tmp_path):
    d = _copy(run, tmp_path)
    whole = metrics.read_metrics(d / "metrics.csv")
    assert [r["generation"] for r in whole] == ["1", "2"]
    text = (d / "metrics.csv").read_bytes()
    header = text.splitlines(keepends=True)[0]
    for tail in (b"1", b"\0" * 300, b"3,defend,1.0\r\n", b"3" + b",," * 10 + b"\r\n"):
        (d / "metrics.csv").write_bytes(text + tail)
        damaged = []
        assert metrics.read_metrics(d / "metrics.csv", damaged) == whole, tail
        assert len(damaged) == 1, tail
        plots.scores_png(d, tmp_path / "scores.png")   # the plot reads the same rows
    (d / "metrics.csv").write_bytes(header + b"1")
    assert metrics.read_metrics(d / "metrics.csv") == []
