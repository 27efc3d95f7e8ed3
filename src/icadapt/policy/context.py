"""The policy's run-time memory of each env slot: its recent observations and commands, its queue of
actions still to execute, and the least-squares estimator's episode memory."""

from __future__ import annotations

import torch

from icadapt.errors import InputError
from icadapt.policy.denoiser import FIT_MEMORY


class ContextBuffer:
    """Per-env-slot rolling context: the last observations and the policy's own commanded actions, and
    where the estimator remembers the whole episode, its fit's sums over the transitions older than that."""

    def __init__(self, n: int, obs: dict[str, torch.Tensor], obs_steps: int, action_tokens: int,
                 action_dim: int, n_act: int, fit_memory: bool = False) -> None:
        dev = next(iter(obs.values())).device
        self.obs = {k: torch.zeros((n, obs_steps, *v.shape[1:]), dtype=v.dtype, device=dev) for k, v in obs.items()}
        self.obs_mask = torch.zeros(n, obs_steps, dtype=torch.bool, device=dev)
        self.actions = torch.zeros(n, action_tokens, action_dim, device=dev)
        self.action_mask = torch.zeros(n, action_tokens, dtype=torch.bool, device=dev)
        self.queue = torch.zeros(n, n_act, action_dim, device=dev)
        self.queue_left = torch.zeros(n, dtype=torch.long, device=dev)
        self.queue_pos = torch.zeros(n, dtype=torch.long, device=dev)
        self.fit_memory = torch.zeros(n, 5, action_dim, device=dev) if fit_memory else None
        # The context of the last step, as that step's chunk was sampled from it (`view`); None after a reset.
        self.acted: dict[str, torch.Tensor] | None = None
        self.n = n

    def clear(self, idx: torch.Tensor) -> None:
        for v in self.obs.values():
            v[idx] = 0
        self.obs_mask[idx] = False
        self.actions[idx] = 0
        self.action_mask[idx] = False
        self.queue_left[idx] = 0
        if self.fit_memory is not None:
            self.fit_memory[idx] = 0
        self.acted = None

    def push_obs(self, obs: dict[str, torch.Tensor]) -> None:
        if set(obs) != set(self.obs):
            raise InputError(f"observation keys changed from {sorted(self.obs)} to {sorted(obs)}; call reset() first")
        for k, v in obs.items():
            self.obs[k] = torch.cat([self.obs[k][:, 1:], v[:, None].to(self.obs[k].dtype)], dim=1)
        self.obs_mask = torch.cat([self.obs_mask[:, 1:], torch.ones_like(self.obs_mask[:, :1])], dim=1)

    def push_action(self, action: torch.Tensor) -> None:
        if self.actions.shape[1]:
            self.actions = torch.cat([self.actions[:, 1:], action[:, None]], dim=1)
            self.action_mask = torch.cat([self.action_mask[:, 1:], torch.ones_like(self.action_mask[:, :1])], dim=1)

    def view(self) -> dict[str, torch.Tensor]:
        """The context of every slot as it stands, sharing the buffer's tensors: the pushes replace them
        rather than write into them, so a view keeps the step it was taken at (`clear` writes in place,
        and forgets `acted`)."""
        ctx = {**self.obs, "obs_mask": self.obs_mask, "past_actions": self.actions,
               "past_action_mask": self.action_mask}
        if self.fit_memory is not None:
            ctx[FIT_MEMORY] = self.fit_memory
        return ctx

    def oldest(self, transitions: int) -> dict[str, torch.Tensor]:
        """`acted` cut to its first ``transitions`` past commands and the observations around them: all that
        the oldest transition's features read (the state changes of the ``transitions - 1`` steps after it)."""
        past = {"past_actions", "past_action_mask"}
        return {k: v[:, :transitions] if k in past else v[:, : transitions + 1]
                for k, v in self.acted.items() if k != FIT_MEMORY}

    def context(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """The context of the slots ``idx``, copied."""
        return {k: v[idx] for k, v in self.view().items()}
