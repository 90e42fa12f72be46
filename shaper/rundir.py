"""A run directory, written and read: its config, checkpoints, champion, metrics and lock.

  config.json                 every setting (RunConfig), so a run can be resumed or replayed
  metrics.csv                 one row per generation
  checkpoints/latest.{npz,json}          after every generation (a killed run loses at most one)
                              (each .json names the engine that made it: sim.engine)
  checkpoints/gen_NNNNN.{npz,json}       every `checkpoint_every` generations
  checkpoints/switch_NNNNN.{npz,json}    the whole population at each milestone switch
  champion.{npz,json}         the best agent of the last generation, with what replays it
  scores.png                  best and mean score per generation, milestones shaded (drawn by
                              the refresh the script passes in)
  run.lock                    flock'ed by the one process writing the run (pid, host, since)

Reading a run (load_champion, read_metrics) needs no trainer. Writing one takes the run's
trainer (shaper.training.Trainer) as an argument: its key, strategy, tables and first state.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fcntl
import io
import json
import math
import os
import pathlib
import socket
import sys
import time
import zipfile
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from shaper import policy as policy_lib
from shaper import rules
from shaper import sim
from shaper.settings import RunConfig, UsageError, setting_name, short_name


def _flatten(tree):
    """A pytree -> {path: numpy array}, PRNG keys as their key data."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = jax.tree_util.keystr(path)
        if jnp.issubdtype(getattr(leaf, "dtype", np.float32), jax.dtypes.prng_key):
            out["key:" + name] = np.asarray(jax.random.key_data(leaf))
        else:
            out[name] = np.asarray(leaf)
    return out


def _unflatten(template, arrays):
    """Inverse of _flatten into the structure of `template`."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    values = []
    for path, leaf in leaves:
        name = jax.tree_util.keystr(path)
        if "key:" + name in arrays:
            data = jnp.asarray(arrays["key:" + name])
            if data.shape != jax.random.key_data(leaf).shape:
                raise UsageError(f"checkpoint key {name} has shape {data.shape}, "
                                 f"this run needs {jax.random.key_data(leaf).shape}")
            values.append(jax.random.wrap_key_data(data))
        elif name in arrays:
            value = jnp.asarray(arrays[name])
            if value.shape != np.shape(leaf):
                raise UsageError(f"checkpoint field {name} has shape {value.shape}, "
                                 f"this run needs {np.shape(leaf)}")
            values.append(value.astype(leaf.dtype))
        else:
            raise UsageError(f"checkpoint lacks field {name}")
    return jax.tree_util.tree_unflatten(treedef, values)


def atomic_write(path: pathlib.Path, data: bytes):
    """Write `path` whole or not at all: a reader never sees half of it."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        # A full disk (or a kill) mid-write: `path` is as it was; drop the partial copy.
        tmp.unlink(missing_ok=True)
        raise


def read_json(path: pathlib.Path, what: str = "file"):
    """The JSON in `path`, or a UsageError naming the file: missing, or not JSON (cut short,
    garbled or overwritten)."""
    path = pathlib.Path(path)
    try:
        return json.loads(path.read_bytes())
    except FileNotFoundError:
        raise UsageError(f"{what} {str(path)!r} does not exist") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise UsageError(f"{what} {str(path)!r} is damaged: not JSON ({e})") from None


# The "trainer" a PPO run's config.json names (shaper.ppo); an evolution run's names none.
PPO_TRAINER = "ppo"


def read_config(path: pathlib.Path, d: dict | None = None) -> RunConfig:
    """The RunConfig of a config.json (or of `d`, read from `path`'s run): a UsageError naming
    the file where it is damaged or holds what is not a run's settings."""
    d = read_json(path, "run config") if d is None else d
    if isinstance(d, dict) and (d.get("trainer") == PPO_TRAINER or "num_envs" in d):
        # ("num_envs": a PPO config.json from before it named its trainer)
        raise UsageError(f"{str(path)!r} holds a PPO run's settings (scripts/ppo.py), not an "
                         "evolution run's: a PPO run is not resumed (Brax's trainer keeps its "
                         "optimizer state to itself); evaluate.py, render.py and view.py replay "
                         "its champion and checkpoints")
    try:
        if not isinstance(d, dict):
            raise TypeError(f"a {type(d).__name__}, not settings by name")
        return RunConfig.from_json(d)
    except UsageError as e:
        raise UsageError(f"{str(path)!r}: {e}") from None
    except (TypeError, ValueError, KeyError, AttributeError) as e:
        raise UsageError(f"{str(path)!r} is damaged: {e}") from None


def read_npz(path: pathlib.Path) -> dict:
    """{name: array} of an .npz, or a UsageError naming the file: missing, or not a whole
    archive (cut short, garbled or overwritten)."""
    path = pathlib.Path(path)
    if not path.exists():
        raise UsageError(f"{str(path)!r} does not exist: the checkpoint's arrays are missing")
    if not zipfile.is_zipfile(path):   # np.load would take it for a pickle
        raise UsageError(f"{str(path)!r} is damaged: not a zip archive (cut short or overwritten)")
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        raise UsageError(f"{str(path)!r} is damaged: {type(e).__name__}: {e}") from None


def check_genomes(path, genomes: np.ndarray, config) -> np.ndarray:
    """`genomes` ((G,) or (P, G)) as float32 if each is finite and has the genes of the network
    of `config` (a RunConfig); else a UsageError naming `path` and both sizes."""
    genomes = np.asarray(genomes, np.float32)
    need = config.policy_config().n_genes
    if genomes.ndim not in (1, 2) or genomes.shape[-1] != need:
        have = genomes.shape[-1] if genomes.ndim else 0
        raise UsageError(f"{str(path)!r} holds a genome of {have} genes, but its run's network "
                         f"(layers {config.policy_config().layer_sizes}) has {need}: it belongs "
                         "to another network")
    bad = int(np.size(genomes) - np.isfinite(genomes).sum())
    if bad:
        raise UsageError(f"{str(path)!r}: {bad} of its genome's {genomes.size} weights are not "
                         "finite (NaN or inf): a failed or damaged checkpoint")
    return genomes


def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


CHECKPOINT_AGENTS = 16


def checkpoint_name(generation: int) -> str:
    """The numbered checkpoint of `generation` (checkpoints/<name>.{npz,json})."""
    return f"gen_{int(generation):05d}"


def save_checkpoint(path: pathlib.Path, trainer, state, info: dict, stats):
    """Write `path`.npz (every array of the state, and the generation's population and scores
    from `stats`, whatever the strategy keeps, so that any checkpoint names its best agent) and
    `path`.json (what it is), atomically: the .json is written last and names the .npz, so a
    reader never sees half a checkpoint."""
    arrays = {"state/" + k: v for k, v in _flatten(state).items()}
    # The generation's best agents, best first (all of them up to CHECKPOINT_AGENTS): enough to
    # name the champion and replay the best few, without the whole population in every file
    # (a GA's population is in its state, which resuming needs; an evolution strategy resumes
    # from its distribution alone).
    scores = _champion_scores(stats)
    best = np.argsort(-scores, kind="stable")[:CHECKPOINT_AGENTS]
    arrays["population"] = np.asarray(stats["population"])[best]
    arrays["scores"] = scores[best]
    arrays["rng_key"] = np.asarray(jax.random.key_data(trainer.key))
    atomic_write(path.with_suffix(".npz"), _npz_bytes(arrays))
    meta = {"generation": int(state.generation),
            "milestone": trainer.table_names[int(state.curriculum.milestone)],
            "npz": path.with_suffix(".npz").name, "engine": sim.engine(trainer.backend), **info}
    atomic_write(path.with_suffix(".json"), json.dumps(meta, indent=1).encode())


def _champion_scores(stats) -> np.ndarray:
    """A generation's scores with failed episodes (non-finite) at -inf: the champion is their
    argmax, in the champion file and in any checkpoint alike."""
    return np.where(np.asarray(stats["finite"]), np.asarray(stats["fitness"]), -np.inf)


def load_checkpoint(path: pathlib.Path, template):
    """The state saved at `path`, in the structure (and shapes) of `template`, a fresh state
    of the run's trainer."""
    arrays = read_npz(path.with_suffix(".npz"))
    return _unflatten(template, {k[len("state/"):]: v for k, v in arrays.items()
                                 if k.startswith("state/")})


def save_genome(path: pathlib.Path, config: RunConfig, genome, **meta):
    """`path`.npz (one genome, (G,)) and `path`.json (`meta`, and the RunConfig `config` that
    replays it: load_champion reads it back), the .json last: any trainer's champion, or a
    checkpoint that holds one agent (a PPO run's)."""
    meta = {**meta, "run": config.to_json(), "n_genes": int(np.size(genome)),
            "npz": path.with_suffix(".npz").name}
    atomic_write(path.with_suffix(".npz"), _npz_bytes({"genome": np.asarray(genome, np.float32)}))
    atomic_write(path.with_suffix(".json"), json.dumps(meta, indent=1).encode())


def save_champion(run_dir: pathlib.Path, trainer, genome, score: float, generation: int,
                  table: str):
    """champion.npz (the genome) and champion.json (everything that replays it). `score` is
    its mean episode score in the last generation, under `table`."""
    save_genome(run_dir / "champion", trainer.config, genome, score=float(score),
                generation=int(generation), table=table, engine=sim.engine(trainer.backend))


@dataclasses.dataclass(frozen=True)
class Champion:
    """A trained agent and the settings it was trained under."""

    genome: np.ndarray
    config: RunConfig
    score: float
    generation: int
    table: str          # the score table of its last generation
    path: pathlib.Path  # the .json it was loaded from (its .npz lies beside it)

    def policy(self):
        return policy_lib.make_policy(self.config.policy_config())


ES_MEAN = "state/.strategy.inner.mean"


GENOMES = ("best", "mean")


def checkpoint_json(path) -> pathlib.Path:
    """The .json of a checkpoint given as a run directory (its champion), a champion or a
    checkpoint, with or without its suffix."""
    path = pathlib.Path(path)
    return (path / "champion.json" if path.is_dir() else path).with_suffix(".json")


def read_checkpoint(path) -> tuple:
    """(its .json, what it holds, its run directory) of a checkpoint (checkpoint_json), or a
    UsageError naming a path that does not exist."""
    path = checkpoint_json(path)
    if not path.exists():
        raise UsageError(f"checkpoint {str(path)!r} does not exist: give a run directory, its "
                         "champion.json or a checkpoint .json")
    run_dir = path.parent if path.name == "champion.json" else path.parent.parent
    meta = read_json(path, "checkpoint")
    if not isinstance(meta, dict):
        raise UsageError(f"checkpoint {str(path)!r} is damaged: not a checkpoint's description")
    return path, meta, run_dir


def _run_config(meta: dict, run_dir: pathlib.Path, path: pathlib.Path) -> RunConfig:
    """The RunConfig a checkpoint replays under: its own (UsageError naming `path`, its .json,
    where damaged), or its run directory's."""
    if "run" in meta:
        return read_config(path, meta["run"])
    return read_config(run_dir / "config.json")


def load_champion(path, genome: str = "best") -> Champion:
    """Load a champion from a run directory, its champion.{npz,json}, or any checkpoint
    (the best agent of that checkpoint's population; in an evosax strategy's checkpoint
    written before populations were saved, the distribution's mean).

    genome "mean": an evolution strategy's distribution mean instead, from the checkpoint (a
    run directory's or champion's: its latest)."""
    if genome not in GENOMES:
        raise UsageError(f"genome={genome!r}: choose one of {GENOMES}")
    path = checkpoint_json(path)
    if genome == "mean" and path.name == "champion.json":
        path = path.parent / "checkpoints" / "latest.json"
    path, meta, run_dir = read_checkpoint(path)
    config = _run_config(meta, run_dir, path)
    npz = path.with_suffix(".npz")
    z = read_npz(npz)
    if genome == "mean":
        if ES_MEAN not in z:
            raise UsageError(f"{str(path)!r}: strategy {config.strategy.name!r} keeps no "
                             "distribution mean: use genome 'best'")
        genome = z[ES_MEAN]
    elif "genome" in z:
        genome = z["genome"]
    elif "population" in z and "scores" in z:
        best = int(np.argmax(np.where(np.isfinite(z["scores"]), z["scores"], -np.inf)))
        genome = z["population"][best]
    elif ES_MEAN in z:   # an evosax run's checkpoint from before populations were saved
        genome = z[ES_MEAN]
    else:
        raise UsageError(f"{str(npz)!r} holds no genome or population")
    genome = check_genomes(npz, genome, config)
    if genome.ndim != 1:
        raise UsageError(f"{str(npz)!r} holds a {genome.shape} array where one genome belongs")
    return Champion(genome=genome, config=config,
                    score=float(meta.get("score", math.nan)), generation=int(meta.get("generation", -1)),
                    table=meta.get("table") or meta.get("milestone") or "all", path=path)


# ---------------------------------------------------------------------------------- metrics

def start_metrics(path: pathlib.Path, names):
    """A new metrics.csv at `path`: its header of column `names` alone."""
    buf = io.StringIO()
    csv.DictWriter(buf, fieldnames=names).writeheader()
    atomic_write(pathlib.Path(path), buf.getvalue().encode())


def append_metrics(path: pathlib.Path, names, row: dict):
    """Append `row` to metrics.csv at `path` and flush it to disk (a kill leaves at most one
    torn row, which read_metrics leaves out)."""
    with open(path, "a", newline="") as f:
        csv.DictWriter(f, fieldnames=names).writerow(row)
        f.flush()
        os.fsync(f.fileno())


def metric_names(trainer) -> list:
    rates = list(trainer.strategy.rates(trainer.init().strategy))
    return (["generation", "milestone", "best", "mean", "median", *rates,
             *[f"n_{e}" for e in rules.EVENTS], "switched", "wall_seconds",
             "steps_per_second", "physics_steps_per_second"])


def metric_row(trainer, state_before, state, stats, seconds,
               steps: int | None = None) -> dict:
    """One metrics.csv row. `steps`: control steps simulated in `seconds` (default this run's
    generation; in a sweep, every run's generation, as they were stepped together)."""
    fitness = np.asarray(stats["fitness"])
    finite = np.asarray(stats["finite"])
    ok = fitness[finite] if finite.any() else np.array([np.nan])
    counts = np.asarray(stats["counts"])
    steps = trainer.steps_per_generation if steps is None else steps
    row = {"generation": int(state.generation), 
           "milestone": trainer.table_names[int(state_before.curriculum.milestone)],
           "best": float(ok.max()), "mean": float(ok.mean()), "median": float(np.median(ok))}
    row.update({k: float(v) for k, v in trainer.strategy.rates(state.strategy).items()})
    row.update({f"n_{e}": int(c) for e, c in zip(rules.EVENTS, counts)})
    row.update({"switched": int(bool(stats["switched"])), "wall_seconds": round(seconds, 4),
                "steps_per_second": round(steps / seconds, 1),
                "physics_steps_per_second": round(steps * trainer.scene.physics.substeps / seconds, 1)})
    return row


def outcome_share(row: dict, outcome: str = "target_wall") -> float:
    """The share of a metrics row's completed flights (its n_<outcome> counts over every
    agent of the generation) that ended in `outcome`; NaN if none completed."""
    done = sum(int(row[f"n_{o}"]) for o in rules.OUTCOMES)
    return int(row[f"n_{outcome}"]) / done if done else math.nan


def read_metrics(path, damaged: list | None = None) -> list:
    """metrics.csv's rows ({column: text}) that parse completely: a line ended, every column
    filled, no NUL. A row torn by a kill or a full disk (its line cut short: `1`, the start of
    `10,...`; a tail of NULs a crash left) is left out, and appended to `damaged` (a list) if
    given: a resume drops it and redoes its generation."""
    path = pathlib.Path(path)
    if not path.exists():
        return []
    text = path.read_bytes().decode("utf-8", errors="replace")
    lines = text.splitlines(keepends=True)
    if not lines:
        return []
    header, body = lines[0], lines[1:]
    names = next(csv.reader([header.strip("\r\n").replace("\0", "")]), [])
    rows = []
    for line in body:
        cells = None
        if line.endswith("\n") and "\0" not in line and "\ufffd" not in line:
            cells = next(csv.reader([line.rstrip("\r\n")]), [])
        if cells is not None and len(cells) == len(names) and all(c != "" for c in cells):
            rows.append(dict(zip(names, cells)))
        elif line.strip("\r\n") and damaged is not None:
            damaged.append(line)
    return rows


def trained_so_far(path) -> dict:
    """How much training a checkpoint (or champion) at `path` had: {"steps": simulated control
    steps, "seconds": the run's wall clock to it}. A PPO checkpoint (shaper.ppo) keeps its
    steps (env_steps) and its metrics.csv the elapsed seconds of each evaluation; an evolution
    run's is its generation x population x episodes x episode steps (the run's config), its
    seconds the sum of the generations' wall_seconds (in a sweep, the whole sweep's)."""
    path, meta, run_dir = read_checkpoint(path)
    rows = read_metrics(run_dir / "metrics.csv")
    if "env_steps" in meta:
        done = [r for r in rows if int(r["env_steps"]) <= int(meta["env_steps"])]
        return {"steps": int(meta["env_steps"]),
                "seconds": float(done[-1]["elapsed_seconds"]) if done else math.nan}
    generation = int(meta["generation"])
    done = [float(r["wall_seconds"]) for r in rows if int(r["generation"]) <= generation]
    return {"steps": generation * _run_config(meta, run_dir, path).steps_per_generation,
            "seconds": sum(done) if len(done) == generation else math.nan}


# ------------------------------------------------------------------------------ run directory

LOCK_NAME = "run.lock"


class RunLock:
    """An exclusive flock on `run.lock` in a run directory, held while one process writes the
    run. The file says who holds it (pid, host, since when); the kernel drops the lock when its
    process dies, so a file left by a killed run blocks nothing."""

    def __init__(self, directory: pathlib.Path):
        self.directory = pathlib.Path(directory)
        self.path = self.directory / LOCK_NAME
        self._fd = None
        self._made = False   # whether acquire made the directory

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self):
        """Take the lock (if this object does not hold it yet), or raise UsageError naming its
        holder."""
        if self.held:
            return
        self._made = not self.directory.exists()
        self.directory.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = dict(line.partition(" ")[::2] for line in
                          os.pread(fd, 4096, 0).decode(errors="replace").splitlines())
            os.close(fd)
            who = (f"pid {holder['pid']} on {holder.get('host', '?')}, since {holder.get('since', '?')}"
                   if "pid" in holder else "a process that has not yet written its pid")
            raise UsageError(f"{str(self.directory)!r} is in use: {who} holds {LOCK_NAME}. One "
                             "process writes a run at a time: wait for it to end, or stop it") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, (f"pid {os.getpid()}\nhost {socket.gethostname()}\n"
                       f"since {time.strftime('%Y-%m-%dT%H:%M:%S%z')}\n").encode(), 0)
        self._fd = fd

    def release(self):
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def abandon(self):
        """Release the lock of a run that never started: a directory that acquire made is
        removed again (it holds only run.lock), so a refused start leaves nothing behind."""
        made, self._made = self._made and self.held, False
        self.release()
        if made:
            self.path.unlink(missing_ok=True)
            with contextlib.suppress(OSError):
                self.directory.rmdir()


def resumed_config(out: pathlib.Path, stored: RunConfig, asked: dict) -> RunConfig:
    """The config a resume of the run in `out` goes on with. `asked`: settings given with the
    resume. Each must be the run's own (UsageError names the first that is not), except
    `generations`, which may extend the run: in schedule mode the last milestone's entry grows
    by as many (it is never left, so its entry only says how long the run goes on)."""
    generations = asked.get("generations", stored.generations)
    if not (isinstance(generations, int) and generations >= stored.generations):
        raise UsageError(f"--resume {str(out)!r}: generations={generations!r}: a resume can extend "
                         f"the run's {stored.generations} generations, not shorten them")
    config = stored
    if generations > stored.generations:
        schedule = tuple(stored.curriculum.schedule)
        if stored.curriculum.mode == "schedule":
            schedule = (*schedule[:-1], schedule[-1] + generations - stored.generations)
        config = stored.replace(generations=generations, schedule=schedule)
    for name, value in asked.items():
        name = setting_name(name)
        have = config.get(name)
        if isinstance(have, tuple):
            value = tuple(value)
        if name == "curriculum.schedule" and config.curriculum.mode == "schedule":
            same = len(value) == len(have) and value[:-1] == have[:-1]
        else:
            same = name == "generations" or value == have
        if not same:
            raise UsageError(f"--resume {str(out)!r}: its config has {short_name(name)}={have!r} "
                             f"but this run asks for {value!r}; resume with the run's own "
                             "settings (only --generations may grow)")
    return config


def _check_writable(out: pathlib.Path):
    """UsageError unless `out` can be made and written: its nearest existing ancestor must be a
    directory this process may write (a file there, or a read-only place, is refused before
    anything is written)."""
    where = out if out.is_dir() else out.parent
    while not where.exists() and where != where.parent:
        where = where.parent
    if not where.is_dir():
        raise UsageError(f"--out {str(out)!r}: {str(where)!r} is a file, not a directory: "
                         "choose a path under a directory")
    if not os.access(where, os.W_OK | os.X_OK):
        raise UsageError(f"--out {str(out)!r}: {str(where)!r} is not writable by this process: "
                         "choose a directory it can write")


def prepare_run_dir(out: pathlib.Path, config: RunConfig | None, resume: bool,
                    settings: dict | None = None):
    """Check `out` before anything is written. Returns the config to use. On resume the
    settings asked for are `config`'s, or `settings` (the flags given) where config is None."""
    cfg_path = out / "config.json"
    if resume:
        if not cfg_path.exists():
            raise UsageError(f"--resume {str(out)!r}: no config.json there, so it is not a run")
        stored = read_config(cfg_path)
        asked = config.flat() if config is not None else dict(settings or {})
        config = resumed_config(out, stored, asked)
        if not _checkpoint_paths(out / "checkpoints"):
            raise UsageError(f"--resume {str(out)!r}: no checkpoint yet (checkpoints/latest.json)")
        return config
    _check_writable(out)
    # A run.lock alone is what a run killed before its first write leaves.
    if out.exists() and (not out.is_dir() or any(p.name != LOCK_NAME for p in out.iterdir())):
        if cfg_path.exists():
            raise UsageError(f"--out {str(out)!r} already holds a run: pass --resume {str(out)!r} "
                             "to continue it, or choose a new --out")
        raise UsageError(f"--out {str(out)!r} exists and is not a run directory: choose a new or "
                         "empty directory")
    return config


def _checkpoint_paths(ckpt_dir: pathlib.Path) -> list:
    """The checkpoints (paths without suffix) a resume may start from, in the order it tries
    them: latest, then gen_NNNNN and switch_NNNNN, latest generation first."""
    stems = {p.stem for p in ckpt_dir.glob("*.npz")} | {p.stem for p in ckpt_dir.glob("*.json")}
    numbered = sorted((s for s in stems if s.partition("_")[0] in ("gen", "switch")
                       and s.partition("_")[2].isdigit()),
                      key=lambda s: (-int(s.partition("_")[2]), s))
    return [ckpt_dir / s for s in (["latest"] if "latest" in stems else []) + numbered]


def _intact_state(path: pathlib.Path, template) -> tuple:
    """(state, None) if the checkpoint at `path` is intact: its .json parses, its .npz loads
    with every field of `template` (a fresh state) at the right shape, and both name the same
    generation; else (None, why)."""
    try:
        generation = int(json.loads(path.with_suffix(".json").read_text())["generation"])
    except FileNotFoundError:
        return None, "no .json"
    except (OSError, ValueError, KeyError, TypeError) as e:
        return None, f".json: {type(e).__name__}: {e}"
    try:
        state = load_checkpoint(path, template)
    except UsageError as e:        # the .npz missing or damaged (read_npz says which)
        return None, str(e)
    except (OSError, ValueError, KeyError) as e:   # its arrays not the run's state
        return None, f".npz: {type(e).__name__}: {e}"
    if int(state.generation) != generation:
        return None, f".json says generation {generation}, .npz holds {int(state.generation)}"
    return state, None


class RunDir:
    """One run's directory: its config, metrics.csv, checkpoints and champion, written for the
    run's `trainer` (its config already checked against the directory: prepare_run_dir).
    refresh_plot(out): called after the generations that checkpoint (None: no plot). lock:
    the directory's RunLock, perhaps already held (default: a new one, taken by take())."""

    def __init__(self, out, trainer, resume: bool, refresh_plot=None, lock: RunLock | None = None):
        self.out = pathlib.Path(out)
        self.trainer = trainer
        self.config = trainer.config
        self.resume = resume
        self.refresh_plot = refresh_plot
        self.ckpt_dir = self.out / "checkpoints"
        self.names = metric_names(self.trainer)
        self.lock = lock or RunLock(self.out)   # open_runs takes it before the trainer is made
        self._resumed = None

    def take(self):
        """Lock the directory; on resume, then find the state to go on from (nothing written
        but run.lock). Raises UsageError if another process holds it or no checkpoint is intact."""
        self.lock.acquire()
        if self.resume:
            try:
                self._resumed = self._newest_intact()
            except BaseException:
                self.lock.release()
                raise

    def _newest_intact(self):
        """The newest intact checkpoint's state; says on stderr which ones it skipped and why."""
        skipped, template = [], self.trainer.init()
        for path in _checkpoint_paths(self.ckpt_dir):
            state, why = _intact_state(path, template)
            if state is None:
                skipped.append(f"{path.name} ({why})")
                continue
            if skipped:
                print(f"resume {str(self.out)!r}: skipped damaged checkpoints {'; '.join(skipped)}; "
                      f"resuming from {path.name} (generation {int(state.generation)})",
                      file=sys.stderr, flush=True)
            self._check_engine(path)
            return state
        raise UsageError(f"--resume {str(self.out)!r}: no intact checkpoint in {str(self.ckpt_dir)!r}: "
                         + "; ".join(skipped))

    def _check_engine(self, path: pathlib.Path):
        """A resume goes on with the engine its checkpoint `path` was made with (sim.engine):
        on another backend (an "auto" that picks mjx here, cpu there) it is refused, its
        episodes would differ; on the cpu backend's other loop (no compiler here) it is said,
        the loops give bitwise the same episodes (tests/test_native.py). A checkpoint written
        before the engine was recorded says nothing."""
        ran = json.loads(path.with_suffix(".json").read_text()).get("engine")
        if not isinstance(ran, dict):
            return
        here, out = sim.engine(self.trainer.backend), str(self.out)
        if ran.get("backend") != here["backend"]:
            hint = " (JAX_PLATFORMS=cpu has backend 'auto' pick it)" if ran.get("backend") == "cpu" else ""
            raise UsageError(f"--resume {out!r}: its generations ran on the {ran.get('backend')} "
                             f"backend, here backend={self.config.backend!r} is "
                             f"{here['backend']}, whose episodes differ: resume on a machine "
                             f"where it is {ran.get('backend')}{hint}")
        if ran.get("loop") != here.get("loop"):
            print(f"resume {out!r}: its generations ran on the cpu backend's {ran.get('loop')} "
                  f"loop, these run on its {here.get('loop')} loop (the two give bitwise the same "
                  "episodes)", file=sys.stderr, flush=True)

    def open(self):
        """The state to go on from: the newest intact checkpoint, or a fresh start (written
        out). Call after take()."""
        if self.resume:
            state = self._resumed
            done = int(state.generation)
            # Rows past the checkpoint (a kill between the two writes, or a damaged latest
            # checkpoint) are redone.
            damaged = []
            rows = [r for r in read_metrics(self.out / "metrics.csv", damaged)
                    if int(r["generation"]) <= done]
            if damaged:
                print(f"resume {str(self.out)!r}: dropped {len(damaged)} damaged row(s) of "
                      "metrics.csv (cut short); their generations are redone",
                      file=sys.stderr, flush=True)
            # An event newer than the run's rows (goal_approach, 2026-12-24) counted none in them.
            newer = {n: "0" for n in self.names if n.startswith("n_")}
            buf = io.StringIO()
            w = csv.DictWriter(buf, fieldnames=self.names)
            w.writeheader()
            w.writerows({**newer, **r} for r in rows)
            atomic_write(self.out / "metrics.csv", buf.getvalue().encode())
            if read_config(self.out / "config.json") != self.config:
                # Extended (--generations): the new count, written whole or not at all.
                atomic_write(self.out / "config.json",
                              json.dumps(self.config.to_json(), indent=1).encode())
            return state
        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        atomic_write(self.out / "config.json", json.dumps(self.config.to_json(), indent=1).encode())
        start_metrics(self.out / "metrics.csv", self.names)
        return self.trainer.init()

    def done(self, state) -> bool:
        return int(state.generation) >= self.config.generations

    def record(self, before, state, stats, seconds: float, steps: int) -> dict:
        """The metrics row, then the checkpoints of this generation (in that order: a kill
        between them costs only the redone generation), then the champion after the last."""
        row = metric_row(self.trainer, before, state, stats, seconds, steps)
        append_metrics(self.out / "metrics.csv", self.names, row)
        if not np.asarray(stats["finite"]).any():
            return row   # nothing to keep: train_runs stops, and a resume would redo it
        g, trainer, config = int(state.generation), self.trainer, self.config
        info = {"best": row["best"], "mean": row["mean"]}
        save_checkpoint(self.ckpt_dir / "latest", trainer, state, info, stats)
        if row["switched"]:
            save_checkpoint(self.ckpt_dir / f"switch_{g:05d}", trainer, state, info, stats)
        if g % config.checkpoint_every == 0 or row["switched"] or g == config.generations:
            if g % config.checkpoint_every == 0:
                save_checkpoint(self.ckpt_dir / checkpoint_name(g), trainer, state, info, stats)
            if self.refresh_plot is not None:
                self.refresh_plot(self.out)
        if g == config.generations:
            fitness = _champion_scores(stats)
            best = int(np.argmax(fitness))
            save_champion(self.out, trainer, np.asarray(stats["population"])[best], fitness[best],
                          g, row["milestone"])
        return row
