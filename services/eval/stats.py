"""95 % intervals of the figures a table compares: rates, means over seeds, same-seed differences.

* A rate (k of n episodes) gets the **Wilson** score interval: it stays inside [0, 1] and keeps
  its width at 0/n and n/n, where the normal approximation collapses to a zero-width interval.
* A mean over seeds gets a **percentile bootstrap** interval: no normality assumed, and the
  spread is the seeds', which is what another set of seeds would change.
* Two runs on the same seeds get the **paired difference** B − A: the mean of the per-seed
  differences with its percentile bootstrap interval. A rate's paired difference is the same on
  the 0/1 flags (each difference −1, 0 or +1): the bootstrap of paired differences of
  proportions. Pairing removes what the seed does to both runs alike (its traffic), so it tells
  apart runs whose own intervals overlap.

The bootstrap draws from a fixed seed (:data:`BOOTSTRAP_SEED`), so a report re-rendered from the
same episodes shows the same interval. Missing figures (None, NaN) are skipped, pairs where either
side is missing too. Why these intervals: docs/design/evaluation.md, "Intervals".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0


@dataclass(frozen=True)
class Interval:
    """A figure with its 95 % interval [lo, hi] over ``n`` values (episodes or seed pairs); all
    NaN when ``n`` is 0, and lo = hi = NaN for a bootstrap of one value (no spread to measure)."""

    value: float
    lo: float
    hi: float
    n: int

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Interval:
        """The inverse of :meth:`as_dict` on a dict read back from JSON (NaN written as null)."""
        nan = lambda v: math.nan if v is None else float(v)  # noqa: E731
        return cls(nan(d.get("value")), nan(d.get("lo")), nan(d.get("hi")), int(d.get("n") or 0))

    @property
    def excludes_zero(self) -> bool:
        """Whether the interval lies wholly above or below zero: a difference measured."""
        return self.lo > 0 or self.hi < 0

    def text(self, fmt: str = ".2f") -> str:
        """``"0.90 [0.60, 0.98]"``; ``"-"`` without a value, the bare value without an interval."""
        if not math.isfinite(self.value):
            return "-"
        if not (math.isfinite(self.lo) and math.isfinite(self.hi)):
            return _format(self.value, fmt)
        return f"{_format(self.value, fmt)} [{_format(self.lo, fmt)}, {_format(self.hi, fmt)}]"


def _format(value: float, fmt: str) -> str:
    """``format(value, fmt)``, with a value that rounds to zero written as zero (never "-0.00")."""
    text = format(value, fmt)
    return format(0.0, fmt) if float(text) == 0 else text


NAN = Interval(math.nan, math.nan, math.nan, 0)


def _finite(values: Sequence) -> np.ndarray:
    arr = np.array([math.nan if v is None else float(v) for v in values], dtype=float)
    return arr[np.isfinite(arr)]


def wilson(k: int, n: int, z: float = Z95) -> Interval:
    """The Wilson score interval of the rate ``k / n``."""
    if n <= 0:
        return NAN
    if not 0 <= k <= n:
        raise ValueError(f"k must be within 0..n, got k={k}, n={n}")
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # the bound is exactly 0 at k = 0 and 1 at k = n; the arithmetic misses it in the last bit
    return Interval(p, 0.0 if k == 0 else centre - half, 1.0 if k == n else centre + half, n)


def rate(flags: Sequence) -> Interval:
    """The Wilson interval of the share of true ``flags`` (None skipped)."""
    known = [bool(f) for f in flags if f is not None]
    return wilson(sum(known), len(known))


def bootstrap_mean(values: Sequence, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED) -> Interval:
    """The mean of the finite ``values`` with its 95 % percentile bootstrap interval."""
    x = _finite(values)
    if x.size == 0:
        return NAN
    mean = float(x.mean())
    if x.size == 1:
        return Interval(mean, math.nan, math.nan, 1)
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(axis=1)  # (resamples,)
    lo, hi = np.percentile(means, [2.5, 97.5])
    # a constant sample's resampled means differ from its mean in the last bit: clip to the data
    return Interval(mean, float(max(lo, x.min())), float(min(hi, x.max())), int(x.size))


def paired_difference(a: Sequence, b: Sequence, resamples: int = BOOTSTRAP_RESAMPLES,
                      seed: int = BOOTSTRAP_SEED) -> Interval:
    """B − A over the same seeds (``a[i]`` and ``b[i]`` from one seed): the mean per-seed
    difference and its percentile bootstrap interval; bools count as 0/1, so two rates give the
    paired difference of proportions. A pair with either side missing is skipped."""
    if len(a) != len(b):
        raise ValueError(f"paired values must have one per seed on both sides, got {len(a)} and {len(b)}")
    diffs = [None if x is None or y is None else float(y) - float(x) for x, y in zip(a, b)]
    return bootstrap_mean(diffs, resamples, seed)
