"""Bad input, said in one line: UsageError, the one declaration of a setting (`setting`: its
default, Range, choices and help), the one check of every setting against it, and the
scripts' one way out (exit status 2).

Imports nothing of shaper, so that every stage's config (scene.Physics, rules.RulesConfig,
policy.PolicySettings, the strategies', the curriculum's) can declare its settings with
`setting` and check them with `check_settings`, and every script can end with `script`."""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import functools
import math
import numbers
import sys


class UsageError(ValueError):
    """Bad settings or a bad run directory: the message names the value and what is valid."""


@dataclasses.dataclass(frozen=True)
class Range:
    """What a numeric setting may be: a finite number (an integer if `integer`) from `low` to
    `high` (None: unbounded; the ends included unless `open_low` / `open_high`). `unit` and
    `note` are said after it. A tuple setting's every item must be in the range."""

    low: float | None = None
    high: float | None = None
    integer: bool = False
    open_low: bool = False
    open_high: bool = False
    unit: str = ""
    note: str = ""
    optional: bool = False      # None is valid too (the note says what it means)

    def holds(self, value) -> bool:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            return False
        if self.integer and not isinstance(value, numbers.Integral):
            return False
        if not math.isfinite(value):
            return False
        if self.low is not None and (value <= self.low if self.open_low else value < self.low):
            return False
        return self.high is None or (value < self.high if self.open_high else value <= self.high)

    def __str__(self) -> str:
        show = lambda v: f"{v:,}" if isinstance(v, int) else f"{v:g}"
        if self.low is not None and self.high is not None:   # finite, as any such range is
            where = (f"in {'(' if self.open_low else '['}{show(self.low)}, {show(self.high)}"
                     f"{')' if self.open_high else ']'}")
            text = f"an integer {where}" if self.integer else where
        else:
            text = "an integer" if self.integer else "a finite number"
            if self.low is not None:
                text += f" {'>' if self.open_low else '>='} {show(self.low)}"
            elif self.high is not None:
                text += f" {'<' if self.open_high else '<='} {show(self.high)}"
        return (f"must be {text}{' ' + self.unit if self.unit else ''}"
                f"{' (' + self.note + ')' if self.note else ''}")


FINITE = Range()


def setting(default, range: Range | None = None, help: str = "", choices=(), metavar: str = ""):
    """A dataclass field that declares a setting, once: its default, its Range (a numeric
    setting's), its choices (a named one's), its help and the metavar of its flag where
    neither says it (a path's: "PATH"). check_settings reads the range and the choices;
    scripts/evolve.py makes the setting's flag, its help and its metavar from them;
    config.json names it by its field."""
    return dataclasses.field(default=default, metadata={
        "range": range, "choices": tuple(choices), "help": help, "metavar": metavar})


def declared(config, key: str) -> dict:
    """{field: its declaration's `key`} ('range', 'choices', 'help') of the dataclass (or its
    class) `config`, for the fields declared with `setting` that have one."""
    return {f.name: f.metadata[key] for f in dataclasses.fields(config)
            if f.metadata.get(key)}


def check_settings(config, ranges: dict | None = None, error=ValueError, flag: str = "") -> None:
    """Check every field of the dataclass `config` against its declaration (`setting`): each
    numeric one (numbers, and tuples of numbers; not bools, not None) against its Range (one
    with none must still be finite), each field with a Range that is not a number, and each
    field with choices against them. `ranges` ({field: Range}) adds ranges of fields declared
    without `setting`. Raises `error`("field=value: must be ...") or "field=value: choose one
    of (...)" for the first that fails, in the fields' order: the form shaper.settings turns
    into the flag's "--field=value: ..."; with `flag` ("--") in that form at once."""
    ranges = {**declared(config, "range"), **(ranges or {})}
    choices = declared(config, "choices")
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        name = flag + field.name.replace("_", "-") if flag else field.name
        if field.name in choices:
            if value not in choices[field.name]:
                raise error(f"{name}={value!r}: choose one of {choices[field.name]}")
            continue
        want = ranges.get(field.name)
        if want is None and not _numeric(value):
            continue
        want = want or FINITE
        items = value if isinstance(value, (tuple, list)) else (value,)
        if value is None and want.optional:
            continue
        if value is None or not all(want.holds(v) for v in items):
            each = "each " if isinstance(value, (tuple, list)) else ""
            raise error(f"{name}={value!r}: {each}{want}")


def _numeric(value) -> bool:
    items = value if isinstance(value, (tuple, list)) else (value,)
    return bool(items) and all(isinstance(v, numbers.Real) and not isinstance(v, bool)
                               for v in items)


# ---------------------------------------------------------------------- the scripts' way out

def os_error_line(e: OSError) -> str:
    """One line for a file the program could not read or write: the file, and why."""
    name = e.filename if e.filename is not None else "a file"
    line = f"{str(name)!r}: {e.strerror or e}"
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        line += (": the disk is full. Files written before it are kept whole (a run's "
                 "checkpoints included): free space, then --resume the run")
    elif e.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        line += ": choose a directory this process can write (--out)"
    elif e.errno in (errno.ENOTDIR, errno.EEXIST):
        line += ": a file stands where a directory should be: choose another path"
    return line


@contextlib.contextmanager
def settings_checked():
    """The ValueErrors of the settings checks run inside (a stage's config, a parse of a flag)
    are bad input: raised on as UsageError, so that `script` says them in one line."""
    try:
        yield
    except UsageError:
        raise
    except ValueError as e:
        raise UsageError(str(e)) from None


def script(name: str):
    """A script's main(argv) -> int, made to end every UsageError (bad settings, a damaged
    or missing file) and every OSError (a file it cannot read or write, a full disk) with one
    line "name: error: ..." on stderr and exit status 2: the one way every script says so."""
    def wrap(main):
        @functools.wraps(main)
        def run(argv=None) -> int:
            try:
                return main(argv)
            except UsageError as e:
                line = str(e)
            except OSError as e:
                line = os_error_line(e)
            except KeyboardInterrupt:
                # Ctrl-C (or SIGINT): what was written stays (a run resumes from its newest
                # checkpoint); no traceback.
                print(f"{name}: interrupted", file=sys.stderr, flush=True)
                return 130
            print(f"{name}: error: {line}", file=sys.stderr, flush=True)
            return 2
        return run
    return wrap
