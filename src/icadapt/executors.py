"""Executors: what runs the episodes of a sweep's cells, here (`LocalExecutor`) or on a Ray cluster (`RayExecutor`).

An executor gets the sweep's spec and the cells still to run, and reports each finished episode; the sweep
(`icadapt.sweep.run_sweep`) gathers them into cells and writes them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Protocol, Sequence

from icadapt.device import resolve_device
from icadapt.errors import InputError, StateError
from icadapt.lanes import rollout_lanes
from icadapt.records import EpisodeJob, EpisodeResult, episode_jobs
from icadapt.rollout import rollout

if TYPE_CHECKING:  # types only: icadapt.sweep imports this module
    from icadapt.envs import Task
    from icadapt.policies import PolicySpec
    from icadapt.sweep import Cell, SweepSpec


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
