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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from icadapt.config import CollectConfig
from icadapt.data.episodes import Episode, EpisodeWriter, episode_from_steps
from icadapt.data.filtering import remove_noops
from icadapt.envs import Task, make_task
from icadapt.errors import StateError
from icadapt.progress import progress_bar
from icadapt.provenance import record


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


def rollout_expert(task: Task, env, expert, seed: int) -> tuple[Episode, bool]:
    """One expert episode as an `Episode` (before filtering) and whether it succeeded."""
    obs, info = env.reset(seed=seed)
    expert.reset()
    frames: dict[str, list[np.ndarray]] = {k: [] for k in obs if k != "privileged"}
    actions, labels, rewards, states = [], [], [], []
    success = False
    attrs = {"seed": seed}
    if "init_state_index" in info:
        attrs["init_state_index"] = int(info["init_state_index"])
    for _ in range(task.max_episode_steps):
        executed, label = expert.act({k: v[None] for k, v in obs.items()})
        for k in frames:
            frames[k].append(obs[k])
        if "sim_state" in info:  # simulators that can replay (LIBERO) report the state before each action
            states.append(info["sim_state"])
        actions.append(executed[0])
        labels.append(label[0])
        obs, reward, terminated, truncated, info = env.step(executed[0])
        rewards.append(reward)
        success = bool(info.get("success", False))
        if terminated or truncated:
            break
    episode = episode_from_steps(
        actions, frames, rewards, labels=labels if expert.noise > 0 else None,
        states=states or None, attrs={**attrs, "success": success},
    )
    return episode, success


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
    task = make_task(cfg.task, obs_mode=cfg.obs_mode)
    settings = {**task.settings(), "expert_noise": cfg.noise, "seed": cfg.seed, "drop_noops": cfg.drop_noops}
    start = time.perf_counter()
    kept = removed = 0
    lengths: list[int] = []
    env = task.make_env()
    expert = task.make_expert(noise=cfg.noise, seed=cfg.seed)
    try:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        provenance = record()  # noisy rollouts are machine-bound
        with EpisodeWriter(cfg.out, task=task.name, settings=settings, attrs=provenance,
                           overwrite=cfg.overwrite) as writer:
            bar = progress_bar(range(cfg.episodes), desc=f"collect {task.name}", unit="ep", disable=not cfg.progress)
            for k in bar:
                episode, success = rollout_expert(task, env, expert, cfg.seed + k)
                if not success:
                    continue
                n = 0
                if cfg.drop_noops:
                    episode, n = drop_noops(task, episode)
                writer.add(episode)
                kept += 1
                removed += n
                lengths.append(len(episode))
                bar.set_postfix(kept=kept)
            if kept == 0:
                raise StateError(f"the expert of {task.name} succeeded in none of {cfg.episodes} episodes"
                                 + (f" with --noise {cfg.noise}; try less noise or more --episodes" if cfg.noise else ""))
    finally:
        env.close()
    return CollectReport(
        path=Path(cfg.out),
        attempted=cfg.episodes,
        kept=kept,
        noops_removed=removed,
        mean_length=float(np.mean(lengths)),
        seconds=time.perf_counter() - start,
    )


__all__ = ["CollectConfig", "CollectReport", "collect", "rollout_expert", "drop_noops"]
