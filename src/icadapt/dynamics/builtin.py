"""The built-in families: constant ones (none, additive, affine) and time-varying ones (gaussian, powerlaw,
sinusoid, randomwalk, step), each registered under its spec's first word.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from icadapt.dynamics.base import (
    TABLE_LENGTH,
    Array,
    Dynamics,
    Fail,
    _arange_like,
    _finite,
    _float_like,
    _take_last,
    format_dims,
    format_number,
    format_range,
    register_dynamics,
)
from icadapt.dynamics.grammar import _AFFINE, _UNIFORM, parse_number, parse_numbers, parse_range
from icadapt.errors import InputError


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
            raise InputError(f"U({format_number(low)},{format_number(high)}) needs lo < hi (write '=v' for a fixed eps)")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    @classmethod
    def parse(cls, dims: tuple[int, ...], params: str, fail: Fail) -> Dynamics:
        if params.startswith("="):
            values = params[1:].split(",")
            if len(values) != len(dims):
                raise fail(
                    f"expected {len(dims)} values after '=' (one per dim in {format_dims(dims)!r}), got {params[1:]!r}"
                )
            return AdditiveFixed(dims, tuple(parse_number(v, "eps", fail) for v in values))
        if _UNIFORM.fullmatch(params) is None:
            raise fail(f"expected 'U(lo,hi)' or '=v' (one value per dim) for additive, got {params!r}")
        return cls(dims, *parse_range(params, "eps", fail))

    @property
    def spec(self) -> str:
        return f"additive:{format_dims(self.dims)}:U({format_number(self.low)},{format_number(self.high)})"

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
                f"{len(eps)} eps values for {len(self.dims)} dims {format_dims(self.dims)!r} (expected one per dim)"
            )
        object.__setattr__(self, "eps", eps)

    @property
    def spec(self) -> str:
        return f"additive:{format_dims(self.dims)}:=" + ",".join(format_number(v) for v in self.eps)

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
                f"k in [{format_number(self.k_low)}, {format_number(self.k_high)}], b in [{format_number(self.b_low)}, {format_number(self.b_high)}] "
                "(expected low <= high)"
            )
        if self.k_low <= 0:
            raise InputError(
                f"k = {format_range(self.k_low, self.k_high)} admits k <= 0 (expected k > 0 throughout, "
                "so that command_for = (executed - b) / k exists and keeps the direction)"
            )

    @classmethod
    def parse(cls, dims: tuple[int, ...], params: str, fail: Fail) -> Dynamics:
        match = _AFFINE.fullmatch(params)
        if match is None:
            raise fail(f"expected 'k=<number or U(lo,hi)>,b=<number or U(lo,hi)>', got {params!r}")
        return cls(dims, *parse_range(match[1], "k", fail), *parse_range(match[2], "b", fail))

    @property
    def spec(self) -> str:
        k, b = format_range(self.k_low, self.k_high), format_range(self.b_low, self.b_high)
        return f"affine:{format_dims(self.dims)}:k={k},b={b}"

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
            raise InputError(f"sigma = {format_number(sigma)} (expected sigma > 0; use 'none' for no noise)")
        object.__setattr__(self, "sigma", sigma)

    @classmethod
    def parse(cls, dims: tuple[int, ...], params: str, fail: Fail) -> Dynamics:
        return cls(dims, *parse_numbers(params, ("sigma",), fail))

    @property
    def spec(self) -> str:
        return f"gaussian:{format_dims(self.dims)}:{format_number(self.sigma)}"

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
        return cls(dims, *parse_numbers(params, ("c", "p"), fail))

    @property
    def spec(self) -> str:
        return f"powerlaw:{format_dims(self.dims)}:{format_number(self.c)},{format_number(self.p)}"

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
            raise InputError(f"period = {format_number(period)} (expected a period > 0, in steps)")
        object.__setattr__(self, "period", period)
        if self.phase is not None:
            object.__setattr__(self, "phase", _finite("phase", self.phase))

    @classmethod
    def parse(cls, dims: tuple[int, ...], params: str, fail: Fail) -> Dynamics:
        if params.count(",") not in (1, 2):
            raise fail(f"expected 'A,period' or 'A,period,phase' for sinusoid, got {params!r}")
        names = ("A", "period", "phase") if params.count(",") == 2 else ("A", "period")
        return cls(dims, *parse_numbers(params, names, fail))

    @property
    def spec(self) -> str:
        phase = "" if self.phase is None else f",{format_number(self.phase)}"
        return f"sinusoid:{format_dims(self.dims)}:{format_number(self.amplitude)},{format_number(self.period)}{phase}"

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
            raise InputError(f"sigma = {format_number(sigma)}, bound = {format_number(bound)} (expected both > 0)")
        object.__setattr__(self, "sigma", sigma)
        object.__setattr__(self, "bound", bound)

    @classmethod
    def parse(cls, dims: tuple[int, ...], params: str, fail: Fail) -> Dynamics:
        return cls(dims, *parse_numbers(params, ("sigma", "bound"), fail))

    @property
    def spec(self) -> str:
        return f"randomwalk:{format_dims(self.dims)}:{format_number(self.sigma)},{format_number(self.bound)}"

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
        return cls(dims, *parse_numbers(values, ("before", "after"), fail), int(t0))

    @property
    def spec(self) -> str:
        return f"step:{format_dims(self.dims)}:{format_number(self.before)},{format_number(self.after)}@{self.t0}"

    def _draw(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        return _full(shape, [self.before, self.after, float(self.t0)])

    def _eval(self, theta: Array, t: Array, xp: Any) -> tuple[Array, Array]:
        eps = xp.where(_float_like(t, theta) < theta[..., 2:3], theta[..., 0:1], theta[..., 1:2])
        return xp.ones_like(eps), -eps


