"""RED read off a success curve: its definition (`icadapt.red`) made exact, per side and for the mean."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from icadapt.errors import InputError

# Grids are often built as multiples of a float step (0.1 * 5 != 0.5 exactly).
_IN_DIST_TOL = 1e-9
# A rate equal to the threshold up to float round-off is not "below" it.
_THRESHOLD_TOL = 1e-12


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
    """RED on one side of the grid.

    ``bracket`` is the ``|eps|`` of the two grid cells the crossing lies between (the inner one
    clamped to delta; ``(edge, inf)`` for a lower bound) and ``red_bracket`` the RED at each; both
    are None for a side read from a ``red.json`` written before they existed.
    """

    eps50: float
    red: float
    lower_bound: bool
    bracket: tuple[float, float] | None = None
    red_bracket: tuple[float, float] | None = None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"eps50": self.eps50, "red": self.red, "lower_bound": self.lower_bound}
        if self.bracket is not None and self.red_bracket is not None:
            out["bracket"] = [_finite_or_none(x) for x in self.bracket]
            out["red_bracket"] = [_finite_or_none(x) for x in self.red_bracket]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SideRED:
        def pair(key: str) -> tuple[float, float] | None:
            value = data.get(key)
            return None if value is None else (float(value[0]), _none_is_inf(value[1]))

        return cls(float(data["eps50"]), float(data["red"]), bool(data["lower_bound"]), pair("bracket"),
                   pair("red_bracket"))


def _finite_or_none(x: float) -> float | None:
    """JSON has no infinity: an unbounded end is written null."""
    return x if math.isfinite(x) else None


def _none_is_inf(x: float | None) -> float:
    return math.inf if x is None else float(x)


@dataclass(frozen=True)
class Interval:
    """``[low, high]``; ``open_high``: the high end is only a lower bound (the grid ends first)."""

    low: float
    high: float
    open_high: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {"low": self.low, "high": self.high, "open_high": self.open_high}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Interval:
        return cls(float(data["low"]), float(data["high"]), bool(data.get("open_high", False)))


@dataclass(frozen=True)
class REDBootstrap:
    """Percentile intervals of RED over resampled episodes (module docstring), per side and for the mean."""

    negative: Interval
    positive: Interval
    mean: Interval
    level: float
    resamples: int
    seed: int
    undefined: int = 0  # resamples with no in-distribution success, counted as RED 0

    def to_dict(self) -> dict[str, Any]:
        return {"level": self.level, "resamples": self.resamples, "seed": self.seed, "undefined": self.undefined,
                "negative": self.negative.to_dict(), "positive": self.positive.to_dict(), "mean": self.mean.to_dict()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> REDBootstrap:
        return cls(Interval.from_dict(data["negative"]), Interval.from_dict(data["positive"]),
                   Interval.from_dict(data["mean"]), float(data["level"]), int(data["resamples"]), int(data["seed"]),
                   int(data.get("undefined", 0)))


@dataclass(frozen=True)
class REDResult:
    """RED of one curve; ``bootstrap`` (None unless computed from counts, `red_from_counts`) its interval."""

    s_in: float
    threshold: float
    delta: float
    negative: SideRED
    positive: SideRED
    bootstrap: REDBootstrap | None = None

    @property
    def mean(self) -> float:
        return 0.5 * (self.negative.red + self.positive.red)

    @property
    def lower_bound(self) -> bool:
        return self.negative.lower_bound or self.positive.lower_bound

    @property
    def red_bracket(self) -> tuple[float, float] | None:
        """The grid bracket of the mean: the mean of the two sides' lower ends and of their upper ends."""
        if self.negative.red_bracket is None or self.positive.red_bracket is None:
            return None
        (n_lo, n_hi), (p_lo, p_hi) = self.negative.red_bracket, self.positive.red_bracket
        return 0.5 * (n_lo + p_lo), 0.5 * (n_hi + p_hi)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "s_in": self.s_in,
            "threshold": self.threshold,
            "delta": self.delta,
            "negative": self.negative.to_dict(),
            "positive": self.positive.to_dict(),
            "mean": self.mean,
            "lower_bound": self.lower_bound,
        }
        if (bracket := self.red_bracket) is not None:
            out["red_bracket"] = [_finite_or_none(x) for x in bracket]
        if self.bootstrap is not None:
            out["bootstrap"] = self.bootstrap.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> REDResult:
        """A ``red.json``'s result; the brackets and the bootstrap are optional (files before them lack them).

        ``mean``, ``lower_bound`` and the mean's bracket are derived, so they are not read back.
        """
        if "error" in data:
            raise InputError(f"this red.json records no RED: {data['error']}")
        bootstrap = data.get("bootstrap")
        return cls(float(data["s_in"]), float(data["threshold"]), float(data["delta"]),
                   SideRED.from_dict(data["negative"]), SideRED.from_dict(data["positive"]),
                   None if bootstrap is None else REDBootstrap.from_dict(bootstrap))


def _walk(e: np.ndarray, delta: float, sign: float) -> tuple[np.ndarray, np.ndarray]:
    """The cells one side's walk visits, in order, as (indices into e, their m = sign * eps)."""
    # Work in m = sign * eps, so "outward" is increasing m on both sides. The start is
    # the outermost in-distribution cell towards this side; if the side has none, that
    # cell lies on the other side (m < 0) and any crossing before delta is clamped anyway.
    m = sign * e
    start = float(m[_in_dist_mask(e, delta)].max())
    walk = np.argsort(m, kind="stable")
    walk = walk[m[walk] >= start]
    return walk, m[walk]


def _side_red(e: np.ndarray, r: np.ndarray, delta: float, threshold: float, sign: float,
              walk: tuple[np.ndarray, np.ndarray] | None = None) -> SideRED:
    idx, ms = walk if walk is not None else _walk(e, delta, sign)
    rates = r[idx]

    def side(eps50: float, lower_bound: bool, inner: float, outer: float) -> SideRED:
        inner = max(inner, delta)
        return SideRED(eps50=eps50, red=(eps50 - delta) / delta, lower_bound=lower_bound,
                       bracket=(inner, outer), red_bracket=((inner - delta) / delta, (outer - delta) / delta))

    prev_m, prev_r = float(ms[0]), float(rates[0])
    if prev_r < threshold - _THRESHOLD_TOL:
        return side(delta, False, delta, delta)
    for cur_m, cur_r in zip(ms[1:].tolist(), rates[1:].tolist()):
        if cur_r < threshold - _THRESHOLD_TOL:
            crossing = prev_m + (prev_r - threshold) / (prev_r - cur_r) * (cur_m - prev_m)
            # A crossing clamped to delta lies between delta and the cell past it.
            return side(max(crossing, delta), False, prev_m, max(cur_m, delta))
        prev_m, prev_r = cur_m, cur_r
    return side(max(prev_m, delta), True, prev_m, math.inf)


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
