"""Sweeps: a policy evaluated over a grid of fixed dynamics, or a list of schedules, N episodes each.

Output directory::

    sweep.json      what was swept (task, policy, cells, episodes, seed) + git commit
    cells.jsonl     one line per finished cell: counts, Wilson CI, timing, episode records
    cells.csv       the same without the episode records, for a spreadsheet
    success_curve.png/.csv  (grid sweeps)   or   schedules.png/.csv  (schedule sweeps)
    red.json        relative extrapolation distance, when the training delta is known, with its
                    grid brackets and bootstrap interval (`icadapt.red.red_from_counts`)
    videos/         mp4 rollouts of chosen cells

The files of the cells, the sweep and RED are `icadapt.results`'s; the executors that run the
episodes, here or on a Ray cluster, are `icadapt.executors`'s.

Resume: rerunning the same sweep into the same directory skips the cells already
in ``cells.jsonl``; a ``sweep.json`` that describes another sweep is refused.
Every cell uses the same episode seeds (episode k: env seed ``seed + k``, which
also seeds a sampling policy's noise: `icadapt.rollout`), so the cells of a
sweep, and two policies swept with the same seed, meet the same initial states,
and a resumed sweep's cells are those an uninterrupted run would have given.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

from icadapt.config import MAX_EPISODES, EvalConfig
from icadapt.device import resolve_device
from icadapt.dynamics import Dynamics, parse_dynamics, parse_grid
from icadapt.envs import Task, make_task, task_as_recorded
from icadapt.errors import InputError, StateError
from icadapt.evaluate import record_videos
from icadapt.executors import Executor, LocalExecutor, RayExecutor
from icadapt.fileio import DirectoryLock, remove_temporaries
from icadapt.plots import Curve, plot_schedule_bars, plot_success_curves
from icadapt.policies import PolicySpec, adapter_options, parse_adapter_options
from icadapt.progress import progress_bar
from icadapt.records import EpisodeResult
from icadapt.red import format_red
from icadapt.results import (
    CELLS_FILE,
    SWEEP_FILE,
    CellResult,
    SweepResult,
    _check_sweep_file,
    _write_cells,
    load_cells,
    print_table,
    write_red,
)

CURVE_FILE = "success_curve.png"
BARS_FILE = "schedules.png"
VIDEO_DIR = "videos"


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



# --- the sweep -----------------------------------------------------------------------------


def training_delta(policy: PolicySpec) -> float | None:
    """The half-width of the policy's training range in the env's units (`icadapt.runconfig.RunConfig.training_delta`),
    under the spec's ``command_units``; None for the expert, a policy object, or a run not trained on
    ``additive:<dims>:U(-delta,delta)``."""
    if policy.is_expert or policy.is_object:
        return None
    from icadapt.pretrained import source_config

    return source_config(policy.source).training_delta(policy.command_units)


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
            if delta is not None:
                red = write_red(out, curve)
                curve = replace(curve, red=red)
            plot = plot_success_curves([curve], out / CURVE_FILE, title=title)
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


def _adapter_options(cfg: EvalConfig) -> Any:
    """The adapter's options from ``--adapter-options`` and the explicit adapter's own flags."""
    values = parse_adapter_options(cfg.adapter, cfg.adapter_options)
    for key, flag, value, default in (("data", "--adapter-data", cfg.adapter_data, ""),
                                      ("forgetting", "--forgetting", cfg.forgetting, 1.0)):
        if value != default:
            if key in values:
                raise InputError(f"{flag} and --adapter-options {key}=... say the same thing; give one")
            values[key] = value
    return adapter_options(cfg.adapter, values, "--adapter-options")


def run_eval(cfg: EvalConfig) -> SweepResult:
    policy = PolicySpec(cfg.policy, adapter=cfg.adapter, options=_adapter_options(cfg), n_act=cfg.n_act,
                        n_act_warmup=cfg.n_act_warmup, num_inference_steps=cfg.num_inference_steps,
                        command_units=cfg.command_units, estimator_memory=cfg.estimator_memory,
                        estimator_fit=cfg.estimator_fit)
    # A run sees the task as its data was recorded (a pixel policy, its camera) unless --task-options says otherwise.
    task = task_as_recorded(cfg.task, cfg.obs_mode, policy.task_settings(), cfg.task_options)
    spec = SweepSpec(task=task, policy=policy, grid=cfg.sweep, schedules=cfg.schedules, episodes=cfg.episodes,
                     seed=cfg.seed, traces=cfg.traces)
    device = str(resolve_device(cfg.device))
    executor: Executor = (
        RayExecutor(address=cfg.address) if cfg.executor == "ray"
        else LocalExecutor(workers=cfg.workers, slots=cfg.slots, device=device, lanes=cfg.lanes)
    )
    return run_sweep(spec, cfg.out, executor=executor, delta=cfg.delta, progress=cfg.progress, video_cells=cfg.videos,
                     device=device)
