"""A run directory: its layout, and the writer that fills it (RunDir), under its lock (RunLock),
started fresh or resumed.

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

What the files hold is written and read by shaper.files (config.json), shaper.checkpoints
(checkpoints, champion) and shaper.metrics (metrics.csv); reading a run needs no trainer. Writing
one takes the run's trainer (shaper.training.Trainer) as an argument: its key, strategy, tables
and first state.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import json
import os
import pathlib
import socket
import sys
import time

import numpy as np

from shaper import sim
from shaper.checkpoints import (champion_scores, checkpoint_name, load_checkpoint, load_start,
                                save_champion, save_checkpoint)
from shaper.files import atomic_write, read_config
from shaper.metrics import append_metrics, metric_names, metric_row, read_metrics, start_metrics
from shaper.settings import RunConfig, UsageError, setting_name, short_name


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
    settings asked for are `config`'s, or `settings` (the flags given) where config is None;
    a fresh run's start_from is checked (checkpoints.load_start), a resume's is not read: it
    goes on from the run's own checkpoints."""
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
    if config is not None:
        load_start(config)   # its start genome loads and fits this run's network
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
        # The template is a random start, whatever start_from says: a resume needs no start file.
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
        out; from the genome of its start_from where it has one). Call after take()."""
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
        state = self.trainer.init(load_start(self.config))   # before the first write
        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        atomic_write(self.out / "config.json", json.dumps(self.config.to_json(), indent=1).encode())
        start_metrics(self.out / "metrics.csv", self.names)
        return state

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
            fitness = champion_scores(stats)
            best = int(np.argmax(fitness))
            save_champion(self.out, trainer, np.asarray(stats["population"])[best], fitness[best],
                          g, row["milestone"])
        return row
