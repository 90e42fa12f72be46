"""Milestones and the plateau rule (SHAPER paper, sections 3.3-3.4 and 4).

The paper trains with one score table (a "milestone") at a time and moves to the next one when
the average score plateaus; the same plateau test, "the average score has not risen by 10 % over
a 100-generation window", also doubles the GA's mutation rate. Both uses go through the one
definition here, `plateaued`.

The plateau window is a ring buffer of per-generation mean scores:
  history: (window,) float32, the k-th mean recorded since the last reset is at k % window;
  count:   int32, how many means were recorded since the last reset.
`record` writes one mean, `plateaued` reads the newest and the oldest of the window.

Milestone curriculum, three modes (`CurriculumConfig.mode`):
  "plateau":  switch to the next milestone when the mean score plateaus (same rule), but not
              before `min_generations` generations in the milestone;
  "schedule": a fixed number of generations per milestone, e.g. (300, 300, 100);
  "single":   one score table (default "all") for the whole run, never switches.
The milestone names are the score-table names owned by shaper.rules; this module only passes the
strings around. Everything that runs per generation (`record`, `plateaued`, `update`) is pure jnp
and jit-able with the config static.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from shaper import pytree, scoring
from shaper.usage import Range, check_settings, setting

# Score tables, in the order the paper trains them (names of shaper.rules' tables).
MILESTONES: tuple[str, ...] = ("contact", "safe_wall", "goal_box")
MODES: tuple[str, ...] = ("plateau", "schedule", "single")

# Floor on |mean_then| so that a "10 % rise" is defined when the old mean is zero.
TINY = 1e-6


# --------------------------------------------------------------------------------------------
# The plateau rule (one definition, used by the GA's mutation doubling and by the curriculum)
# --------------------------------------------------------------------------------------------


def empty_history(window: int) -> jax.Array:
    """A fresh ring buffer of means: (window,) float32 zeros (ignored until `window` are recorded)."""
    if int(window) < 1:
        raise ValueError(f"plateau window must be >= 1, got {window!r}")
    return jnp.zeros((int(window),), jnp.float32)


def record(history: jax.Array, count: jax.Array, mean: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Append one generation's mean score to the ring buffer.

    history: (window,) float32; count: int32 scalar (means recorded since the last reset);
    mean: float scalar. A non-finite mean (e.g. a population that all failed) is replaced by the
    previous recorded mean (0 right after a reset) so it cannot poison the plateau arithmetic.
    Returns (history, count + 1).
    """
    window = history.shape[0]
    count = jnp.asarray(count, jnp.int32)
    previous = jnp.where(count > 0, history[(count - 1) % window], 0.0)
    mean = jnp.asarray(mean, jnp.float32)
    mean = jnp.where(jnp.isfinite(mean), mean, previous)
    return history.at[count % window].set(mean), count + 1


def plateaued(history: jax.Array, count: jax.Array, window: int, gain: float) -> jax.Array:
    """Has the mean score failed to rise by `gain` (e.g. 0.10 = 10 %) over the last window?

    history: (window,) ring buffer written by `record`; count: int32 means recorded since the
    last reset; window: the buffer length (static); gain: required relative rise.
    With now = the newest mean and then = the oldest mean still in the window (recorded
    window - 1 generations before now), returns a bool scalar that is True exactly when

        count >= window  and  now - then < gain * max(|then|, 1e-6)

    The absolute value keeps "rose by 10 %" meaningful for negative means (from -100 a rise
    to -90 is needed), and the 1e-6 floor for a zero mean (any rise above 1e-7 counts).
    """
    if history.shape[0] != int(window):
        raise ValueError(
            f"history has length {history.shape[0]} but window is {window!r}; they must match"
        )
    count = jnp.asarray(count, jnp.int32)
    now = history[(count - 1) % window]
    then = history[count % window]  # the slot the next record overwrites: the oldest
    required = gain * jnp.maximum(jnp.abs(then), TINY)
    return (count >= window) & (now - then < required)


# --------------------------------------------------------------------------------------------
# Milestone curriculum
# --------------------------------------------------------------------------------------------


def parse_schedule(text: str) -> tuple[int, ...]:
    """Parse a schedule such as "300,300,100" into (300, 300, 100).

    Each entry is a positive whole number of generations for one milestone. Raises ValueError,
    quoting the input, on empty input, non-integers or entries < 1.
    """
    if not isinstance(text, str):
        raise ValueError(f"schedule must be a string like '300,300,100', got {text!r}")
    parts = [p.strip() for p in text.split(",")]
    if not text.strip() or any(p == "" for p in parts):
        raise ValueError(
            f"bad schedule {text!r}: expected comma-separated generation counts like '300,300,100'"
        )
    counts = []
    for p in parts:
        try:
            n = int(p)
        except ValueError:
            raise ValueError(
                f"bad schedule {text!r}: {p!r} is not a whole number of generations"
            ) from None
        if n < 1:
            raise ValueError(f"bad schedule {text!r}: every entry must be >= 1, got {n}")
        counts.append(n)
    return tuple(counts)


@dataclasses.dataclass(frozen=True)
class CurriculumConfig:
    """Static curriculum settings (hashable, so it can be a static argument of jit), each
    declared once (usage.setting); schedule is checked in __post_init__ as well.

    schedule may also be given as a string "300,300,100"; one entry per milestone; the last
    entry is the last milestone's share of the run.
    """

    mode: str = setting("plateau", choices=MODES,
                        help="plateau (switch milestones when the mean score plateaus, the "
                             "paper's rule), schedule (a fixed number of generations each) or "
                             "single (one table for the whole run)")
    milestones: tuple[str, ...] = setting(MILESTONES, help="score-table names in training "
                                                           "order (plateau and schedule modes)")
    window: int = setting(100, Range(1, integer=True),
                          "the plateau rule's window in generations")
    gain: float = setting(0.10, Range(0), "the plateau rule: the mean not up by this share over "
                                          "the window")
    min_generations: int | None = setting(None, Range(0, integer=True, optional=True,
                                                      note="or none: the window"),
                                          "least generations per milestone in plateau mode")
    schedule: tuple[int, ...] | str = setting((300, 300, 100),
                                              help="generations per milestone (schedule mode)")
    single_table: str = setting("all", choices=tuple(scoring.TABLES),
                                help="the score table of single mode")

    def __post_init__(self):
        milestones = tuple(self.milestones)
        if not milestones or not all(isinstance(m, str) and m for m in milestones):
            raise ValueError(f"milestones must be non-empty table names, got {self.milestones!r}")
        object.__setattr__(self, "milestones", milestones)
        check_settings(self)
        schedule = self.schedule
        if isinstance(schedule, str):
            schedule = parse_schedule(schedule)
        schedule = tuple(schedule)
        if any(not isinstance(n, int) or isinstance(n, bool) or n < 1 for n in schedule):
            raise ValueError(f"schedule={self.schedule!r}: entries must be whole numbers >= 1")
        if self.mode == "schedule" and len(schedule) != len(milestones):
            raise ValueError(
                f"schedule={schedule!r}: {len(schedule)} entries for the {len(milestones)} "
                f"milestones {milestones!r}; give one count per milestone"
            )
        object.__setattr__(self, "schedule", schedule)

    @property
    def least_generations(self) -> int:
        """min_generations, or the window where it is None (kept None, so that a changed
        window moves it too)."""
        return int(self.window if self.min_generations is None else self.min_generations)


@pytree.dataclass
class CurriculumState:
    """Where the run is in the curriculum (a pytree).

    milestone: int32, index into `tables(config)`.
    generations_in_milestone: int32, generations completed under the current milestone.
    mean_history: (window,) float32 ring buffer of mean scores (see `record`).
    count: int32, means recorded since the last milestone change.
    """

    milestone: jax.Array
    generations_in_milestone: jax.Array
    mean_history: jax.Array
    count: jax.Array


def tables(config: CurriculumConfig) -> tuple[str, ...]:
    """The score-table names this run uses, indexed by `CurriculumState.milestone`."""
    return (config.single_table,) if config.mode == "single" else config.milestones


def last_milestone(config: CurriculumConfig) -> int:
    """The index of the run's last milestone (the one never left)."""
    return len(tables(config)) - 1


def init(config: CurriculumConfig) -> CurriculumState:
    """The state at the start of a run: first milestone, empty window."""
    return CurriculumState(
        milestone=jnp.zeros((), jnp.int32),
        generations_in_milestone=jnp.zeros((), jnp.int32),
        mean_history=empty_history(config.window),
        count=jnp.zeros((), jnp.int32),
    )


def update(
    config: CurriculumConfig, state: CurriculumState, mean_score: jax.Array
) -> tuple[CurriculumState, jax.Array]:
    """Close one generation: record its mean score and decide whether to change milestone.

    config: static; state: CurriculumState; mean_score: float scalar, the population's average
    score this generation under the current milestone's table.
    Returns (state, switched) with switched a bool scalar: True when this generation ended the
    milestone, so the next generation is scored with `tables(config)[state.milestone]`. On a
    switch the generation count and the plateau window restart (the new table's scores are on
    another scale). The last milestone is never left.
    """
    history, count = record(state.mean_history, state.count, mean_score)
    generations = state.generations_in_milestone + 1
    can_advance = state.milestone < last_milestone(config)

    if config.mode == "single":
        switched = jnp.zeros((), bool)
    elif config.mode == "schedule":
        quota = jnp.asarray(config.schedule, jnp.int32)[state.milestone]
        switched = can_advance & (generations >= quota)
    else:  # plateau
        flat = plateaued(history, count, config.window, config.gain)
        switched = can_advance & flat & (generations >= config.least_generations)

    state = CurriculumState(
        milestone=state.milestone + switched.astype(jnp.int32),
        generations_in_milestone=jnp.where(switched, 0, generations).astype(jnp.int32),
        mean_history=history,
        count=jnp.where(switched, 0, count).astype(jnp.int32),
    )
    return state, switched


def schedule_total(config: CurriculumConfig) -> int:
    """Total generations of a schedule-mode run (sum of the schedule), e.g. 700 for 300,300,100."""
    if config.mode != "schedule":
        raise ValueError(
            f"schedule_total needs mode 'schedule', but the curriculum mode is {config.mode!r}"
        )
    return int(sum(config.schedule))
