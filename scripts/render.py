#!/usr/bin/env python3
"""Render SHAPER episodes with CPU MuJoCo offscreen, to MP4, GIF or a PNG of the last frame.

    python scripts/render.py --checkpoint runs/x --out champion.mp4      # the run's champion
    python scripts/render.py --checkpoint runs/x --grid 4 --out four.mp4 # four launches side by side
    python scripts/render.py --checkpoint runs/x/checkpoints/gen_00100.json --grid 4 \\
        --grid-of agents --out agents.mp4                                # that population's best four
    python scripts/render.py --policy still --seconds 0.6 --out scene.png

MUJOCO_GL: egl where it works, else osmesa (probed in a subprocess before mujoco is imported);
a MUJOCO_GL you set is kept. MP4 and GIF are written by mediapy with imageio-ffmpeg's ffmpeg.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from shaper import render  # noqa: E402  (standard library and numpy only: no mujoco yet)
from shaper.usage import script, settings_checked  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", help="run directory, champion.json or a checkpoint .json "
                   "(default: none, random weights)")
    p.add_argument("--policy", choices=render.POLICIES,
                   help="default: champion with --checkpoint, else random")
    p.add_argument("--seconds", type=float, default=10.0, help="episode length")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--size", default="640x360", help="WxH of each panel")
    p.add_argument("--seed", type=int, default=0, help="picks the episodes (and random genomes)")
    p.add_argument("--grid", type=int, default=1, help="panels side by side")
    p.add_argument("--grid-of", choices=render.GRID_OF, default="episodes",
                   help="panels show different launches, or different agents on one launch")
    p.add_argument("--table", help="score table of the overlay (default: the champion's last "
                   "milestone, else all)")
    p.add_argument("--camera", default="arena")
    p.add_argument("--no-overlay", action="store_true")
    p.add_argument("--threads", type=int, help="cpu backend threads (default: all cores)")
    p.add_argument("--out", default="episode.mp4", help="output file: .mp4, .gif or .png")
    return p.parse_args(argv)


@script("render.py")
def main(argv=None) -> int:
    args = parse_args(argv)
    from shaper.cache import enable_compilation_cache
    enable_compilation_cache()
    try:
        platform = render.choose_gl()
    except render.GLUnavailable as e:
        print(f"render.py: error: {e}", file=sys.stderr)
        return 1
    with settings_checked():
        video = render.VideoConfig(seconds=args.seconds, fps=args.fps,
                                   size=render.parse_size(args.size), camera=args.camera,
                                   overlay=not args.no_overlay)
        render.check_out(args.out, *video.size)
        render.check_camera(video.camera)
        subject = render.subject(args.policy, args.checkpoint, grid=args.grid,
                                 grid_of=args.grid_of, seed=args.seed, table=args.table)
    t0 = time.perf_counter()
    trace, scene = render.fly(subject, video.steps, threads=args.threads)
    t1 = time.perf_counter()
    with settings_checked():
        last_only = pathlib.Path(args.out).suffix.lower() == ".png"
        images = render.frames(subject, trace, scene, video, last_only=last_only)
        render.write(args.out, images, video.fps)
    t2 = time.perf_counter()
    print(f"{args.out}: {len(images)} frame(s) of {images.shape[2]}x{images.shape[1]}, "
          f"{len(subject.panels)} panel(s), table {subject.table}, MUJOCO_GL={platform}; "
          f"simulated in {t1 - t0:.1f} s, drawn and written in {t2 - t1:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
