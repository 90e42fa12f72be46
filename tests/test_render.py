"""shaper.render and scripts/render.py: headless frames of the scene, MP4/GIF/PNG files."""

import os
import pathlib
import sys

import imageio_ffmpeg
import numpy as np
import pytest
from PIL import Image

from shaper import render
from shaper import scene as scene_lib
from shaper.settings import UsageError

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "scripts"))
import render as render_script  # noqa: E402

PLACE = dict(cannon_pos=(-4.5, 0.0, 0.0), goal_pos=(4.5, 0.0, 2.5), goal_quat=(1.0, 0.0, 0.0, 0.0))


def arm_pixels(image):
    r, g, b = (image[..., i].astype(int) for i in range(3))
    return (r > 200) & (g > 120) & (r - b > 70)


def goal_pixels(image):
    r, g, b = (image[..., i].astype(int) for i in range(3))
    return (g - r > 40) & (g - b > 40)


def test_choose_gl_prefers_egl_then_osmesa_and_names_missing_packages():
    tried, lines = [], []

    def probe(ok):
        def p(platform):
            tried.append(platform)
            return None if platform in ok else f"{platform} broken"
        return p

    env = {}
    assert render.choose_gl(probe=probe({"egl", "osmesa"}), env=env) == "egl"
    assert env["MUJOCO_GL"] == "egl" and tried == ["egl"]
    env = {}
    assert render.choose_gl(probe=probe({"osmesa"}), env=env, log=lines.append) == "osmesa"
    assert env["MUJOCO_GL"] == "osmesa" and "egl broken" in lines[0]
    with pytest.raises(render.GLUnavailable, match="egl broken.*osmesa broken"):
        render.choose_gl(probe=probe(set()), env={})
    assert render.choose_gl(probe=probe(set()), env={"MUJOCO_GL": "glx"}) == "glx"  # user's choice


def test_probe_gl_renders_with_egl_here():
    assert render.probe_gl("egl") is None
    assert render.probe_gl("no-such-platform") is not None


def test_frames_show_the_scene_and_the_arm_moving():
    scene = scene_lib.load()
    replayer = render.Replayer(scene, (160, 90))
    try:
        qpos = scene.model.qpos0.copy()
        hanging = replayer.draw(qpos, 0, 0.3, **PLACE)
        qpos[scene.ids.arm_qpos] = [1.2, -0.5, 0.3]
        raised = replayer.draw(qpos, 0, 0.3, **PLACE)
    finally:
        replayer.close()
    assert hanging.shape == (90, 160, 3) and hanging.dtype == np.uint8
    assert hanging.std() > 20                                  # not blank
    assert arm_pixels(hanging).sum() > 30 and goal_pixels(hanging).sum() > 30
    changed = np.abs(raised.astype(int) - hanging.astype(int)).sum(-1) > 30
    assert changed.sum() > 50


def test_subject_rejects_bad_requests():
    with pytest.raises(UsageError, match="checkpoint"):
        render.subject("champion")
    with pytest.raises(UsageError, match="alike"):
        render.subject("still", grid=2, grid_of="agents")
    with pytest.raises(UsageError, match="table"):
        render.subject("still", table="nope")
    with pytest.raises(ValueError, match="even"):
        render.check_out("x.mp4", 161, 90)


def test_a_grid_of_agents_shows_a_checkpoints_best_first(tmp_path):
    import shutil

    from shaper.checkpoints import load_best_agents, load_champion, ranking
    np.testing.assert_array_equal(ranking([1.0, np.nan, 3.0, np.inf, -2.0]), [2, 0, 4, 1, 3])
    docs = pathlib.Path(__file__).resolve().parent.parent / "docs/champion-3substeps"
    # A copy of a kept checkpoint whose worst agent has NaN genes: the best ones still load.
    (tmp_path / "checkpoints").mkdir()
    shutil.copy(docs / "config.json", tmp_path)
    shutil.copy(docs / "checkpoints/gen_00100.json", tmp_path / "checkpoints")
    with np.load(docs / "checkpoints/gen_00100.npz") as z:
        arrays = dict(z)
    worst = int(np.argmin(arrays["scores"]))
    arrays["population"][worst] = np.nan
    np.savez(tmp_path / "checkpoints/gen_00100.npz", **arrays)
    kept = tmp_path / "checkpoints/gen_00100.json"
    best = np.argsort(-arrays["scores"], kind="stable")[:3]
    champion, genomes, order, scores = load_best_agents(kept, 3)
    np.testing.assert_array_equal(order, best)
    np.testing.assert_array_equal(genomes, arrays["population"][best])
    np.testing.assert_array_equal(scores, arrays["scores"][best])
    np.testing.assert_array_equal(load_champion(kept).genome, genomes[0])
    shown = render.subject("champion", checkpoint=kept, grid=3, grid_of="agents")
    np.testing.assert_array_equal(np.asarray(shown.params), genomes)
    assert [label for _, _, label in shown.panels][0].startswith(f"agent {best[0]} (rank 1,")
    with pytest.raises(UsageError, match="holds one agent"):
        render.subject("champion", checkpoint=docs, grid=2, grid_of="agents")


def mp4_frames(path):
    """Frames of an MP4. (mediapy.read_video passes -vsync, which the ffmpeg 9 that
    imageio-ffmpeg 0.8 ships no longer accepts; imageio-ffmpeg reads it.)"""
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    return np.stack([np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader])


@pytest.mark.slow
def test_script_writes_mp4_gif_and_png(tmp_path, capsys):
    common = ["--policy", "random", "--seconds", "0.5", "--fps", "10", "--size", "160x90",
              "--grid", "2", "--seed", "3"]
    assert render_script.main(common + ["--out", str(tmp_path / "a.mp4")]) == 0
    video = mp4_frames(tmp_path / "a.mp4")
    assert video.shape == (5, 90, 320, 3)                       # 0.5 s at 10 fps, 2 panels
    moved = np.abs(video[-1].astype(int) - video[0].astype(int)).sum(-1) > 60
    assert moved.sum() > 50                                     # the random arms move
    assert render_script.main(common + ["--out", str(tmp_path / "a.gif")]) == 0
    with Image.open(tmp_path / "a.gif") as gif:
        assert gif.n_frames == 5 and gif.size == (320, 90)
    assert render_script.main(common + ["--out", str(tmp_path / "a.png"), "--no-overlay"]) == 0
    with Image.open(tmp_path / "a.png") as png:
        assert png.size == (320, 90)
    assert "5 frame(s)" in capsys.readouterr().out
    assert os.environ["MUJOCO_GL"] == "egl"
    assert render_script.main(common + ["--out", str(tmp_path / "a.avi")]) == 2
