"""Success rates and their confidence intervals.

Success rates
    A cell of a sweep (one dynamics setting, ``episodes`` rollouts) is summarised as
    ``successes / episodes`` with a Wilson score interval (95 % by default). Unlike the
    normal approximation, the Wilson interval stays inside [0, 1] and is not degenerate
    at 0 or ``episodes`` successes, which is where small evaluation budgets live.

The relative extrapolation distance (RED) of a success curve, and its uncertainty, are
`icadapt.red`'s.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from typing import Any

from icadapt.errors import InputError


def _count(value: Any, name: str) -> int:
    if isinstance(value, bool):
        raise TypeError(f"{name} must be an integer count, got bool {value!r}")
    try:
        return operator.index(value)
    except TypeError:
        raise TypeError(f"{name} must be an integer count, got {type(value).__name__} {value!r}") from None


def wilson_interval(successes: int, episodes: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion; ``z=1.96`` gives 95 %.

    With no episodes nothing is known, so the interval is the whole of [0, 1].
    """
    s = _count(successes, "successes")
    n = _count(episodes, "episodes")
    if n < 0:
        raise InputError(f"episodes must be >= 0, got {n}")
    if not 0 <= s <= n:
        raise InputError(f"successes must satisfy 0 <= successes <= episodes, got {s}/{n}")
    if not (math.isfinite(z) and z > 0):
        raise InputError(f"z must be a positive finite number, got {z!r}")
    if n == 0:
        return (0.0, 1.0)
    p = s / n
    z2 = z * z
    denom = 1.0 + z2 / n
    center = (p + z2 / (2 * n)) / denom
    half = (z / denom) * math.sqrt(p * (1.0 - p) / n + z2 / (4 * n * n))
    # Analytically the bounds are exactly 0 / 1 at s = 0 / n, where round-off can land on either side
    # (100/100 gives 0.9999999999999999): an error bar drawn from the rate must not go negative.
    low = 0.0 if s == 0 else max(0.0, center - half)
    high = 1.0 if s == n else min(1.0, center + half)
    return (low, high)


@dataclass(frozen=True)
class SuccessRate:
    """``successes`` out of ``episodes`` rollouts, with a 95 % Wilson interval."""

    successes: int
    episodes: int

    def __post_init__(self) -> None:
        wilson_interval(self.successes, self.episodes)

    @property
    def rate(self) -> float:
        """Fraction of successful episodes; NaN when there were no episodes."""
        return self.successes / self.episodes if self.episodes else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.episodes)

    def __str__(self) -> str:
        if self.episodes == 0:
            return "n/a (0/0)"
        lo, hi = self.interval
        return f"{100 * self.rate:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}] ({self.successes}/{self.episodes})"

    def text(self) -> str:
        """``k/n (rate%) [lo, hi]`` in whole percent: how tables, reports and claims write a success rate."""
        if self.episodes == 0:
            return "0/0"
        lo, hi = self.interval
        return f"{self.successes}/{self.episodes} ({100 * self.rate:.0f}%) [{100 * lo:.0f}, {100 * hi:.0f}]"
