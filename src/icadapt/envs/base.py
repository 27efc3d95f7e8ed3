"""What every simulator task offers the rest of icadapt.

A `Task` is a small, picklable description (name + settings). Environments and
experts are built from it lazily, so that a spawned worker process can build
its own simulator: MuJoCo GL contexts do not survive a fork.
"""

from __future__ import annotations

import importlib.util
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, Sequence, runtime_checkable

import gymnasium as gym
import numpy as np

from icadapt.errors import InputError

if TYPE_CHECKING:
    from icadapt.dynamics import Dynamics

OBS_MODES = ("state", "pixels")


def before_gl_context() -> None:
    """Load triton, where it is installed, before the process's first MuJoCo GL context.

    Headless MuJoCo renders through Mesa (EGL or OSMesa), whose llvmpipe puts its LLVM in the global
    symbol table. triton, which torch installs and diffusers imports, exports its own LLVM, and loaded
    after Mesa's it binds to that copy and crashes the interpreter (SIGSEGV): a process that renders
    frames and then trains on them died on ``import diffusers``. Loaded first, both work. Every
    renderer icadapt builds calls this first.
    """
    if importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


class Policy(Protocol):
    """The runtime API shared by learned policies and scripted experts."""

    def reset(self, indices: Sequence[int] | None = None) -> None:
        """Forget the context of all env slots, or of the given ones."""

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Map a batch of N observations (dict of (N, ...) arrays) to (N, A) commanded actions."""


@runtime_checkable
class DynamicsAware(Protocol):
    """A policy that is told the true dynamics of each episode (an oracle baseline, never a learner)."""

    def set_dynamics(self, slot: int, dynamics: Dynamics, theta: np.ndarray) -> None:
        """Called after ``reset([slot])`` when an episode under ``dynamics`` with parameters ``theta`` starts."""


@runtime_checkable
class EpisodeSeeded(Protocol):
    """A policy that samples, with noise seeded per episode: an episode's actions then depend on its own
    seed, not on which episodes share its batch, ran before it, or were already done when a sweep resumed."""

    def seed_episode(self, slot: int, seed: int) -> None:
        """Called after ``reset([slot])`` with the seed of the episode that starts on ``slot``."""


@dataclass(frozen=True)
class Task(ABC):
    """A named simulator task.

    Attributes:
        name: registry name, e.g. ``metaworld/pick-place-v3``.
        obs_mode: ``state`` or ``pixels``.
        max_episode_steps: the step limit after which an episode is truncated.
    """

    name: str
    obs_mode: str = "state"
    max_episode_steps: int = 200

    def __post_init__(self) -> None:
        if self.obs_mode not in OBS_MODES:
            raise InputError(f"task {self.name!r}: obs_mode must be one of {OBS_MODES}, got {self.obs_mode!r}")
        if self.max_episode_steps <= 0:
            raise InputError(f"task {self.name!r}: max_episode_steps must be positive, got {self.max_episode_steps}")

    @property
    @abstractmethod
    def action_dim(self) -> int:
        """Length of an action vector."""

    @property
    @abstractmethod
    def motion_dims(self) -> tuple[int, ...]:
        """Action dimensions that move the robot (a no-op has their norm near zero)."""

    @property
    @abstractmethod
    def proprio_dims(self) -> tuple[int, ...]:
        """Entries of the ``state`` observation that describe the robot itself (not the objects)."""

    @property
    @abstractmethod
    def gripper_dims(self) -> tuple[int, ...]:
        """Action dimensions that command the gripper."""

    @abstractmethod
    def make_env(self) -> gym.Env:
        """Build the environment. ``reset(seed=k)`` must always give the same episode for the same k."""

    @abstractmethod
    def make_expert(self, noise: float = 0.0, seed: int = 0) -> Policy:
        """Build the task's scripted expert; ``noise`` is the std of Gaussian noise added to its actions."""

    def settings(self) -> dict[str, Any]:
        """The JSON-able settings that rebuild this task with `icadapt.envs.make_task`."""
        return {"obs_mode": self.obs_mode, "max_episode_steps": self.max_episode_steps}


class ScriptedExpert(ABC):
    """A privileged scripted policy, optionally with Gaussian action noise.

    `act` returns both the (possibly noisy) action to execute and the clean
    expert label, which DART-style collection stores side by side.
    """

    def __init__(self, noise: float = 0.0, seed: int = 0) -> None:
        if noise < 0:
            raise InputError(f"expert noise must be >= 0, got {noise}")
        self.noise = noise
        self._rng = np.random.default_rng(seed)

    @abstractmethod
    def clean_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(N, A) noiseless expert actions for a batch of observations."""

    def reset(self, indices: Sequence[int] | None = None) -> None:
        """Stateless experts have nothing to forget."""

    def for_actor(self) -> ScriptedExpert:
        """This expert as the labeller of states another actor reaches (DAgger); a stateless one already is."""
        return self

    def act(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(executed, label)``: the action to send and the clean expert action."""
        label = self.clean_action(obs).astype(np.float32)
        if self.noise == 0.0:
            return label.copy(), label
        noisy = label + self._rng.normal(0.0, self.noise, size=label.shape).astype(np.float32)
        return np.clip(noisy, -1.0, 1.0), label

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.act(obs)[0]
