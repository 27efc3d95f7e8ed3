"""The spec grammar: `parse_dynamics` (a spec to its family), the dims and number primitives a family's
``parse`` reads its parameters with, and grids (`parse_grid`, `parse_sweep`, `with_grid_points`).
"""

from __future__ import annotations

import math
import re

import numpy as np

from icadapt.dynamics.base import _REGISTRY, DIM_NAMES, GRIPPER, Dynamics, Fail, families, format_number
from icadapt.dynamics.composite import SEPARATOR, Composite
from icadapt.errors import InputError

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


def parse_number(text: str, what: str, fail: Fail) -> float:
    """One finite number of a spec; ``what`` names it in ``fail``'s error."""
    try:
        value = float(text)
    except ValueError:
        raise fail(f"{what} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise fail(f"{what} {text!r} is not finite (expected a finite number)")
    return value


def parse_numbers(text: str, names: tuple[str, ...], fail: Fail) -> list[float]:
    """Exactly ``len(names)`` comma-separated numbers (``0.3,50`` for ``("amplitude", "period")``)."""
    parts = text.split(",")
    if len(parts) != len(names):
        raise fail(f"expected {len(names)} numbers '{','.join(names)}', got {text!r}")
    return [parse_number(part, name, fail) for part, name in zip(parts, names, strict=True)]


def parse_range(text: str, what: str, fail: Fail) -> tuple[float, float]:
    """A number (a point) or U(lo,hi) with lo < hi."""
    match = _UNIFORM.fullmatch(text)
    if match is None:
        value = parse_number(text, what, fail)
        return value, value
    low, high = parse_number(match[1], f"{what} lo", fail), parse_number(match[2], f"{what} hi", fail)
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
    if SEPARATOR in text:
        try:
            return Composite(parts=tuple(parse_dynamics(part) for part in text.split(SEPARATOR)))
        except ValueError as err:
            raise fail(f"{err} (a composite is '<spec>{SEPARATOR}<spec>', each family on its own dims)") from None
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
    In a composite the grid is in one part, ``additive:x:-0.5..0.5:5&affine:gripper:k=1,b=-0.5``, and the
    other parts are the same in every cell.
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
    # In a composite the grid is one part's; the other parts are the same in every cell.
    parts = text.split(SEPARATOR)
    at = next(i for i, part in enumerate(parts) if ".." in part)
    before, after = SEPARATOR.join(parts[:at] + [""]), SEPARATOR.join([""] + parts[at + 1 :])
    part = parts[at]
    family, dims_text, params = (part.split(":", 2) + ["", ""])[:3]
    if family == "additive" and _GRID.fullmatch(params.removeprefix("=")):
        width = len(_parse_dims(dims_text, fail))
        cells = [f"additive:{dims_text}:=" + ",".join([format_number(v)] * width) for v in _grid_values(low, high, n)]
    else:
        inner = _GRID.search(part)
        assert inner is not None
        cells = [part[: inner.start()] + format_number(v) + part[inner.end() :] for v in _grid_values(low, high, n)]
    templates = [before + cell + after for cell in cells]
    try:
        return [(v, parse_dynamics(item)) for v, item in zip(_grid_values(low, high, n), templates, strict=True)]
    except ValueError as err:
        raise fail(str(err)) from None


def with_grid_points(spec: str, n: int) -> str:
    """``spec`` with its grid's point count set to ``n`` (a recipe profile's ``grid_points``); a spec without
    a well-formed grid comes back as it is, for `parse_grid` to name what is wrong with it."""
    match = _GRID.search(spec)
    return spec if match is None else spec[: match.start("n")] + str(n) + spec[match.end("n") :]
