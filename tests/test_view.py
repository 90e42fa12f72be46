"""scripts/view.py: the champion in MuJoCo's interactive viewer, and no traceback without a display."""

import os
import pathlib
import shutil
import subprocess
import sys

import pytest

from helpers import script_module

ROOT = pathlib.Path(__file__).resolve().parent.parent
VIEW = [sys.executable, str(ROOT / "scripts" / "view.py"), "--checkpoint", "docs/champion"]


def test_without_a_display_it_says_so_and_exits_2():
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    result = subprocess.run([*VIEW, "--seconds", "1"], cwd=ROOT, env=env, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "no display" in lines[0] and "render.py" in lines[0], result.stderr


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="xvfb-run is not installed (apt-get install xvfb)")
def test_plays_the_champion_under_xvfb():
    # One second of the champion's episode, played to its end in a virtual X server.
    result = subprocess.run(["xvfb-run", "-a", *VIEW, "--seconds", "1"], cwd=ROOT,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]


def test_keys_pause_and_restart():
    view = script_module("view")
    keys = view.Keys()
    keys(view.KEY_SPACE)
    assert keys.paused and not keys.restart
    keys(view.KEY_SPACE)
    assert not keys.paused
    for key in (view.KEY_BACKSPACE, view.KEY_R):
        keys.restart = False
        keys(key)
        assert keys.restart
