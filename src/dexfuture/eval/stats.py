"""Small-sample statistics for evaluation tables: how sure a success rate is, whether two methods differ.

A success rate over 16 or 24 episodes moves by 4-6 points per episode, so tables print it with an
interval, and a "policy beats the floor" claim comes with a paired test on the same episodes:

- :func:`wilson_interval`: Wilson score interval of a proportion. Unlike the normal (Wald) interval it
  stays inside [0, 1] and does not collapse to a point at 0/n or n/n, where small evaluations often are.
- :func:`mcnemar_exact`: exact two-sided McNemar test for paired binary outcomes. Only the discordant
  episodes (one method succeeds, the other fails) carry information; under "no difference" each is
  either way with probability 1/2, so the p-value is a binomial test on them.
- :func:`mean_interval`: Student-t interval of a mean error (episodes whose error is NaN, e.g. with no
  tracked step, are left out). Chosen over a bootstrap because it is deterministic (a table printed twice
  gives the same digits, no RNG to seed) and at the 16-24 episodes a table averages over it is a little
  wider than a percentile bootstrap (which has neither the t quantile nor the n − 1), so where the
  errors' skew makes both approximate, it errs the cautious way.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from scipy.stats import binom, norm
from scipy.stats import t as student_t

CONFIDENCE = 0.95


def _check_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")


def wilson_interval(successes: int, trials: int, *, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval ``(low, high)`` of the success probability, as fractions in [0, 1].

    ``trials == 0`` gives ``(0.0, 1.0)``: no episode says nothing (it is also the limit of the interval as
    the trials go to 0). At ``successes == 0`` the low end is exactly 0 and at ``successes == trials`` the
    high end is exactly 1 (the formula reaches them only up to rounding).
    """
    _check_confidence(confidence)
    if trials < 0 or not 0 <= successes <= max(trials, 0):
        raise ValueError(f"need 0 ≤ successes ≤ trials, got {successes} of {trials}")
    if trials == 0:
        return 0.0, 1.0
    z = float(norm.ppf(0.5 + confidence / 2))
    p, n, z2 = successes / trials, trials, z * z
    center = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    low = 0.0 if successes == 0 else max(0.0, center - half)
    high = 1.0 if successes == trials else min(1.0, center + half)
    return low, high


def discordant_pairs(first: Iterable[bool], second: Iterable[bool]) -> tuple[int, int]:
    """``(b, c)`` of paired outcomes: b = pairs only ``first`` succeeded on, c = pairs only ``second`` did."""
    a = np.asarray(list(first), dtype=bool)
    s = np.asarray(list(second), dtype=bool)
    if a.shape != s.shape:
        raise ValueError(f"paired outcomes need equal lengths, got {a.size} and {s.size}")
    return int(np.sum(a & ~s)), int(np.sum(~a & s))


def mcnemar_exact(b: int, c: int) -> float:
    """Exact two-sided McNemar p-value from the discordant counts ``b`` and ``c``.

    Under the null each of the ``b + c`` discordant pairs goes either way with probability 1/2, so
    ``p = min(1, 2 · P[X ≤ min(b, c)])`` for ``X ~ Binomial(b + c, 1/2)``; with no discordant pair there is
    no evidence either way and ``p = 1``.
    """
    if b < 0 or c < 0:
        raise ValueError(f"discordant counts must be ≥ 0, got b={b}, c={c}")
    n = b + c
    if n == 0:
        return 1.0
    return min(1.0, 2.0 * float(binom.cdf(min(b, c), n, 0.5)))


def mean_interval(values: Iterable[float], *, confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """``(mean, low, high)``: NaN-aware mean of ``values`` with its Student-t interval.

    NaN entries are dropped. No finite value left gives all NaN; one value gives its mean and a NaN
    interval (one episode says nothing about the spread).
    """
    _check_confidence(confidence)
    x = np.asarray(list(values), dtype=np.float64).ravel()
    x = x[~np.isnan(x)]
    nan = float("nan")
    if x.size == 0:
        return nan, nan, nan
    mean = float(x.mean())
    if x.size == 1:
        return mean, nan, nan
    half = float(student_t.ppf(0.5 + confidence / 2, x.size - 1)) * float(x.std(ddof=1)) / math.sqrt(x.size)
    return mean, mean - half, mean + half
