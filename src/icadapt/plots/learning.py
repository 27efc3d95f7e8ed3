"""Success against training step, one line per run: `LearningCurve` and `plot_learning_curves`."""

from __future__ import annotations

import operator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from icadapt.errors import InputError
from icadapt.plots.base import _cell, _checked_curves, _colours, _png_path, _publish, _rates

_LEARNING_CSV_HEADER = ("label", "step", "successes", "episodes", "rate", "ci_low", "ci_high")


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
