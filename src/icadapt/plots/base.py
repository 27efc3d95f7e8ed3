"""What every figure shares: the checks of its plotted cells, Wilson rates, colours, and writing the PNG
with the CSV of its numbers beside it."""

from __future__ import annotations

import csv
import operator
from pathlib import Path
from typing import Any, Sequence

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from icadapt.errors import InputError
from icadapt.fileio import atomic_path
from icadapt.metrics import wilson_interval

_DPI = 120


def _cell(successes: Any, episodes: Any, where: str) -> tuple[int, int]:
    """Validate one plotted cell's counts (via ``wilson_interval``) and return them as ints."""
    try:
        wilson_interval(successes, episodes)
    except (TypeError, ValueError) as err:
        raise type(err)(f"{where}: {err}") from None
    if episodes == 0:
        raise InputError(f"{where}: episodes must be > 0 for a plotted cell, got 0")
    return operator.index(successes), operator.index(episodes)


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
