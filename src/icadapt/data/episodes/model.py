"""The episode data model: `Episode`, `EpisodeFile` and `EpisodeFileError` (`icadapt.data.episodes`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from icadapt.errors import InputError


class EpisodeFileError(InputError):
    """A problem found in an episode file; the message names the file, the demo and the key."""


@dataclass
class Episode:
    """One demonstration: T steps of observation, executed action, reward and done flag."""

    actions: np.ndarray
    obs: dict[str, np.ndarray]
    rewards: np.ndarray
    dones: np.ndarray
    labels: np.ndarray | None = None
    attrs: dict[str, Any] = field(default_factory=dict)
    states: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.actions.shape[0])


def episode_from_steps(actions: Sequence[np.ndarray], frames: Mapping[str, Sequence[np.ndarray]],
                       rewards: Sequence[float], *, labels: Sequence[np.ndarray] | None = None,
                       states: Sequence[np.ndarray] | None = None, attrs: dict[str, Any] | None = None) -> Episode:
    """An `Episode` from per-step lists as a rollout collects them; the last step is the only done one."""
    dones = np.zeros(len(actions), dtype=bool)
    dones[-1] = True
    return Episode(
        actions=np.asarray(actions, dtype=np.float32),
        obs={k: np.stack(v) for k, v in frames.items()},
        rewards=np.asarray(rewards, dtype=np.float32),
        dones=dones,
        labels=None if labels is None else np.asarray(labels, dtype=np.float32),
        attrs=dict(attrs or {}),
        states=None if states is None else np.asarray(states, dtype=np.float64),
    )


@dataclass
class EpisodeFile:
    """The contents of one episode file."""

    path: Path
    task: str
    settings: dict[str, Any]
    attrs: dict[str, Any]
    episodes: list[Episode]
