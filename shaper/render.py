"""Videos of episodes: fly them on the CPU backend with a per-step trace, then replay the trace
frame by frame in MuJoCo's offscreen renderer, with a score overlay.

MuJoCo picks its OpenGL platform from MUJOCO_GL when it is first imported, so `choose_gl` must
run before anything imports mujoco. This module's top level imports only the standard library
and numpy; mujoco and the rest of shaper are imported inside the functions that need them.
"""

from __future__ import annotations

import copy
import ctypes.util
import dataclasses
import math
import os
import pathlib
import subprocess
import sys

import numpy as np

from shaper.usage import Range, check_settings   # the standard library alone

# ----------------------------------------------------------------------------- OpenGL platform

GL_BACKENDS = ("egl", "osmesa")
# The shared library each platform loads, and the Debian/Ubuntu packages that bring it.
_GL_LIBRARIES = {"egl": ("EGL", "libegl1 libegl-mesa0"), "osmesa": ("OSMesa", "libosmesa6")}
_GL_PROBE = ("import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
             "mujoco.Renderer(m, 16, 16).render()")


class GLUnavailable(RuntimeError):
    """No headless OpenGL platform works: the message names the missing system package."""


def probe_gl(platform: str, timeout: float = 120.0) -> str | None:
    """None if MuJoCo can render offscreen with MUJOCO_GL=`platform` (tried in a subprocess,
    since a process cannot switch platforms once mujoco is imported); else why not."""
    env = {**os.environ, "MUJOCO_GL": platform}
    env.pop("PYOPENGL_PLATFORM", None)  # mujoco derives it from MUJOCO_GL
    try:
        r = subprocess.run([sys.executable, "-c", _GL_PROBE], env=env, capture_output=True,
                           text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return f"a test render did not finish in {timeout:.0f} s"
    if r.returncode == 0:
        return None
    library, packages = _GL_LIBRARIES.get(platform, (None, None))
    if library and ctypes.util.find_library(library) is None:
        return f"lib{library}.so is not installed (Debian/Ubuntu: apt-get install -y {packages})"
    last = (r.stderr.strip().splitlines() or [f"exit status {r.returncode}"])[-1]
    return f"a test render failed: {last}"


def choose_gl(order=GL_BACKENDS, probe=probe_gl, env=None, log=None) -> str:
    """Set MUJOCO_GL to the first platform of `order` that renders, and return it.

    A MUJOCO_GL already set is kept (the user's choice), and so is whatever mujoco already
    loaded. Raises GLUnavailable, naming what is missing, when no platform works."""
    env = os.environ if env is None else env
    log = log or (lambda line: print(line, file=sys.stderr))
    if env.get("MUJOCO_GL"):
        return env["MUJOCO_GL"]
    if env is os.environ and "mujoco" in sys.modules:
        return "glfw"  # too late to choose: mujoco loaded its default
    failed = {}
    for platform in order:
        why = probe(platform)
        if why is None:
            env["MUJOCO_GL"] = platform
            if failed:
                log("render: " + "; ".join(f"MUJOCO_GL={p} does not work ({w})" for p, w in failed.items())
                    + f"; using MUJOCO_GL={platform}")
            return platform
        failed[platform] = why
    raise GLUnavailable("no headless OpenGL for MuJoCo: "
                        + "; ".join(f"MUJOCO_GL={p}: {w}" for p, w in failed.items())
                        + ". Install what is missing, or set MUJOCO_GL to a platform that works.")


# ----------------------------------------------------------------------------- settings

GRID_OF = ("episodes", "agents")
POLICIES = ("champion", "random", "still")
FORMATS = (".mp4", ".gif", ".png")
_EPISODE_TAG = 0x52454E44  # "REND": render keys are not the held-out or training ones


# Every numeric setting of VideoConfig, checked by its __post_init__ (shaper.usage).
VIDEO_RANGES = {
    "seconds": Range(0, 3600, open_low=True, unit="s"),
    "fps": Range(0, 120, open_low=True, note="at most the control rate"),
    "size": Range(16, 7680, integer=True, unit="pixels", note="width and height"),
}


@dataclasses.dataclass(frozen=True)
class VideoConfig:
    """What a video shows and how. `size` is each panel's (width, height) in pixels."""

    seconds: float = 10.0
    fps: float = 30.0
    size: tuple = (640, 360)
    camera: str = "arena"
    overlay: bool = True

    def __post_init__(self):
        check_settings(self, VIDEO_RANGES)

    @property
    def steps(self) -> int:
        """Control steps to fly (120 a second)."""
        return max(1, round(self.seconds * 120))

    @property
    def frame_steps(self) -> np.ndarray:
        """(frames,) the control step each frame shows: the state at the end of its interval."""
        n = max(1, round(self.seconds * self.fps))
        steps = np.round((np.arange(n) + 1) * 120 / self.fps).astype(int) - 1
        return np.minimum(steps, self.steps - 1)


def parse_size(text: str) -> tuple:
    """'640x360' -> (640, 360)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size={text!r}: give WIDTHxHEIGHT, e.g. 640x360") from None
    return w, h


# ----------------------------------------------------------------------------- what to fly

@dataclasses.dataclass
class Subject:
    """Agents and episodes to fly: `params` has a leading (P,) axis; panels index (agent,
    episode) pairs of the P x E batch."""

    policy: object
    params: object
    keys: object                  # (E,) PRNG keys
    panels: list                  # [(agent, episode, label)]
    physics: object
    rules_config: object
    table: str


def subject(policy: str | None = None, checkpoint=None, grid: int = 1, grid_of: str = "episodes",
            seed: int = 0, table: str | None = None) -> Subject:
    """Choose what to fly. policy: champion (needs `checkpoint`), random or still; default:
    champion with a checkpoint, random weights without. grid_of="agents" shows `grid` agents on
    one episode: the best of a checkpoint's population, or random genomes. table: the overlay's
    score table; default the champion's last milestone, or "all"."""
    import jax
    import jax.numpy as jnp

    from shaper import scoring
    from shaper.evaluate import cached_policy
    from shaper.policy import Still, init_population
    from shaper.checkpoints import load_best_agents, load_champion
    from shaper.settings import RunConfig, UsageError

    policy = policy or ("champion" if checkpoint else "random")
    if policy not in POLICIES:
        raise UsageError(f"policy={policy!r}: choose one of {POLICIES}")
    if grid_of not in GRID_OF:
        raise UsageError(f"grid-of={grid_of!r}: choose one of {GRID_OF}")
    if not (isinstance(grid, int) and grid >= 1):
        raise UsageError(f"grid={grid!r}: must be an integer >= 1")
    if policy == "champion" and checkpoint is None:
        raise UsageError("policy=champion needs --checkpoint (a run directory or checkpoint .json)")
    agents = grid if grid_of == "agents" else 1
    episodes = 1 if grid_of == "agents" else grid
    root = jax.random.fold_in(jax.random.key(seed), _EPISODE_TAG)
    keys = jax.random.split(root, episodes)

    config, last_table, labels = RunConfig(), None, None
    if checkpoint is not None:
        if policy == "champion" and agents > 1:
            champion, genomes, order, scores = load_best_agents(checkpoint, agents)
        else:
            champion = load_champion(checkpoint)
        config = champion.config
        last_table = champion.table
    if policy == "still":
        if agents > 1:
            raise UsageError("still arms are all alike: use --grid-of episodes")
        fn, params, name = Still(), jnp.zeros((1, 1)), "still arm"
    elif policy == "random":
        fn = cached_policy(config.policy_config())
        params = init_population(config.policy_config(), jax.random.fold_in(root, 1), agents)
        name = "random genome"
        labels = [f"random genome {i}" for i in range(agents)]
    else:
        fn = cached_policy(config.policy_config())
        name = f"champion (gen {champion.generation})"
        if agents == 1:
            params = jnp.asarray(champion.genome)[None]
        else:
            params = jnp.asarray(genomes)
            labels = [f"agent {i} (rank {r + 1}, score {score:.0f})"
                      for r, (i, score) in enumerate(zip(order, scores))]
    table = table or last_table or "all"
    if table not in scoring.TABLES:
        raise UsageError(f"table={table!r}: choose one of {tuple(scoring.TABLES)}")
    if grid_of == "agents":
        agents = int(jax.tree.leaves(params)[0].shape[0])
        panels = [(a, 0, (labels or [name] * agents)[a]) for a in range(agents)]
    else:
        panels = [(0, e, f"{name}, episode {e}") for e in range(episodes)]
    return Subject(policy=fn, params=params, keys=keys, panels=panels, physics=config.physics,
                   rules_config=config.rules, table=table)


def fly(subject: Subject, steps: int, threads: int | None = None):
    """Fly the subject's episodes on the CPU backend. Returns (trace, scene): the per-step
    trace of CpuBackend.run(record=True) and the scene it flew in."""
    from shaper import rules
    from shaper.evaluate import cached_backend
    backend = cached_backend("cpu", subject.physics, subject.rules_config, threads)
    _, trace = backend.run(subject.policy, subject.params, subject.keys, steps, record=True)
    return trace, backend.scene


# ----------------------------------------------------------------------------- drawing

def check_camera(name: str, model=None) -> str:
    """`name` if the model (default: models/shaper.xml) has such a camera, else ValueError."""
    import mujoco
    if model is None:
        from shaper import scene as scene_lib
        model = mujoco.MjModel.from_xml_path(str(scene_lib.MODEL_PATH))
    names = [model.camera(i).name for i in range(model.ncam)]
    if name not in names:
        raise ValueError(f"camera={name!r}: the model has {names}")
    return name


class Replayer:
    """Draws the scene at any recorded control step. Owns a copy of the model, since the
    polygon's mesh changes with the shape in play."""

    def __init__(self, scene, size, camera: str = "arena"):
        import mujoco
        self._mj = mujoco
        self.scene = scene
        self.model = copy.deepcopy(scene.model)
        width, height = (int(v) for v in size)
        glob = self.model.vis.global_
        glob.offwidth, glob.offheight = max(glob.offwidth, width), max(glob.offheight, height)
        self.camera = check_camera(camera, self.model)
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, height, width)

    def draw(self, qpos, shape: int, aim: float, cannon_pos, goal_pos, goal_quat) -> np.ndarray:
        """(height, width, 3) uint8: the scene with arm and polygon at `qpos` (nq,), shape index
        `shape` in play, the barrel aimed at `aim` and the mocap bodies placed."""
        from shaper import launch
        m, d, ids = self.model, self.data, self.scene.ids
        self.scene.set_shape(m, int(shape))
        d.qpos[:] = qpos
        d.qvel[:] = 0.0
        d.mocap_pos[ids.cannon_mocap] = cannon_pos
        d.mocap_quat[ids.cannon_mocap] = np.asarray(launch.aim_quat(np.float32(aim)))
        d.mocap_pos[ids.goal_mocap] = goal_pos
        d.mocap_quat[ids.goal_mocap] = goal_quat
        self._mj.mj_forward(m, d)
        self.renderer.update_scene(d, camera=self.camera)
        return self.renderer.render()

    def close(self):
        self.renderer.close()


def overlay_text(trace: dict, table: str) -> dict:
    """Per-step overlay quantities of every simulation, arrays (P, E, T): the running score
    under `table` (scoring.score of the counts so far: NAN_SCORE from a blow-up on), the flight
    in play (1-based), and the step and bitmask of the last event."""
    from shaper import rules, scoring
    events = np.asarray(trace["events"])
    shown = np.array([e != "launches" for e in rules.EVENTS])
    # A flight ends at a launch of the next (or a blow-up): under the original's rules a
    # safe-wall or cannon hit is an outcome event that does not end one.
    outcome = np.isin(np.array(rules.EVENTS), ("launches", "nan"))
    steps = np.arange(events.shape[2])
    fired = (events[..., shown] > 0).any(-1)
    last = np.maximum.accumulate(np.where(fired, steps, -1), axis=2)
    mask = (events > 0) @ (1 << np.arange(len(rules.EVENTS)))
    return {"score": scoring.score(np.cumsum(events, axis=2), scoring.table_weights(table)),
            "flight": np.cumsum(events[..., outcome].sum(-1), axis=2) + 1,
            "last_step": last,
            "last_mask": np.take_along_axis(mask, np.maximum(last, 0), axis=2)}


def _font(size: int):
    from PIL import ImageFont
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one bitmap size
        return ImageFont.load_default()


def annotate(image: np.ndarray, lines: list) -> np.ndarray:
    """Write `lines` bottom left (the floor's corner: the goal box and the cannon stay clear)
    over a darkened band."""
    from PIL import Image, ImageDraw
    h = image.shape[0]
    size = max(10, h // 24)
    font = _font(size)
    pad, gap = size // 2, size + size // 3
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    width = int(max(measure.textlength(line, font=font) for line in lines)) + 2 * pad
    top = max(0, h - (2 * pad + gap * (len(lines) - 1) + size))
    out = image.copy()
    out[top:, :width] = (out[top:, :width] * 0.35).astype(np.uint8)
    img = Image.fromarray(out)
    draw = ImageDraw.Draw(img)
    for i, line in enumerate(lines):
        draw.text((pad, top + pad + i * gap), line, fill=(255, 255, 255), font=font)
    return np.asarray(img)


def panel_lines(label: str, table: str, info: dict, p: int, e: int, t: int) -> list:
    from shaper import rules
    last = int(info["last_step"][p, e, t])
    if last < 0:
        event = "none yet"
    else:
        mask = int(info["last_mask"][p, e, t])
        names = [n.replace("_", " ") for i, n in enumerate(rules.EVENTS)
                 if mask >> i & 1 and n != "launches"]
        event = f"{', '.join(names)} ({(t - last) / 120:.1f} s ago)"
    return [f"{label}   t {(t + 1) / 120:.1f} s   flight {int(info['flight'][p, e, t])}",
            f"score {info['score'][p, e, t]:+.0f}   table: {table}",
            f"last event: {event}"]


def frames(subject: Subject, trace: dict, scene, video: VideoConfig,
           last_only: bool = False) -> np.ndarray:
    """(frames, rows * height, cols * width, 3) uint8: the panels of `subject` side by side,
    from the trace `fly` returned (with its scene). last_only: just the last frame."""
    replayer = Replayer(scene, video.size, video.camera)
    width, height = (int(v) for v in video.size)
    n = len(subject.panels)
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    place = trace["placement"]
    info = overlay_text(trace, subject.table)
    steps = video.frame_steps[-1:] if last_only else video.frame_steps
    out = np.full((len(steps), rows * height, cols * width, 3), 24, np.uint8)
    for i, t in enumerate(steps):
        # The shape and aim recorded at step t are those after any relaunch at t, while qpos
        # is before it: the flight shown at t is the one recorded at t - 1.
        before = max(int(t) - 1, 0)
        for k, (p, e, label) in enumerate(subject.panels):
            image = replayer.draw(trace["qpos"][p, e, t], trace["shape"][p, e, before],
                                  trace["aim"][p, e, before], place.cannon_pos[e],
                                  place.goal_pos[e], place.goal_quat[e])
            if video.overlay:
                image = annotate(image, panel_lines(label, subject.table, info, p, e, int(t)))
            r, c = divmod(k, cols)
            out[i, r * height:(r + 1) * height, c * width:(c + 1) * width] = image
    replayer.close()
    return out


def check_out(path, width: int, height: int):
    """Raise ValueError unless `path` names a format we write, at a frame size it takes."""
    suffix = pathlib.Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise ValueError(f"out={str(path)!r}: end it in one of {FORMATS}")
    if suffix == ".mp4" and (width % 2 or height % 2):
        raise ValueError(f"H.264 needs even frame sizes, got {width}x{height}: choose an even --size")


def write(path, images: np.ndarray, fps: float):
    """Write frames (N, H, W, 3) as .mp4 (H.264) or .gif through mediapy, with the ffmpeg that
    imageio-ffmpeg ships (no system ffmpeg needed), or the last frame as .png."""
    import imageio_ffmpeg
    import mediapy
    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    check_out(path, images.shape[2], images.shape[1])
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".png":
        mediapy.write_image(path, images[-1])
        return
    mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())
    mediapy.write_video(path, images, fps=fps, codec="gif" if suffix == ".gif" else "h264")
