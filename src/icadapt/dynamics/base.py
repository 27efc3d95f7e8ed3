"""The family API: `Dynamics`, which every family subclasses, its registry (`register_dynamics`), and the
formatting helpers a family's ``spec`` writes with (docs/architecture.md, "Adding a dynamics family").
"""

from __future__ import annotations

import math
import re
import sys
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np

from icadapt.errors import InputError

TABLE_LENGTH = 1024
"""Steps pre-drawn into theta by the random per-step families; longer than any task's step limit."""

DIM_NAMES = ("x", "y", "z", "rx", "ry", "rz")
GRIPPER = -1
"""The dim ``gripper`` names: the last action dimension, whatever the simulator's action size (an index
from the end, as numpy and torch read it)."""

Fail = Callable[[str], ValueError]  # makes the error for a problem found in a spec, naming the spec
Array = Any  # np.ndarray or torch.Tensor; torch stays optional, so no static type for it here


# ----------------------------------------------------------------------------- array helpers


def _torch() -> Any:
    """torch if some module imported it; a tensor cannot exist otherwise, so never import it here."""
    return sys.modules.get("torch")


def _is_tensor(x: object) -> bool:
    torch = _torch()
    return torch is not None and isinstance(x, torch.Tensor)


def _as_numpy(x: Array) -> np.ndarray:
    return x.detach().cpu().numpy() if _is_tensor(x) else np.asarray(x)


def _copy(x: Array) -> Array:
    return x.clone() if _is_tensor(x) else x.copy()


def _float_like(t: Array, like: Array) -> Array:
    return t.to(like.dtype) if _is_tensor(t) else t.astype(like.dtype)


def _full(shape: tuple[int, ...], values: list[float]) -> np.ndarray:
    """``values`` repeated over ``shape``: a theta of fixed parameters for every draw."""
    return np.broadcast_to(np.asarray(values, dtype=np.float64), shape + (len(values),)).copy()


def _arange_like(n: int, like: Array) -> Array:
    return _torch().arange(n, device=like.device) if _is_tensor(like) else np.arange(n)


def _take_last(x: Array, index: Array) -> Array:
    """x[..., index] along the last axis, with x and index broadcast against each other."""
    if _is_tensor(x):
        return _torch().take_along_dim(x, index, dim=-1)
    return np.take_along_axis(x, index, axis=-1)


# ----------------------------------------------------------------------------- formatting


def format_number(value: float) -> str:
    """Shortest text that parses back to exactly this float."""
    text = repr(float(value))
    return text[:-2] if text.endswith(".0") else text


def format_dims(dims: tuple[int, ...]) -> str:
    """``x+z``: dims as a spec writes them (names for 0..5 and the gripper, indices beyond)."""
    return "+".join("gripper" if d == GRIPPER else DIM_NAMES[d] if d < len(DIM_NAMES) else str(d) for d in dims)


def format_range(low: float, high: float) -> str:
    """A point as a number, a range as ``U(lo,hi)``: what `parse_range` reads back."""
    return format_number(low) if low == high else f"U({format_number(low)},{format_number(high)})"


def _finite(name: str, value: float) -> float:
    number = float(value)
    if not math.isfinite(number):
        raise InputError(f"{name} = {value!r} is not finite (expected a finite number)")
    return number


def _check_dims(dims: tuple[int, ...]) -> tuple[int, ...]:
    dims = tuple(dims)
    if not dims:
        raise InputError("dims is empty (expected at least one action dimension)")
    for d in dims:
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < GRIPPER:
            raise InputError(f"dims {dims} holds {d!r} (expected non-negative integer indices, or {GRIPPER} for "
                             "the gripper)")
    if len(set(dims)) != len(dims):
        raise InputError(f"dims {dims} repeat a dimension (expected each at most once)")
    return tuple(int(d) for d in dims)


def fits_actions(dims: tuple[int, ...], action_dim: int) -> bool:
    """Whether ``dims`` are distinct dimensions of actions with ``action_dim`` entries (the gripper the
    last): ``3+gripper`` names one dimension twice on Meta-World's four."""
    return all(d < action_dim for d in dims) and len({d % action_dim for d in dims}) == len(dims)


# ----------------------------------------------------------------------------- the families


@dataclass(frozen=True)
class Dynamics(ABC):
    """A family ``f_theta``: a distribution over theta and the affine map theta defines (module doc)."""

    dims: tuple[int, ...]

    # A registered family's spec starts with ``family``, then, where it takes them, its dims and parameters,
    # which ``example`` shows in error messages.
    family: ClassVar[str] = ""
    takes_parameters: ClassVar[bool] = True
    example: ClassVar[str] = ""
    # Each family declares what theta holds: P = shared_params + params_per_dim * len(dims).
    constant: ClassVar[bool]  # True when theta fixes k and b for the whole episode
    shared_params: ClassVar[int] = 0
    params_per_dim: ClassVar[int] = 0
    table_length: ClassVar[int | None] = None  # steps theta covers, for families with pre-drawn tables

    def __post_init__(self) -> None:
        # A class attribute cannot be abstract: a family that forgets it fails here, not at first use
        # (read on the instance: a composite's depends on its parts).
        if not isinstance(getattr(self, "constant", None), bool):
            raise TypeError(f"dynamics family {type(self).__name__} must declare `constant: ClassVar[bool]`")
        object.__setattr__(self, "dims", _check_dims(self.dims))

    def __str__(self) -> str:
        return self.spec

    @classmethod
    def parse(cls, dims: tuple[int, ...], params: str, fail: Fail) -> Dynamics:
        """The family ``<family>:<dims>:<params>`` names; ``fail(problem)`` makes the error to raise. A
        registered family defines it, and `spec` is its inverse."""
        raise NotImplementedError(f"dynamics family {cls.__name__} does not parse specs")

    @property
    @abstractmethod
    def spec(self) -> str:
        """Compact text form; ``parse_dynamics(d.spec) == d``."""

    @property
    def param_dim(self) -> int:
        """P, the length of one theta vector."""
        return self.shared_params + self.params_per_dim * len(self.dims)

    @abstractmethod
    def _draw(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        """Thetas of shape ``shape + (P,)``."""

    @abstractmethod
    def _eval(self, theta: Array, t: Array, xp: Any) -> tuple[Array, Array]:
        """k, b broadcastable to ``(..., len(dims))`` from theta ``(..., P)`` and integer t ``(..., 1)``.

        theta and t have the same ndim; ``xp`` is numpy or torch (both spell sin, where, ones_like alike).
        """

    def sample(self, rng: np.random.Generator, size: int | None = None) -> np.ndarray:
        """One theta ``(P,)``, or ``size`` of them ``(size, P)``, float64."""
        if size is not None and (isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 0):
            raise InputError(f"dynamics {self.spec!r}: size = {size!r} (expected None or an integer >= 0)")
        shape = () if size is None else (int(size),)
        return np.asarray(self._draw(rng, shape), dtype=np.float64).reshape(shape + (self.param_dim,))

    def coefficients(self, theta: Array, t: Array | int, *, lead_ndim: int | None = None) -> tuple[Array, Array]:
        """k_t and b_t, each of shape ``lead + (len(dims),)``.

        ``lead`` is theta's batch axis (if any) followed by singleton axes, broadcast with ``t``'s shape
        right-aligned, over ``lead_ndim`` axes: by default ``max(t.ndim, theta.ndim - 1)``. Pass the number
        of leading axes of the actions (``commanded.ndim - 1``) when a batched theta meets a t that
        omits the batch axis, e.g. theta ``(B, P)`` with t ``(T,)`` and ``lead_ndim=2`` gives ``(B, T, D)``.
        Returns torch tensors when theta or t is one, numpy arrays otherwise.
        """
        like = theta if _is_tensor(theta) else t if _is_tensor(t) else None
        theta_, t_, xp, lead = self._prepare(theta, t, lead_ndim, like)
        k, b = self._eval(theta_, t_, xp)
        shape = lead + (len(self.dims),)
        return _copy(xp.broadcast_to(k, shape)), _copy(xp.broadcast_to(b, shape))

    def apply(self, commanded: Array, theta: Array, t: Array | int) -> Array:
        """The executed action ``k_t * commanded + b_t`` on ``dims``; the same array type as ``commanded``."""
        return self._map(commanded, theta, t, inverse=False)

    def command_for(self, executed: Array, theta: Array, t: Array | int) -> Array:
        """The command whose execution is ``executed``: ``(executed - b_t) / k_t`` on ``dims``."""
        return self._map(executed, theta, t, inverse=True)

    def _prepare(
        self, theta: Array, t: Array | int, lead_ndim: int | None, like: Array | None
    ) -> tuple[Array, Array, Any, tuple[int, ...]]:
        """Validate theta and t, and give both ``lead_ndim + 1`` axes so that they broadcast."""
        if like is None:
            xp = np
            theta = _as_numpy(theta).astype(np.float64, copy=False)
            t = _as_numpy(t)
            integral = np.issubdtype(t.dtype, np.integer)
        else:
            xp = _torch()
            theta = xp.as_tensor(theta, device=like.device)
            if not theta.is_floating_point():
                theta = theta.to(xp.get_default_dtype())
            t = xp.as_tensor(t, device=like.device)
            integral = not (t.is_floating_point() or t.is_complex() or t.dtype == xp.bool)
        p = self.param_dim
        if theta.ndim not in (1, 2) or theta.shape[-1] != p:
            raise InputError(
                f"dynamics {self.spec!r}: theta has shape {tuple(theta.shape)} (expected ({p},) or (batch, {p}))"
            )
        if not integral:
            raise InputError(f"dynamics {self.spec!r}: t has dtype {t.dtype} (expected integer steps)")
        t = t.astype(np.int64) if xp is np else t.to(xp.int64)
        if math.prod(t.shape) > 0:
            first, last = int(t.min()), int(t.max())
            if first < 0:
                raise InputError(f"dynamics {self.spec!r}: t = {first} (expected t >= 0, 0 being the first action)")
            if self.table_length is not None and last >= self.table_length:
                raise InputError(
                    f"dynamics {self.spec!r}: t = {last} is past the pre-drawn table of {self.table_length} steps "
                    f"(expected 0 <= t < {self.table_length})"
                )
        batched = theta.ndim == 2
        if lead_ndim is None:
            lead_ndim = max(t.ndim, int(batched))
        if batched and lead_ndim < 1:
            raise InputError(
                f"dynamics {self.spec!r}: a batch of thetas {tuple(theta.shape)} needs actions with a batch axis"
            )
        if t.ndim > lead_ndim:
            raise InputError(
                f"dynamics {self.spec!r}: t has shape {tuple(t.shape)}, more axes than the {lead_ndim} "
                "leading axes of the actions (expected t broadcastable to commanded.shape[:-1])"
            )
        if batched:
            theta = theta.reshape((theta.shape[0],) + (1,) * (lead_ndim - 1) + (p,))
        else:
            theta = theta.reshape((1,) * lead_ndim + (p,))
        t = t.reshape((1,) * (lead_ndim - t.ndim) + tuple(t.shape) + (1,))
        try:
            lead = np.broadcast_shapes(tuple(theta.shape[:-1]), tuple(t.shape[:-1]))
        except ValueError:
            raise InputError(
                f"dynamics {self.spec!r}: theta batch axis {tuple(theta.shape[:-1])} and t of shape "
                f"{tuple(t.shape[:-1])} do not broadcast (theta's batch axis is the actions' first axis, "
                "t is right-aligned with the actions' leading axes)"
            ) from None
        return theta, t, xp, lead

    def _map(self, x: Array, theta: Array, t: Array | int, *, inverse: bool) -> Array:
        if _is_tensor(x):
            out = x.clone() if x.is_floating_point() else x.to(_torch().get_default_dtype())
        else:
            x = np.asarray(x)
            out = x.astype(x.dtype if np.issubdtype(x.dtype, np.floating) else np.float64, copy=True)
        if out.ndim < 1:
            raise InputError(f"dynamics {self.spec!r}: actions have shape {tuple(out.shape)} (expected (..., A))")
        if self.dims and not fits_actions(self.dims, out.shape[-1]):
            raise InputError(
                f"dynamics {self.spec!r} acts on action dims {self.dims} but the actions have "
                f"{out.shape[-1]} dims (shape {tuple(out.shape)}), or the gripper is one of the others"
            )
        theta_, t_, xp, lead = self._prepare(theta, t, out.ndim - 1, out if _is_tensor(out) else None)
        actions_lead = tuple(out.shape[:-1])
        try:
            fits = np.broadcast_shapes(lead, actions_lead) == actions_lead
        except ValueError:
            fits = False
        if not fits:
            raise InputError(
                f"dynamics {self.spec!r}: theta and t give shape {lead}, which does not fit actions of shape "
                f"{tuple(out.shape)} (expected theta (P,) or (B, P) with B = actions.shape[0], "
                "t broadcastable to actions.shape[:-1])"
            )
        if not self.dims:
            return out
        k, b = self._eval(theta_, t_, xp)
        k = k.to(out.dtype) if xp is not np else k.astype(out.dtype)
        b = b.to(out.dtype) if xp is not np else b.astype(out.dtype)
        index = list(self.dims)
        chosen = out[..., index]
        if inverse:
            if bool((k == 0).any()):
                raise InputError(f"dynamics {self.spec!r}: theta gives k = 0, which command_for cannot invert")
            out[..., index] = (chosen - b) / k
        else:
            out[..., index] = k * chosen + b
        return out


_REGISTRY: dict[str, type[Dynamics]] = {}
D = TypeVar("D", bound=type[Dynamics])


def register_dynamics(cls: D) -> D:
    """Class decorator: specs starting with ``cls.family`` parse with ``cls.parse`` (`parse_dynamics`)."""
    if not re.fullmatch(r"[a-z][a-z0-9_]*", cls.family or ""):
        raise TypeError(f"dynamics family {cls.__name__} needs a lower-case `family: ClassVar[str]` name")
    # As with `constant`, a family that forgets its parser or example fails here, not at a user's first spec.
    if cls.parse.__func__ is Dynamics.parse.__func__:
        raise TypeError(f"dynamics family {cls.__name__} must define the classmethod `parse`")
    if cls.takes_parameters and not cls.example:
        raise TypeError(f"dynamics family {cls.__name__} takes parameters, so it needs an `example` spec")
    if _REGISTRY.get(cls.family, cls) is not cls:
        raise TypeError(f"dynamics family {cls.family!r} is already {_REGISTRY[cls.family].__name__}")
    _REGISTRY[cls.family] = cls
    return cls


def families() -> tuple[str, ...]:
    """The names a dynamics spec may start with, in registration order."""
    return tuple(_REGISTRY)


