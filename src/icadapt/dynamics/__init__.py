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
    additive:x:U(-0.5,0.5)&affine:gripper:k=U(0.5,1.5),b=U(-0.5,0.5)
                                           several families at once, each on its own dims (`.composite`)

The time-varying families are additive (``k = 1, b = -eps_t``). A sweep writes one number of a
spec as a grid ``lo..hi:n`` (``additive:x:-1.0..1.0:13``); see ``parse_sweep``. Each family
class parses its own parameters and writes its own spec, and `register_dynamics` makes its name
known to `parse_dynamics` (docs/architecture.md, "Adding a dynamics family"). The package holds the
family API (`icadapt.dynamics.base`), the built-in families (`.constant`, `.timevarying`), composites
(`.composite`) and the spec grammar (`.grammar`); every public name is here.
"""

from icadapt.dynamics.base import (
    DIM_NAMES,
    GRIPPER,
    TABLE_LENGTH,
    Dynamics,
    families,
    fits_actions,
    format_dims,
    format_number,
    register_dynamics,
)
from icadapt.dynamics.composite import Composite, compose
from icadapt.dynamics.constant import Additive, AdditiveFixed, Affine, NoDynamics
from icadapt.dynamics.grammar import (
    parse_dynamics,
    parse_grid,
    parse_number,
    parse_numbers,
    parse_range,
    parse_sweep,
    with_grid_points,
)
from icadapt.dynamics.timevarying import Gaussian, PowerLaw, RandomWalk, Sinusoid, Step

__all__ = [
    "DIM_NAMES",
    "GRIPPER",
    "TABLE_LENGTH",
    "Additive",
    "AdditiveFixed",
    "Affine",
    "Composite",
    "Dynamics",
    "Gaussian",
    "NoDynamics",
    "PowerLaw",
    "RandomWalk",
    "Sinusoid",
    "Step",
    "compose",
    "families",
    "fits_actions",
    "format_dims",
    "format_number",
    "parse_dynamics",
    "parse_grid",
    "parse_number",
    "parse_numbers",
    "parse_range",
    "parse_sweep",
    "register_dynamics",
    "with_grid_points",
]
