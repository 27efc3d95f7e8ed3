"""Paper-style figures with the plotted numbers beside them.

``plot_success_curves`` draws success rate against a constant perturbation eps (the
paper's Fig. 3, and Fig. 4 when several curves overlay): 95 % Wilson bands, solid lines
inside each curve's training range and bold dashed lines outside it, the training range
shaded, and each curve's relative extrapolation distance (see ``icadapt.red``)
written on the axes with its 50 %-of-in-distribution level dotted, each crossing's
bootstrap 95 % interval drawn along that level, and the legend giving RED with its
interval and grid bracket (the RED the sweep recorded, `icadapt.results.load_red`, or else
`icadapt.red.red_from_counts` on the curve's counts). ``plot_schedule_bars`` draws success
under time-varying dynamics schedules as grouped bars with Wilson error bars, and
``plot_learning_curves`` success against training step, one line per run, to show the
budget a task needs.

Every figure is written as ``<stem>.png`` plus ``<stem>.csv`` holding its numbers, each
through a temporary file renamed into place, so a reader never sees half a file.
Figures are rendered with matplotlib's Agg canvas directly (no pyplot), which leaves the
process-wide backend and rcParams untouched.
"""

from __future__ import annotations

import csv
import math
import operator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from icadapt.errors import InputError
from icadapt.fileio import atomic_path
from icadapt.metrics import wilson_interval
from icadapt.red import REDResult, format_interval, format_mean, in_distribution_mean, red_from_counts

_DPI = 120
# Same tolerance as red's in-distribution test, so the solid part of a curve is
# exactly the cells that S_in averages.
_IN_DIST_TOL = 1e-9
_CURVE_CSV_HEADER = ("label", "eps", "successes", "episodes", "rate", "ci_low", "ci_high")
_LEARNING_CSV_HEADER = ("label", "step", "successes", "episodes", "rate", "ci_low", "ci_high")
_BARS_CSV_HEADER = ("policy", "schedule", "successes", "episodes", "rate", "ci_low", "ci_high")


def _cell(successes: Any, episodes: Any, where: str) -> tuple[int, int]:
    """Validate one plotted cell's counts (via ``wilson_interval``) and return them as ints."""
    try:
        wilson_interval(successes, episodes)
    except (TypeError, ValueError) as err:
        raise type(err)(f"{where}: {err}") from None
    if episodes == 0:
        raise InputError(f"{where}: episodes must be > 0 for a plotted cell, got 0")
    return operator.index(successes), operator.index(episodes)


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


def _checked_curves(curves: Sequence[Any], kind: type, caller: str) -> list[Any]:
    """``curves`` as a list, checked: at least one, each a ``kind``, their labels unique."""
    curves = list(curves)
    if not curves:
        raise InputError(f"curves is empty: {caller} needs at least one {kind.__name__}")
    for c in curves:
        if not isinstance(c, kind):
            raise TypeError(f"curves must hold {kind.__name__} objects, got {type(c).__name__}")
    labels = [c.label for c in curves]
    if len(set(labels)) != len(labels):
        raise InputError(f"curve labels must be unique (they key the CSV rows), got {labels}")
    return curves


def _rates(successes: np.ndarray, episodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each cell's success rate, and its Wilson 95% interval as rows ``(low, high)``."""
    return successes / episodes, np.array([wilson_interval(int(k), int(n)) for k, n in zip(successes, episodes)])


def _png_path(out_png: str | Path) -> Path:
    path = Path(out_png)
    if path.suffix.lower() != ".png":
        raise InputError(f"out_png must be a path ending in .png (the CSV goes beside it), got {str(path)!r}")
    return path


def _colours(n: int) -> list[Any]:
    if n <= 10:
        return list(matplotlib.colormaps["tab10"].colors[:n])
    return list(matplotlib.colormaps["turbo"](np.linspace(0.05, 0.95, n)))


def _publish(fig: Figure, png: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> Path:
    png.parent.mkdir(parents=True, exist_ok=True)
    csv_path = png.with_suffix(".csv")
    # Regenerated from the sweeps, so not durable. The CSV is renamed first: if that fails, no PNG is published.
    with atomic_path(png, durable=False) as tmp_png, atomic_path(csv_path, durable=False) as tmp_csv:
        with tmp_csv.open("x", newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            writer.writerows(rows)
        fig.savefig(tmp_png, format="png", dpi=_DPI)
    return png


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


@dataclass(frozen=True)
class LearningCurve:
    """One run's success at its checkpoints: ``successes[i]`` of ``episodes[i]`` episodes at training step
    ``steps[i]`` (say the success pooled over a checkpoint's in-distribution cells)."""

    label: str
    steps: tuple[int, ...]
    successes: tuple[int, ...]
    episodes: tuple[int, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.label, str) or not self.label:
            raise InputError(f"LearningCurve.label must be a non-empty string, got {self.label!r}")
        where = f"LearningCurve {self.label!r}"
        if not (len(self.steps) == len(self.successes) == len(self.episodes)):
            raise InputError(f"{where}: steps, successes and episodes must have the same length, "
                             f"got {len(self.steps)}, {len(self.successes)} and {len(self.episodes)}")
        if not self.steps:
            raise InputError(f"{where}: steps is empty; a learning curve needs at least one checkpoint")
        try:
            steps = tuple(operator.index(s) for s in self.steps)
        except TypeError:
            raise InputError(f"{where}: steps must be integers, got {list(self.steps)}") from None
        if any(s <= 0 for s in steps) or any(b <= a for a, b in zip(steps, steps[1:])):
            raise InputError(f"{where}: steps must be positive and increasing, got {list(steps)}")
        cells = [_cell(k, n, f"{where} at step {s}") for s, k, n in zip(steps, self.successes, self.episodes)]
        object.__setattr__(self, "steps", steps)
        object.__setattr__(self, "successes", tuple(c[0] for c in cells))
        object.__setattr__(self, "episodes", tuple(c[1] for c in cells))


def _step_text(step: int) -> str:
    return f"{step / 1000:g}k" if step >= 1000 else str(step)


def plot_learning_curves(
    curves: Sequence[LearningCurve],
    out_png: str | Path,
    *,
    title: str = "",
    xlabel: str = "training steps",
    ylabel: str = "success rate (%), Wilson 95%",
    log_steps: bool = False,
    references: Mapping[str, float] | None = None,
) -> Path:
    """Success (%) vs training step for one or more runs, with Wilson 95% error bars; writes ``out_png``
    and a CSV beside it, and returns the PNG path.

    ``references`` draws a dashed level per label (a success rate in [0, 1], e.g. a paper's number);
    ``log_steps`` spaces the checkpoints logarithmically, for runs whose checkpoints grow geometrically.
    """
    curves = _checked_curves(curves, LearningCurve, "plot_learning_curves")
    for name, level in (references or {}).items():
        if not (isinstance(level, (int, float)) and 0.0 <= level <= 1.0):
            raise InputError(f"references[{name!r}] must be a success rate in [0, 1], got {level!r}")
    png = _png_path(out_png)

    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    rows: list[tuple[Any, ...]] = []
    for curve, colour in zip(curves, _colours(len(curves))):
        s = np.asarray(curve.successes)
        n = np.asarray(curve.episodes)
        rate, bounds = _rates(s, n)
        rows.extend((curve.label, step, int(si), int(ni), float(ri), float(lo), float(hi))
                    for step, si, ni, ri, (lo, hi) in zip(curve.steps, s, n, rate, bounds))
        yerr = 100 * np.vstack([rate - bounds[:, 0], bounds[:, 1] - rate])
        ax.errorbar(curve.steps, 100 * rate, yerr=yerr, marker="o", capsize=3, color=colour, label=curve.label)
    greys = ("0.45", "0.65", "0.25")
    for i, (name, level) in enumerate((references or {}).items()):
        ax.axhline(100 * level, color=greys[i % len(greys)], linestyle="--", linewidth=1.2, label=name)
    if log_steps:
        ax.set_xscale("log")
    steps = sorted({s for c in curves for s in c.steps})
    ax.set_xticks(steps, [_step_text(s) for s in steps])
    ax.minorticks_off()
    ax.set_ylim(-3, 103)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3, linewidth=0.6)
    ax.legend(fontsize=8)
    return _publish(fig, png, _LEARNING_CSV_HEADER, rows)


def plot_schedule_bars(
    labels: Sequence[str],
    groups: Mapping[str, Sequence[tuple[int, int]]],
    out_png: str | Path,
    *,
    title: str = "",
) -> Path:
    """Grouped bars: x = schedule ``labels``, one bar per policy in ``groups``.

    ``groups`` maps a policy name to its ``(successes, episodes)`` per schedule, aligned
    with ``labels``. Error bars are 95 % Wilson intervals. Writes ``out_png`` and a CSV
    beside it; returns the PNG path.
    """
    labels = list(labels)
    if not labels:
        raise InputError("labels is empty: plot_schedule_bars needs at least one schedule")
    if not all(isinstance(lab, str) and lab for lab in labels):
        raise InputError(f"labels must be non-empty strings, got {labels}")
    if len(set(labels)) != len(labels):
        raise InputError(f"schedule labels must be unique, got {labels}")
    if not groups:
        raise InputError("groups is empty: plot_schedule_bars needs at least one policy")
    cells: dict[str, list[tuple[int, int]]] = {}
    for policy, counts in groups.items():
        if not isinstance(policy, str) or not policy:
            raise InputError(f"groups keys must be non-empty policy names, got {policy!r}")
        counts = list(counts)
        if len(counts) != len(labels):
            raise InputError(
                f"groups[{policy!r}] has {len(counts)} (successes, episodes) pairs but there are "
                f"{len(labels)} schedule labels; they must align"
            )
        parsed = []
        for lab, pair in zip(labels, counts):
            where = f"groups[{policy!r}] at schedule {lab!r}"
            if len(pair) != 2:
                raise InputError(f"{where}: expected a (successes, episodes) pair, got {pair!r}")
            parsed.append(_cell(pair[0], pair[1], where))
        cells[policy] = parsed
    png = _png_path(out_png)

    fig = Figure(figsize=(max(4.8, 1.0 + 0.45 * len(labels) * len(cells)), 4.0))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    x = np.arange(len(labels), dtype=np.float64)
    width = 0.8 / len(cells)
    rows: list[tuple[Any, ...]] = []
    for i, ((policy, counts), colour) in enumerate(zip(cells.items(), _colours(len(cells)))):
        s = np.array([c[0] for c in counts])
        n = np.array([c[1] for c in counts])
        rate, bounds = _rates(s, n)
        rows.extend(
            (policy, lab, int(si), int(ni), float(ri), float(lo), float(hi))
            for lab, si, ni, ri, (lo, hi) in zip(labels, s, n, rate, bounds)
        )
        pos = x + (i - (len(cells) - 1) / 2) * width
        yerr = 100 * np.vstack([rate - bounds[:, 0], bounds[:, 1] - rate])
        ax.bar(pos, 100 * rate, width * 0.92, yerr=yerr, capsize=3, color=colour, label=policy,
               error_kw={"elinewidth": 1.0, "ecolor": "0.25"})
        for p, r, hi in zip(pos, rate, bounds[:, 1]):
            ax.text(p, 100 * hi + 1.5, f"{100 * r:.1f}%", ha="center", va="bottom", fontsize=7.5)
    ax.set_xticks(x, labels)
    ax.set_ylim(0, 112)
    ax.set_ylabel("success rate (%)")
    ax.set_xlabel("dynamics schedule")
    if title:
        ax.set_title(title)
    ax.grid(True, axis="y", alpha=0.3, linewidth=0.6)
    ax.legend(fontsize=8, loc="upper right", framealpha=0.85)
    fig.tight_layout()
    return _publish(fig, png, _BARS_CSV_HEADER, rows)
