"""shaper.stats: the Wilson interval and McNemar's mid-p test on known counts."""

import math

import numpy as np
import pytest

from shaper import stats


@pytest.mark.parametrize("k, n, low, high", [
    # By hand: centre (p + z^2/2n) / (1 + z^2/n), half-width z/(1 + z^2/n) sqrt(p(1-p)/n + z^2/4n^2).
    (0, 100, 0.0, 0.036994),
    (50, 100, 0.403832, 0.596168),
    (5, 1000, 0.002137, 0.011650),
    (100, 100, 0.963006, 1.0),
])
def test_wilson_interval_on_known_counts(k, n, low, high):
    lo, hi = stats.wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=2e-6) and hi == pytest.approx(high, abs=2e-6)
    assert lo <= k / n <= hi


def test_wilson_interval_agrees_with_scipy():
    scipy_stats = pytest.importorskip("scipy.stats")
    for k, n in ((0, 100), (50, 100), (5, 1000), (37, 5000), (4999, 5000)):
        ci = scipy_stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        np.testing.assert_allclose(stats.wilson_interval(k, n), (ci.low, ci.high), atol=1e-9)


def test_wilson_interval_edges():
    assert stats.wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        stats.wilson_interval(5, 4)
    # A 1 % share of 5,000 flights is known to about +-0.3 points.
    lo, hi = stats.wilson_interval(50, 5000)
    assert 0.0074 < lo < 0.0076 and 0.0131 < hi < 0.0133


def test_mcnemar_midp_on_known_counts():
    # 0 of 10 discordant pairs the other way: 2 P(X < 0) + P(X = 0) = 1/1024.
    assert stats.mcnemar_midp(10, 0) == pytest.approx(1 / 1024)
    assert stats.mcnemar_midp(0, 10) == pytest.approx(1 / 1024)
    # 2 against 8: (2 (C(10,0) + C(10,1)) + C(10,2)) / 1024 = 67/1024.
    assert stats.mcnemar_midp(2, 8) == pytest.approx(67 / 1024)
    # Balanced: no evidence either way.
    assert stats.mcnemar_midp(5, 5) == 1.0 and stats.mcnemar_midp(0, 0) == 1.0
    # Thousands of pairs: exact, no underflow to nonsense.
    p = stats.mcnemar_midp(1000, 1100)
    assert 0.0 < p < 0.05


def test_mcnemar_midp_is_below_the_exact_test():
    scipy_stats = pytest.importorskip("scipy.stats")
    for a, b in ((3, 12), (20, 31), (7, 7)):
        exact = scipy_stats.binomtest(min(a, b), a + b, 0.5).pvalue
        pmf = math.comb(a + b, min(a, b)) / 2 ** (a + b)
        assert stats.mcnemar_midp(a, b) == pytest.approx(min(1.0, exact - pmf) if a != b else 1.0)


def test_paired_test_on_constructed_flights():
    # 1,000 flights: policy a reaches the target wall on 100 of them, b on those 100 and 30 more.
    a = np.zeros(1000, bool)
    a[:100] = True
    b = a.copy()
    b[100:130] = True
    t = stats.paired_test(a, b)
    assert (t["a_only"], t["b_only"], t["flights"]) == (0, 30, 1000)
    assert t["share_a"] == 0.1 and t["share_b"] == 0.13
    assert t["significant"] and t["p_value"] == pytest.approx(2 ** -30)
    # The same shares on different flights (10 each way): the pairing sees no difference.
    c = a.copy()
    c[:10] = False
    c[100:110] = True
    assert not stats.paired_test(a, c)["significant"]
    with pytest.raises(ValueError):
        stats.paired_test(a, b[:10])
