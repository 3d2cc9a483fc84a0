"""Comparisons of learned results over seeds or instances, on the host.

An ordering between two methods is claimed only where an interval says so:
:func:`welch_interval` gives the difference of two means with Welch's interval (unequal
variances, Welch-Satterthwaite degrees of freedom), and :func:`verdict` reads it as above, below
or not distinguishable.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import stats


class Interval(NamedTuple):
    difference: float
    """mean(a) − mean(b)."""
    low: float
    high: float


def welch_interval(a, b, level: float = 0.95) -> Interval:
    """mean(a) − mean(b) and its two-sided Welch interval at ``level``.

    With ``s² = var(a)/n_a + var(b)/n_b`` (sample variances) and
    ``ν = s⁴ / ((var(a)/n_a)²/(n_a − 1) + (var(b)/n_b)²/(n_b − 1))``, the interval is
    ``d ± t_{ν, (1+level)/2} s``. Two samples without spread give the point ``d``.
    """
    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    if a.size < 2 or b.size < 2:
        raise ValueError(f"each sample needs ≥ 2 values, got {a.size} and {b.size}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("samples must be finite")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    d = float(a.mean() - b.mean())
    s2 = va + vb
    if s2 == 0:
        return Interval(d, d, d)
    nu = s2**2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))
    half = float(stats.t.ppf((1 + level) / 2, nu) * np.sqrt(s2))
    return Interval(d, d - half, d + half)


def verdict(interval: Interval) -> str:
    """Read an interval: "above" where it lies above 0, "below" under it, else "not distinguishable"."""
    if interval.low > 0:
        return "above"
    if interval.high < 0:
        return "below"
    return "not distinguishable"
