"""Roll out a task's scripted expert, or a learned policy labelled by it (DAgger), into an episode file.

Episode k is ``env.reset(seed=seed + k)``, so a collection is deterministic for
a seed. Failed expert episodes are dropped; no-op steps are removed as OpenVLA does
for LIBERO (see `icadapt.data.filtering`). On Meta-World pick-place that rule
also removes the expert's 3-4 motionless steps while the gripper closes, and
3 of 20 filtered episodes then fail when replayed open loop; ``drop_noops=False``
keeps every step. With ``noise > 0`` the expert's
actions are executed with Gaussian noise (DART-style) and the clean expert
actions are stored as ``labels`` beside the executed ``actions``.

With a run as ``policy`` the run acts, under ``dynamics``, and the scripted expert labels
each state the run visits with the action it would have taken there (DAgger, Ross et al.
2011). Each step stores the action the simulator executed (the dynamics applied to the run's
command, clipped to the action box as the simulator clips it) and the expert's label, so that
training re-expresses the executed actions under its own dynamics as it does a demonstration's,
and learns the expert's action from the states the run itself reaches. Every such episode is
kept by default: the failures hold the states the demonstrations never show. ``keep_failed=False``
keeps only the run's successful episodes, whose labels lie along paths that reached the goal
(a filtered round; on pick-place under gains it kept a 6,000-step policy's imitation at k = 1 and
lost the round's gain at k = 0.5, docs/results/gains-below-one). ``include`` writes an earlier
file's episodes first, so that one file holds the aggregate.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from icadapt.config import CollectConfig
from icadapt.data.episodes import Episode, EpisodeWriter, episode_from_steps, read_episodes
from icadapt.data.filtering import remove_noops
from icadapt.dynamics import Dynamics, NoDynamics, parse_dynamics
from icadapt.envpool import Reply
from icadapt.envs import EpisodeSeeded, Policy, ScriptedExpert, Task, task_as_recorded
from icadapt.errors import InputError, StateError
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
    succeeded: int | None = None  # of the kept episodes, where a policy acted
    included: int = 0  # episodes copied first from --include

    @property
    def dropped(self) -> int:
        return self.attempted - self.kept

    def __str__(self) -> str:
        kept = (f"kept {self.kept}/{self.attempted} successful episodes" if self.succeeded is None else
                f"kept {self.kept}/{self.attempted} policy episodes ({self.succeeded} successful)")
        return (
            f"{kept} ({self.dropped} dropped), "
            f"removed {self.noops_removed} no-op steps, mean length {self.mean_length:.1f}, "
            f"{self.seconds:.1f} s -> {self.path}"
            + (f" after {self.included} included episodes" if self.included else "")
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


class _Episodes:
    """The rollout's policy (the expert, or ``actor`` labelled by the expert) and its `Recorder`, building
    each episode from its steps: the executed actions and the expert's clean labels."""

    def __init__(self, expert: ScriptedExpert, actor: Policy | None = None, nominal: bool = True) -> None:
        self.expert = expert if actor is None else expert.for_actor()
        self.actor = actor
        self.nominal = nominal  # no dynamics between the actions sent and the simulator
        self._labels = np.zeros((0, 0), np.float32)
        self._running: dict[int, _Steps] = {}

    def reset(self, indices: Sequence[int] | None = None) -> None:
        self.expert.reset(indices)
        if self.actor is not None:
            self.actor.reset(indices)

    def seed_episode(self, slot: int, seed: int) -> None:
        if isinstance(self.actor, EpisodeSeeded):
            self.actor.seed_episode(slot, seed)

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        executed, self._labels = self.expert.act(obs)
        return executed if self.actor is None else self.actor.select_action(obs)

    @property
    def labelled(self) -> bool:
        """Whether the stored actions can differ from the labels (noise, dynamics, or another actor)."""
        return self.actor is not None or self.expert.noise > 0 or not self.nominal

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
        # What the simulator received: under nominal dynamics the action sent, else the dynamics' output, which
        # the simulator clips to its box (every task's is [-1, 1], as `ScriptedExpert.act` clips to).
        executed = action if self.nominal or reply.executed is None else np.clip(reply.executed, -1.0, 1.0)
        steps.actions.append(executed)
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
                                  labels=steps.labels if self.labelled else None,
                                  states=steps.states or None, attrs={**attrs, "success": result.success})


Finished = tuple[Episode | None, EpisodeResult]  # an expert episode (None: it faulted before a step) and its outcome


def expert_episodes(task: Task, expert: ScriptedExpert, seeds: Sequence[int],
                    on_episode: Callable[[Episode | None, EpisodeResult], None] | None = None, *,
                    actor: Policy | None = None, dynamics: Dynamics | None = None) -> list[Finished]:
    """The expert's episodes from env seeds ``seeds``, run in turn on one env in this process (its noise
    is one stream across them), each as an `Episode` (before filtering; None where it faulted before its
    first step) with its `EpisodeResult` (success, or the fault's error); ``on_episode`` sees each as it
    finishes. With ``actor``, the actor acts and the expert labels (DAgger); ``dynamics`` (default none)
    acts between them and the simulator."""
    dynamics = dynamics or NoDynamics()
    recorder = _Episodes(expert, actor, nominal=isinstance(dynamics, NoDynamics))
    episodes: list[Finished] = []

    def finished(result: EpisodeResult) -> None:
        episode = recorder.episode(result)
        episodes.append((episode, result))
        if on_episode is not None:
            on_episode(episode, result)

    jobs = [EpisodeJob(index=k, seed=seed, dynamics=dynamics) for k, seed in enumerate(seeds)]
    rollout(task, recorder, jobs, slots=1, workers=0, on_result=finished, recorder=recorder,
            info_keys=("sim_state", "init_state_index"))
    return episodes


def _included(path: Path, task: Task) -> list[Episode]:
    """The episodes of ``path``, checked to be of ``task`` with its settings (camera, image size, mode)."""
    source = read_episodes(path)
    if source.task != task.name:
        raise InputError(f"--include {path}: its episodes are of task {source.task!r}, not {task.name!r}")
    differ = {k: (source.settings.get(k), v) for k, v in task.settings().items() if source.settings.get(k) != v}
    if differ:
        raise InputError(f"--include {path}: recorded with other task settings than this collection's "
                         f"(file, here): {differ}")
    return source.episodes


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
    from icadapt.policies import PolicySpec

    spec = None if cfg.policy == "expert" else PolicySpec(source=cfg.policy)
    # A run sees the camera and image size it was trained with, unless told otherwise.
    task = task_as_recorded(cfg.task, cfg.obs_mode, {} if spec is None else spec.task_settings(), cfg.task_options)
    dynamics = parse_dynamics(cfg.dynamics)
    settings = {**task.settings(), "expert_noise": cfg.noise, "seed": cfg.seed, "drop_noops": cfg.drop_noops}
    if spec is not None or not isinstance(dynamics, NoDynamics):
        settings |= {"policy": cfg.policy, "dynamics": dynamics.spec}
    included = [] if cfg.include is None else _included(Path(cfg.include), task)
    if included:
        settings["included"] = {"path": str(cfg.include), "episodes": len(included)}
    actor = None if spec is None else spec.build(task)
    start = time.perf_counter()
    kept = removed = succeeded = 0
    lengths: list[int] = []
    errors: list[str] = []
    Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
    provenance = record()  # noisy rollouts are machine-bound
    with EpisodeWriter(cfg.out, task=task.name, settings=settings, attrs=provenance,
                       overwrite=cfg.overwrite) as writer:
        for episode in included:
            writer.add(episode)
        bar = progress_bar(total=cfg.episodes, desc=f"collect {task.name}", unit="ep", disable=not cfg.progress)

        def keep(episode: Episode | None, result: EpisodeResult) -> None:
            nonlocal kept, removed, succeeded
            bar.update()
            if result.error is not None:
                errors.append(f"seed {result.seed}: {result.error}")
            if episode is None or not (result.success or (actor is not None and cfg.keep_failed)):
                return
            n = 0
            if cfg.drop_noops:
                episode, n = drop_noops(task, episode)
            writer.add(episode)
            kept += 1
            succeeded += int(result.success)
            removed += n
            lengths.append(len(episode))
            bar.set_postfix(kept=kept)

        with bar:
            expert_episodes(task, task.make_expert(noise=cfg.noise, seed=cfg.seed),
                            range(cfg.seed, cfg.seed + cfg.episodes), keep, actor=actor, dynamics=dynamics)
        who = "expert" if actor is None else "policy"
        if errors:
            warnings.warn(f"{task.name}: {len(errors)} of {cfg.episodes} {who} episodes faulted and were dropped "
                          f"(first, {errors[0]})", stacklevel=2)
        if kept == 0:
            raise StateError(f"the {who} of {task.name} "
                             + ("completed" if actor is not None and cfg.keep_failed else "succeeded in")
                             + f" none of {cfg.episodes} episodes"
                             + (f" with --noise {cfg.noise}; try less noise or more --episodes" if cfg.noise else ""))
    return CollectReport(
        path=Path(cfg.out),
        attempted=cfg.episodes,
        kept=kept,
        noops_removed=removed,
        mean_length=float(np.mean(lengths)),
        seconds=time.perf_counter() - start,
        succeeded=None if actor is None else succeeded,
        included=len(included),
    )


__all__ = ["CollectConfig", "CollectReport", "collect", "expert_episodes", "drop_noops"]
