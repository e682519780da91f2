"""Confidence intervals for success rates (pure: no I/O, no numpy needed).

* `wilson(k, n)`: the Wilson score interval of a binomial proportion k/n (Wilson 1927). Unlike the Wald
  interval it stays inside [0, 1] and is sensible at k = 0 or k = n, which small benchmarks hit often.
* `newcombe(k1, n1, k2, n2)`: the difference p1 - p2 of two independent proportions with Newcombe's hybrid
  score interval (Newcombe 1998, method 10), built from the two Wilson intervals.

Known values: wilson(81, 263) = [0.2553, 0.3662]; newcombe(56, 70, 48, 80) = 0.2 in [0.0524, 0.3339].
"""

from __future__ import annotations

import dataclasses
import math

Z95 = 1.959963984540054  # the standard normal's 97.5% quantile


@dataclasses.dataclass(frozen=True)
class Interval:
    """A point estimate with its confidence interval [low, high]."""

    estimate: float
    low: float
    high: float

    def as_dict(self, digits: int = 4) -> dict[str, float]:
        return {"estimate": round(self.estimate, digits), "low": round(self.low, digits),
                "high": round(self.high, digits)}


def _check(k: int, n: int) -> None:
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"a proportion needs 0 <= k <= n and n >= 1, got k={k}, n={n}")


def wilson(k: int, n: int, z: float = Z95) -> Interval:
    """k successes out of n trials: k/n with its Wilson score interval (95% for the default z)."""
    _check(k, n)
    p = k / n
    z2 = z * z
    denominator = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denominator
    half = z / denominator * math.sqrt(max(p * (1 - p) / n + z2 / (4 * n * n), 0.0))
    # Rounding must not push the interval past the estimate at k = 0 or k = n, nor outside [0, 1].
    return Interval(p, max(0.0, min(centre - half, p)), min(1.0, max(centre + half, p)))


def newcombe(k1: int, n1: int, k2: int, n2: int, z: float = Z95) -> Interval:
    """p1 - p2 for k1/n1 and k2/n2 (independent samples) with Newcombe's hybrid score interval."""
    a, b = wilson(k1, n1, z), wilson(k2, n2, z)
    d = a.estimate - b.estimate
    low = d - math.sqrt((a.estimate - a.low) ** 2 + (b.high - b.estimate) ** 2)
    high = d + math.sqrt((a.high - a.estimate) ** 2 + (b.estimate - b.low) ** 2)
    return Interval(d, max(-1.0, min(low, d)), min(1.0, max(high, d)))
