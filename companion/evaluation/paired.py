"""Two trackers flown on the same seeds: the paired difference of a metric and its 95 % confidence interval.

Why paired: the seed fixes the camera noise and the detector's misses, and flights of one seed share most of their
luck, so the per-seed difference varies far less than either arm does (SLem-1.0 x3's FTV: a per-arm spread of
~6 points, docs/svt-plus.md). The interval is Student's t on the n differences (n - 1 degrees of freedom); with
one seed there is no interval.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass

from scipy.stats import t as student_t

__all__ = ["PairedDifference", "paired_difference"]


@dataclass(frozen=True)
class PairedDifference:
    n: int
    mean_a: float
    mean_b: float
    diff: float  # mean of a - b over the seeds
    sd: float | None  # standard deviation of the differences (None: one seed)
    lo: float | None  # 95 % confidence interval of the mean difference (None: one seed)
    hi: float | None


def paired_difference(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> PairedDifference:
    if len(a) != len(b) or not a:
        raise ValueError(f"paired values must be two lists of the same length >= 1, got {len(a)} and {len(b)}")
    if not all(math.isfinite(x) for x in (*a, *b)):
        raise ValueError("paired values must be finite numbers")
    d = [x - y for x, y in zip(a, b, strict=True)]
    n, diff = len(d), statistics.fmean(d)
    if n == 1:
        return PairedDifference(1, a[0], b[0], diff, None, None, None)
    sd = statistics.stdev(d)
    half = float(student_t.ppf(0.5 + level / 2, n - 1)) * sd / math.sqrt(n)
    return PairedDifference(n, statistics.fmean(a), statistics.fmean(b), diff, sd, diff - half, diff + half)
