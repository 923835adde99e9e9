"""The paper's significance tests, through ``scipy.stats``, honest about tiny samples.

Every test the report makes is one-sided, in the direction of the paper's claim (README,
"Decisions where the paper leaves a choice", says why for each), and its text says so
next to the p-value:

- ES alone against POET (§5.1): a one-sample t-test of the ES runs' scores against the
  single POET score, "whether the direct optimization distribution's mean is
  statistically significantly lower" (``alternative="less"``).
- The direct-path control's distances to its target against 0 (one-sample t-test,
  ``alternative="greater"``: the closest environment reached is away from the target).
- Mann-Whitney U between difficulty classes (``greater``: are the distances greater the
  harder the class) and between POET and POET without transfer (``less``: per-sample
  nearest distances of coverage, are POET's smaller).

A test that cannot be computed (fewer than 2 values for a t-test, an empty group, every
value equal) is returned with NaN statistic and p and a ``reason`` that the report
prints, instead of scipy's warnings and NaNs without explanation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

ALTERNATIVES = ("two-sided", "less", "greater")
NAN = float("nan")


@dataclass(frozen=True)
class Significance:
    """One test's outcome: its statistic and p-value, or NaN and why."""

    test: str
    alternative: str
    sizes: tuple[int, ...]
    statistic: float = NAN
    p: float = NAN
    reason: str = ""

    @property
    def computed(self) -> bool:
        return not self.reason

    @property
    def sides(self) -> str:
        """``one-sided`` or ``two-sided``: printed with the p-value, which it changes by a factor of 2."""
        return "two-sided" if self.alternative == "two-sided" else "one-sided"

    def text(self) -> str:
        """For a report cell, e.g. ``t = -3.46, one-sided p = 0.0371 (less, n = 3)``, or why it was not
        computed."""
        sizes = " and ".join(map(str, self.sizes))
        if not self.computed:
            return f"{self.reason} (n = {sizes})"
        symbol = "t" if self.test == "t" else "U"
        direction = "" if self.alternative == "two-sided" else f"{self.alternative}, "
        return (
            f"{symbol} = {self.statistic:.3g}, {self.sides} p = {format_p(self.p)} ({direction}n = {sizes})"
        )


def format_p(p: float) -> str:
    """A p-value readable at a glance: 4 significant digits, and tiny ones in e-notation."""
    return "nan" if math.isnan(p) else f"{p:.4g}" if p >= 1e-4 else f"{p:.2e}"


def _check_alternative(alternative: str) -> None:
    if alternative not in ALTERNATIVES:
        raise ValueError(f"alternative must be one of {', '.join(ALTERNATIVES)}, got {alternative!r}")


def one_sample_t(values: Sequence[float], popmean: float | None, alternative: str) -> Significance:
    """Student's one-sample t-test of ``values``' mean against ``popmean``.

    ``alternative="less"``: the mean is below ``popmean``.  Fewer than 2 values have no
    variance estimate; equal values have zero variance, and t is then undefined.  A None
    ``popmean`` is a comparison with nothing (an experiment whose POET score was not recorded).
    """
    _check_alternative(alternative)
    data = np.asarray(values, dtype=float)
    sizes = (len(data),)
    if popmean is None:
        return Significance("t", alternative, sizes, reason="no score to compare with")
    if len(data) < 2:
        return Significance("t", alternative, sizes, reason="n too small for a t-test")
    if np.all(data == data[0]):
        return Significance("t", alternative, sizes, reason="zero variance: the t-test is undefined")
    result = stats.ttest_1samp(data, popmean, alternative=alternative)
    return Significance("t", alternative, sizes, float(result.statistic), float(result.pvalue))


def mann_whitney(x: Sequence[float], y: Sequence[float], alternative: str) -> Significance:
    """The Mann-Whitney U test of ``x`` against ``y``; U is ``x``'s statistic.

    ``alternative="greater"``: ``x`` is stochastically greater than ``y``.  scipy picks the
    exact distribution for small samples without ties and the normal approximation
    (with tie and continuity corrections) otherwise.  An empty group, or every value of
    both equal, leaves nothing to rank.
    """
    _check_alternative(alternative)
    a, b = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    sizes = (len(a), len(b))
    if not len(a) or not len(b):
        return Significance("U", alternative, sizes, reason="n too small: a group is empty")
    both = np.concatenate([a, b])
    if np.all(both == both[0]):
        return Significance("U", alternative, sizes, reason="every value equal: nothing to rank")
    result = stats.mannwhitneyu(a, b, alternative=alternative)
    return Significance("U", alternative, sizes, float(result.statistic), float(result.pvalue))


@dataclass(frozen=True)
class Spread:
    """Mean, sample standard deviation and range of one figure over several runs."""

    n: int
    mean: float
    sd: float  # NaN for a single value
    low: float
    high: float

    def text(self, digits: int = 1) -> str:
        if not self.n:
            return "-"
        sd = "-" if math.isnan(self.sd) else f"{self.sd:.{digits}f}"
        return f"{self.mean:.{digits}f} (sd {sd}, {self.low:.{digits}f}-{self.high:.{digits}f}, n = {self.n})"


def spread(values: Sequence[float]) -> Spread:
    """The ``Spread`` of ``values``; an empty sequence has n = 0 and NaN everywhere."""
    data = np.asarray(values, dtype=float)
    if not len(data):
        return Spread(0, NAN, NAN, NAN, NAN)
    sd = float(np.std(data, ddof=1)) if len(data) > 1 else NAN
    return Spread(len(data), float(np.mean(data)), sd, float(data.min()), float(data.max()))
