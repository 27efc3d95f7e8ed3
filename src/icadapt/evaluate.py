"""Evaluation on top of the rollout engine (`icadapt.rollout`): one cell's episodes (`evaluate`), and the
videos of a cell's first episodes (`record_videos`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import torch

from icadapt.dynamics import Dynamics
from icadapt.envs import Policy, Task
from icadapt.errors import StateError
from icadapt.fileio import atomic_path
from icadapt.policies import PolicySpec
from icadapt.records import EpisodeResult, episode_jobs
from icadapt.rollout import rollout


def evaluate(
    task: Task,
    policy: Policy | PolicySpec,
    dynamics: Dynamics,
    episodes: int,
    *,
    base_seed: int = 0,
    slots: int = 4,
    workers: int = 2,
    traces: bool = False,
    on_result: Callable[[EpisodeResult], None] | None = None,
    device: str | torch.device = "cpu",
) -> list[EpisodeResult]:
    """Episodes ``0..episodes-1`` of one cell (env seed ``base_seed + k``) under ``dynamics``; a `PolicySpec`
    is built with its policy on ``device``."""
    if isinstance(policy, PolicySpec):
        policy = policy.build(task, device)
    return rollout(
        task,
        policy,
        episode_jobs(dynamics, episodes, base_seed),
        slots=slots,
        workers=workers,
        traces=traces,
        on_result=on_result,
    )


def record_videos(
    task: Task,
    policy_spec: PolicySpec,
    dynamics: Dynamics,
    episodes: int,
    out_dir: str | Path,
    *,
    base_seed: int = 0,
    fps: int = 20,
    workers: int = 1,
    device: str | torch.device = "cpu",
) -> list[Path]:
    """Write one mp4 per episode (``<dynamics>_ep<k>.mp4``) of the cell's first ``episodes`` episodes.

    Frames are the task's ``pixels`` observations in pixels mode, else
    ``env.render()``. With ``workers >= 1`` rendering happens in a spawned
    process, which picks its GL backend from ``MUJOCO_GL`` at start. A run's policy runs on ``device``.
    """
    import imageio.v2 as imageio

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    policy = policy_spec.build(task, device)
    results = rollout(
        task, policy, episode_jobs(dynamics, episodes, base_seed), slots=1, workers=workers, render=True
    )
    stem = _slug(dynamics.spec)
    paths = []
    for res in results:
        if res.frames is None:
            raise StateError(f"no frames for episode {res.index} of {dynamics.spec!r}: {res.error}")
        path = out / f"{stem}_ep{res.index}.mp4"
        # macro_block_size=1: keep the env's frame size (64x64 is not what ffmpeg would pick).
        with atomic_path(path, durable=False, keep_suffix=True) as tmp, imageio.get_writer(
                tmp, fps=fps, codec="libx264", macro_block_size=1, quality=8) as writer:
            for frame in res.frames:
                writer.append_data(frame)
        paths.append(path)
    return paths


def _slug(text: str) -> str:
    """A file-name-safe version of a dynamics spec."""
    return "".join(c if c.isalnum() or c in "-_.=" else "_" for c in text)
