"""The constant families, drawn once per episode: none, additive (and its fixed-offset form) and affine;
each registered under its spec's first word. The time-varying ones are in `icadapt.dynamics.timevarying`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from icadapt.dynamics.base import (
    Array,
    Dynamics,
    Fail,
    _finite,
    _full,
    format_dims,
    format_number,
    format_range,
    register_dynamics,
)
from icadapt.dynamics.grammar import _AFFINE, _UNIFORM, parse_number, parse_range
from icadapt.errors import InputError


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
