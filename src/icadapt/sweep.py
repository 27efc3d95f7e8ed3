"""Sweeps: a policy evaluated over a grid of fixed dynamics, or a list of schedules, N episodes each.

Output directory::

    sweep.json      what was swept (task, policy, cells, episodes, seed) + git commit
    cells.jsonl     one line per finished cell: counts, Wilson CI, timing, episode records
    cells.csv       the same without the episode records, for a spreadsheet
    success_curve.png/.csv  (grid sweeps)   or   schedules.png/.csv  (schedule sweeps)
    red.json        relative extrapolation distance, when the training delta is known, with its
                    grid brackets and bootstrap interval (`icadapt.metrics.red_from_counts`)
    videos/         mp4 rollouts of chosen cells

``cells.jsonl`` is rewritten whole after each cell, to a temporary file that is
fsynced and renamed over the old one. Appending a line would be cheaper, but a
crash or a kill during the write could leave a torn last line that the next
resume must guess about; a rename is atomic, so a reader sees either the old
complete file or the new one. The files stay small (a few MB even with traces).

Resume: rerunning the same sweep into the same directory skips the cells already
in ``cells.jsonl``; a ``sweep.json`` that describes another sweep is refused.
Every cell uses the same episode seeds (episode k: env seed ``seed + k``, which
also seeds a sampling policy's noise: `icadapt.evaluate`), so the cells of a
sweep, and two policies swept with the same seed, meet the same initial states,
and a resumed sweep's cells are those an uninterrupted run would have given.
"""

from __future__ import annotations

import csv
import io
import json
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from icadapt import __version__
from icadapt.config import MAX_EPISODES, EvalConfig
from icadapt.dynamics import Additive, Dynamics, parse_dynamics, parse_grid
from icadapt.device import resolve_device
from icadapt.envs import Task, make_task
from icadapt.errors import ExistsError, InputError, StateError
from icadapt.fileio import DirectoryLock, read_json, remove_temporaries, write_text_atomic
from icadapt.evaluate import record_videos, rollout
from icadapt.records import EpisodeJob, EpisodeResult, episode_jobs
from icadapt.policies import PolicySpec
from icadapt.lanes import rollout_lanes
from icadapt.metrics import REDResult, SuccessRate, format_red, red_from_counts
from icadapt.plots import Curve, plot_schedule_bars, plot_success_curves
from icadapt.progress import progress_bar
from icadapt.provenance import environment, kernel_differences, record

SWEEP_FILE = "sweep.json"
CELLS_FILE = "cells.jsonl"
CSV_FILE = "cells.csv"
CURVE_FILE = "success_curve.png"
BARS_FILE = "schedules.png"
RED_FILE = "red.json"
VIDEO_DIR = "videos"
_CSV_HEADER = (
    "cell", "value", "successes", "episodes", "rate", "ci_low", "ci_high", "mean_steps", "errors", "wall_time",
)


@dataclass(frozen=True)
class Cell:
    """One sweep cell: its dynamics, labelled by spec; ``value`` is the grid number (None for a schedule)."""

    label: str
    value: float | None
    dynamics: Dynamics


def grid_cells(spec: str) -> tuple[Cell, ...]:
    """The cells of a grid sweep such as ``additive:x:-1.0..1.0:21`` (see `icadapt.dynamics.parse_grid`)."""
    return tuple(Cell(d.spec, v, d) for v, d in parse_grid(spec))


def schedule_cells(specs: Sequence[str]) -> tuple[Cell, ...]:
    """One cell per dynamics spec, e.g. ``gaussian:x:0.3``, ``step:x:0,0.4@50``."""
    cells = tuple(Cell(d.spec, None, d) for d in (parse_dynamics(s) for s in specs))
    labels = [c.label for c in cells]
    if len(set(labels)) != len(labels):
        raise InputError(f"schedules repeat a dynamics spec: {labels}")
    return cells


def sweep_cells(grid: str | None, schedules: Sequence[str]) -> tuple[Cell, ...]:
    """The cells of a sweep: of its grid when it has one, else one per schedule."""
    return grid_cells(grid) if grid is not None else schedule_cells(schedules)


@dataclass(frozen=True)
class SweepSpec:
    """What a sweep evaluates. Exactly one of ``grid`` (a sweep spec) and ``schedules`` (dynamics specs)."""

    task: Task
    policy: PolicySpec = PolicySpec()
    grid: str | None = None
    schedules: tuple[str, ...] = ()
    episodes: int = 20
    seed: int = 0
    traces: bool = False
    cells: tuple[Cell, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if (self.grid is None) == (not self.schedules):
            raise InputError("a sweep needs exactly one of grid (e.g. 'additive:x:-1.0..1.0:21') and schedules")
        if not 0 < self.episodes <= MAX_EPISODES:
            raise InputError(f"sweep episodes must be in 1..{MAX_EPISODES} per cell, got {self.episodes}")
        object.__setattr__(self, "schedules", tuple(self.schedules))
        object.__setattr__(self, "cells", sweep_cells(self.grid, self.schedules))

    @property
    def kind(self) -> str:
        return "grid" if self.grid is not None else "schedules"

    def describe(self) -> dict[str, Any]:
        """What identifies the sweep: resuming into a directory needs an equal description."""
        return {
            "task": {"name": self.task.name, "settings": self.task.settings()},
            "policy": self.policy.to_dict(),
            "grid": self.grid,
            "schedules": list(self.schedules),
            "cells": [c.label for c in self.cells],
            "episodes": self.episodes,
            "seed": self.seed,
            "traces": self.traces,
        }

    @classmethod
    def from_description(cls, data: dict[str, Any]) -> SweepSpec:
        task = make_task(data["task"]["name"], **data["task"]["settings"])
        return cls(
            task=task,
            policy=PolicySpec.from_dict(data["policy"]),
            grid=data["grid"],
            schedules=tuple(data["schedules"]),
            episodes=int(data["episodes"]),
            seed=int(data["seed"]),
            traces=bool(data["traces"]),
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


class Executor(Protocol):
    """Runs the episodes of some cells and reports each finished episode (with ``cell`` = the cell's index)."""

    def run(
        self, spec: SweepSpec, cells: Sequence[tuple[int, Cell]], on_result: Callable[[EpisodeResult], None]
    ) -> None: ...


def sweep_jobs(spec: SweepSpec, cells: Sequence[tuple[int, Cell]]) -> list[EpisodeJob]:
    """The episodes of ``cells`` (index in the sweep, cell), in order: episode k of each gets env seed ``seed + k``."""
    return [job for i, cell in cells for job in episode_jobs(cell.dynamics, spec.episodes, spec.seed, cell=i)]


@dataclass(frozen=True)
class LocalExecutor:
    """The process-based engine: ``slots`` envs over ``workers`` spawned processes, per lane.

    With one lane the policy runs here; with ``lanes`` > 1 each lane is a process with its own copy of
    the policy (`icadapt.lanes`), so that inference, most of a learned policy's time, uses as many cores.
    All pending cells' episodes form one queue (per lane), so slots do not idle at cell boundaries. The
    policy runs on ``device`` (a torch device or its name, `icadapt.device.resolve_device`), the envs on
    the CPU; the device is not part of the sweep's description, so a sweep resumes on another one.
    """

    workers: int = 2
    slots: int = 4
    device: str = "cpu"
    lanes: int = 1

    def __post_init__(self) -> None:
        if self.workers < 0 or self.slots <= 0 or self.lanes <= 0:
            raise InputError(f"local executor needs workers >= 0, slots > 0 and lanes > 0, got {self.workers}, "
                             f"{self.slots}, {self.lanes}")
        resolve_device(str(self.device), "the local executor's device")

    def run(
        self, spec: SweepSpec, cells: Sequence[tuple[int, Cell]], on_result: Callable[[EpisodeResult], None]
    ) -> None:
        device = resolve_device(str(self.device), "the local executor's device")
        jobs = sweep_jobs(spec, cells)
        if self.lanes > 1:
            rollout_lanes(spec.task, spec.policy, jobs, lanes=self.lanes, slots=self.slots, workers=self.workers,
                          traces=spec.traces, device=str(device), on_result=on_result)
            return
        rollout(spec.task, spec.policy.build(spec.task, device), jobs, slots=self.slots, workers=self.workers,
                traces=spec.traces, on_result=on_result)


def _ray_batch(task: Task, policy: PolicySpec, jobs: list[EpisodeJob], slots: int, traces: bool) -> list[EpisodeResult]:
    """One Ray task: a batch of episodes, stepped in the Ray worker's own process."""
    return rollout(task, policy.build(task), jobs, slots=slots, workers=0, traces=traces)


@dataclass(frozen=True)
class RayExecutor:
    """Spreads batches of ``batch`` episodes over a Ray cluster, one CPU each.

    ``address`` is passed to ``ray.init`` (``"auto"`` joins a running cluster;
    None starts a local one) unless Ray is already initialised. Each batch runs
    with ``slots`` envs in its Ray worker. The cluster's workers must be able to
    import icadapt.
    """

    address: str | None = None
    batch: int = 10
    slots: int = 1
    num_cpus: float = 1.0

    def __post_init__(self) -> None:
        if self.batch <= 0 or self.slots <= 0 or self.num_cpus <= 0:
            raise InputError(f"ray executor needs batch, slots and num_cpus > 0, got {self.batch}, {self.slots}, {self.num_cpus}")

    def run(
        self, spec: SweepSpec, cells: Sequence[tuple[int, Cell]], on_result: Callable[[EpisodeResult], None]
    ) -> None:
        try:
            import ray
        except ImportError:
            raise StateError("the ray executor needs Ray: pip install 'icadapt[ray]'") from None
        owns = not ray.is_initialized()
        if owns:
            ray.init(address=self.address)
        remote = ray.remote(num_cpus=self.num_cpus)(_ray_batch)
        jobs = sweep_jobs(spec, cells)
        pending = [
            remote.remote(spec.task, spec.policy, jobs[i : i + self.batch], self.slots, spec.traces)
            for i in range(0, len(jobs), self.batch)
        ]
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for result in ray.get(done[0]):
                    on_result(result)
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
            if owns:
                ray.shutdown()


# --- files ---------------------------------------------------------------------------------


def _check_sweep_file(out: Path, spec: SweepSpec) -> bool:
    """Write ``sweep.json``, or check that the one there describes ``spec``; returns whether it was written."""
    path = out / SWEEP_FILE
    want = spec.describe()
    if not path.exists():
        if (out / CELLS_FILE).exists():
            raise ExistsError(f"{out / CELLS_FILE} exists without {path}; refusing to mix it with a new sweep")
        write_text_atomic(path, json.dumps({**want, **record(), "icadapt": __version__,
                                            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}, indent=2) + "\n")
        return True
    have = read_json(path, f"the description of the sweep in {out}")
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


# --- the sweep -----------------------------------------------------------------------------


def training_delta(policy: PolicySpec) -> float | None:
    """The half-width delta of a run's training dynamics ``additive:<dims>:U(-delta,delta)``, if it has one,
    in the env's units, where sweeps perturb: a run with ``action_scale`` s met eps in its own units, s x the
    env's, so its range in the env's is U(-delta / s, delta / s), unless its commands reach the env undivided
    (``command_units`` ``model``), which makes its units the env's."""
    if policy.is_expert or policy.is_object:
        return None
    from icadapt.pretrained import source_config

    config = source_config(policy.source)
    spec = config["train"].get("train_dynamics")
    if not isinstance(spec, str):
        return None
    dynamics = parse_dynamics(spec)
    if isinstance(dynamics, Additive) and dynamics.low == -dynamics.high:
        units = policy.command_units or config["policy"].get("command_units", "env")
        return dynamics.high / (float(config["policy"].get("action_scale", 1.0)) if units == "env" else 1.0)
    return None


def _select(cells: Sequence[Cell], wanted: Sequence[str]) -> list[Cell]:
    """Cells named by spec, or by grid value (``"0.5"``)."""
    chosen = []
    for name in wanted:
        match = [c for c in cells if c.label == name or (c.value is not None and _same_number(name, c.value))]
        if not match:
            raise InputError(f"video cell {name!r} is not in this sweep; cells are {[c.label for c in cells]}")
        chosen.extend(match)
    return chosen


def _same_number(text: str, value: float) -> bool:
    try:
        return abs(float(text) - value) <= 1e-9
    except ValueError:
        return False


def _run_cells(spec: SweepSpec, out: Path, executor: Executor, progress: bool,
               on_cell: Callable[[CellResult], None] | None) -> tuple[tuple[CellResult, ...], int]:
    """Run the cells not yet in ``out/cells.jsonl``, writing each as it finishes; returns every cell in
    spec order and how many were already done."""
    done = load_cells(out, spec)
    skipped = len(done)
    todo = [(i, c) for i, c in enumerate(spec.cells) if c.label not in done]
    partial: dict[int, list[EpisodeResult]] = {i: [] for i, _ in todo}
    bar = progress_bar(
        total=len(spec.cells) * spec.episodes, initial=skipped * spec.episodes, unit="ep",
        disable=not progress, desc=spec.policy.label, dynamic_ncols=True,
    )
    counts = [sum(r.success.successes for r in done.values()), skipped * spec.episodes]

    def on_result(result: EpisodeResult) -> None:
        counts[0] += result.success
        counts[1] += 1
        bar.update(1)
        bar.set_postfix_str(f"success {counts[0]}/{counts[1]}")
        records = partial[result.cell]
        records.append(result)
        if len(records) == spec.episodes:
            cell = spec.cells[result.cell]
            finished = CellResult(cell.label, cell.value, tuple(sorted(records, key=lambda r: r.index)))
            done[cell.label] = finished
            _write_cells(out, spec, done)
            if on_cell is not None:
                on_cell(finished)

    try:
        if todo:
            executor.run(spec, todo, on_result)
    finally:
        bar.close()
    missing = [c.label for c in spec.cells if c.label not in done]
    if missing:
        raise StateError(f"the executor finished without the cells {missing}")

    return tuple(done[c.label] for c in spec.cells), skipped


def run_sweep(
    spec: SweepSpec,
    out_dir: str | Path,
    *,
    executor: Executor | None = None,
    delta: float | None = None,
    progress: bool = True,
    print_results: bool = True,
    on_cell: Callable[[CellResult], None] | None = None,
    video_cells: Sequence[str] = (),
    video_episodes: int = 2,
    device: str = "cpu",
) -> SweepResult:
    """Run (or resume) ``spec`` into ``out_dir`` and return its cells, plot and RED.

    ``delta`` is the policy's training range half-width for RED and the plot's
    dashed out-of-distribution parts; when None it is read from the policy's run
    config (see `training_delta`). ``on_cell`` is called after each finished cell
    has been written. ``video_cells`` (specs or grid values) get
    ``video_episodes`` mp4 rollouts each in ``out_dir/videos``, with the policy on ``device`` (the
    executor places the sweep's own).

    The sweep holds ``out_dir``'s lock (`icadapt.fileio.DirectoryLock`) while it runs, so a second sweep
    into the same directory is refused; one that fails before finishing a cell leaves no ``sweep.json``
    behind to refuse the next, corrected command.
    """
    start = time.perf_counter()
    out = Path(out_dir)
    with DirectoryLock(out, "sweep"):
        remove_temporaries(out)
        created = _check_sweep_file(out, spec)
        try:
            executor = executor if executor is not None else LocalExecutor()
            delta = delta if delta is not None else training_delta(spec.policy)
            videos = _select(spec.cells, video_cells)
            cells, skipped = _run_cells(spec, out, executor, progress, on_cell)
        except BaseException:
            if created and not (out / CELLS_FILE).exists():
                (out / SWEEP_FILE).unlink(missing_ok=True)
            raise
        title = f"{spec.task.name}: {spec.policy.label}"
        red = None
        if spec.kind == "grid":
            curve = Curve(
                label=spec.policy.label,
                eps=tuple(c.value for c in cells),
                successes=tuple(c.success.successes for c in cells),
                episodes=tuple(c.success.episodes for c in cells),
                delta=delta,
            )
            plot = plot_success_curves([curve], out / CURVE_FILE, title=title)
            if delta is not None:
                red = _write_red(out, curve, delta)
        else:
            plot = plot_schedule_bars(
                [c.cell for c in cells], {spec.policy.label: [(c.success.successes, c.success.episodes) for c in cells]},
                out / BARS_FILE, title=title,
            )
        for cell in videos:
            record_videos(spec.task, spec.policy, cell.dynamics, video_episodes, out / VIDEO_DIR, base_seed=spec.seed,
                          device=device)
        if print_results:
            print_table(cells, title)
            if red is not None:
                print(f"RED (delta {delta:g}; mean [bootstrap 95% over episodes], grid bracket): {format_red(red)}")
        return SweepResult(spec, out, cells, plot, red, time.perf_counter() - start, skipped)


def _write_red(out: Path, curve: Curve, delta: float) -> REDResult | None:
    try:
        red = red_from_counts(curve.eps, curve.successes, curve.episodes, delta)
    except ValueError as err:
        write_text_atomic(out / RED_FILE, json.dumps({"delta": delta, "error": str(err)}, indent=2) + "\n")
        return None
    write_text_atomic(out / RED_FILE, json.dumps(red.to_dict(), indent=2) + "\n")
    return red


def run_eval(cfg: EvalConfig) -> SweepResult:
    task = make_task(cfg.task, obs_mode=cfg.obs_mode)
    policy = PolicySpec(cfg.policy, adapter=cfg.adapter, data=cfg.adapter_data, n_act=cfg.n_act,
                        n_act_warmup=cfg.n_act_warmup, num_inference_steps=cfg.num_inference_steps,
                        forgetting=cfg.forgetting, command_units=cfg.command_units)
    spec = SweepSpec(task=task, policy=policy, grid=cfg.sweep, schedules=cfg.schedules, episodes=cfg.episodes,
                     seed=cfg.seed, traces=cfg.traces)
    device = str(resolve_device(cfg.device))
    executor: Executor = (
        RayExecutor(address=cfg.address) if cfg.executor == "ray"
        else LocalExecutor(workers=cfg.workers, slots=cfg.slots, device=device, lanes=cfg.lanes)
    )
    return run_sweep(spec, cfg.out, executor=executor, delta=cfg.delta, progress=cfg.progress, video_cells=cfg.videos,
                     device=device)
