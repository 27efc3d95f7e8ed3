"""The relative extrapolation distance (RED) of a success curve, and its uncertainty.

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

RED's uncertainty
    The interpolated value is one number read off a coarse grid of noisy cells; two
    things bound it, and `red_from_counts` reports both beside it:

    * the **grid bracket**: the two grid cells the crossing lies between (the inner one
      clamped to ``delta``), and the RED at each. Linear interpolation puts the crossing
      somewhere in that bracket; the grid alone cannot say where. A side that never
      falls below the threshold inside the grid has the bracket ``(edge, inf)``.
    * a **bootstrap interval over episodes**: each cell's episodes are resampled with
      replacement (``resamples`` times, from a generator seeded with ``seed``, so the
      interval is the same on every run), RED is recomputed on each resample, and the
      interval is the ``(1 - level) / 2`` and ``(1 + level) / 2`` percentiles, per side
      and for the mean. Episodes are success or failure, so resampling a cell's ``n``
      episodes with replacement draws its successes from Binomial(n, k / n); that is
      how it is computed, from the counts alone. A resample with no in-distribution
      success has no RED; it counts as 0, the least RED there is, so it can only widen
      the interval downwards (`REDBootstrap.undefined` says how many there were). When
      more than ``(1 - level) / 2`` of the resamples run to the grid's edge on a side
      without falling below the threshold, that side's upper end is only a lower bound
      (``open_high``).

    The bootstrap only redraws what was seen: a cell at 0/n stays at 0/n in every
    resample, so far out, where cells are empty, the bracket is the better guide.
    Targets on RED are judged on the bootstrap interval's lower bound
    (`icadapt.claims.judge_target`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from icadapt.errors import InputError
from icadapt.metrics import wilson_interval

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


def _counts(eps: Sequence[float], successes: Sequence[int], episodes: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    if not (len(eps) == len(successes) == len(episodes)):
        raise InputError(f"eps, successes and episodes must have the same length, "
                         f"got {len(eps)}, {len(successes)} and {len(episodes)}")
    k, n = [], []
    for e, s_, n_ in zip(eps, successes, episodes):
        wilson_interval(s_, n_)  # integer counts with 0 <= successes <= episodes
        if n_ == 0:
            raise InputError(f"the cell at eps={float(e):g} has no episodes")
        k.append(int(s_))
        n.append(int(n_))
    return np.asarray(k, dtype=np.int64), np.asarray(n, dtype=np.int64)


BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0


def red_bootstrap(
    eps: Sequence[float],
    successes: Sequence[int],
    episodes: Sequence[int],
    delta: float,
    *,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    level: float = 0.95,
) -> REDBootstrap:
    """Percentile bootstrap intervals of RED over each cell's episodes (module docstring)."""
    k, n = _counts(eps, successes, episodes)
    e, _, d = _validated_curve(eps, k / n, delta)  # also sorts by eps: the counts must follow
    order = np.argsort(np.asarray(eps, dtype=np.float64), kind="stable")
    k, n = k[order], n[order]
    if not (isinstance(resamples, int) and resamples > 0):
        raise InputError(f"resamples must be a positive integer, got {resamples!r}")
    if not 0.0 < level < 1.0:
        raise InputError(f"level must lie in (0, 1), got {level!r}")
    draws = np.random.default_rng(seed).binomial(n, k / n, size=(resamples, n.size)) / n
    inside = _in_dist_mask(e, d)
    if not inside.any():
        raise InputError(f"no grid cell lies in the training range |eps| <= {d}; grid is {e.tolist()}")
    reds = np.zeros((resamples, 2))
    censored = np.zeros((resamples, 2), dtype=bool)
    undefined = 0
    walks = [_walk(e, d, sign) for sign in (-1.0, 1.0)]
    s_ins = draws[:, inside].mean(axis=1)
    for i, (rate, s_in) in enumerate(zip(draws, s_ins.tolist())):
        if s_in <= 0.0:
            undefined += 1  # no RED: counted as 0, not censored
            continue
        for j, sign in enumerate((-1.0, 1.0)):
            side = _side_red(e, rate, d, 0.5 * s_in, sign, walks[j])
            reds[i, j], censored[i, j] = side.red, side.lower_bound
    tail = (1.0 - level) / 2

    def interval(values: np.ndarray, hit_edge: np.ndarray) -> Interval:
        low, high = np.quantile(values, [tail, 1.0 - tail])
        return Interval(float(low), float(high), open_high=bool(hit_edge.mean() > tail))

    return REDBootstrap(
        negative=interval(reds[:, 0], censored[:, 0]),
        positive=interval(reds[:, 1], censored[:, 1]),
        mean=interval(reds.mean(axis=1), censored.any(axis=1)),
        level=level, resamples=resamples, seed=seed, undefined=undefined,
    )


def red_from_counts(
    eps: Sequence[float],
    successes: Sequence[int],
    episodes: Sequence[int],
    delta: float,
    *,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    level: float = 0.95,
) -> REDResult:
    """RED of a swept curve from its cells' counts, with its grid brackets and bootstrap interval.

    What the sweep's ``red.json``, ``icadapt report``, the plots and the claims all report: the
    one place RED and its uncertainty are computed. ValueError when RED is undefined.
    """
    k, n = _counts(eps, successes, episodes)
    point = relative_extrapolation_distance(eps, k / n, delta)
    boot = red_bootstrap(eps, successes, episodes, delta, resamples=resamples, seed=seed, level=level)
    return dataclasses.replace(point, bootstrap=boot)


def _pct(x: float) -> str:
    return "∞" if math.isinf(x) else f"{100 * x:.0f}%"


def format_interval(value: float, lower_bound: bool, interval: Interval | None) -> str:
    """``95% [69%, 113%]``: a RED and its interval, ``≥`` on an end that is only a lower bound."""
    text = f"{'≥' if lower_bound else ''}{_pct(value)}"
    if interval is not None:
        text += f" [{_pct(interval.low)}, {'≥' if interval.open_high else ''}{_pct(interval.high)}]"
    return text


def _format_bracket(bracket: tuple[float, float] | None) -> str:
    if bracket is None:
        return ""
    lo, hi = bracket
    return f", grid {_pct(lo)}" if lo == hi else f", grid {_pct(lo)}–{_pct(hi)}"


def format_side(side: SideRED, interval: Interval | None = None) -> str:
    """``80% [40%, 111%], grid 50%–100%``: one side's RED, its interval, and its grid bracket."""
    return format_interval(side.red, side.lower_bound, interval) + _format_bracket(side.red_bracket)


def format_mean(res: REDResult) -> str:
    """``95% [69%, 113%], grid 75%–125%``: the mean of both sides, its interval, and its grid bracket."""
    boot = res.bootstrap.mean if res.bootstrap is not None else None
    return format_interval(res.mean, res.lower_bound, boot) + _format_bracket(res.red_bracket)


def format_red(res: REDResult) -> str:
    """`format_mean` and then each side's value: ``95% [69%, 113%], grid 75%–125% (− 80% / + 110%)``."""
    return (f"{format_mean(res)} (− {format_interval(res.negative.red, res.negative.lower_bound, None)}"
            f" / + {format_interval(res.positive.red, res.positive.lower_bound, None)})")
