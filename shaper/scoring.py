"""Score tables: points per event, and an episode's score from its event counts (the NaN
rule). Episodes only count events (shaper.events); their score under a milestone's table is
reckoned afterwards, outside the physics loop.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from shaper.rules import EVENTS

# Milestone score tables: points per event. -250 target wall and +250 cannon hold throughout.
TABLES = {
    "contact": {"arm_contact": 10.0, "target_wall": -250.0, "cannon": 250.0},
    "safe_wall": {"safe_wall": 50.0, "target_wall": -250.0, "cannon": 250.0},
    "goal_box": {"goal_box": 300.0, "target_wall": -250.0, "cannon": 250.0},
    # The original program's scores, all at once: the single-table baseline.
    "all": {"arm_contact": 10.0, "safe_wall": 50.0, "goal_box": 300.0,
            "target_wall": -250.0, "cannon": 250.0},
    # Ours, for the held-out goal (few target-wall flights): the target wall costs twice as
    # much, and arm contacts earn nothing (under 'all', touching a polygon many times pays).
    "defend": {"safe_wall": 50.0, "goal_box": 300.0, "target_wall": -500.0, "cannon": 250.0},
    # The goal box as the aim (issue 37): it pays most, the cannon little more than a safe
    # wall, and each level of approach to the box's mouth after the arm struck the polygon
    # (RulesConfig.goal_approach) pays a share of it, so that a flight steered nearly into the
    # box ranks above one batted anywhere else. The target wall costs as under 'defend'.
    "goal": {"goal_box": 500.0, "goal_approach": 50.0, "safe_wall": 50.0, "cannon": 100.0,
             "target_wall": -500.0},
    # 'goal' with the target wall at four times the goal box: under 'goal' a champion traded
    # 36 % goal box for 11 % target wall (held out), a trade this table makes a loss. From random
    # genomes it keeps the search from the box; as a second stage after 'goal' it keeps the box
    # and gives up the target wall (RESULTS 2t, docs/goal-cpu-strict).
    "goal_strict": {"goal_box": 500.0, "goal_approach": 50.0, "safe_wall": 50.0, "cannon": 100.0,
                    "target_wall": -2000.0},
}
# 'defend' with a flight that outlasts the time-out (--flight-timeout: the arm holds or juggles
# the polygon) costing as the target wall: under 'defend' holding scores 0 and keeps the next
# launch away, a trap some seeds never leave (RESULTS 2v).
TABLES["defend_hold"] = dict(TABLES["defend"], timeout=TABLES["defend"]["target_wall"])

NAN_SCORE = -1.0e9  # the score of an episode whose physics blew up: worse than any real one
_NAN = EVENTS.index("nan")


def table_weights(name: str) -> np.ndarray:
    """Points per event of a named table, (len(EVENTS),)."""
    if name not in TABLES:
        raise ValueError(f"score table {name!r}: choose one of {tuple(TABLES)}")
    return np.array([TABLES[name].get(e, 0.0) for e in EVENTS], np.float32)


def points(counts, table):
    """Points of event counts (..., len(EVENTS)) under `table` (len(EVENTS),): (...,). No NaN
    rule: also for counts pooled over many episodes or flights. JAX arrays give float32 (an
    episode's points are whole multiples of the table's entries, exact there); numpy counts
    give float64 (pooled counts can pass float32's 2**24 of exact integers)."""
    if isinstance(counts, jax.Array):
        return counts.astype(jnp.float32) @ jnp.asarray(table, jnp.float32)
    return np.asarray(counts, np.float64) @ np.asarray(table, np.float64)


def score(counts, table):
    """The score of episodes from their event counts (..., len(EVENTS)) under `table`
    (len(EVENTS),): (...,), their points, or NAN_SCORE for an episode whose physics blew up
    (a "nan" count), whatever it scored before. JAX or numpy, as `points`."""
    xp = jnp if isinstance(counts, jax.Array) else np
    counts = counts if xp is jnp else np.asarray(counts)
    total = points(counts, table)
    return xp.where(counts[..., _NAN] > 0, xp.asarray(NAN_SCORE, total.dtype), total)
