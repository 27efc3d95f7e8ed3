"""The numbers the paper reports, put beside the reproduction's own measurement of the same thing.

A recipe lists them as ``[[paper]]`` entries (`PaperNumber`); the report says, for each, what the
reproduction measured (with its 95% interval) and whether the paper's value lies inside it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from icadapt.claims import Evaluated, Results, in_distribution, percent, pooled, red_range
from icadapt.dynamics import parse_dynamics
from icadapt.errors import InputError
from icadapt.fields import build, read_fields

METRICS = ("in_distribution", "red", "cell")


@dataclass(frozen=True)
class PaperNumber:
    """A number the paper reports, and where the reproduction measures the same thing.

    ``metric``: ``in_distribution`` (success pooled over the grid cells inside the policy's training
    range), ``red`` (relative extrapolation distance, mean of both sides) or ``cell`` (success in the
    one cell ``cell`` of the sweep, e.g. a schedule). ``value`` is a fraction (0.4 for 40%).
    """

    what: str
    sweep: str
    policy: str
    metric: str
    value: float
    quote: str
    cell: str = ""

    def __post_init__(self) -> None:
        if self.metric not in METRICS:
            raise InputError(f"metric must be one of {METRICS}, got {self.metric!r}")
        if (self.metric == "cell") != bool(self.cell):
            raise InputError("cell names the measured cell exactly when metric is 'cell'")
        if not (math.isfinite(self.value) and self.value >= 0):
            raise InputError(f"value must be a fraction >= 0 (0.4 for 40%), got {self.value!r}")
        if self.cell:
            object.__setattr__(self, "cell", parse_dynamics(self.cell).spec)  # the sweep's own label

    @classmethod
    def parse(cls, data: Any, where: str) -> PaperNumber:
        return build(cls, read_fields(cls, data, where, complete=True), where)

    def _needs(self, result: Evaluated, label: str, value: float | None) -> bool:
        """Whether the cell ``label`` (grid value ``value``) is one this number is measured on."""
        if self.metric == "red":
            return True
        if self.metric == "cell":
            return label == self.cell
        return result.delta is not None and in_distribution(value, result.delta)

    def measure(self, results: Results) -> tuple[str, str]:
        """Our measurement as text, and whether the paper's value lies in our 95% range (yes / no / —)."""
        result = results.get(self.sweep, {}).get(self.policy)
        if result is None:
            return "not evaluated", "—"
        if pending := sum(self._needs(result, label, value) for label, value in result.missing):
            return f"not evaluated (yet): {pending} of its cells", "—"
        if self.metric == "red":
            red = red_range(result)
            if red is None:
                return "undefined (no in-distribution success or no training range)", "—"
            point, lo, hi = red
            return f"{percent(point)} [{percent(lo)}, {percent(hi)}]", "yes" if lo <= self.value <= hi else "no"
        if self.metric == "cell":
            cells = [c for c in result.cells if c.label == self.cell]
        elif result.delta is None:
            return "n/a (no additive training range)", "—"
        else:
            cells = [c for c in result.cells if in_distribution(c.value, result.delta)]
        rate = pooled(cells)
        if rate.episodes == 0:
            return "no such cell", "—"
        lo, hi = rate.interval
        return rate.text(), "yes" if lo <= self.value <= hi else "no"
