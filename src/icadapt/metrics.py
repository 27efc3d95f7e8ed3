"""Success rates, their confidence intervals, and the relative extrapolation distance.

Success rates
    A cell of a sweep (one dynamics setting, ``episodes`` rollouts) is summarised as
    ``successes / episodes`` with a Wilson score interval (95 % by default). Unlike the
    normal approximation, the Wilson interval stays inside [0, 1] and is not degenerate
    at 0 or ``episodes`` successes, which is where small evaluation budgets live.

Relative extrapolation distance (RED)
    The paper (§5) defines RED as "to what extent the extrapolation can be extended
    beyond the training distribution when out-of-distribution success rates fall to 50 %
    average in-distribution ones". This module makes that exact, for a policy trained on
    ``eps ~ U[-delta, delta]`` and a success curve ``rate(eps)`` measured on a grid:

    1. ``S_in`` is the mean success rate over the grid cells with ``|eps| <= delta``
       (a tolerance of 1e-9 absorbs grid round-off). RED is undefined when ``S_in == 0``.
    2. ``threshold = 0.5 * S_in``.
    3. Each side (negative and positive eps) is walked outward on its own. The walk
       starts at the in-distribution cell furthest out on that side (at ``|eps| = delta``
       when the grid has that point, otherwise the last cell inside it) and visits the
       cells beyond it in order of increasing ``|eps|``.
    4. ``eps50`` is the first ``|eps|`` at which the rate drops strictly below
       ``threshold``, linearly interpolated between that cell and the previous one (whose
       rate is at or above the threshold). A crossing that would lie inside the training
       range is clamped to ``delta``. Later recoveries above the threshold are ignored.
    5. If the rate never drops below the threshold inside the grid, ``eps50`` is the
       grid's edge on that side and the side's RED is only a lower bound
       (``lower_bound=True``).
    6. ``red = (eps50 - delta) / delta`` per side; the reported RED is the mean of the
       two sides.

    Example: ``delta = 0.5`` and ``eps50 = 0.775`` on both sides give RED 0.55 (the
    paper's policy A, 55 %); ``delta = 1`` and ``eps50 = 1.2`` give 0.20 (policy B).
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from icadapt.errors import InputError

# Grids are often built as multiples of a float step (0.1 * 5 != 0.5 exactly).
_IN_DIST_TOL = 1e-9
# A rate equal to the threshold up to float round-off is not "below" it.
_THRESHOLD_TOL = 1e-12


def _count(value: Any, name: str) -> int:
    if isinstance(value, bool):
        raise InputError(f"{name} must be an integer count, got bool {value!r}")
    try:
        return operator.index(value)
    except TypeError:
        raise InputError(f"{name} must be an integer count, got {type(value).__name__} {value!r}") from None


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
    # Analytically the bounds are exactly 0 / 1 at s = 0 / n; clip the round-off.
    return (max(0.0, center - half), min(1.0, center + half))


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


def _validated_curve(
    eps: Sequence[float], rate: Sequence[float], delta: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """Check a success curve and return it sorted by eps."""
    e = np.asarray(eps, dtype=np.float64)
    r = np.asarray(rate, dtype=np.float64)
    if e.ndim != 1 or r.ndim != 1:
        raise InputError(f"eps and rate must be 1-d sequences, got shapes {e.shape} and {r.shape}")
    if e.size != r.size:
        raise InputError(f"eps and rate must have the same length, got {e.size} and {r.size}")
    if e.size == 0:
        raise InputError("eps and rate are empty: a success curve needs at least one grid cell")
    if not np.all(np.isfinite(e)):
        raise InputError(f"eps must be finite, got {e.tolist()}")
    if not np.all(np.isfinite(r)) or np.any(r < 0.0) or np.any(r > 1.0):
        raise InputError(f"rate must be success fractions in [0, 1], got {r.tolist()}")
    d = float(delta)
    if not (math.isfinite(d) and d > 0):
        raise InputError(f"delta (the training range half-width) must be a positive finite number, got {delta!r}")
    order = np.argsort(e, kind="stable")
    e, r = e[order], r[order]
    if np.any(np.diff(e) == 0):
        dup = np.unique(e[1:][np.diff(e) == 0]).tolist()
        raise InputError(f"eps has duplicate grid values {dup}; pool the episodes of each cell first")
    return e, r, d


def _in_dist_mask(e: np.ndarray, delta: float) -> np.ndarray:
    return np.abs(e) <= delta + _IN_DIST_TOL


def in_distribution_mean(eps: Sequence[float], rate: Sequence[float], delta: float) -> float:
    """Mean success rate over the grid cells with ``|eps| <= delta``."""
    e, r, d = _validated_curve(eps, rate, delta)
    mask = _in_dist_mask(e, d)
    if not mask.any():
        raise InputError(f"no grid cell lies in the training range |eps| <= {d}; grid is {e.tolist()}")
    return float(r[mask].mean())


@dataclass(frozen=True)
class SideRED:
    """RED on one side of the grid."""

    eps50: float
    red: float
    lower_bound: bool


@dataclass(frozen=True)
class REDResult:
    s_in: float
    threshold: float
    delta: float
    negative: SideRED
    positive: SideRED

    @property
    def mean(self) -> float:
        return 0.5 * (self.negative.red + self.positive.red)

    @property
    def lower_bound(self) -> bool:
        return self.negative.lower_bound or self.positive.lower_bound

    def to_dict(self) -> dict[str, Any]:
        def side(s: SideRED) -> dict[str, Any]:
            return {"eps50": s.eps50, "red": s.red, "lower_bound": s.lower_bound}

        return {
            "s_in": self.s_in,
            "threshold": self.threshold,
            "delta": self.delta,
            "negative": side(self.negative),
            "positive": side(self.positive),
            "mean": self.mean,
            "lower_bound": self.lower_bound,
        }


def _side_red(e: np.ndarray, r: np.ndarray, delta: float, threshold: float, sign: float) -> SideRED:
    # Work in m = sign * eps, so "outward" is increasing m on both sides. The start is
    # the outermost in-distribution cell towards this side; if the side has none, that
    # cell lies on the other side (m < 0) and any crossing before delta is clamped anyway.
    m = sign * e
    start = float(m[_in_dist_mask(e, delta)].max())
    walk = np.argsort(m, kind="stable")
    walk = walk[m[walk] >= start]
    prev_m, prev_r = float(m[walk[0]]), float(r[walk[0]])
    if prev_r < threshold - _THRESHOLD_TOL:
        return SideRED(eps50=delta, red=0.0, lower_bound=False)
    for i in walk[1:]:
        cur_m, cur_r = float(m[i]), float(r[i])
        if cur_r < threshold - _THRESHOLD_TOL:
            crossing = prev_m + (prev_r - threshold) / (prev_r - cur_r) * (cur_m - prev_m)
            eps50 = max(crossing, delta)
            return SideRED(eps50=eps50, red=(eps50 - delta) / delta, lower_bound=False)
        prev_m, prev_r = cur_m, cur_r
    eps50 = max(prev_m, delta)
    return SideRED(eps50=eps50, red=(eps50 - delta) / delta, lower_bound=True)


def relative_extrapolation_distance(eps: Sequence[float], rate: Sequence[float], delta: float) -> REDResult:
    """RED of a success curve ``rate(eps)`` for a policy trained on ``U[-delta, delta]``.

    See the module docstring for the exact definition.
    """
    e, r, d = _validated_curve(eps, rate, delta)
    s_in = in_distribution_mean(e, r, d)
    if s_in <= 0.0:
        raise InputError(
            "RED is undefined when in-distribution success is 0: "
            f"every cell with |eps| <= {d} has rate 0, so there is no 50 % level to fall to"
        )
    threshold = 0.5 * s_in
    return REDResult(
        s_in=s_in,
        threshold=threshold,
        delta=d,
        negative=_side_red(e, r, d, threshold, -1.0),
        positive=_side_red(e, r, d, threshold, 1.0),
    )
