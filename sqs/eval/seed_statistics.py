"""What several seeds of one setting say: the mean with its 95 % interval, and paired differences between settings.

A study's claim is a difference between two settings (SQS minus scratch), and runs of the same seed share their
label subset and initialisation, so the difference is taken seed by seed and the interval is over those paired
differences (Student's t with n - 1 degrees of freedom). With one seed there is no interval: the spread across
seeds is unknown, and the report says so instead of printing a number.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from scipy import stats


@dataclass(frozen=True)
class Interval:
    """A mean over n values and the half-width of its two-sided interval (None with fewer than two values)."""

    mean: float
    half_width: float | None
    n: int

    @property
    def excludes_zero(self) -> bool:
        """True when the interval lies wholly on one side of zero: an effect larger than the spread across seeds."""
        return self.half_width is not None and abs(self.mean) > self.half_width

    def format(self, digits: int = 2, sign: bool = False) -> str:
        mean = f"{self.mean:+.{digits}f}" if sign else f"{self.mean:.{digits}f}"
        return mean if self.half_width is None else f"{mean} ± {self.half_width:.{digits}f}"


def t_interval(values: list[float], confidence: float = 0.95) -> Interval:
    """Mean of `values` with the Student-t interval of the mean at `confidence` (non-finite values are dropped)."""
    values = [float(v) for v in values if v is not None and math.isfinite(v)]
    if not values:
        raise ValueError("t_interval: no finite values")
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return Interval(mean, None, n)
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    quantile = float(stats.t.ppf(0.5 + confidence / 2, n - 1))
    return Interval(mean, quantile * sd / math.sqrt(n), n)


def paired_difference(a: dict, b: dict, confidence: float = 0.95) -> Interval | None:
    """`a - b` over the seeds both have (dicts seed -> value); None when they share no seed with a finite value."""
    diffs = [a[s] - b[s] for s in sorted(set(a) & set(b))
             if a[s] is not None and b[s] is not None and math.isfinite(a[s]) and math.isfinite(b[s])]
    return t_interval(diffs, confidence) if diffs else None
