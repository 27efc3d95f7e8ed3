"""Roll out a task's scripted expert under nominal dynamics into an episode file.

Episode k is ``env.reset(seed=seed + k)``, so a collection is deterministic for
a seed. Failed episodes are dropped; no-op steps are removed as OpenVLA does
for LIBERO (see `icadapt.data.filtering`). On Meta-World pick-place that rule
also removes the expert's 3-4 motionless steps while the gripper closes, and
3 of 20 filtered episodes then fail when replayed open loop; ``drop_noops=False``
keeps every step. With ``noise > 0`` the expert's
actions are executed with Gaussian noise (DART-style) and the clean expert
actions are stored as ``labels`` beside the executed ``actions``.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from icadapt.config import CollectConfig
from icadapt.data.episodes import Episode, EpisodeWriter, episode_from_steps
from icadapt.data.filtering import remove_noops
from icadapt.dynamics import NoDynamics
from icadapt.envpool import Reply
from icadapt.envs import ScriptedExpert, Task, make_task, parse_task_options
from icadapt.errors import StateError
from icadapt.progress import progress_bar
from icadapt.provenance import record
from icadapt.records import EpisodeJob, EpisodeResult
from icadapt.rollout import rollout


@dataclass(frozen=True)
class CollectReport:
    path: Path
    attempted: int
    kept: int
    noops_removed: int
    mean_length: float
    seconds: float

    @property
    def dropped(self) -> int:
        return self.attempted - self.kept

    def __str__(self) -> str:
        return (
            f"kept {self.kept}/{self.attempted} successful episodes ({self.dropped} dropped), "
            f"removed {self.noops_removed} no-op steps, mean length {self.mean_length:.1f}, "
            f"{self.seconds:.1f} s -> {self.path}"
        )


@dataclass
class _Steps:
    """One expert episode so far: each step's observation (before its action), executed and clean action,
    reward, and a replayable simulator's state before the action."""

    seed: int
    init_state_index: int | None
    obs: dict[str, np.ndarray]
    info: dict[str, Any]
    frames: dict[str, list[np.ndarray]] = field(default_factory=dict)
    actions: list[np.ndarray] = field(default_factory=list)
    labels: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)


class _ExpertEpisodes:
    """The expert as the rollout's policy (keeping the clean labels of the actions it sends) and as its
    `Recorder`, building each episode from its steps."""

    def __init__(self, expert: ScriptedExpert) -> None:
        self.expert = expert
        self._labels = np.zeros((0, 0), np.float32)
        self._running: dict[int, _Steps] = {}

    def reset(self, indices: Sequence[int] | None = None) -> None:
        self.expert.reset(indices)

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        executed, self._labels = self.expert.act(obs)
        return executed

    def on_reset(self, slot: int, job: EpisodeJob, reply: Reply) -> None:
        self._running.pop(job.index, None)
        if reply.obs is not None:
            info = reply.info or {}
            self._running[job.index] = _Steps(job.seed, info.get("init_state_index"), reply.obs, info,
                                              {k: [] for k in reply.obs if k != "privileged"})

    def on_step(self, slot: int, job: EpisodeJob, action: np.ndarray, reply: Reply) -> None:
        steps = self._running[job.index]
        for key, frames in steps.frames.items():
            frames.append(steps.obs[key])
        if "sim_state" in steps.info:  # simulators that can replay (LIBERO) report the state before each action
            steps.states.append(steps.info["sim_state"])
        steps.actions.append(action)
        steps.labels.append(self._labels[slot])
        steps.rewards.append(reply.reward)
        if reply.obs is not None:
            steps.obs, steps.info = reply.obs, reply.info or {}

    def episode(self, result: EpisodeResult) -> Episode | None:
        """The finished episode of ``result``, as recorded (before filtering); None for one that faulted
        before its first step."""
        steps = self._running.pop(result.index, None)
        if steps is None or not steps.actions:
            return None
        attrs: dict[str, Any] = {"seed": steps.seed}
        if steps.init_state_index is not None:
            attrs["init_state_index"] = int(steps.init_state_index)
        return episode_from_steps(steps.actions, steps.frames, steps.rewards,
                                  labels=steps.labels if self.expert.noise > 0 else None,
                                  states=steps.states or None, attrs={**attrs, "success": result.success})


Finished = tuple[Episode | None, EpisodeResult]  # an expert episode (None: it faulted before a step) and its outcome


def expert_episodes(task: Task, expert: ScriptedExpert, seeds: Sequence[int],
                    on_episode: Callable[[Episode | None, EpisodeResult], None] | None = None) -> list[Finished]:
    """The expert's episodes from env seeds ``seeds``, run in turn on one env in this process (its noise
    is one stream across them), each as an `Episode` (before filtering; None where it faulted before its
    first step) with its `EpisodeResult` (success, or the fault's error); ``on_episode`` sees each as it
    finishes."""
    recorder = _ExpertEpisodes(expert)
    episodes: list[Finished] = []

    def finished(result: EpisodeResult) -> None:
        episode = recorder.episode(result)
        episodes.append((episode, result))
        if on_episode is not None:
            on_episode(episode, result)

    jobs = [EpisodeJob(index=k, seed=seed, dynamics=NoDynamics()) for k, seed in enumerate(seeds)]
    rollout(task, recorder, jobs, slots=1, workers=0, on_result=finished, recorder=recorder,
            info_keys=("sim_state", "init_state_index"))
    return episodes


def drop_noops(task: Task, episode: Episode) -> tuple[Episode, int]:
    """The episode without its no-op steps, and how many were removed."""
    keep = remove_noops(episode.actions, task.motion_dims, task.gripper_dims)
    removed = len(episode) - len(keep)
    if removed == 0:
        return episode, 0
    dones = episode.dones[keep].copy()
    dones[-1] = True
    return (
        Episode(
            actions=episode.actions[keep],
            obs={k: v[keep] for k, v in episode.obs.items()},
            rewards=episode.rewards[keep],
            dones=dones,
            labels=None if episode.labels is None else episode.labels[keep],
            attrs=episode.attrs,
            states=None if episode.states is None else episode.states[keep],
        ),
        removed,
    )


def collect(cfg: CollectConfig) -> CollectReport:
    task = make_task(cfg.task, obs_mode=cfg.obs_mode, **parse_task_options(cfg.task, cfg.task_options))
    settings = {**task.settings(), "expert_noise": cfg.noise, "seed": cfg.seed, "drop_noops": cfg.drop_noops}
    start = time.perf_counter()
    kept = removed = 0
    lengths: list[int] = []
    errors: list[str] = []
    Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
    provenance = record()  # noisy rollouts are machine-bound
    with EpisodeWriter(cfg.out, task=task.name, settings=settings, attrs=provenance,
                       overwrite=cfg.overwrite) as writer:
        bar = progress_bar(total=cfg.episodes, desc=f"collect {task.name}", unit="ep", disable=not cfg.progress)

        def keep(episode: Episode | None, result: EpisodeResult) -> None:
            nonlocal kept, removed
            bar.update()
            if result.error is not None:
                errors.append(f"seed {result.seed}: {result.error}")
            if episode is None or not result.success:
                return
            n = 0
            if cfg.drop_noops:
                episode, n = drop_noops(task, episode)
            writer.add(episode)
            kept += 1
            removed += n
            lengths.append(len(episode))
            bar.set_postfix(kept=kept)

        with bar:
            expert_episodes(task, task.make_expert(noise=cfg.noise, seed=cfg.seed),
                            range(cfg.seed, cfg.seed + cfg.episodes), keep)
        if errors:
            warnings.warn(f"{task.name}: {len(errors)} of {cfg.episodes} expert episodes faulted and were dropped "
                          f"(first, {errors[0]})", stacklevel=2)
        if kept == 0:
            raise StateError(f"the expert of {task.name} succeeded in none of {cfg.episodes} episodes"
                             + (f" with --noise {cfg.noise}; try less noise or more --episodes" if cfg.noise else ""))
    return CollectReport(
        path=Path(cfg.out),
        attempted=cfg.episodes,
        kept=kept,
        noops_removed=removed,
        mean_length=float(np.mean(lengths)),
        seconds=time.perf_counter() - start,
    )


__all__ = ["CollectConfig", "CollectReport", "collect", "expert_episodes", "drop_noops"]
