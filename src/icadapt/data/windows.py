"""Training windows under randomized action dynamics (the paper's §4.2).

A window is one demonstration seen at step t: the context (observations
o[t-K..t] and commanded actions c[t-K..t-1]) and the target chunk
c[t..t+H-1]. The commanded actions re-express the demonstration under one
theta drawn for the whole window from the training dynamics::

    c[i] = dynamics.command_for(s * a[i], theta, i)      (i = step index in the episode)

so that executing c[i] under ``f_theta`` reproduces the demonstration. History
slots use the executed actions ``a = actions``; target steps use the clean
expert ``labels`` when the episode has them (demonstrations executed with
injected noise) and ``actions`` otherwise. Observations stay the
demonstration's own: they are what the world did when the expert's action was
executed.

Action scale ``s`` (the paper's §5.4): the demonstration's actions are
multiplied by ``s`` *before* the dynamics re-expresses them, so the policy
works in model units = ``s`` x env units and the training dynamics act in
model units (for the additive family the target is ``s * a + eps``). At run
time ``DiffusionPolicy.select_action`` returns the model-space command divided
by ``s``, i.e. in env units; an additive bias the policy learnt to compensate
for is therefore ``eps / s`` in env units. Observations are never scaled.

Edges: history slots before the episode's first step are zero and masked
(``obs_mask`` / ``past_action_mask`` False), never copies of a real step,
which would pass a real action off as history. Target steps past the last step
repeat the last one and are masked out of the loss (``action_mask`` False).

Batches are built vectorised: the episodes are held concatenated with their
offsets, a batch is index arithmetic plus one ``command_for`` call.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from icadapt.data.episodes import Episode, EpisodeFile
from icadapt.dynamics import Dynamics, fits_actions
from icadapt.errors import InputError, MissingKeyError


class WindowDataset:
    """Context/target windows over a set of episodes, with a theta drawn per window.

    Batches are dicts of tensors: ``<obs key>`` (B, obs_steps, ...), ``obs_mask`` (B, obs_steps),
    ``past_actions`` (B, action_tokens, A), ``past_action_mask`` (B, action_tokens), ``actions``
    (B, H, A), ``nominal`` (B, H, A) (the target chunk before the dynamics re-expressed it), ``action_mask`` (B, H), ``theta`` (B, P), ``coefficients`` (B, 2A) (see
    `coefficients`), ``episode`` (B,) and ``step`` (B,).
    ``obs_steps`` is 1 with ``drop_past_obs`` else K+1; ``action_tokens`` is 0 with
    ``drop_past_actions`` else K. Masks are True on real data.
    """

    def __init__(self, episodes: EpisodeFile | Sequence[Episode], dynamics: Dynamics, history: int, horizon: int,
                 obs_keys: Sequence[str] = ("state",), drop_past_actions: bool = False,
                 drop_past_obs: bool = False, action_scale: float = 1.0) -> None:
        source = str(episodes.path) if isinstance(episodes, EpisodeFile) else "episodes"
        eps = list(episodes.episodes if isinstance(episodes, EpisodeFile) else episodes)
        if not eps:
            raise InputError(f"{source}: no episodes to build windows from")
        if history < 0 or horizon < 1:
            raise InputError(f"need history >= 0 and horizon >= 1, got history={history}, horizon={horizon}")
        if not action_scale > 0:
            raise InputError(f"action_scale must be > 0, got {action_scale}")
        self.dynamics = dynamics
        self.history = history
        self.horizon = horizon
        self.obs_keys = tuple(obs_keys)
        self.obs_steps = 1 if drop_past_obs else history + 1
        self.action_tokens = 0 if drop_past_actions else history
        self.action_scale = float(action_scale)
        self.action_dim = int(eps[0].actions.shape[1])
        if not fits_actions(dynamics.dims, self.action_dim):
            raise InputError(f"dynamics {dynamics.spec!r} acts on dims {dynamics.dims}; actions have {self.action_dim} "
                             "dims (the gripper is the last)")
        for i, ep in enumerate(eps):
            if ep.actions.ndim != 2 or ep.actions.shape[1] != self.action_dim:
                raise InputError(
                    f"{source}: episode {i} actions have shape {ep.actions.shape}, expected (T, {self.action_dim})"
                )
            if ep.labels is not None and ep.labels.shape != ep.actions.shape:
                raise InputError(
                    f"{source}: episode {i} labels have shape {ep.labels.shape}, actions {ep.actions.shape}"
                )
            for k in self.obs_keys:
                if k not in ep.obs:
                    raise MissingKeyError(f"{source}: episode {i} has no observation {k!r} (it has {sorted(ep.obs)})")
                if ep.obs[k].shape[1:] != eps[0].obs[k].shape[1:] or len(ep.obs[k]) != len(ep):
                    raise InputError(f"{source}: episode {i} obs {k!r} has shape {ep.obs[k].shape}, expected "
                                     f"({len(ep)}, *{eps[0].obs[k].shape[1:]})")
        self.lengths = np.array([len(ep) for ep in eps], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]])
        s = self.action_scale
        self._executed = np.concatenate([ep.actions for ep in eps]).astype(np.float64) * s
        targets = [ep.labels if ep.labels is not None else ep.actions for ep in eps]
        self._target = np.concatenate(targets).astype(np.float64) * s
        self._obs = {k: np.concatenate([ep.obs[k] for ep in eps]) for k in self.obs_keys}
        self._episode_of = np.repeat(np.arange(len(eps)), self.lengths)
        self._step_of = np.concatenate([np.arange(n) for n in self.lengths])

    def coefficients(self, theta: np.ndarray, t: np.ndarray) -> np.ndarray:
        """``(B, 2A)`` float32: the dynamics at step ``t`` as a per-dimension affine map ``[k..., b...]``.

        ``executed = k * commanded + b`` on every action dimension (k = 1, b = 0 where the family
        does not act), in model units. This is what the ``estimator`` history encoding learns to read.
        """
        n = len(t)
        k = np.ones((n, self.action_dim))
        b = np.zeros((n, self.action_dim))
        dims = list(self.dynamics.dims)
        if dims:
            kd, bd = self.dynamics.coefficients(theta, np.asarray(t), lead_ndim=1)
            k[:, dims], b[:, dims] = kd, bd
        return np.concatenate([k, b], axis=1).astype(np.float32)

    def __len__(self) -> int:
        """Number of distinct windows: one per step of every episode."""
        return len(self._episode_of)

    @property
    def window_steps(self) -> np.ndarray:
        """``(len(self),)``: the step t within its episode of every window (flat index order)."""
        return self._step_of

    @property
    def obs_shapes(self) -> dict[str, tuple[int, ...]]:
        return {k: tuple(v.shape[1:]) for k, v in self._obs.items()}

    def sample_batch(self, generator: np.random.Generator, batch_size: int,
                     obs_keys: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
        """``batch_size`` windows drawn uniformly over all steps, each with its own theta."""
        index = generator.integers(0, len(self), size=batch_size)
        theta = self.dynamics.sample(generator, size=batch_size)
        return self.windows(index, theta, obs_keys)

    def windows(self, index: np.ndarray, theta: np.ndarray,
                obs_keys: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
        """The windows at flat step ``index`` (B,) with dynamics parameters ``theta`` (B, P).

        ``obs_keys`` picks which observations to gather (all by default; e.g. none of the frames
        when only action statistics are wanted).
        """
        index = np.asarray(index, dtype=np.int64)
        theta = np.asarray(theta, dtype=np.float64).reshape(len(index), self.dynamics.param_dim)
        ep = self._episode_of[index]
        t = self._step_of[index]
        first = self.offsets[ep][:, None]
        last = (self.offsets[ep] + self.lengths[ep] - 1)[:, None]

        obs_t = t[:, None] + np.arange(1 - self.obs_steps, 1)
        obs_valid = obs_t >= 0
        obs_rows = first + np.maximum(obs_t, 0)
        batch: dict[str, torch.Tensor] = {}
        for k in self.obs_keys if obs_keys is None else obs_keys:
            o = self._obs[k][obs_rows]
            o[~obs_valid] = 0
            batch[k] = torch.from_numpy(o)

        # Past actions and target chunk in one command_for call: steps t-Ka .. t+H-1.
        ka = self.action_tokens
        steps = t[:, None] + np.arange(-ka, self.horizon)
        rows = np.clip(first + steps, first, last)
        expert = np.concatenate([self._executed[rows[:, :ka]], self._target[rows[:, ka:]]], axis=1)
        # Edge rows get the index of the step they copy, so time-varying dynamics stay consistent.
        commanded = self.dynamics.command_for(expert, theta, rows - first)
        past_valid = steps[:, :ka] >= 0
        past = commanded[:, :ka]
        past[~past_valid] = 0
        target_valid = steps[:, ka:] < self.lengths[ep][:, None]

        batch.update(
            obs_mask=torch.from_numpy(obs_valid),
            past_actions=torch.from_numpy(past.astype(np.float32)),
            past_action_mask=torch.from_numpy(past_valid),
            actions=torch.from_numpy(commanded[:, ka:].astype(np.float32)),
            nominal=torch.from_numpy(expert[:, ka:].astype(np.float32)),
            action_mask=torch.from_numpy(target_valid),
            theta=torch.from_numpy(theta.astype(np.float32)),
            coefficients=torch.from_numpy(self.coefficients(theta, t)),
            episode=torch.from_numpy(ep),
            step=torch.from_numpy(t),
        )
        return batch
