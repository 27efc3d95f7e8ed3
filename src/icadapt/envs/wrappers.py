"""Gymnasium wrappers that put latent action dynamics between a policy and a simulator."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from icadapt.dynamics import Dynamics
from icadapt.errors import InputError


class DynamicsWrapper(gym.Wrapper):
    """Execute ``dynamics.apply(commanded, theta, t)`` instead of the commanded action.

    On each reset a theta is drawn from the family with an rng seeded by the
    reset seed (so episode k of a sweep always meets the same theta), unless
    ``options={"theta": ...}`` gives one. The executed action goes to the
    wrapped env unchanged; the env clips it to its box as it always does.
    ``info`` reports ``commanded``, ``executed``, ``theta`` and ``t`` (the index of
    the step just taken, 0 for the first action).

    Commanded actions may leave the env's action box (compensating a bias of
    0.5 can need a command of 1.5), so the wrapper's action space is unbounded.
    """

    def __init__(self, env: gym.Env, dynamics: Dynamics) -> None:
        super().__init__(env)
        self.dynamics = dynamics
        inner = env.action_space
        if not isinstance(inner, gym.spaces.Box):
            raise TypeError(f"DynamicsWrapper needs a Box action space, got {type(inner).__name__}")
        self.action_space = gym.spaces.Box(-np.inf, np.inf, shape=inner.shape, dtype=inner.dtype)
        self.theta: np.ndarray = np.zeros(dynamics.param_dim)
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = dict(options or {})
        theta = options.pop("theta", None)
        if theta is None:
            theta = self.dynamics.sample(np.random.default_rng(seed))
        theta = np.asarray(theta, dtype=np.float64)
        if theta.shape != (self.dynamics.param_dim,):
            raise InputError(
                f"theta for {self.dynamics.spec!r} must have shape ({self.dynamics.param_dim},), got {theta.shape}"
            )
        self.theta = theta
        self._t = 0
        obs, info = self.env.reset(seed=seed, options=options or None)
        info["theta"] = self.theta.copy()
        return obs, info

    def step(self, action):
        commanded = np.asarray(action, dtype=np.float64)
        executed = self.dynamics.apply(commanded, self.theta, self._t)
        obs, reward, terminated, truncated, info = self.env.step(executed.astype(self.env.action_space.dtype))
        info.update(commanded=commanded, executed=executed, theta=self.theta.copy(), t=self._t)
        self._t += 1
        return obs, reward, terminated, truncated, info
