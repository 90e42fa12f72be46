#!/usr/bin/env python3
"""Replay a champion in MuJoCo's interactive viewer, at real time.

    python scripts/view.py --checkpoint runs/x                # the run's champion
    python scripts/view.py --checkpoint docs/champion --seconds 30 --seed 3 --hold

The episode is flown first on the cpu backend (C MuJoCo, the champion's policy and the rules
of training, as scripts/render.py does) and its recorded states are then played back in
`mujoco.viewer.launch_passive`, posed frame by frame by shaper/render.py's Replayer. Keys:
space pauses and resumes, backspace or R restarts. The window closes at the episode's end
(--hold keeps it open), or when it is closed.

The viewer needs a display: without one (no DISPLAY, or one that does not open) this says so
and exits with status 2; scripts/render.py writes the same episode to a video instead.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import queue
import sys
import threading
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from shaper import render  # noqa: E402  (standard library and numpy only: no mujoco yet)
from shaper.usage import UsageError, script, settings_checked  # noqa: E402

OPEN_TIMEOUT = 30.0   # seconds the viewer may take to open its window
FPS = 60.0            # playback frames a second (the episode has 120 control steps a second)
KEY_SPACE, KEY_BACKSPACE, KEY_R = 32, 259, 82   # GLFW key codes


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", required=True,
                   help="run directory, champion.json or a checkpoint .json (its best agent)")
    p.add_argument("--seconds", type=float, default=60.0, help="episode length to fly and play")
    p.add_argument("--seed", type=int, default=0, help="picks the episode (as render.py's --seed)")
    p.add_argument("--table", help="score table of the overlay (default: the champion's last milestone)")
    p.add_argument("--camera", default="arena", help="the model's camera to start from")
    p.add_argument("--hold", action="store_true", help="keep the window open at the episode's end")
    p.add_argument("--threads", type=int, help="cpu backend threads (default: all cores)")
    return p.parse_args(argv)


def no_display() -> str | None:
    """Why the viewer cannot open a window here, or None."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display: DISPLAY is not set"
    import glfw
    if not glfw.init():
        return f"no display: GLFW cannot open DISPLAY={os.environ.get('DISPLAY')!r}"
    return None


class Keys:
    """Playback state that the viewer's key callback (its own thread) changes."""

    def __init__(self):
        self.paused = False
        self.restart = False

    def __call__(self, key: int):
        if key == KEY_SPACE:
            self.paused = not self.paused
        elif key in (KEY_BACKSPACE, KEY_R):
            self.restart = True


class Poser(render.Replayer):
    """render.Replayer's posing of a frame (shape in play, qpos, cannon aim, mocap bodies)
    into its own model and data, which the viewer shows. Its setup is kept whole, so that
    view.py follows render.py's changes; only its offscreen renderer (made 16 x 16) gives way
    to one that draws nothing."""

    class _NoRenderer:
        def update_scene(self, *args, **kw):
            pass

        def render(self):
            return None

        def close(self):
            pass

    def __init__(self, scene, camera: str):
        super().__init__(scene, (16, 16), camera)
        self.renderer.close()
        self.renderer = self._NoRenderer()


def open_viewer(model, data, keys):
    """(launch_passive's handle, the threads it started), or (None, ()) if its window does
    not open within OPEN_TIMEOUT (launch_passive would otherwise wait for ever)."""
    import mujoco.viewer
    box = queue.Queue(1)
    before = set(threading.enumerate())
    opener = threading.Thread(daemon=True, target=lambda: box.put(
        mujoco.viewer.launch_passive(model, data, key_callback=keys, show_left_ui=False,
                                     show_right_ui=False)))
    opener.start()
    try:
        handle = box.get(timeout=OPEN_TIMEOUT)
    except queue.Empty:
        return None, ()
    return handle, tuple(set(threading.enumerate()) - before - {opener})


def play(viewer, poser, trace, subject, seconds: float, keys: Keys, hold: bool):
    """Play the first panel's recorded episode at real time until its end (or for ever with
    `hold`) or until the window is closed."""
    import mujoco
    place = trace["placement"]
    steps = trace["qpos"].shape[2]
    info = render.overlay_text(trace, subject.table)
    agent, episode, label = subject.panels[0]
    with viewer.lock():
        viewer.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        viewer.cam.fixedcamid = poser.model.camera(poser.camera).id
    shown, last = 0.0, time.perf_counter()
    while viewer.is_running():
        now = time.perf_counter()
        if keys.restart:
            shown, keys.restart = 0.0, False
        elif not keys.paused:
            shown += now - last
        last = now
        t = min(int(shown * 120), steps - 1)
        # As render.frames: the shape and aim recorded at step t are those after a relaunch
        # at t, while qpos is before it, so the flight shown at t is the one recorded at t - 1.
        before = max(t - 1, 0)
        lines = render.panel_lines(label, subject.table, info, agent, episode, t)
        with viewer.lock():
            poser.draw(trace["qpos"][agent, episode, t], trace["shape"][agent, episode, before],
                       trace["aim"][agent, episode, before], place.cannon_pos[episode],
                       place.goal_pos[episode], place.goal_quat[episode])
        viewer.set_texts((None, mujoco.mjtGridPos.mjGRID_BOTTOMLEFT,   # takes the lock itself
                          "\n".join(lines + ["paused (space)" if keys.paused else "space: pause"]),
                          None))
        viewer.sync()
        if shown >= seconds and not hold:
            break
        time.sleep(1.0 / FPS)
    viewer.close()


@script("view.py")
def main(argv=None) -> int:
    args = parse_args(argv)
    # The viewer draws in its own GLFW window; a headless MUJOCO_GL (egl, osmesa) set for
    # render.py would give the posing model a context of another kind.
    if os.environ.get("MUJOCO_GL") not in (None, "", "glfw"):
        os.environ["MUJOCO_GL"] = "glfw"
    why = no_display()
    if why:
        raise UsageError(f"{why}. The MuJoCo viewer needs a desktop session (or xvfb-run); "
                         f"scripts/render.py --checkpoint {args.checkpoint} --out episode.mp4 "
                         "writes the episode to a video instead")
    from shaper.cache import enable_compilation_cache
    enable_compilation_cache()
    with settings_checked():
        video = render.VideoConfig(seconds=args.seconds)   # checks the length
        subject = render.subject("champion", args.checkpoint, seed=args.seed, table=args.table)
        render.check_camera(args.camera)
    trace, scene = render.fly(subject, video.steps, threads=args.threads)
    poser = Poser(scene, args.camera)
    keys = Keys()
    viewer, threads = open_viewer(poser.model, poser.data, keys)
    if viewer is None:
        raise UsageError(f"the MuJoCo viewer did not open a window within {OPEN_TIMEOUT:.0f} s "
                         f"on DISPLAY={os.environ.get('DISPLAY')!r}")
    play(viewer, poser, trace, subject, video.steps / 120, keys, args.hold)
    # The viewer's thread closes its window after ours has asked it to: exiting before then
    # would terminate GLFW under it (a segmentation fault at exit).
    for thread in threads:
        thread.join(timeout=OPEN_TIMEOUT)
    return 0


if __name__ == "__main__":
    sys.exit(main())
