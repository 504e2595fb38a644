"""Evaluation statistics against hand-computed values: Wilson intervals, exact McNemar, t intervals."""

import math

import numpy as np
import pytest

from dexfuture.eval.stats import discordant_pairs, mcnemar_exact, mean_interval, wilson_interval

Z = 1.959963984540054  # standard normal 0.975 quantile


@pytest.mark.parametrize(
    "k, n, low, high",
    [
        (8, 10, 0.4902, 0.9433),
        # Newcombe (1998), Stat. Med. 17:857, Table I, method 3 (Wilson score without continuity correction)
        (81, 263, 0.2553, 0.3662),
        (15, 148, 0.0624, 0.1605),
        (0, 20, 0.0, 0.1611),
        (1, 29, 0.0061, 0.1718),
    ],
)
def test_wilson_matches_published_values(k, n, low, high):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=5e-5) and hi == pytest.approx(high, abs=5e-5)


def test_wilson_at_the_edges():
    # at k = 0 the interval is [0, z²/(n + z²)], at k = n [n/(n + z²), 1], exactly at the closed ends
    assert wilson_interval(0, 24) == (0.0, pytest.approx(Z**2 / (24 + Z**2), rel=1e-12))
    assert wilson_interval(24, 24) == (pytest.approx(24 / (24 + Z**2), rel=1e-12), 1.0)
    assert wilson_interval(0, 24)[1] == pytest.approx(0.13798, abs=1e-5)
    assert wilson_interval(0, 0) == (0.0, 1.0)  # no episode: no information
    # an interval around p̂ that narrows with n, unlike Wald it never leaves [0, 1]
    lo1, hi1 = wilson_interval(1, 4)
    lo2, hi2 = wilson_interval(25, 100)
    assert lo1 < lo2 < 0.25 < hi2 < hi1 and 0.0 < lo1
    assert wilson_interval(12, 24, confidence=0.5)[1] < wilson_interval(12, 24)[1]


@pytest.mark.parametrize("k, n", [(-1, 4), (5, 4), (0, -1)])
def test_wilson_refuses_impossible_counts(k, n):
    with pytest.raises(ValueError, match="0 ≤ successes ≤ trials"):
        wilson_interval(k, n)


def test_mcnemar_exact_is_the_binomial_test_on_discordant_pairs():
    # b = 22, c = 9: p = 2 · Σ_{i ≤ 9} C(31, i) / 2³¹ (exact integers)
    want = 2 * sum(math.comb(31, i) for i in range(10)) / 2**31
    assert mcnemar_exact(22, 9) == pytest.approx(want, rel=1e-12) and want == pytest.approx(0.029449, abs=1e-6)
    assert mcnemar_exact(9, 22) == mcnemar_exact(22, 9)
    assert mcnemar_exact(0, 0) == 1.0  # no discordant pair: no evidence either way
    assert mcnemar_exact(5, 5) == 1.0  # 2 · P[X ≤ 5] > 1 is clamped
    assert mcnemar_exact(0, 6) == pytest.approx(2 / 64) and mcnemar_exact(0, 5) == pytest.approx(2 / 32)
    assert mcnemar_exact(1, 7) == pytest.approx(2 * (1 + 8) / 256)
    with pytest.raises(ValueError, match="≥ 0"):
        mcnemar_exact(-1, 3)


def test_discordant_pairs_counts_each_way():
    first = [True, True, False, False, True]
    second = [True, False, True, False, False]
    assert discordant_pairs(first, second) == (2, 1)
    assert discordant_pairs(second, first) == (1, 2)
    with pytest.raises(ValueError, match="equal lengths"):
        discordant_pairs([True], [True, False])


def test_mean_interval_is_student_t_and_ignores_nan():
    t4 = 2.7764451051977987  # t distribution, 4 degrees of freedom, 0.975 quantile
    half = t4 * math.sqrt(2.5) / math.sqrt(5)  # sample sd of 1..5 is √2.5
    mean, low, high = mean_interval([1.0, 2.0, np.nan, 3.0, 4.0, 5.0, np.nan])
    assert mean == 3.0 and low == pytest.approx(3 - half, rel=1e-12) and high == pytest.approx(3 + half, rel=1e-12)
    assert low == pytest.approx(1.03676, abs=1e-5)
    assert mean_interval([2.0, 2.0, 2.0]) == (2.0, 2.0, 2.0)
    one = mean_interval([np.nan, 1.5])
    assert one[0] == 1.5 and math.isnan(one[1]) and math.isnan(one[2])
    assert all(math.isnan(v) for v in mean_interval([np.nan, np.nan]))
    assert all(math.isnan(v) for v in mean_interval([]))
