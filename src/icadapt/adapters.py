"""Baselines that adapt a *nominal* policy to the action dynamics from outside it.

Both wrap a policy trained under nominal dynamics (e.g. a reactive run with
``--train-dynamics none``) and turn its action ``a`` into the command that
executes as ``a`` under an affine model of the dynamics, ``executed = k * c + b``
per action dimension, i.e. ``c = (a - b) / k``:

* `OracleAdapter` is told the true dynamics of each episode (the evaluation
  engine calls ``set_dynamics`` at every reset) and inverts them exactly. It is
  the upper bound of any method that infers the dynamics and compensates.
* `ExplicitEstimator` is classical adaptive control: a learned
  inverse-dynamics model (`InverseDynamics`, fitted on the demonstrations)
  says which action was executed from the state changes it produced; an online
  least-squares fit of those executed actions against the policy's own
  commands estimates k and b per motion dimension, with a prior at the nominal
  dynamics and optional forgetting for dynamics that change within an episode.
  Its evidence is causal (what the world did with each command), so, unlike a
  history-conditioned network, it cannot read its own past errors as the
  dynamics.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from icadapt.data.episodes import Episode
from icadapt.dynamics import Dynamics
from icadapt.envs.base import EpisodeSeeded, Policy
from icadapt.errors import InputError, MissingKeyError, StateError
from icadapt.policy.policy import ACTION_BOUND, DIRECT_PRIOR, MIN_GAIN


@dataclass(frozen=True)
class InverseDynamics:
    """A linear model of the executed action from the next ``steps`` state changes.

    ``a[t] ~ W . [o[t+1] - o[t], ..., o[t+steps] - o[t+steps-1], 1]``. Two steps because a
    position-controlled arm follows its target with a lag: on Meta-World the motion a command
    causes shows mostly one step later (``docs/self-delusion.md``).
    """

    weights: np.ndarray  # (steps * D + 1, A)
    steps: int
    r2: tuple[float, ...]  # squared correlation of read-out and executed action, per dimension, on the fitting data

    @classmethod
    def fit(cls, episodes: Sequence[Episode], steps: int = 2, ridge: float = 1e-3,
            key: str = "state") -> InverseDynamics:
        """Ridge regression of the executed ``actions`` on the state changes that followed them."""
        if steps < 1:
            raise InputError(f"inverse dynamics needs steps >= 1, got {steps}")
        rows, targets = [], []
        for i, ep in enumerate(episodes):
            if key not in ep.obs:
                raise MissingKeyError(f"episode {i} has no observation {key!r} (it has {sorted(ep.obs)})")
            delta = np.diff(np.asarray(ep.obs[key], dtype=np.float64), axis=0)
            n = len(delta) - steps + 1  # actions whose next `steps` changes were all observed
            if n <= 0:
                continue
            rows.append(np.concatenate([delta[s:s + n] for s in range(steps)] + [np.ones((n, 1))], axis=1))
            targets.append(np.asarray(ep.actions[:n], dtype=np.float64))
        if not rows:
            raise InputError(f"no episode is longer than {steps + 1} steps: nothing to fit inverse dynamics on")
        x, y = np.concatenate(rows), np.concatenate(targets)
        # Standardized ridge, so the penalty means the same for every state dimension.
        scale = x.std(0)
        scale[-1] = 1.0
        scale[scale == 0] = 1.0
        xs = x / scale
        weights = np.linalg.solve(xs.T @ xs + ridge * len(xs) * np.eye(xs.shape[1]), xs.T @ y) / scale[:, None]
        # A regression of a on the state changes predicts E[a | changes], which shrinks toward the mean
        # (slope of prediction on truth ~0.7-0.8 on Meta-World); a least-squares fit of those predictions
        # against the commands would inherit that shrinkage as a gain below 1. Recalibrating so that
        # E[â | a] = a (regressing the prediction on the truth, then inverting) removes it.
        pred = x @ weights
        centred = y - y.mean(0)
        slope = (centred * (pred - pred.mean(0))).sum(0) / np.maximum((centred ** 2).sum(0), 1e-12)
        slope = np.where(slope > 1e-6, slope, 1.0)
        weights = weights / slope
        weights[-1] -= (pred.mean(0) - slope * y.mean(0)) / slope
        r2 = tuple(float(np.corrcoef(p_, y_)[0, 1] ** 2) if y_.std() > 0 else float("nan")
                   for p_, y_ in zip(pred.T, y.T))
        return cls(weights, steps, r2)

    def executed(self, states: np.ndarray) -> np.ndarray:
        """``(N, A)``: the action executed before the last ``steps`` changes of ``states`` ``(N, steps+1, D)``."""
        delta = np.diff(states, axis=1).reshape(len(states), -1)
        return np.concatenate([delta, np.ones((len(delta), 1))], axis=1) @ self.weights


class _NominalWrapper:
    """What an adapter passes straight on to the nominal policy it wraps."""

    nominal: Policy

    def seed_episode(self, slot: int, seed: int) -> None:
        if isinstance(self.nominal, EpisodeSeeded):
            self.nominal.seed_episode(slot, seed)


class OracleAdapter(_NominalWrapper):
    """The nominal policy plus the exact inverse of each episode's true dynamics."""

    def __init__(self, nominal: Policy) -> None:
        self.nominal = nominal
        self._dynamics: dict[int, tuple[Dynamics, np.ndarray]] = {}
        self._t = np.zeros(0, dtype=np.int64)  # steps since each slot's reset

    def reset(self, indices: Sequence[int] | None = None) -> None:
        self.nominal.reset(indices)
        if indices is None:
            self._t = np.zeros(0, dtype=np.int64)
        else:
            self._t[[i for i in indices if i < len(self._t)]] = 0

    def set_dynamics(self, slot: int, dynamics: Dynamics, theta: np.ndarray) -> None:
        """Tell the oracle the dynamics of the episode that starts on ``slot``."""
        self._dynamics[slot] = (dynamics, np.asarray(theta, dtype=np.float64))

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        nominal = np.asarray(self.nominal.select_action(obs), dtype=np.float64)
        if len(self._t) != len(nominal):
            self._t = np.zeros(len(nominal), dtype=np.int64)
        commands = nominal.copy()
        for slot in range(len(nominal)):
            if slot not in self._dynamics:
                raise StateError(f"the oracle was not told the dynamics of env slot {slot} (set_dynamics)")
            dynamics, theta = self._dynamics[slot]
            commands[slot] = dynamics.command_for(nominal[slot], theta, int(self._t[slot]))
        self._t += 1
        return commands.astype(np.float32)


class ExplicitEstimator(_NominalWrapper):
    """The nominal policy plus an online least-squares estimate of the dynamics (see the module docstring).

    For each motion dimension d it minimizes, over k and b,
    ``sum_i w_i (â_i - k c_i - b)^2 + prior * ((k - 1)^2 + b^2)`` where c_i is its own command,
    â_i the executed action the inverse-dynamics model reads from the state changes after it,
    and ``w_i = forgetting ** age``. Steps where â_i lies at the action bound are left out:
    there the simulator clipped the execution, which no affine map explains. This biases k low;
    selecting instead on the execution the estimate predicts, ``|k c_i + b| < bound``, would feed
    the estimate's errors back into which steps it sees, which is worse in closed loop
    (docs/design-notes.md#explicit-selection). Its default prior and bound, and the smallest gain it
    divides by, are the policy's own (``estimator_fit="direct"`` is this fit on the policy's read-out).
    """

    def __init__(self, nominal: Policy, model: InverseDynamics, motion_dims: Sequence[int],
                 prior: float = DIRECT_PRIOR, forgetting: float = 1.0, action_bound: float = ACTION_BOUND,
                 key: str = "state") -> None:
        if not 0.0 < forgetting <= 1.0:
            raise InputError(f"forgetting must be in (0, 1], got {forgetting}")
        if prior <= 0:
            raise InputError(f"prior must be > 0 (it keeps the fit defined before any evidence), got {prior}")
        self.nominal = nominal
        self.model = model
        self.motion_dims = list(motion_dims)
        self.prior = prior
        self.forgetting = forgetting
        self.action_bound = action_bound
        self.key = key
        self._n = 0  # env slots; per-slot state is sized on the first batch

    def _allocate(self, n: int, action_dim: int) -> None:
        m = self.model.steps
        self._n = n
        self.k, self.b = np.ones((n, action_dim)), np.zeros((n, action_dim))
        self._states = np.zeros((n, m + 1, (self.model.weights.shape[0] - 1) // m))  # o[t-m .. t]
        self._commands = np.zeros((n, m, action_dim))  # c[t-m .. t-1]
        self._seen = np.zeros(n, dtype=np.int64)  # observations so far this episode
        # Weighted sufficient statistics of the fit, per slot and motion dimension: sums of 1, c, c^2, â, â c.
        self._stats = np.zeros((n, 5, len(self.motion_dims)))

    def reset(self, indices: Sequence[int] | None = None) -> None:
        self.nominal.reset(indices)
        if indices is None or not self._n:
            self._n = 0
            return
        idx = np.asarray(list(indices), dtype=np.int64)
        self.k[idx], self.b[idx] = 1.0, 0.0
        self._states[idx], self._commands[idx], self._seen[idx], self._stats[idx] = 0.0, 0.0, 0, 0.0

    def current_estimate(self) -> np.ndarray:
        """``(N, 2A)``: each slot's current model of the dynamics as ``[k - 1, b]`` (env units)."""
        if not self._n:
            raise StateError("current_estimate needs a context: call select_action first")
        return np.concatenate([self.k - 1.0, self.b], axis=1)

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        state = np.asarray(obs[self.key], dtype=np.float64)
        nominal = np.asarray(self.nominal.select_action(obs), dtype=np.float64)
        n, a = nominal.shape
        if self._n != n:
            self._allocate(n, a)
        m = self.model.steps
        self._states = np.concatenate([self._states[:, 1:], state[:, None]], axis=1)
        self._seen += 1
        ready = self._seen > m  # the command m steps back has all its m state changes observed
        if ready.any():
            executed = self.model.executed(self._states[ready])[:, self.motion_dims]
            command = self._commands[ready, 0][:, self.motion_dims]
            usable = (np.abs(executed) < self.action_bound).astype(np.float64)
            stats = self._stats[ready] * self.forgetting
            stats += usable[:, None] * np.stack([np.ones_like(command), command, command ** 2,
                                                 executed, executed * command], axis=1)
            self._stats[ready] = stats
            self._solve(np.flatnonzero(ready))
        commands = (nominal - self.b) / np.maximum(self.k, MIN_GAIN)
        self._commands = np.concatenate([self._commands[:, 1:], commands[:, None]], axis=1)
        return commands.astype(np.float32)

    def _solve(self, slots: np.ndarray) -> None:
        """Closed-form 2x2 normal equations with the prior at k = 1, b = 0."""
        s1, sc, scc, sa, sac = np.moveaxis(self._stats[slots], 1, 0)
        p = self.prior
        a11, a12, a22 = scc + p, sc, s1 + p
        r1, r2 = sac + p, sa
        det = a11 * a22 - a12 ** 2
        self.k[np.ix_(slots, self.motion_dims)] = (r1 * a22 - a12 * r2) / det
        self.b[np.ix_(slots, self.motion_dims)] = (a11 * r2 - a12 * r1) / det
