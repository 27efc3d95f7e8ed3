"""The exponential moving average of a model's weights that training keeps and evaluation samples with."""

from __future__ import annotations

import torch
from torch import nn


class EMA:
    """Exponential moving average of a model's state; decay ``min(max, 1 - n^-power)`` at update n.

    The warm-up (``n^-power``, Diffusion Policy's power 0.75) lets early updates move the average
    fast; buffers are copied, not averaged. Each shadow tensor lives on the device of the model's
    tensor it averages, ``state`` (a checkpoint's, read on the CPU) included, so an update never copies
    weights between devices: build it from the model where it trains (after ``accelerator.prepare``).
    """

    def __init__(self, model: nn.Module, power: float, max_decay: float,
                 state: dict[str, torch.Tensor] | None = None, updates: int = 0) -> None:
        self.power, self.max_decay, self.updates = power, max_decay, updates
        own = model.state_dict()
        source = state if state is not None else own
        self.state = {k: self._shadow(v.detach().to(own[k].device)) for k, v in source.items()}

    @staticmethod
    def _shadow(value: torch.Tensor) -> torch.Tensor:
        return value.clone().float() if value.is_floating_point() else value.clone()

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        decay = min(self.max_decay, 1.0 - self.updates ** -self.power)
        params = dict(model.named_parameters())
        for name, value in model.state_dict().items():
            shadow = self.state[name]
            if name in params and shadow.is_floating_point():
                shadow.lerp_(value.detach().to(shadow.device, shadow.dtype), 1.0 - decay)
            else:
                shadow.copy_(value)
