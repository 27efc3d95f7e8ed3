"""Action dynamics: how a commanded action becomes the executed one.

Every family is a per-dimension affine map on a few action dimensions ``dims``::

    executed[..., d] = k_t[d] * commanded[..., d] + b_t[d]     for d in dims

and passes the other dimensions through, so ``command_for(executed) = (executed - b_t) / k_t``
is its exact inverse. ``t`` counts the episode's actions from 0.

Sign convention. The paper's problem statement writes ``a_exec = a + eps``, but its simulator
executes ``predicted - eps`` and it trains on the target ``a + eps``. We follow what it ran:
additive families execute ``commanded - eps`` (``k = 1, b = -eps``), so the command that makes
the simulator execute the expert's action ``a`` is ``command_for(a) = a + eps``.

``theta`` holds every number the map needs for one episode (each family's docstring gives its
layout); the spec says which distribution ``sample`` draws theta from, a point mass for fixed
families. Random per-step families (gaussian, randomwalk) pre-draw ``TABLE_LENGTH`` steps into
theta, so that ``apply`` and ``command_for`` are pure functions of ``(theta, t)``, vectorised
over ``t`` and exactly invertible; ``t >= TABLE_LENGTH`` is an error for them.

Specs (dims are x, y, z, rx, ry, rz for 0..5, integer indices, or ``gripper``, the last action
dimension on every simulator (Meta-World's 3, LIBERO's 6), joined by ``+``)::

    none                                   identity
    additive:x:U(-0.5,0.5)                 eps ~ U[lo, hi] per dim, constant per episode
    additive:x+y:=0.3,-0.1                 fixed eps, one value per dim
    affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)    k and b each a number or U(lo,hi), k > 0
    gaussian:x:0.3                         eps_t ~ N(0, sigma^2), independent per step and dim
    powerlaw:x:-0.2,0.25                   eps_t = c * (t + 1)^(-p)  (the paper's step t >= 1 is our t + 1)
    sinusoid:x:0.3,50[,phase]              eps_t = A sin(2 pi t / period + phase), phase ~ U[0, 2 pi) per dim
    randomwalk:x:0.05,0.5                  eps_0 = 0, N(0, sigma^2) steps, reflected into [-bound, bound]
    step:x:0,0.3@50                        eps_t = before for t < t0, after from t0 on

The time-varying families are additive (``k = 1, b = -eps_t``). A sweep writes one number of a
spec as a grid ``lo..hi:n`` (``additive:x:-1.0..1.0:13``); see ``parse_sweep``. Each family
class parses its own parameters and writes its own spec, and `register_dynamics` makes its name
known to `parse_dynamics` (docs/architecture.md, "Adding a dynamics family").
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

__all__ = [
    "DIM_NAMES",
    "GRIPPER",
    "TABLE_LENGTH",
    "Additive",
    "AdditiveFixed",
    "Affine",
    "Dynamics",
    "Gaussian",
    "NoDynamics",
    "PowerLaw",
    "RandomWalk",
    "Sinusoid",
    "Step",
    "families",
    "parse_dynamics",
    "register_dynamics",
    "fits_actions",
    "parse_grid",
    "parse_sweep",
    "with_grid_points",
]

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


def _arange_like(n: int, like: Array) -> Array:
    return _torch().arange(n, device=like.device) if _is_tensor(like) else np.arange(n)


def _take_last(x: Array, index: Array) -> Array:
    """x[..., index] along the last axis, with x and index broadcast against each other."""
    if _is_tensor(x):
        return _torch().take_along_dim(x, index, dim=-1)
    return np.take_along_axis(x, index, axis=-1)


# ----------------------------------------------------------------------------- formatting


def _fmt(value: float) -> str:
    """Shortest text that parses back to exactly this float."""
    text = repr(float(value))
    return text[:-2] if text.endswith(".0") else text


def _fmt_dims(dims: tuple[int, ...]) -> str:
    return "+".join("gripper" if d == GRIPPER else DIM_NAMES[d] if d < len(DIM_NAMES) else str(d) for d in dims)


def _fmt_range(low: float, high: float) -> str:
    return _fmt(low) if low == high else f"U({_fmt(low)},{_fmt(high)})"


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
        # A class attribute cannot be abstract: a family that forgets it fails here, not at first use.
        if not isinstance(getattr(type(self), "constant", None), bool):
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


def _full(shape: tuple[int, ...], values: list[float]) -> np.ndarray:
    return np.broadcast_to(np.asarray(values, dtype=np.float64), shape + (len(values),)).copy()


@register_dynamics
@dataclass(frozen=True)
class NoDynamics(Dynamics):
    """The identity, spec ``none``: no randomization. theta is empty (P = 0)."""

    family: ClassVar[str] = "none"
    takes_parameters: ClassVar[bool] = False
    constant: ClassVar[bool] = True

    dims: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if tuple(self.dims):
            raise InputError(f"'none' acts on no dims, got dims {self.dims}")
        object.__setattr__(self, "dims", ())

    @classmethod
    def parse(cls, dims: tuple[int, ...], params: str, fail: Fail) -> Dynamics:
        return cls()

    @property
    def spec(self) -> str:
        return "none"

    def _draw(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        return np.zeros(shape + (0,))

    def _eval(self, theta: Array, t: Array, xp: Any) -> tuple[Array, Array]:
        return theta + 1, theta  # theta is (..., 0): empty coefficients of the right type


@register_dynamics
@dataclass(frozen=True)
class Additive(Dynamics):
    """``additive:<dims>:U(low,high)``, the paper's: executed = commanded - eps, eps ~ U[low, high] per dim.

    theta = eps, one value per dim (P = len(dims)), constant for the episode.
    """

    family: ClassVar[str] = "additive"
    example: ClassVar[str] = "additive:x:U(-0.5,0.5)"
    constant: ClassVar[bool] = True
    params_per_dim: ClassVar[int] = 1

    low: float
    high: float

    def __post_init__(self) -> None:
        super().__post_init__()
        low, high = _finite("low", self.low), _finite("high", self.high)
        if not low < high:
            raise InputError(f"U({_fmt(low)},{_fmt(high)}) needs lo < hi (write '=v' for a fixed eps)")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    @classmethod
    def parse(cls, dims: tuple[int, ...], params: str, fail: Fail) -> Dynamics:
        if params.startswith("="):
            values = params[1:].split(",")
            if len(values) != len(dims):
                raise fail(
                    f"expected {len(dims)} values after '=' (one per dim in {_fmt_dims(dims)!r}), got {params[1:]!r}"
                )
            return AdditiveFixed(dims, tuple(_number(v, "eps", fail) for v in values))
        if _UNIFORM.fullmatch(params) is None:
            raise fail(f"expected 'U(lo,hi)' or '=v' (one value per dim) for additive, got {params!r}")
        return cls(dims, *_range(params, "eps", fail))

    @property
    def spec(self) -> str:
        return f"additive:{_fmt_dims(self.dims)}:U({_fmt(self.low)},{_fmt(self.high)})"

    def _draw(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        return rng.uniform(self.low, self.high, shape + (len(self.dims),))

    def _eval(self, theta: Array, t: Array, xp: Any) -> tuple[Array, Array]:
        return xp.ones_like(theta), -theta


@dataclass(frozen=True)
class AdditiveFixed(Dynamics):
    """``additive:<dims>:=v1,v2,...``: a fixed eps, one value per dim, for evaluation grids.

    theta = eps (P = len(dims)); ``sample`` returns it without drawing.
    """

    constant: ClassVar[bool] = True
    params_per_dim: ClassVar[int] = 1

    eps: tuple[float, ...]

    def __post_init__(self) -> None:
        super().__post_init__()
        eps = tuple(_finite("eps", v) for v in self.eps)
        if len(eps) != len(self.dims):
            raise InputError(
                f"{len(eps)} eps values for {len(self.dims)} dims {_fmt_dims(self.dims)!r} (expected one per dim)"
            )
        object.__setattr__(self, "eps", eps)

    @property
    def spec(self) -> str:
        return f"additive:{_fmt_dims(self.dims)}:=" + ",".join(_fmt(v) for v in self.eps)

    def _draw(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        return _full(shape, list(self.eps))

    def _eval(self, theta: Array, t: Array, xp: Any) -> tuple[Array, Array]:
        return xp.ones_like(theta), -theta


@register_dynamics
@dataclass(frozen=True)
class Affine(Dynamics):
    """``affine:<dims>:k=<K>,b=<B>``, the paper's two-variable case: executed = k * commanded + b.

    K and B are each a number or ``U(lo,hi)``; ``k_low == k_high`` means a fixed k (likewise b).
    k and b are drawn independently per dim; k must stay positive so the map is invertible and
    never flips a direction. theta = (k_1..k_D, b_1..b_D), P = 2 * len(dims).
    """

    family: ClassVar[str] = "affine"
    example: ClassVar[str] = "affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)"
    constant: ClassVar[bool] = True
    params_per_dim: ClassVar[int] = 2

    k_low: float
    k_high: float
    b_low: float
    b_high: float

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("k_low", "k_high", "b_low", "b_high"):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))
        if self.k_low > self.k_high or self.b_low > self.b_high:
            raise InputError(
                f"k in [{_fmt(self.k_low)}, {_fmt(self.k_high)}], b in [{_fmt(self.b_low)}, {_fmt(self.b_high)}] "
                "(expected low <= high)"
            )
        if self.k_low <= 0:
            raise InputError(
                f"k = {_fmt_range(self.k_low, self.k_high)} admits k <= 0 (expected k > 0 throughout, "
                "so that command_for = (executed - b) / k exists and keeps the direction)"
            )

    @classmethod
    def parse(cls, dims: tuple[int, ...], params: str, fail: Fail) -> Dynamics:
        match = _AFFINE.fullmatch(params)
        if match is None:
            raise fail(f"expected 'k=<number or U(lo,hi)>,b=<number or U(lo,hi)>', got {params!r}")
        return cls(dims, *_range(match[1], "k", fail), *_range(match[2], "b", fail))

    @property
    def spec(self) -> str:
        k, b = _fmt_range(self.k_low, self.k_high), _fmt_range(self.b_low, self.b_high)
        return f"affine:{_fmt_dims(self.dims)}:k={k},b={b}"

    def _draw(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        # uniform(v, v) is exactly v, so fixed k or b need no special case.
        k = rng.uniform(self.k_low, self.k_high, shape + (len(self.dims),))
        b = rng.uniform(self.b_low, self.b_high, shape + (len(self.dims),))
        return np.concatenate([k, b], axis=-1)

    def _eval(self, theta: Array, t: Array, xp: Any) -> tuple[Array, Array]:
        d = len(self.dims)
        return theta[..., :d], theta[..., d:]


@dataclass(frozen=True)
class _PerStepTable(Dynamics):
    """A family whose theta is a pre-drawn table eps[t, d] for t < TABLE_LENGTH, flattened row-major
    (index t * D + d): executed = commanded - eps_t. Subclasses say how the table is drawn."""

    constant: ClassVar[bool] = False
    params_per_dim: ClassVar[int] = TABLE_LENGTH
    table_length: ClassVar[int | None] = TABLE_LENGTH

    def _eval(self, theta: Array, t: Array, xp: Any) -> tuple[Array, Array]:
        d = len(self.dims)
        eps = _take_last(theta, t * d + _arange_like(d, t))
        return xp.ones_like(eps), -eps


@register_dynamics
@dataclass(frozen=True)
class Gaussian(_PerStepTable):
    """``gaussian:<dims>:sigma``, the paper's: executed = commanded - eps_t, eps_t ~ N(0, sigma^2).

    eps_t is independent per step and per dim; theta is its table (`_PerStepTable`).
    """

    family: ClassVar[str] = "gaussian"
    example: ClassVar[str] = "gaussian:x:0.3"

    sigma: float

    def __post_init__(self) -> None:
        super().__post_init__()
        sigma = _finite("sigma", self.sigma)
        if sigma <= 0:
            raise InputError(f"sigma = {_fmt(sigma)} (expected sigma > 0; use 'none' for no noise)")
        object.__setattr__(self, "sigma", sigma)

    @classmethod
    def parse(cls, dims: tuple[int, ...], params: str, fail: Fail) -> Dynamics:
        return cls(dims, *_numbers(params, ("sigma",), fail))

    @property
    def spec(self) -> str:
        return f"gaussian:{_fmt_dims(self.dims)}:{_fmt(self.sigma)}"

    def _draw(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        return rng.normal(0.0, self.sigma, shape + (self.param_dim,))


@register_dynamics
@dataclass(frozen=True)
class PowerLaw(Dynamics):
    """``powerlaw:<dims>:c,p``, the paper's drift: executed = commanded - eps_t, eps_t = c * (t + 1)^(-p).

    The paper counts steps from t = 1; our t = 0 is its t = 1. The same eps_t acts on every dim.
    theta = (c, p), P = 2.
    """

    family: ClassVar[str] = "powerlaw"
    example: ClassVar[str] = "powerlaw:x:-0.2,0.25"
    constant: ClassVar[bool] = False
    shared_params: ClassVar[int] = 2

    c: float
    p: float

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "c", _finite("c", self.c))
        object.__setattr__(self, "p", _finite("p", self.p))

    @classmethod
    def parse(cls, dims: tuple[int, ...], params: str, fail: Fail) -> Dynamics:
        return cls(dims, *_numbers(params, ("c", "p"), fail))

    @property
    def spec(self) -> str:
        return f"powerlaw:{_fmt_dims(self.dims)}:{_fmt(self.c)},{_fmt(self.p)}"

    def _draw(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        return _full(shape, [self.c, self.p])

    def _eval(self, theta: Array, t: Array, xp: Any) -> tuple[Array, Array]:
        eps = theta[..., 0:1] * (_float_like(t, theta) + 1) ** (-theta[..., 1:2])
        return xp.ones_like(eps), -eps


@register_dynamics
@dataclass(frozen=True)
class Sinusoid(Dynamics):
    """``sinusoid:<dims>:A,period[,phase]``: executed = commanded - A sin(2 pi t / period + phase).

    Without a phase, each dim draws its own phase ~ U[0, 2 pi) per episode.
    theta = (A, period, phase_1..phase_D), P = 2 + len(dims).
    """

    family: ClassVar[str] = "sinusoid"
    example: ClassVar[str] = "sinusoid:x:0.3,50"
    constant: ClassVar[bool] = False
    shared_params: ClassVar[int] = 2
    params_per_dim: ClassVar[int] = 1

    amplitude: float
    period: float
    phase: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "amplitude", _finite("amplitude", self.amplitude))
        period = _finite("period", self.period)
        if period <= 0:
            raise InputError(f"period = {_fmt(period)} (expected a period > 0, in steps)")
        object.__setattr__(self, "period", period)
        if self.phase is not None:
            object.__setattr__(self, "phase", _finite("phase", self.phase))

    @classmethod
    def parse(cls, dims: tuple[int, ...], params: str, fail: Fail) -> Dynamics:
        if params.count(",") not in (1, 2):
            raise fail(f"expected 'A,period' or 'A,period,phase' for sinusoid, got {params!r}")
        names = ("A", "period", "phase") if params.count(",") == 2 else ("A", "period")
        return cls(dims, *_numbers(params, names, fail))

    @property
    def spec(self) -> str:
        phase = "" if self.phase is None else f",{_fmt(self.phase)}"
        return f"sinusoid:{_fmt_dims(self.dims)}:{_fmt(self.amplitude)},{_fmt(self.period)}{phase}"

    def _draw(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        d = len(self.dims)
        if self.phase is None:
            phase = rng.uniform(0.0, 2 * math.pi, shape + (d,))
        else:
            phase = np.full(shape + (d,), self.phase)
        return np.concatenate([_full(shape, [self.amplitude, self.period]), phase], axis=-1)

    def _eval(self, theta: Array, t: Array, xp: Any) -> tuple[Array, Array]:
        angle = 2 * math.pi * _float_like(t, theta) / theta[..., 1:2] + theta[..., 2:]
        eps = theta[..., 0:1] * xp.sin(angle)
        return xp.ones_like(eps), -eps


@register_dynamics
@dataclass(frozen=True)
class RandomWalk(_PerStepTable):
    """``randomwalk:<dims>:sigma,bound``: executed = commanded - eps_t, a walk reflected into [-bound, bound].

    eps_0 = 0 and each step adds N(0, sigma^2), independently per dim. The table is the free walk
    folded into [-bound, bound]: folding reflects the walk at the walls, and since the steps are
    symmetric they keep their N(0, sigma^2) law; theta is that table (`_PerStepTable`).
    """

    family: ClassVar[str] = "randomwalk"
    example: ClassVar[str] = "randomwalk:x:0.05,0.5"

    sigma: float
    bound: float

    def __post_init__(self) -> None:
        super().__post_init__()
        sigma, bound = _finite("sigma", self.sigma), _finite("bound", self.bound)
        if sigma <= 0 or bound <= 0:
            raise InputError(f"sigma = {_fmt(sigma)}, bound = {_fmt(bound)} (expected both > 0)")
        object.__setattr__(self, "sigma", sigma)
        object.__setattr__(self, "bound", bound)

    @classmethod
    def parse(cls, dims: tuple[int, ...], params: str, fail: Fail) -> Dynamics:
        return cls(dims, *_numbers(params, ("sigma", "bound"), fail))

    @property
    def spec(self) -> str:
        return f"randomwalk:{_fmt_dims(self.dims)}:{_fmt(self.sigma)},{_fmt(self.bound)}"

    def _draw(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        d = len(self.dims)
        steps = rng.normal(0.0, self.sigma, shape + (TABLE_LENGTH - 1, d))
        walk = np.concatenate([np.zeros(shape + (1, d)), np.cumsum(steps, axis=-2)], axis=-2)
        cycle = 4 * self.bound
        folded = np.mod(walk + self.bound, cycle)
        folded = np.where(folded > 2 * self.bound, cycle - folded, folded) - self.bound
        return folded.reshape(shape + (self.param_dim,))


@register_dynamics
@dataclass(frozen=True)
class Step(Dynamics):
    """``step:<dims>:before,after@t0``: executed = commanded - eps_t, eps_t = before for t < t0, else after.

    theta = (before, after, t0), P = 3.
    """

    family: ClassVar[str] = "step"
    example: ClassVar[str] = "step:x:0,0.3@50"
    constant: ClassVar[bool] = False
    shared_params: ClassVar[int] = 3

    before: float
    after: float
    t0: int

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "before", _finite("before", self.before))
        object.__setattr__(self, "after", _finite("after", self.after))
        if isinstance(self.t0, bool) or not isinstance(self.t0, (int, np.integer)) or self.t0 < 0:
            raise InputError(f"t0 = {self.t0!r} (expected an integer step >= 0)")
        object.__setattr__(self, "t0", int(self.t0))

    @classmethod
    def parse(cls, dims: tuple[int, ...], params: str, fail: Fail) -> Dynamics:
        values, at, t0 = params.rpartition("@")
        if not at:
            raise fail(f"expected 'before,after@t0' for step, got {params!r}")
        if re.fullmatch(r"[0-9]+", t0) is None:
            raise fail(f"t0 {t0!r} is not an integer step >= 0")
        return cls(dims, *_numbers(values, ("before", "after"), fail), int(t0))

    @property
    def spec(self) -> str:
        return f"step:{_fmt_dims(self.dims)}:{_fmt(self.before)},{_fmt(self.after)}@{self.t0}"

    def _draw(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        return _full(shape, [self.before, self.after, float(self.t0)])

    def _eval(self, theta: Array, t: Array, xp: Any) -> tuple[Array, Array]:
        eps = xp.where(_float_like(t, theta) < theta[..., 2:3], theta[..., 0:1], theta[..., 1:2])
        return xp.ones_like(eps), -eps


# ----------------------------------------------------------------------------- parsing

_UNIFORM = re.compile(r"U\(([^(),]*),([^(),]*)\)")
_AFFINE = re.compile(r"k=(U\([^()]*\)|[^,()=]+),b=(U\([^()]*\)|[^,()=]+)")
_NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
_GRID = re.compile(rf"(?P<lo>{_NUM})\.\.(?P<hi>{_NUM}):(?P<n>\d+)(?![\d.eE])")


def _parse_dims(text: str, fail: Fail) -> tuple[int, ...]:
    if not text:
        raise fail("no action dimensions (expected names like x or x+y, or integer indices like 0+2)")
    dims = []
    for name in text.split("+"):
        if name in DIM_NAMES:
            dims.append(DIM_NAMES.index(name))
        elif name == "gripper":
            dims.append(GRIPPER)
        elif re.fullmatch(r"[0-9]+", name):
            dims.append(int(name))
        else:
            raise fail(f"unknown action dimension {name!r} (expected x, y, z, rx, ry, rz, gripper or an integer index)")
    if len(set(dims)) != len(dims):
        raise fail(f"action dimensions {text!r} repeat a dimension (expected each at most once)")
    return tuple(dims)


def _number(text: str, what: str, fail: Fail) -> float:
    try:
        value = float(text)
    except ValueError:
        raise fail(f"{what} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise fail(f"{what} {text!r} is not finite (expected a finite number)")
    return value


def _numbers(text: str, names: tuple[str, ...], fail: Fail) -> list[float]:
    parts = text.split(",")
    if len(parts) != len(names):
        raise fail(f"expected {len(names)} numbers '{','.join(names)}', got {text!r}")
    return [_number(part, name, fail) for part, name in zip(parts, names, strict=True)]


def _range(text: str, what: str, fail: Fail) -> tuple[float, float]:
    """A number (a point) or U(lo,hi) with lo < hi."""
    match = _UNIFORM.fullmatch(text)
    if match is None:
        value = _number(text, what, fail)
        return value, value
    low, high = _number(match[1], f"{what} lo", fail), _number(match[2], f"{what} hi", fail)
    if not low < high:
        raise fail(f"{what} = {text!r} needs lo < hi (write a plain number for a fixed value)")
    return low, high


def parse_dynamics(spec: str) -> Dynamics:
    """The family a spec names (module doc); ``ValueError`` naming the wrong part otherwise."""

    def fail(problem: str) -> InputError:
        return InputError(f"dynamics spec {spec!r}: {problem}")

    if not isinstance(spec, str):
        raise InputError(f"dynamics spec must be a str, got {type(spec).__name__}")
    text = spec.strip()
    family, _, rest = text.partition(":")
    if family not in _REGISTRY:
        *head, last = families()
        raise fail(f"unknown family {family!r} (expected {', '.join(head)} or {last})")
    cls = _REGISTRY[family]
    if not cls.takes_parameters:
        if rest or text != family:
            raise fail(f"{family!r} takes no dims or parameters (expected just {family!r})")
        return cls.parse((), "", fail)
    dims_text, _, params = rest.partition(":")
    if not params:
        raise fail(f"expected '{family}:<dims>:<parameters>', e.g. {cls.example!r}")
    dims = _parse_dims(dims_text, fail)
    try:
        return cls.parse(dims, params, fail)
    except ValueError as err:
        if str(err).startswith("dynamics spec "):
            raise
        raise fail(str(err)) from None  # a family's own validation, which does not know the spec


def _grid_values(low: float, high: float, n: int) -> list[float]:
    """n evenly spaced values, both ends exact, rounded to 12 digits of the grid's scale.

    The rounding keeps specs readable (0 rather than 1.1e-16, 0.3 rather than 0.30000000000000004).
    """
    decimals = 12 - math.floor(math.log10(max(abs(low), abs(high))))
    values = [float(np.round(v, decimals)) + 0.0 for v in np.linspace(low, high, n)]  # + 0.0 turns -0 into 0
    values[0], values[-1] = low, high
    return values


# More cells than any sweep runs (20 episodes of 1001 cells take days); a typo's 10^8 would take minutes
# and gigabytes just to parse.
MAX_GRID_POINTS = 1001


def parse_sweep(spec: str) -> list[Dynamics]:
    """The families of a sweep: one number of a spec written as a grid ``lo..hi:n`` (lo < hi, n >= 2)."""
    return [family for _, family in parse_grid(spec)]


def parse_grid(spec: str) -> list[tuple[float, Dynamics]]:
    """The points of a sweep grid, each its grid value and the family it gives: one number of a spec written
    as ``lo..hi:n`` (lo < hi, n >= 2).

    ``additive:x:-1.0..1.0:13`` gives 13 fixed-eps families ``additive:x:=-1`` ... ``additive:x:=1``;
    for several dims the bare grid sets every dim (``additive:x+y:-1..1:3`` gives ``=-1,-1`` ...).
    Elsewhere the grid stands for exactly one number: ``affine:x:k=0.5..1.5:5,b=0``,
    ``step:x:0,-0.5..0.5:5@50``, ``gaussian:x:0.1..0.3:3`` (families stay random where the spec says so).
    """

    def fail(problem: str) -> InputError:
        return InputError(f"sweep spec {spec!r}: {problem}")

    text = spec.strip()
    count = text.count("..")
    if count == 0:
        raise fail("no grid (expected one number written as 'lo..hi:n', e.g. 'additive:x:-1.0..1.0:13')")
    if count > 1:
        raise fail(f"{count} grids (expected exactly one 'lo..hi:n')")
    match = _GRID.search(text)
    if match is None:
        raise fail("malformed grid (expected 'lo..hi:n' with numbers lo < hi and an integer n >= 2)")
    low, high, n = float(match["lo"]), float(match["hi"]), int(match["n"])
    if not (math.isfinite(low) and math.isfinite(high) and low < high):
        raise fail(f"grid {match[0]!r} needs finite lo < hi")
    if not 2 <= n <= MAX_GRID_POINTS:
        raise fail(f"grid {match[0]!r} has n = {n} (expected 2 <= n <= {MAX_GRID_POINTS} points, both ends included)")
    family, dims_text, params = (text.split(":", 2) + ["", ""])[:3]
    if family == "additive" and _GRID.fullmatch(params.removeprefix("=")):
        width = len(_parse_dims(dims_text, fail))
        templates = [f"additive:{dims_text}:=" + ",".join([_fmt(v)] * width) for v in _grid_values(low, high, n)]
    else:
        head, tail = text[: match.start()], text[match.end() :]
        templates = [head + _fmt(v) + tail for v in _grid_values(low, high, n)]
    try:
        return [(v, parse_dynamics(item)) for v, item in zip(_grid_values(low, high, n), templates, strict=True)]
    except ValueError as err:
        raise fail(str(err)) from None


def with_grid_points(spec: str, n: int) -> str:
    """``spec`` with its grid's point count set to ``n`` (a recipe profile's ``grid_points``); a spec without
    a well-formed grid comes back as it is, for `parse_grid` to name what is wrong with it."""
    match = _GRID.search(spec)
    return spec if match is None else spec[: match.start("n")] + str(n) + spec[match.end("n") :]
