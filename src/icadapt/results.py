"""A sweep's results: its finished cells, their file store and their tables.

The cells' results (`CellResult`, `SweepResult`), the file store of a sweep directory (``cells.jsonl`` +
``cells.csv``, ``sweep.json``, ``red.json``) and the tables that print them. The sweep that produces them
is `icadapt.sweep`'s.

``cells.jsonl`` is rewritten whole after each cell, to a temporary file that is
fsynced and renamed over the old one. Appending a line would be cheaper, but a
crash or a kill during the write could leave a torn last line that the next
resume must guess about; a rename is atomic, so a reader sees either the old
complete file or the new one. The files stay small (a few MB even with traces).
"""

from __future__ import annotations

import csv
import io
import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from icadapt import __version__
from icadapt.errors import ExistsError, InputError
from icadapt.fileio import read_json, relative_path, resolve_path, write_text_atomic
from icadapt.metrics import SuccessRate
from icadapt.policies import PolicySpec
from icadapt.provenance import environment, kernel_differences, record
from icadapt.records import EpisodeResult
from icadapt.red import REDResult, red_from_counts

if TYPE_CHECKING:  # types only: icadapt.sweep imports this module, and plots imports matplotlib
    from icadapt.plots import Curve
    from icadapt.sweep import SweepSpec

SWEEP_FILE = "sweep.json"
CELLS_FILE = "cells.jsonl"
CSV_FILE = "cells.csv"
RED_FILE = "red.json"
# 2: the policy's local paths (POLICY_PATHS) are recorded relative to the sweep directory, so that a sweep moved
# or copied with its runs resumes there; absent (still read): as they were given.
SWEEP_FORMAT = 2
POLICY_PATHS = ("source", "data")
_CSV_HEADER = (
    "cell", "value", "successes", "episodes", "rate", "ci_low", "ci_high", "mean_steps", "errors", "wall_time",
)


@dataclass(frozen=True)
class CellResult:
    """A finished cell: its episode records, in episode order."""

    cell: str
    value: float | None
    records: tuple[EpisodeResult, ...]

    @property
    def success(self) -> SuccessRate:
        return SuccessRate(sum(r.success for r in self.records), len(self.records))

    @property
    def mean_steps(self) -> float:
        return float(np.mean([r.steps for r in self.records]))

    @property
    def errors(self) -> int:
        return sum(r.error is not None for r in self.records)

    @property
    def wall_time(self) -> float:
        """Seconds from the cell's first reset to its last episode's end."""
        return max(r.started + r.wall_time for r in self.records) - min(r.started for r in self.records)

    def summary(self) -> dict[str, Any]:
        s = self.success
        lo, hi = s.interval
        return {
            "cell": self.cell,
            "value": self.value,
            "successes": s.successes,
            "episodes": s.episodes,
            "rate": s.rate,
            "ci_low": lo,
            "ci_high": hi,
            "mean_steps": self.mean_steps,
            "errors": self.errors,
            "wall_time": self.wall_time,
        }

    def to_dict(self) -> dict[str, Any]:
        return {**self.summary(), "records": [r.to_dict() for r in self.records]}

    @classmethod
    def from_dict(cls, data: dict[str, Any], cell_index: int) -> CellResult:
        records = tuple(EpisodeResult.from_dict(r, cell=cell_index) for r in data["records"])
        value = data["value"]
        return cls(cell=str(data["cell"]), value=None if value is None else float(value), records=records)


@dataclass(frozen=True)
class SweepResult:
    spec: SweepSpec
    out_dir: Path
    cells: tuple[CellResult, ...]
    plot: Path
    red: REDResult | None
    wall_time: float
    skipped: int = 0

    def table(self) -> str:
        return format_table(self.cells)


# --- files ---------------------------------------------------------------------------------


def _recorded(description: dict[str, Any], out: Path) -> dict[str, Any]:
    """``description`` as ``out``'s sweep.json records it: a policy path that names a local file or directory
    relative to ``out`` (a hub id, or ``expert``, as it is)."""
    policy = description["policy"]
    return {**description, "policy": {**policy, **{k: relative_path(policy[k], out) for k in POLICY_PATHS
                                                   if policy.get(k) and Path(policy[k]).exists()}}}


def read_description(out: Path) -> dict[str, Any]:
    """``out``'s sweep.json, its policy's paths as this process names them (resolved against ``out``)."""
    path = out / SWEEP_FILE
    data = read_json(path, f"the description of the sweep in {out} (written by icadapt eval)")
    policy = data.get("policy")
    if data.get("format_version") == SWEEP_FORMAT and isinstance(policy, dict):
        data["policy"] = {**policy, **{k: resolve_path(policy[k], out) for k in POLICY_PATHS
                                       if isinstance(policy.get(k), str)}}
    return data


def _check_sweep_file(out: Path, spec: SweepSpec) -> bool:
    """Write ``sweep.json``, or check that the one there describes ``spec``; returns whether it was written."""
    path = out / SWEEP_FILE
    want = _recorded(spec.describe(), out)
    if not path.exists():
        if (out / CELLS_FILE).exists():
            raise ExistsError(f"{out / CELLS_FILE} exists without {path}; refusing to mix it with a new sweep")
        write_text_atomic(path, json.dumps({"format_version": SWEEP_FORMAT, **want, **record(),
                                            "icadapt": __version__,
                                            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}, indent=2) + "\n")
        return True
    have = read_json(path, f"the description of the sweep in {out}")
    if have.get("format_version") != SWEEP_FORMAT:
        want = spec.describe()  # written before paths were recorded relative to the sweep: as they were given
    if isinstance(have.get("policy"), dict):
        # Written before PolicySpec grew a field: compare it with that field at its default.
        try:
            have["policy"] = PolicySpec.from_dict(have["policy"]).to_dict()
        except (TypeError, ValueError) as err:
            raise InputError(f"{path}: 'policy' is not a policy description ({err})") from None
    differ = [key for key in want if have.get(key) != want[key]]
    if differ:
        details = "; ".join(f"{k}: {have.get(k)!r} there, {want[k]!r} now" for k in differ)
        raise InputError(
            f"{path} describes a different sweep ({details}); resume only the same sweep, "
            "or write to another output directory"
        )
    if moved := kernel_differences(have.get("environment"), environment()):
        warnings.warn(f"{path}: its first cells ran elsewhere ({'; '.join(moved)}); the cells run now may differ "
                      "from what that machine would have given (icadapt.provenance)", stacklevel=3)
    return False


def load_cells(out_dir: str | Path, spec: SweepSpec) -> dict[str, CellResult]:
    """The finished cells in ``out_dir/cells.jsonl``, checked against ``spec``."""
    path = Path(out_dir) / CELLS_FILE
    if not path.exists():
        return {}
    index = {c.label: i for i, c in enumerate(spec.cells)}
    done: dict[str, CellResult] = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            data = json.loads(line)
            label = data["cell"]
            if label not in index:
                raise InputError(f"cell {label!r} is not in this sweep")
            result = CellResult.from_dict(data, index[label])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
            raise InputError(f"{path}, line {number}: not a finished cell of this sweep ({err})") from None
        if len(result.records) != spec.episodes:
            raise InputError(f"{path}, line {number}: cell {label!r} has {len(result.records)} episodes, "
                             f"the sweep has {spec.episodes}")
        done[label] = result
    return done


def _write_cells(out: Path, spec: SweepSpec, done: dict[str, CellResult]) -> None:
    ordered = [done[c.label] for c in spec.cells if c.label in done]
    write_text_atomic(out / CELLS_FILE, "".join(json.dumps(r.to_dict()) + "\n" for r in ordered))
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(_CSV_HEADER)
    for r in ordered:
        s = r.summary()
        writer.writerow(["" if s[k] is None else s[k] for k in _CSV_HEADER])
    write_text_atomic(out / CSV_FILE, buf.getvalue())


def write_red(out: Path, curve: Curve) -> REDResult | None:
    """Compute the grid sweep's RED against ``curve.delta`` and record it in ``out/red.json``; None where undefined.

    The one place RED is computed from a sweep's counts: the report, the claims and the plots read it back
    (`load_red`).
    """
    assert curve.delta is not None
    try:
        red = red_from_counts(curve.eps, curve.successes, curve.episodes, curve.delta)
    except ValueError as err:
        write_text_atomic(out / RED_FILE, json.dumps({"delta": curve.delta, "error": str(err)}, indent=2) + "\n")
        return None
    write_text_atomic(out / RED_FILE, json.dumps(red.to_dict(), indent=2) + "\n")
    return red


@dataclass(frozen=True)
class RecordedRED:
    """What a sweep's ``red.json`` records: the training range RED was measured against, and RED (None where
    undefined: no in-distribution success)."""

    delta: float
    red: REDResult | None


def load_red(out: Path, eps: Sequence[float], successes: Sequence[int], episodes: Sequence[int]) -> RecordedRED | None:
    """The RED recorded in ``out/red.json`` (`write_red`); None when the sweep recorded none.

    A file written before icadapt recorded RED's bootstrap interval gets it from the sweep's counts
    (``eps``, ``successes``, ``episodes``), exactly as `write_red` would now record it.
    """
    path = out / RED_FILE
    if not path.exists():
        return None
    data = read_json(path, "a sweep's RED (written by icadapt eval)")
    try:
        delta = float(data["delta"])
        red = None if "error" in data else REDResult.from_dict(data)
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"{path}: not a RED written by icadapt eval ({err!r})") from None
    if red is not None and red.bootstrap is None:
        red = red_from_counts(eps, successes, episodes, delta)
    return RecordedRED(delta, red)


# --- tables --------------------------------------------------------------------------------


def _rows(cells: Sequence[CellResult]) -> list[tuple[str, str, str, str, str]]:
    rows = []
    for r in cells:
        s = r.success
        lo, hi = s.interval
        rows.append((
            r.cell, f"{100 * s.rate:.1f}% ({s.successes}/{s.episodes})",
            f"[{100 * lo:.1f}, {100 * hi:.1f}]", f"{r.mean_steps:.1f}", str(r.errors),
        ))
    return rows


_TABLE_HEADER = ("cell", "success", "95% CI", "mean steps", "errors")


def format_table(cells: Sequence[CellResult]) -> str:
    """A plain-text table of cell, success and 95 % Wilson CI."""
    rows = [_TABLE_HEADER, *_rows(cells)]
    widths = [max(len(row[i]) for row in rows) for i in range(len(_TABLE_HEADER))]
    lines = ["  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def print_table(cells: Sequence[CellResult], title: str = "") -> None:
    """Print the table with rich when it is installed, else as plain text."""
    try:
        from rich.console import Console
        from rich.table import Table
        from rich.text import Text
    except ImportError:
        print(f"{title}\n{format_table(cells)}" if title else format_table(cells))
        return
    # Text, not str: specs like "additive:x:=0" would otherwise render ":x:" as an emoji.
    table = Table(title=Text(title) if title else None)
    for name in _TABLE_HEADER:
        table.add_column(name, justify="left" if name == "cell" else "right")
    for row in _rows(cells):
        table.add_row(*(Text(v) for v in row))
    Console().print(table)
