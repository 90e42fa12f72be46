"""Small statistics for held-out results: an interval for a share, a paired test of two policies.

Pure functions of counts (Python numbers and numpy arrays), no JAX: the evaluation's reports
call them on the per-flight outcomes they read off the traces.
"""

from __future__ import annotations

import math

import numpy as np

ALPHA = 0.05                  # the significance level of every claim in the reports
Z = 1.959963984540054         # the normal quantile of 1 - ALPHA / 2: a 95 % interval


def wilson_interval(successes: int, trials: int, z: float = Z) -> tuple:
    """(low, high): the Wilson score interval of a share `successes / trials`, 95 % by default.

    Unlike the normal approximation it stays inside [0, 1] and is not empty at 0 or n
    successes, which the rare outcomes (a 1 % target-wall share) need. No trials: (0, 1)."""
    if not 0 <= successes <= trials:
        raise ValueError(f"{successes} successes of {trials} trials")
    if trials == 0:
        return 0.0, 1.0
    n, p = trials, successes / trials
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # Exact at the edges, where centre - half is 0 (or centre + half 1) but for rounding.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


def mcnemar_midp(a_only: int, b_only: int) -> float:
    """Two-sided mid-p value of McNemar's exact test from the discordant pairs: `a_only`
    pairs where only the first policy had the outcome, `b_only` where only the second did.

    Under "no difference" each discordant pair goes either way with probability 1/2, so
    min(a_only, b_only) is binomial(n = a_only + b_only, 1/2); the mid-p value is
    2 P(X < m) + P(X = m), less conservative than the exact test's 2 P(X <= m) and close to
    its nominal level. Exact in integers (no underflow for thousands of pairs). No
    discordant pairs: 1."""
    if a_only < 0 or b_only < 0:
        raise ValueError(f"discordant counts {a_only}, {b_only}: must be >= 0")
    n, m = a_only + b_only, min(a_only, b_only)
    if n == 0:
        return 1.0
    below = sum(math.comb(n, k) for k in range(m))
    return min(1.0, (2 * below + math.comb(n, m)) / 2 ** n)


def paired_test(a, b) -> dict:
    """McNemar's mid-p test of two policies on the same flights: a, b (N,) bool, whether each
    had the outcome on flight i. Returns the flights, both shares, the discordant counts,
    the p value and whether the difference is significant at ALPHA."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired outcomes of shapes {a.shape} and {b.shape}: need two (N,)")
    a_only, b_only = int(np.sum(a & ~b)), int(np.sum(~a & b))
    p = mcnemar_midp(a_only, b_only)
    n = len(a)
    return {"flights": n, "share_a": float(a.mean()) if n else None,
            "share_b": float(b.mean()) if n else None, "a_only": a_only, "b_only": b_only,
            "p_value": p, "significant": p < ALPHA}


def holm(p_values) -> list:
    """Holm's step-down adjustment of p values tested together: the adjusted p values, in the
    order given. With m tests sorted ascending, p_(i) becomes max over j <= i of
    min(1, (m - j + 1) p_(j)); a test is significant at ALPHA for the whole family (its
    family-wise error rate at most ALPHA) where its adjusted p value is below ALPHA. Ties keep
    the order given. No p values: []."""
    p = np.asarray(p_values, float).reshape(-1)
    if np.any((p < 0) | (p > 1)) or np.any(np.isnan(p)):
        raise ValueError(f"p values must lie in [0, 1], got {p.tolist()}")
    m = len(p)
    order = np.argsort(p, kind="stable")
    adjusted = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adjusted
    return out.tolist()

