"""Affine normalization of commanded actions and states, fitted on what is trained on.

The map sends the fitted range [min, max] of each dimension to [-1, 1] and is
affine everywhere else: a value outside the fitted range maps outside [-1, 1]
and comes back exactly. Nothing here clamps, because clamping would cap the
commands the policy can give under dynamics it has not seen
(docs/architecture.md, "Where icadapt departs from Diffusion Policy's
transformer"). Fit it on the commanded actions under the *training* dynamics,
not on the demonstration's own actions. (The samplers bound their intermediate
estimates at five half-ranges from the centre, ``policy.X0_CLIP``, far beyond
any command the dynamics could need.)
"""

from __future__ import annotations

import torch
from torch import nn

from icadapt.errors import InputError

# A dimension whose fitted range is narrower than this is centred but not stretched.
_MIN_RANGE = 1e-4
_KEYS = ("action", "state", "delta")


class Normalizer(nn.Module):
    """Per-dimension ``x -> (x - centre) / half_range`` for actions and (optionally) states."""

    def __init__(self, action_min: torch.Tensor, action_max: torch.Tensor,
                 state_min: torch.Tensor | None = None, state_max: torch.Tensor | None = None,
                 delta_min: torch.Tensor | None = None, delta_max: torch.Tensor | None = None) -> None:
        super().__init__()
        self.stats: dict[str, tuple[int, ...]] = {}
        self._register("action", action_min, action_max)
        for key, lo, hi in (("state", state_min, state_max), ("delta", delta_min, delta_max)):
            if (lo is None) != (hi is None):
                raise InputError(f"Normalizer needs both {key}_min and {key}_max, or neither")
            if lo is not None:
                self._register(key, lo, hi)

    def _register(self, key: str, lo: torch.Tensor, hi: torch.Tensor) -> None:
        lo = torch.as_tensor(lo, dtype=torch.float32).flatten()
        hi = torch.as_tensor(hi, dtype=torch.float32).flatten()
        finite = bool(torch.isfinite(lo).all() and torch.isfinite(hi).all())
        if lo.shape != hi.shape or not finite or not bool(torch.all(hi >= lo)):
            raise InputError(
                f"Normalizer {key}: need finite min <= max of one shape, got {lo.tolist()} / {hi.tolist()}"
            )
        centre = (hi + lo) / 2
        half = torch.where(hi - lo < _MIN_RANGE, torch.ones_like(lo), (hi - lo) / 2)
        # Not persistent: the checkpoint stores the fitted min/max in their own file.
        self.register_buffer(f"{key}_min", lo, persistent=False)
        self.register_buffer(f"{key}_max", hi, persistent=False)
        self.register_buffer(f"{key}_centre", centre, persistent=False)
        self.register_buffer(f"{key}_half", half, persistent=False)
        self.stats[key] = tuple(lo.shape)

    @classmethod
    def fit(cls, actions: torch.Tensor, states: torch.Tensor | None = None,
            deltas: torch.Tensor | None = None) -> Normalizer:
        """Fit on samples ``actions (N, A)``, ``states (N, D)`` and per-step state changes ``deltas (M, D)``.

        State changes get their own range: a step moves the hand about 1 cm where the state spans
        tens of cm, so in state units a transition would be a whisper next to the commanded action.
        """
        actions = torch.as_tensor(actions, dtype=torch.float32).reshape(-1, actions.shape[-1])
        if actions.shape[0] == 0:
            raise InputError("Normalizer.fit: no action samples")
        ranges = []
        for name, x in (("states", states), ("deltas", deltas)):
            if x is None:
                ranges += [None, None]
                continue
            x = torch.as_tensor(x, dtype=torch.float32).reshape(-1, x.shape[-1])
            if x.shape[0] == 0:
                raise InputError(f"Normalizer.fit: no {name} samples")
            ranges += [x.amin(0), x.amax(0)]
        return cls(actions.amin(0), actions.amax(0), *ranges)

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return (x - getattr(self, f"{key}_centre")) / getattr(self, f"{key}_half")

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return x * getattr(self, f"{key}_half") + getattr(self, f"{key}_centre")

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """The fitted ranges, for ``safetensors`` (``action_min``, ``action_max``, ...)."""
        out = {}
        for key in self.stats:
            out[f"{key}_min"] = getattr(self, f"{key}_min").detach().cpu().contiguous()
            out[f"{key}_max"] = getattr(self, f"{key}_max").detach().cpu().contiguous()
        return out

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor], *, source: str = "normalizer") -> Normalizer:
        allowed = {f"{k}_{m}" for k in _KEYS for m in ("min", "max")}
        unknown = sorted(set(tensors) - allowed)
        if unknown or "action_min" not in tensors or "action_max" not in tensors:
            raise InputError(
                f"{source}: expected keys action_min, action_max[, state_min, state_max][, delta_min, delta_max], "
                f"got {sorted(tensors)}"
            )
        return cls(tensors["action_min"], tensors["action_max"], tensors.get("state_min"), tensors.get("state_max"),
                   tensors.get("delta_min"), tensors.get("delta_max"))
