"""Success against a constant perturbation eps: `Curve` and `plot_success_curves` (the paper's Fig. 3
and 4), with each curve's RED on the axes."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from icadapt.errors import InputError
from icadapt.plots.base import _cell, _checked_curves, _colours, _png_path, _publish, _rates
from icadapt.red import REDResult, format_interval, format_mean, in_distribution_mean, red_from_counts

# Same tolerance as red's in-distribution test, so the solid part of a curve is
# exactly the cells that S_in averages.
_IN_DIST_TOL = 1e-9
_CURVE_CSV_HEADER = ("label", "eps", "successes", "episodes", "rate", "ci_low", "ci_high")


@dataclass(frozen=True)
class Curve:
    """One policy's success counts over a grid of constant perturbations eps.

    ``delta`` is the half-width of the policy's training range ``U[-delta, delta]``;
    ``None`` for a policy without one (e.g. a scripted expert), which is then drawn solid
    throughout and gets no RED. ``red`` is the RED its sweep recorded (`icadapt.results.load_red`), drawn
    as it is; without it, a curve with a ``delta`` gets RED computed from its counts.
    """

    label: str
    eps: tuple[float, ...]
    successes: tuple[int, ...]
    episodes: tuple[int, ...]
    delta: float | None = None
    red: REDResult | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.label, str) or not self.label:
            raise InputError(f"Curve.label must be a non-empty string, got {self.label!r}")
        where = f"Curve {self.label!r}"
        eps = tuple(float(e) for e in self.eps)
        if not (len(eps) == len(self.successes) == len(self.episodes)):
            raise InputError(
                f"{where}: eps, successes and episodes must have the same length, "
                f"got {len(eps)}, {len(self.successes)} and {len(self.episodes)}"
            )
        if not eps:
            raise InputError(f"{where}: eps is empty; a curve needs at least one grid cell")
        if not all(math.isfinite(e) for e in eps):
            raise InputError(f"{where}: eps must be finite, got {list(eps)}")
        if len(set(eps)) != len(eps):
            raise InputError(f"{where}: eps has duplicate grid values; pool the episodes of each cell first")
        cells = [_cell(s, n, f"{where} at eps={e:g}") for e, s, n in zip(eps, self.successes, self.episodes)]
        successes = tuple(c[0] for c in cells)
        episodes = tuple(c[1] for c in cells)
        if self.delta is not None:
            delta = float(self.delta)
            if not (math.isfinite(delta) and delta > 0):
                raise InputError(f"{where}: delta must be a positive finite number or None, got {self.delta!r}")
            object.__setattr__(self, "delta", delta)
        if self.red is not None and self.red.delta != self.delta:
            raise InputError(f"{where}: red was measured against delta {self.red.delta!r}, the curve has {self.delta!r}")
        if self.red is not None and self.red.bootstrap is None:
            raise InputError(f"{where}: red has no bootstrap interval to draw (`icadapt.red.red_from_counts` gives it)")
        # Accept any sequences (lists, numpy arrays) but store hashable, immutable tuples.
        object.__setattr__(self, "eps", eps)
        object.__setattr__(self, "successes", successes)
        object.__setattr__(self, "episodes", episodes)


def _red_text(res: REDResult) -> str:
    """``RED 95% [69%, 113%], grid 75%–125%`` and, on a second line, ``− 80% / + 110%``; ``≥`` on a lower bound."""
    neg = format_interval(res.negative.red, res.negative.lower_bound, None)
    pos = format_interval(res.positive.red, res.positive.lower_bound, None)
    return f"RED {format_mean(res)}\n− {neg} / + {pos}"


def _draw_curve(ax: Axes, curve: Curve, e: np.ndarray, pct: np.ndarray, colour: Any, legend: str) -> None:
    solid = {"color": colour, "linestyle": "-", "linewidth": 1.5, "marker": "o", "markersize": 3.5}
    dashed = {"color": colour, "linestyle": "--", "linewidth": 2.6, "marker": "o", "markersize": 3.5}
    if curve.delta is None:
        ax.plot(e, pct, label=legend, **solid)
        return
    inside = np.flatnonzero(np.abs(e) <= curve.delta + _IN_DIST_TOL)
    if inside.size == 0:
        ax.plot(e, pct, label=legend, **dashed)
        return
    # The in-distribution cells of a sorted grid are contiguous; each o.o.d. side is a
    # dashed segment that starts at the outermost in-distribution cell so the line is unbroken.
    first, last = int(inside[0]), int(inside[-1])
    ax.plot(e[first : last + 1], pct[first : last + 1], label=legend, **solid)
    if first > 0:
        ax.plot(e[: first + 1], pct[: first + 1], **dashed)
    if last < e.size - 1:
        ax.plot(e[last:], pct[last:], **dashed)


def _annotate_red(ax: Axes, curve: Curve, e: np.ndarray, rate: np.ndarray, colour: Any) -> str:
    """Draw the curve's 50 % level, crossings and their intervals; return its RED text for the legend."""
    assert curve.delta is not None
    try:
        s_in = in_distribution_mean(e, rate, curve.delta)
    except ValueError as err:
        raise InputError(f"Curve {curve.label!r}: {err}") from None
    if s_in == 0.0:
        # A policy that fails everywhere in distribution is a legitimate result to plot.
        return "RED n/a (0% in distribution)"
    res = curve.red if curve.red is not None else red_from_counts(curve.eps, curve.successes, curve.episodes,
                                                                  curve.delta)
    assert res.bootstrap is not None
    y = 100 * res.threshold
    ax.axhline(y, color=colour, linestyle=":", linewidth=1.0)
    for side, interval, sign in ((res.negative, res.bootstrap.negative, -1.0),
                                 (res.positive, res.bootstrap.positive, 1.0)):
        # The interval of the crossing, eps50 = delta (1 + RED), drawn along the threshold inside the grid.
        ends = [sign * curve.delta * (1.0 + x) for x in (interval.low, interval.high)]
        lo, hi = max(min(ends), e.min()), min(max(ends), e.max())
        if lo < hi:
            ax.plot([lo, hi], [y, y], color=colour, linewidth=4, alpha=0.35, solid_capstyle="butt")
        # A crossing beyond the grid (a range wider than the grid, 0% RED) has no point on the plot.
        if side.lower_bound or not e.min() <= sign * side.eps50 <= e.max():
            continue
        # The paper writes each side's RED beside the point where success halves; outward
        # and above the marker is where a falling curve leaves room.
        ax.plot([sign * side.eps50], [y], marker="x", color=colour, markersize=7, mew=2)
        ax.annotate(
            format_interval(side.red, False, None), (sign * side.eps50, y),
            xytext=(5 * sign, 4), textcoords="offset points", ha="left" if sign > 0 else "right",
            color=colour, fontsize=8, fontweight="bold",
        )
    return _red_text(res)


def shared_delta(curves: Sequence[Curve]) -> float | None:
    """The training range the curves that have one agree on; None when none has one or they differ."""
    deltas = {c.delta for c in curves if c.delta is not None}
    return deltas.pop() if len(deltas) == 1 else None


def plot_success_curves(
    curves: Sequence[Curve],
    out_png: str | Path,
    *,
    title: str = "",
    xlabel: str = "perturbation eps",
    shade_delta: float | None = None,
) -> Path:
    """Success (%) vs eps for one or more curves; writes ``out_png`` and a CSV beside it.

    The shaded training range is ``±shade_delta``, or when not given the curves' own training
    range if they share one (none if they differ, as fig6's action scales do). Returns the PNG path.
    """
    curves = _checked_curves(curves, Curve, "plot_success_curves")
    shade = shade_delta if shade_delta is not None else shared_delta(curves)
    if shade is not None and not (math.isfinite(shade) and shade > 0):
        raise InputError(f"shade_delta must be a positive finite number or None, got {shade!r}")
    png = _png_path(out_png)

    # Constrained layout makes room for the legend outside the axes, clear of the data.
    fig = Figure(figsize=(8.4, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    handles: list[Any] = []
    if shade is not None:
        ax.axvspan(-shade, shade, color="0.88", zorder=0)
        handles.append(Patch(color="0.88", label=f"training range ±{shade:g}"))

    rows: list[tuple[Any, ...]] = []
    for curve, colour in zip(curves, _colours(len(curves))):
        order = np.argsort(curve.eps, kind="stable")
        e = np.asarray(curve.eps, dtype=np.float64)[order]
        s = np.asarray(curve.successes)[order]
        n = np.asarray(curve.episodes)[order]
        rate, bounds = _rates(s, n)
        rows.extend(
            (curve.label, float(ei), int(si), int(ni), float(ri), float(lo), float(hi))
            for ei, si, ni, ri, (lo, hi) in zip(e, s, n, rate, bounds)
        )
        ax.fill_between(e, 100 * bounds[:, 0], 100 * bounds[:, 1], color=colour, alpha=0.2, linewidth=0)
        legend = curve.label
        if curve.delta is not None:
            legend += "\n" + _annotate_red(ax, curve, e, rate, colour)
        _draw_curve(ax, curve, e, 100 * rate, colour, legend)

    curve_handles, _ = ax.get_legend_handles_labels()
    handles = curve_handles + handles
    if any(c.delta is not None for c in curves):
        handles += [
            Line2D([], [], color="0.35", linestyle="-", linewidth=1.5, label="in distribution"),
            Line2D([], [], color="0.35", linestyle="--", linewidth=2.6, label="out of distribution"),
            Line2D([], [], color="0.35", linestyle=":", linewidth=1.0, label="50% of in-dist. success"),
            Line2D([], [], color="0.35", linewidth=4, alpha=0.35, label="where it is crossed:\nbootstrap 95%"),
        ]
    ax.legend(handles=handles, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax.set_ylim(-3, 103)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate (%)")
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3, linewidth=0.6)
    return _publish(fig, png, _CURVE_CSV_HEADER, rows)
