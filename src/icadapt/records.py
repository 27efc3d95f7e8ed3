"""What a rollout is asked to run and what it reports: an episode job, its result and its per-step trace.

Plain picklable records: the rollout engine (`icadapt.rollout`), its env workers (`icadapt.envpool`),
the sweep's files (`icadapt.results`) and Ray tasks all pass them around.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from icadapt.dynamics import Dynamics
from icadapt.errors import InputError


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to run: env seed, dynamics, and the cell it belongs to (for grouping)."""

    index: int
    seed: int
    dynamics: Dynamics
    cell: int = 0


def episode_jobs(dynamics: Dynamics, episodes: int, base_seed: int = 0, cell: int = 0) -> list[EpisodeJob]:
    """The ``episodes`` jobs of one cell: episode k gets env seed ``base_seed + k``."""
    if episodes <= 0:
        raise InputError(f"episodes must be positive, got {episodes}")
    return [EpisodeJob(index=k, seed=base_seed + k, dynamics=dynamics, cell=cell) for k in range(episodes)]


@dataclass(frozen=True)
class Trace:
    """Per-step actions of one episode: step index t, commanded and executed (T, A)."""

    t: np.ndarray
    commanded: np.ndarray
    executed: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        return {"t": self.t.tolist(), "commanded": self.commanded.tolist(), "executed": self.executed.tolist()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Trace:
        return cls(
            t=np.asarray(data["t"], dtype=np.int64),
            commanded=np.asarray(data["commanded"], dtype=np.float64),
            executed=np.asarray(data["executed"], dtype=np.float64),
        )


@dataclass(frozen=True)
class EpisodeResult:
    """The record of one finished episode. ``error`` is None unless the episode faulted.

    ``steps`` counts the steps taken without a fault; ``started`` is the Unix time of
    the episode's reset and ``wall_time`` its duration in seconds.

    ``frames`` (T+1, H, W, 3) is kept only when rendering was asked for and is
    never serialised.
    """

    index: int
    seed: int
    success: bool
    steps: int
    dynamics: str
    theta: tuple[float, ...]
    wall_time: float
    started: float = 0.0
    error: str | None = None
    cell: int = 0
    trace: Trace | None = None
    frames: np.ndarray | None = field(default=None, compare=False, repr=False)

    def outcome(self) -> tuple[Any, ...]:
        """Everything but timing: what must agree between two runs of the same episode."""
        return (self.index, self.seed, self.success, self.steps, self.dynamics, self.theta, self.error)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "index": self.index,
            "seed": self.seed,
            "success": self.success,
            "steps": self.steps,
            "dynamics": self.dynamics,
            "theta": list(self.theta),
            "wall_time": self.wall_time,
            "started": self.started,
            "error": self.error,
        }
        if self.trace is not None:
            out["trace"] = self.trace.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], cell: int = 0) -> EpisodeResult:
        trace = data.get("trace")
        return cls(
            index=int(data["index"]),
            seed=int(data["seed"]),
            success=bool(data["success"]),
            steps=int(data["steps"]),
            dynamics=str(data["dynamics"]),
            theta=tuple(float(x) for x in data["theta"]),
            wall_time=float(data["wall_time"]),
            started=float(data["started"]),
            error=data["error"],
            cell=cell,
            trace=None if trace is None else Trace.from_dict(trace),
        )
