"""Success under time-varying dynamics schedules as grouped bars: `plot_schedule_bars`."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from icadapt.errors import InputError
from icadapt.plots.base import _cell, _colours, _png_path, _publish, _rates

_BARS_CSV_HEADER = ("policy", "schedule", "successes", "episodes", "rate", "ci_low", "ci_high")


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
