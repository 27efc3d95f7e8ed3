"""The time-varying families, eps_t per step: gaussian, powerlaw, sinusoid, randomwalk and step (all additive,
k = 1, b = -eps_t); each registered under its spec's first word. The constant ones are in
`icadapt.dynamics.constant`.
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
    _full,
    _take_last,
    format_dims,
    format_number,
    register_dynamics,
)
from icadapt.dynamics.grammar import parse_numbers
from icadapt.errors import InputError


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


