"""Several families at once, each on its own action dims: the spec ``<spec>&<spec>[&...]``.

A robot rarely has one fault. ``additive:x:U(-0.5,0.5)&affine:gripper:k=U(0.5,1.5),b=U(-0.5,0.5)``
biases x and weakens or miscalibrates the gripper in the same episode, each drawn independently.
theta is the parts' thetas one after the other (P is the sum of theirs), and k_t and b_t on each
part's dims are that part's. The parts' dims must be disjoint: on a shared dim the order of two maps
would matter, and one affine map per dim is what every reader of the dynamics takes (the estimator's
targets, inverse compensation, the coefficients a window records).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from icadapt.dynamics.base import Array, Dynamics, format_dims
from icadapt.errors import InputError

SEPARATOR = "&"


@dataclass(frozen=True)
class Composite(Dynamics):
    """``parts`` applied together, each on its own dims (module doc); build it with `compose`."""

    dims: tuple[int, ...] = ()
    parts: tuple[Dynamics, ...] = ()

    def __post_init__(self) -> None:
        parts = tuple(self.parts)
        if len(parts) < 2 or not all(isinstance(p, Dynamics) for p in parts):
            raise InputError(f"a composite needs two or more dynamics families, got {parts!r}")
        for part in parts:
            if isinstance(part, Composite) or not part.dims:
                raise InputError(f"{part.spec!r} cannot be part of a composite (expected families that act on "
                                 "some dims; a composite's parts are flattened by compose)")
        seen: dict[int, str] = {}
        for part in parts:
            for d in part.dims:
                if d in seen:
                    raise InputError(f"{seen[d]!r} and {part.spec!r} both act on dim {format_dims((d,))} "
                                     "(expected each dim in one family: on a shared dim their order would matter)")
                seen[d] = part.spec
        object.__setattr__(self, "parts", parts)
        object.__setattr__(self, "dims", tuple(seen))
        super().__post_init__()

    @property
    def constant(self) -> bool:  # type: ignore[override]  # a composite is constant when all its parts are
        return all(p.constant for p in self.parts)

    @property
    def table_length(self) -> int | None:  # type: ignore[override]
        lengths = [p.table_length for p in self.parts if p.table_length is not None]
        return min(lengths) if lengths else None

    @property
    def spec(self) -> str:
        return SEPARATOR.join(p.spec for p in self.parts)

    @property
    def param_dim(self) -> int:
        return sum(p.param_dim for p in self.parts)

    def _draw(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        # Part by part, in order: a composite's draws are its parts' draws, one after the other.
        return np.concatenate([np.asarray(p._draw(rng, shape), dtype=np.float64).reshape(shape + (p.param_dim,))
                               for p in self.parts], axis=-1)

    def _eval(self, theta: Array, t: Array, xp: Any) -> tuple[Array, Array]:
        lead = tuple(np.broadcast_shapes(tuple(theta.shape[:-1]), tuple(t.shape[:-1])))
        ks, bs, start = [], [], 0
        for part in self.parts:
            k, b = part._eval(theta[..., start : start + part.param_dim], t, xp)
            shape = lead + (len(part.dims),)
            ks.append(xp.broadcast_to(k, shape))
            bs.append(xp.broadcast_to(b, shape))
            start += part.param_dim
        return xp.concatenate(ks, -1), xp.concatenate(bs, -1)


def compose(*parts: Dynamics) -> Dynamics:
    """The dynamics of ``parts`` together; composites among them are flattened, and ``none`` drops out."""
    flat = [q for p in parts for q in (p.parts if isinstance(p, Composite) else (p,)) if q.dims]
    if not flat:
        from icadapt.dynamics.constant import NoDynamics

        return NoDynamics()
    return flat[0] if len(flat) == 1 else Composite(parts=tuple(flat))
