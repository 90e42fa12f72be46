"""A run's files written whole or not at all, and read back with errors that name them: JSON,
npz archives and a run's config.json."""

from __future__ import annotations

import io
import json
import os
import pathlib
import zipfile
import zlib

import numpy as np

from shaper.settings import RunConfig, UsageError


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


def npz_bytes(arrays: dict) -> bytes:
    """`arrays` ({name: array}) as the bytes of an .npz archive."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()
