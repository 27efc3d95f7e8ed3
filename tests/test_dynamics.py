"""Action dynamics: inverses, specs, schedules, broadcasting, sampling, sweeps and errors."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from icadapt.dynamics import (
    TABLE_LENGTH,
    Additive,
    AdditiveFixed,
    Affine,
    Composite,
    Dynamics,
    Gaussian,
    NoDynamics,
    PowerLaw,
    RandomWalk,
    Sinusoid,
    Step,
    compose,
    parse_dynamics,
    parse_grid,
    parse_sweep,
    with_grid_points,
)

EXAMPLES = [
    "none",
    "additive:x:U(-0.5,0.5)",
    "additive:x+z:=0.3,-0.1",
    "affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)",
    "affine:y+6:k=1.2,b=0.3",
    "gaussian:x+y:0.3",
    "powerlaw:x:-0.2,0.25",
    "sinusoid:x:0.3,50",
    "sinusoid:rz:0.3,50,1.5",
    "randomwalk:x+rx:0.05,0.5",
    "step:x:0,0.3@50",
    "additive:x:U(-0.5,0.5)&affine:gripper:k=U(0.5,1.5),b=U(-0.5,0.5)",
    "gaussian:x:0.3&step:y:0,0.3@50",
]
FAMILIES = [parse_dynamics(spec) for spec in EXAMPLES]
RANDOM_FAMILIES = [d for d in FAMILIES if d.spec in {EXAMPLES[i] for i in (1, 3, 5, 7, 9, 11, 12)}]

PROPERTY = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ----------------------------------------------------------------------------- strategies

dims_st = st.lists(st.integers(0, 6), min_size=1, max_size=3, unique=True).map(tuple)
value_st = st.floats(-2.0, 2.0, allow_nan=False)
positive_st = st.floats(0.05, 3.0)


@st.composite
def interval_st(draw: st.DrawFn, low: float = -2.0, high: float = 2.0) -> tuple[float, float]:
    a = draw(st.floats(low, high))
    b = draw(st.floats(low, high).filter(lambda v: v != a))
    return min(a, b), max(a, b)


@st.composite
def dynamics_st(draw: st.DrawFn) -> Dynamics:
    """Any family with numbers in well-conditioned ranges (k >= 0.05 keeps inverses accurate)."""
    dims = draw(dims_st)
    kinds = ["none", "additive", "fixed", "affine", "gaussian", "powerlaw", "sinusoid", "walk", "step"]
    kind = draw(st.sampled_from(kinds))
    if kind == "none":
        return NoDynamics()
    if kind == "additive":
        return Additive(dims, *draw(interval_st()))
    if kind == "fixed":
        return AdditiveFixed(dims, tuple(draw(value_st) for _ in dims))
    if kind == "affine":
        k = draw(st.one_of(interval_st(0.05, 3.0), positive_st.map(lambda v: (v, v))))
        b = draw(st.one_of(interval_st(), value_st.map(lambda v: (v, v))))
        return Affine(dims, *k, *b)
    if kind == "gaussian":
        return Gaussian(dims, draw(positive_st))
    if kind == "powerlaw":
        return PowerLaw(dims, draw(value_st), draw(st.floats(0.0, 2.0)))
    if kind == "sinusoid":
        return Sinusoid(dims, draw(value_st), draw(st.floats(1.0, 200.0)), draw(st.none() | st.floats(0.0, 6.28)))
    if kind == "walk":
        return RandomWalk(dims, draw(positive_st), draw(positive_st))
    return Step(dims, draw(value_st), draw(value_st), draw(st.integers(0, 300)))


@st.composite
def case_st(draw: st.DrawFn) -> tuple[Dynamics, np.ndarray, np.ndarray, np.ndarray | int]:
    """A family with commanded actions of shape (A,), (T, A), (B, A) or (B, T, A), a theta and a t."""
    dyn = draw(dynamics_st())
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    action_dim = max(dyn.dims, default=0) + 1 + draw(st.integers(0, 2))
    lead = tuple(draw(st.lists(st.integers(1, 4), min_size=0, max_size=2)))
    commanded = rng.normal(0.0, 2.0, lead + (action_dim,))
    batched = bool(lead) and draw(st.booleans())
    theta = dyn.sample(rng, lead[0]) if batched else dyn.sample(rng)
    t_axes = draw(st.integers(0, len(lead)))  # t is right-aligned with the leading axes
    t_shape = lead[len(lead) - t_axes :]
    t = int(rng.integers(0, TABLE_LENGTH)) if t_axes == 0 else rng.integers(0, TABLE_LENGTH, t_shape)
    return dyn, commanded, theta, t


# ----------------------------------------------------------------------------- inverse


@PROPERTY
@given(case_st())
def test_command_for_inverts_apply_numpy(case: tuple) -> None:
    dyn, commanded, theta, t = case
    executed = dyn.apply(commanded, theta, t)
    assert executed.shape == commanded.shape and executed.dtype == np.float64
    np.testing.assert_allclose(dyn.command_for(executed, theta, t), commanded, rtol=1e-9, atol=1e-9)
    again = dyn.apply(dyn.command_for(commanded, theta, t), theta, t)
    np.testing.assert_allclose(again, commanded, rtol=1e-9, atol=1e-9)
    untouched = [d for d in range(commanded.shape[-1]) if d not in dyn.dims]
    np.testing.assert_array_equal(executed[..., untouched], commanded[..., untouched])


@PROPERTY
@given(case_st(), st.sampled_from([torch.float32, torch.float64]))
def test_command_for_inverts_apply_torch(case: tuple, dtype: torch.dtype) -> None:
    dyn, commanded, theta, t = case
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    c = torch.tensor(commanded, dtype=dtype)
    th = torch.tensor(theta)
    tt = torch.as_tensor(t)
    executed = dyn.apply(c, th, tt)
    assert isinstance(executed, torch.Tensor) and executed.dtype == dtype and executed.shape == c.shape
    torch.testing.assert_close(dyn.command_for(executed, th, tt), c, rtol=tol, atol=tol)
    torch.testing.assert_close(dyn.apply(dyn.command_for(c, th, tt), th, tt), c, rtol=tol, atol=tol)
    # torch and numpy compute the same map; theta and t may also arrive as numpy.
    np.testing.assert_allclose(dyn.apply(c, theta, t).numpy(), dyn.apply(commanded, theta, t), rtol=tol, atol=tol)


def test_additive_follows_the_papers_sign_convention() -> None:
    dyn = parse_dynamics("additive:x:U(-0.5,0.5)")
    eps = np.array([0.3])
    a = np.array([1.0, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(dyn.apply(a, eps, 0), [0.7, 1.0, 1.0, 1.0])  # the simulator executes a - eps
    np.testing.assert_allclose(dyn.command_for(a, eps, 0), [1.3, 1.0, 1.0, 1.0])  # the training target a + eps


def test_affine_executes_k_times_command_plus_b() -> None:
    dyn = parse_dynamics("affine:x+y:k=U(0.5,1.5),b=U(-0.5,0.5)")
    theta = np.array([1.2, 0.8, 0.3, -0.1])  # (k_x, k_y, b_x, b_y)
    np.testing.assert_allclose(dyn.apply(np.array([1.0, 2.0, 5.0]), theta, 7), [1.5, 1.5, 5.0])


def test_none_is_the_identity_and_returns_a_copy() -> None:
    dyn = parse_dynamics("none")
    a = np.arange(4.0)
    out = dyn.apply(a, dyn.sample(np.random.default_rng(0)), 3)
    np.testing.assert_array_equal(out, a)
    assert out is not a and not np.shares_memory(out, a)


@pytest.mark.parametrize("dyn", FAMILIES, ids=EXAMPLES)
def test_inputs_are_never_mutated(dyn: Dynamics) -> None:
    rng = np.random.default_rng(0)
    theta = dyn.sample(rng, 2)
    commanded = rng.normal(size=(2, 3, 7))
    t = np.arange(3)
    saved = commanded.copy(), theta.copy(), t.copy()
    dyn.apply(commanded, theta, t)
    dyn.command_for(commanded, theta, t)
    k, _ = dyn.coefficients(theta, t, lead_ndim=2)
    k += 1.0  # a returned array must not alias theta
    for before, after in zip(saved, (commanded, theta, t), strict=True):
        np.testing.assert_array_equal(before, after)
    ct, tht = torch.tensor(commanded), torch.tensor(theta)
    dyn.apply(ct, tht, torch.arange(3))
    assert torch.equal(ct, torch.tensor(saved[0])) and torch.equal(tht, torch.tensor(saved[1]))


def test_torch_apply_is_differentiable() -> None:
    dyn = parse_dynamics("affine:x:k=2,b=0.5")
    commanded = torch.zeros(2, 3, 4, requires_grad=True)
    dyn.apply(commanded, torch.tensor(dyn.sample(np.random.default_rng(0), 2)), torch.arange(3)).sum().backward()
    expected = torch.ones(2, 3, 4)
    expected[..., 0] = 2.0
    torch.testing.assert_close(commanded.grad, expected)


def test_integer_commands_come_back_as_floats() -> None:
    out = parse_dynamics("additive:x:=0.5").apply(np.array([1, 2]), np.array([0.5]), 0)
    assert out.dtype == np.float64
    np.testing.assert_allclose(out, [0.5, 2.0])


# ----------------------------------------------------------------------------- specs


@PROPERTY
@given(dynamics_st())
def test_specs_round_trip(dyn: Dynamics) -> None:
    parsed = parse_dynamics(dyn.spec)
    assert parsed == dyn
    assert parsed.spec == dyn.spec == str(dyn)
    assert parse_dynamics(parsed.spec).spec == parsed.spec


@pytest.mark.parametrize("spec", EXAMPLES)
def test_canonical_examples_are_their_own_spec(spec: str) -> None:
    assert parse_dynamics(spec).spec == spec


@pytest.mark.parametrize(
    ("written", "canonical"),
    [
        ("additive:0+2:U(-0.50,.5)", "additive:x+z:U(-0.5,0.5)"),
        ("additive:5+6:=1.0,-2e-1", "additive:rz+6:=1,-0.2"),
        ("affine:x:k=U(0.5,1.5),b=0.0", "affine:x:k=U(0.5,1.5),b=0"),
        ("  step:y:0.0,1.50@020 ", "step:y:0,1.5@20"),
        ("sinusoid:x:0.3,50.0,0", "sinusoid:x:0.3,50,0"),
    ],
)
def test_specs_are_written_canonically(written: str, canonical: str) -> None:
    dyn = parse_dynamics(written)
    assert dyn.spec == canonical
    assert parse_dynamics(canonical) == dyn


def test_dims_names_and_indices() -> None:
    assert parse_dynamics("additive:x+y+z+rx+ry+rz:U(0,1)").dims == (0, 1, 2, 3, 4, 5)
    assert parse_dynamics("additive:ry+0+11:U(0,1)").dims == (4, 0, 11)


# ----------------------------------------------------------------------------- schedules


@pytest.mark.parametrize("dyn", [d for d in FAMILIES if d.constant], ids=lambda d: d.spec)
def test_constant_families_keep_k_and_b_at_every_t(dyn: Dynamics) -> None:
    theta = dyn.sample(np.random.default_rng(3))
    t = np.arange(0, 5000, 7)
    k, b = dyn.coefficients(theta, t)
    assert k.shape == b.shape == (len(t), len(dyn.dims))
    np.testing.assert_array_equal(k, np.broadcast_to(k[:1], k.shape))
    np.testing.assert_array_equal(b, np.broadcast_to(b[:1], b.shape))


def test_constant_flags() -> None:
    assert [d.constant for d in FAMILIES] == [True] * 5 + [False] * 6 + [True, False]  # a composite: all its parts


def test_a_family_without_constant_fails_when_built() -> None:
    @dataclass(frozen=True)
    class Forgetful(Dynamics):
        spec = "forgetful"

        def _draw(self, rng, shape):
            return np.zeros(shape + (0,))

        def _eval(self, theta, t, xp):
            return 1.0, 0.0

    with pytest.raises(TypeError, match="Forgetful must declare `constant: ClassVar"):
        Forgetful(dims=(0,))


def test_a_new_family_is_one_registered_class_and_parses_specs_and_grids_like_the_shipped_ones() -> None:
    from icadapt import dynamics

    @dynamics.register_dynamics
    @dataclass(frozen=True)
    class Gain(Dynamics):
        """``gain:<dims>:k``: executed = k * commanded (a toy for this test)."""

        family: ClassVar[str] = "gain"
        example: ClassVar[str] = "gain:x:0.5"
        constant: ClassVar[bool] = True
        params_per_dim: ClassVar[int] = 1
        k: float

        @classmethod
        def parse(cls, dims, params, fail):
            (k,) = dynamics.parse_numbers(params, ("k",), fail)
            if k <= 0:
                raise fail(f"k = {k} (expected k > 0)")
            return cls(dims, k)

        @property
        def spec(self) -> str:
            return f"gain:{dynamics.format_dims(self.dims)}:{dynamics.format_number(self.k)}"

        def _draw(self, rng, shape):
            return np.full(shape + (len(self.dims),), self.k)

        def _eval(self, theta, t, xp):
            return theta, xp.zeros_like(theta)

    try:
        assert "gain" in dynamics.families()
        dyn = parse_dynamics("gain:x+z:0.5")
        assert dyn == Gain((0, 2), 0.5) and parse_dynamics(dyn.spec) == dyn
        theta = dyn.sample(np.random.default_rng(0))
        executed = dyn.apply(np.ones(4), theta, 0)
        np.testing.assert_allclose(executed, [0.5, 1.0, 0.5, 1.0])
        np.testing.assert_allclose(dyn.command_for(executed, theta, 0), np.ones(4))
        assert [v for v, _ in parse_grid("gain:x:0.5..1.5:3")] == [0.5, 1.0, 1.5]
        with pytest.raises(ValueError, match=r"dynamics spec 'gain:x:-1': k = -1.0 \(expected k > 0\)"):
            parse_dynamics("gain:x:-1")
        with pytest.raises(ValueError, match=r"expected 'gain:<dims>:<parameters>', e.g. 'gain:x:0.5'"):
            parse_dynamics("gain:x")
        with pytest.raises(TypeError, match="'gain' is already Gain"):
            dynamics.register_dynamics(type("Other", (Gain,), {}))
        with pytest.raises(TypeError, match="Unparsed must define the classmethod `parse`"):
            dynamics.register_dynamics(type("Unparsed", (Dynamics,), {"family": "unparsed", "example": "unparsed:x:1"}))
        with pytest.raises(TypeError, match="Bare takes parameters, so it needs an `example` spec"):
            dynamics.register_dynamics(type("Bare", (Gain,), {"family": "bare", "example": ""}))
    finally:
        dynamics.base._REGISTRY.pop("gain")
    with pytest.raises(ValueError, match="unknown family 'gain'"):
        parse_dynamics("gain:x:0.5")


def test_powerlaw_matches_the_formula() -> None:
    dyn = parse_dynamics("powerlaw:x+y:-0.2,0.25")
    theta = dyn.sample(np.random.default_rng(0))
    t = np.arange(600)
    k, b = dyn.coefficients(theta, t)
    eps = -0.2 * (t + 1.0) ** -0.25  # the paper's eps_t = -0.2 t^(-1/4), its t = 1 being our t = 0
    np.testing.assert_allclose(b, -np.stack([eps, eps], axis=-1), rtol=1e-12)
    np.testing.assert_array_equal(k, np.ones_like(k))
    assert b[0, 0] == pytest.approx(0.2) and np.all(np.diff(b[:, 0]) < 0)  # decaying drift


def test_step_switches_at_t0() -> None:
    dyn = parse_dynamics("step:x:0.1,-0.4@5")
    _, b = dyn.coefficients(dyn.sample(np.random.default_rng(0)), np.arange(10))
    np.testing.assert_array_equal(b[:, 0], [-0.1] * 5 + [0.4] * 5)


def test_sinusoid_matches_the_formula_and_draws_a_phase_per_dim() -> None:
    fixed = parse_dynamics("sinusoid:x:0.3,40,1")
    t = np.arange(100)
    _, b = fixed.coefficients(fixed.sample(np.random.default_rng(0)), t)
    np.testing.assert_allclose(b[:, 0], -0.3 * np.sin(2 * np.pi * t / 40 + 1), atol=1e-12)
    free = parse_dynamics("sinusoid:x+y:0.3,40")
    phases = free.sample(np.random.default_rng(0), 2000)[:, 2:]
    assert np.all((phases >= 0) & (phases < 2 * np.pi))
    assert abs(phases.mean() - np.pi) < 0.15 and not np.allclose(phases[:, 0], phases[:, 1])


def test_gaussian_table_has_the_right_law_and_is_what_apply_uses() -> None:
    dyn = parse_dynamics("gaussian:x+y:0.3")
    theta = dyn.sample(np.random.default_rng(0), 16)
    table = theta.reshape(16, TABLE_LENGTH, 2)
    assert abs(table.std() - 0.3) < 0.01 and abs(table.mean()) < 0.01
    lag = np.corrcoef(table[:, 1:, 0].ravel(), table[:, :-1, 0].ravel())[0, 1]
    assert abs(lag) < 0.05  # independent per step
    t = np.array([0, 1, 500, TABLE_LENGTH - 1])
    _, b = dyn.coefficients(theta, t, lead_ndim=2)
    np.testing.assert_array_equal(b, -table[:, t, :])


def test_random_walk_starts_at_zero_steps_with_sigma_and_stays_in_bounds() -> None:
    free = RandomWalk((0,), 0.05, 1e6)
    walk = free.sample(np.random.default_rng(0), 8).reshape(8, TABLE_LENGTH)
    np.testing.assert_array_equal(walk[:, 0], 0.0)
    assert abs(np.diff(walk, axis=1).std() - 0.05) < 0.002
    walled = RandomWalk((0,), 0.1, 0.25)
    walk = walled.sample(np.random.default_rng(1), 8).reshape(8, TABLE_LENGTH)
    assert np.all(np.abs(walk) <= 0.25) and np.abs(walk).max() > 0.24  # reaches the walls, never leaves
    assert np.all(np.abs(np.diff(walk, axis=1)) <= 1.0)  # a reflected step is no longer than the free one


@pytest.mark.parametrize("spec", ["gaussian:x:0.3", "randomwalk:x:0.05,0.5"])
def test_pre_drawn_tables_end_at_table_length(spec: str) -> None:
    dyn = parse_dynamics(spec)
    theta = dyn.sample(np.random.default_rng(0))
    dyn.apply(np.zeros(4), theta, TABLE_LENGTH - 1)
    with pytest.raises(ValueError, match="past the pre-drawn table of 1024 steps"):
        dyn.apply(np.zeros((3, 4)), theta, np.array([0, 1, TABLE_LENGTH]))
    with pytest.raises(ValueError, match="past the pre-drawn table"):
        dyn.apply(torch.zeros(4), torch.tensor(theta), torch.tensor(TABLE_LENGTH))


# ----------------------------------------------------------------------------- broadcasting


@pytest.mark.parametrize("dyn", FAMILIES, ids=EXAMPLES)
def test_batched_windows_equal_a_loop_over_the_batch(dyn: Dynamics) -> None:
    rng = np.random.default_rng(5)
    batch, steps = 3, 6
    commanded = rng.normal(size=(batch, steps, 7))
    theta = dyn.sample(rng, batch)
    t = np.arange(steps) + 40
    starts = np.array([0, 17, 300])[:, None] + np.arange(steps)  # per-window steps, shape (B, T)
    for tt in (t, starts):
        executed = dyn.apply(commanded, theta, tt)
        looped = np.stack([dyn.apply(commanded[i], theta[i], tt if tt.ndim == 1 else tt[i]) for i in range(batch)])
        np.testing.assert_allclose(executed, looped, rtol=0, atol=1e-15)
        as_torch = dyn.command_for(torch.tensor(executed), torch.tensor(theta), torch.tensor(tt))
        np.testing.assert_allclose(as_torch.numpy(), commanded, atol=1e-12)
    # one step per batch element: (B, A) with t of shape (B,) or a scalar
    np.testing.assert_allclose(
        dyn.apply(commanded[:, 0], theta, starts[:, 0]),
        np.stack([dyn.apply(commanded[i, 0], theta[i], starts[i, 0]) for i in range(batch)]),
        atol=1e-15,
    )


def test_coefficient_shapes() -> None:
    dyn = parse_dynamics("gaussian:x+y:0.3")
    rng = np.random.default_rng(0)
    one, batch = dyn.sample(rng), dyn.sample(rng, 4)
    assert dyn.coefficients(one, 3)[0].shape == (2,)
    assert dyn.coefficients(one, np.arange(5))[1].shape == (5, 2)
    assert dyn.coefficients(batch, 3)[1].shape == (4, 2)
    assert dyn.coefficients(batch, np.arange(5), lead_ndim=2)[1].shape == (4, 5, 2)
    k, b = dyn.coefficients(torch.tensor(batch, dtype=torch.float32), torch.arange(5), lead_ndim=2)
    assert isinstance(b, torch.Tensor) and b.dtype == torch.float32 and k.shape == (4, 5, 2)


# ----------------------------------------------------------------------------- sampling


@pytest.mark.parametrize("dyn", FAMILIES, ids=EXAMPLES)
def test_sample_shapes_and_reproducibility(dyn: Dynamics) -> None:
    one = dyn.sample(np.random.default_rng(11))
    many = dyn.sample(np.random.default_rng(11), 5)
    assert one.shape == (dyn.param_dim,) and many.shape == (5, dyn.param_dim)
    assert one.dtype == many.dtype == np.float64
    np.testing.assert_array_equal(many, dyn.sample(np.random.default_rng(11), 5))
    if dyn in RANDOM_FAMILIES:
        assert not np.array_equal(many, dyn.sample(np.random.default_rng(12), 5))
    else:
        np.testing.assert_array_equal(many, np.broadcast_to(many[:1], many.shape))


def test_affine_and_additive_samples_stay_in_range() -> None:
    affine = parse_dynamics("affine:x+y:k=U(0.5,1.5),b=U(-0.5,0.5)")
    theta = affine.sample(np.random.default_rng(0), 5000)
    k, b = theta[:, :2], theta[:, 2:]
    assert k.min() >= 0.5 and k.max() < 1.5 and k.min() < 0.51 and k.max() > 1.49
    assert b.min() >= -0.5 and b.max() < 0.5 and b.min() < -0.49 and b.max() > 0.49
    additive = parse_dynamics("additive:x:U(-1,0.25)")
    eps = additive.sample(np.random.default_rng(0), 5000)
    assert eps.min() >= -1 and eps.max() < 0.25 and eps.min() < -0.99 and eps.max() > 0.24
    fixed_k = parse_dynamics("affine:x:k=1.2,b=U(0,1)").sample(np.random.default_rng(0), 10)
    np.testing.assert_array_equal(fixed_k[:, 0], 1.2)


def test_fixed_families_sample_their_values() -> None:
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(parse_dynamics("additive:x+y:=0.3,-0.1").sample(rng), [0.3, -0.1])
    np.testing.assert_array_equal(parse_dynamics("affine:x:k=1.2,b=0.3").sample(np.random.default_rng(0)), [1.2, 0.3])
    np.testing.assert_array_equal(parse_dynamics("step:x:0,0.3@50").sample(np.random.default_rng(0)), [0, 0.3, 50])


# ----------------------------------------------------------------------------- sweeps


def test_sweep_grid_values_count_and_endpoints() -> None:
    grid = parse_sweep("additive:x:-1.0..1.0:13")
    assert len(grid) == 13 and all(isinstance(d, AdditiveFixed) and d.dims == (0,) for d in grid)
    values = [d.eps[0] for d in grid]
    assert values[0] == -1.0 and values[-1] == 1.0 and values[6] == 0.0
    np.testing.assert_allclose(values, np.linspace(-1, 1, 13), atol=1e-12)
    assert grid[6].spec == "additive:x:=0" and grid[9].spec == "additive:x:=0.5"
    precise = parse_sweep("additive:x:0.12345678901234567..1:3")  # ends stay exact despite the 12-digit rounding
    assert precise[0].eps == (0.12345678901234567,) and precise[-1].eps == (1.0,)
    assert [d.spec for d in parse_sweep("additive:x+y:=-0.5..0.5:3")] == [
        "additive:x+y:=-0.5,-0.5",
        "additive:x+y:=0,0",
        "additive:x+y:=0.5,0.5",
    ]


def test_sweep_over_one_number_of_any_family() -> None:
    ks = parse_sweep("affine:x:k=0.5..1.5:5,b=0.2")
    assert [(d.k_low, d.k_high, d.b_low) for d in ks] == [(v, v, 0.2) for v in (0.5, 0.75, 1.0, 1.25, 1.5)]
    assert [d.spec for d in parse_sweep("step:x:0,-0.5..0.5:3@50")] == [
        "step:x:0,-0.5@50",
        "step:x:0,0@50",
        "step:x:0,0.5@50",
    ]
    assert [d.sigma for d in parse_sweep("gaussian:x:0.1..0.3:3")] == [0.1, 0.2, 0.3]
    assert parse_sweep("additive:x+y:=0.3,-1..1:2")[0] == AdditiveFixed((0, 1), (0.3, -1.0))


def test_a_grid_gives_each_point_its_value_and_its_family() -> None:
    """The value is the number the grid wrote, for every family: exactly the one its family's spec shows."""
    for spec in ("additive:x:-1.0..1.0:21", "affine:x:k=0.5..1.5:5,b=U(-0.5,0.5)", "step:x:0,-0.5..0.5:3@50",
                 "additive:x+y:=0.3,-1..1:2", "gaussian:x:0.1..0.3:3"):
        points = parse_grid(spec)
        assert [d for _, d in points] == parse_sweep(spec)
        assert all(repr(v).removesuffix(".0") in d.spec for v, d in points)
    assert [v for v, _ in parse_grid("additive:x:-1.0..1.0:21")][:3] == [-1.0, -0.9, -0.8]


def test_a_grids_point_count_is_replaced_in_place() -> None:
    assert with_grid_points("additive:x:-1.0..1.0:21", 3) == "additive:x:-1.0..1.0:3"
    assert with_grid_points("affine:x:k=1,b=-1e-1..2.5E0:9", 4) == "affine:x:k=1,b=-1e-1..2.5E0:4"
    assert with_grid_points("step:x:0,-0.5..0.5:11@50", 2) == "step:x:0,-0.5..0.5:2@50"
    assert with_grid_points("additive:x:-1..1", 3) == "additive:x:-1..1"  # malformed: parse_grid names it


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("additive:x:U(-1,1)", "no grid"),
        ("additive:x:1..-1:5", "needs finite lo < hi"),
        ("additive:x:1..1:5", "needs finite lo < hi"),
        ("additive:x:-1..1:1", "expected 2 <= n <= 1001"),
        ("additive:x:-1..1:0", "expected 2 <= n <= 1001"),
        ("additive:x:-1..1", "malformed grid"),
        ("additive:x:-1..1:2.5", "malformed grid"),
        ("additive:x:a..b:3", "malformed grid"),
        ("affine:x:k=0.5..1.5:3,b=-1..1:3", "2 grids"),
        ("affine:x:k=-1..1:3,b=0", "expected k > 0"),
        ("additive:q:-1..1:3", "unknown action dimension 'q'"),
    ],
)
def test_sweep_rejects_bad_grids(spec: str, message: str) -> None:
    with pytest.raises(ValueError) as err:
        parse_sweep(spec)
    assert str(err.value).startswith(f"sweep spec {spec!r}: ")
    assert message in str(err.value)


# ----------------------------------------------------------------------------- errors


def test_unknown_dimension_message() -> None:
    with pytest.raises(ValueError) as err:
        parse_dynamics("additive:q:U(0,1)")
    assert str(err.value) == (
        "dynamics spec 'additive:q:U(0,1)': unknown action dimension 'q' "
        "(expected x, y, z, rx, ry, rz, gripper or an integer index)"
    )


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        (
            "foo:x:1",
            "unknown family 'foo' (expected none, additive, affine, gaussian, powerlaw, sinusoid, randomwalk or step)",
        ),
        ("", "unknown family ''"),
        ("none:x", "'none' takes no dims or parameters"),
        ("additive:x", "expected 'additive:<dims>:<parameters>', e.g. 'additive:x:U(-0.5,0.5)'"),
        ("additive::U(0,1)", "no action dimensions"),
        ("additive:-1:U(0,1)", "unknown action dimension '-1'"),
        ("additive:x+x:U(0,1)", "repeat a dimension"),
        ("additive:x:0.3", "expected 'U(lo,hi)' or '=v' (one value per dim)"),
        ("additive:x:U(1,0)", "needs lo < hi"),
        ("additive:x:U(0.5,0.5)", "needs lo < hi"),
        ("additive:x:U(a,1)", "eps lo 'a' is not a number"),
        ("additive:x+y:=0.3", "expected 2 values after '=' (one per dim in 'x+y'), got '0.3'"),
        ("additive:x:=nan", "eps 'nan' is not finite"),
        ("affine:x:k=U(-0.5,1.5),b=0", "admits k <= 0 (expected k > 0"),
        ("affine:x:k=0,b=0", "admits k <= 0"),
        ("affine:x:b=0,k=1", "expected 'k=<number or U(lo,hi)>,b=<number or U(lo,hi)>'"),
        ("gaussian:x:-1", "expected sigma > 0"),
        ("gaussian:x:abc", "sigma 'abc' is not a number"),
        ("gaussian:x:inf", "sigma 'inf' is not finite"),
        ("powerlaw:x:0.2", "expected 2 numbers 'c,p', got '0.2'"),
        ("sinusoid:x:0.3,0", "expected a period > 0"),
        ("sinusoid:x:0.3", "expected 'A,period' or 'A,period,phase'"),
        ("randomwalk:x:0.1,0", "expected both > 0"),
        ("step:x:0,1", "expected 'before,after@t0'"),
        ("step:x:0,1@-3", "t0 '-3' is not an integer step >= 0"),
        ("step:x:0,1@2.5", "t0 '2.5' is not an integer step >= 0"),
    ],
)
def test_malformed_specs_name_the_wrong_part(spec: str, message: str) -> None:
    with pytest.raises(ValueError) as err:
        parse_dynamics(spec)
    assert str(err.value).startswith(f"dynamics spec {spec!r}: ")
    assert message in str(err.value)


def test_direct_construction_is_validated() -> None:
    with pytest.raises(ValueError, match="needs lo < hi"):
        Additive((0,), 1.0, 0.0)
    with pytest.raises(ValueError, match="repeat a dimension"):
        Gaussian((1, 1), 0.3)
    with pytest.raises(ValueError, match="expected one per dim"):
        AdditiveFixed((0, 1), (0.3,))
    with pytest.raises(ValueError, match="expected an integer step >= 0"):
        Step((0,), 0.0, 1.0, 2.5)  # type: ignore[arg-type]


def test_bad_calls_are_explained() -> None:
    dyn = parse_dynamics("additive:rz:=0.1")
    with pytest.raises(ValueError, match=r"acts on action dims \(5,\) but the actions have 4 dims"):
        dyn.apply(np.zeros(4), np.array([0.1]), 0)
    with pytest.raises(ValueError, match=r"theta has shape \(2,\) \(expected \(1,\) or \(batch, 1\)\)"):
        dyn.apply(np.zeros(6), np.zeros(2), 0)
    with pytest.raises(ValueError, match="does not fit actions of shape"):
        dyn.apply(np.zeros((3, 6)), np.zeros((2, 1)), 0)
    with pytest.raises(ValueError, match="more axes than the 0 leading axes"):
        dyn.apply(np.zeros(6), np.zeros(1), np.arange(3))
    with pytest.raises(ValueError, match="does not fit actions of shape"):
        dyn.apply(np.zeros((2, 6)), np.zeros(1), np.arange(3))
    with pytest.raises(ValueError, match="needs actions with a batch axis"):
        dyn.apply(np.zeros(6), np.zeros((2, 1)), 0)
    with pytest.raises(ValueError, match="expected integer steps"):
        dyn.apply(np.zeros(6), np.zeros(1), 1.0)
    with pytest.raises(ValueError, match="expected t >= 0"):
        dyn.apply(torch.zeros(6), torch.zeros(1), torch.tensor([-1]))
    affine = parse_dynamics("affine:x:k=1,b=0")
    with pytest.raises(ValueError, match="k = 0"):
        affine.command_for(np.ones(4), np.array([0.0, 0.0]), 0)
    with pytest.raises(ValueError, match="size"):
        affine.sample(np.random.default_rng(0), -1)
    assert math.isfinite(affine.command_for(np.ones(4), np.array([2.0, 0.0]), 0)[0])


def test_the_gripper_is_the_last_action_dimension_on_any_simulator() -> None:
    dyn = parse_dynamics("affine:gripper:k=0.5,b=0.25")
    assert dyn.dims == (-1,) and dyn.spec == "affine:gripper:k=0.5,b=0.25"
    assert parse_dynamics("additive:x+gripper:U(-0.5,0.5)").spec == "additive:x+gripper:U(-0.5,0.5)"
    theta = dyn.sample(np.random.default_rng(0))
    for action_dim in (4, 7):  # Meta-World's x, y, z, gripper; LIBERO's x, y, z, rx, ry, rz, gripper
        commanded = np.linspace(-1, 1, action_dim)
        executed = dyn.apply(commanded, theta, 0)
        np.testing.assert_allclose(executed[:-1], commanded[:-1])
        np.testing.assert_allclose(executed[-1], 0.5 * commanded[-1] + 0.25)
        np.testing.assert_allclose(dyn.command_for(executed, theta, 0), commanded)
    torch_executed = dyn.apply(torch.zeros(2, 4), torch.as_tensor(theta), 0)
    assert torch_executed[:, -1].tolist() == [0.25, 0.25] and torch_executed[:, :-1].abs().sum() == 0
    with pytest.raises(ValueError, match="or the gripper is one of the others"):
        parse_dynamics("additive:3+gripper:=0.1,0.2").apply(np.zeros(4), np.array([0.1, 0.2]), 0)
    assert parse_dynamics("additive:3+gripper:=0.1,0.2").apply(np.zeros(7), np.array([0.1, 0.2]), 0)[[3, 6]].tolist() \
        == [-0.1, -0.2]


# ----------------------------------------------------------------------------- composites


def test_a_composite_is_its_parts_each_on_its_dims() -> None:
    bias, grip = parse_dynamics("additive:x:U(-0.5,0.5)"), parse_dynamics("affine:gripper:k=U(0.5,1.5),b=U(-0.5,0.5)")
    both = parse_dynamics(f"{bias.spec}&{grip.spec}")
    assert both == Composite(parts=(bias, grip)) == compose(bias, compose(grip))
    assert (both.dims, both.param_dim, both.constant, both.table_length) == ((0, -1), 3, True, None)
    # Its draws are the parts' draws, one after the other, from the same generator.
    rng, again = np.random.default_rng(4), np.random.default_rng(4)
    theta = both.sample(rng, 6)
    np.testing.assert_array_equal(theta, np.concatenate([bias.sample(again, 6), grip.sample(again, 6)], axis=1))
    commanded = np.random.default_rng(5).normal(size=(6, 3, 4))  # Meta-World's x, y, z, gripper
    t = np.arange(3)
    expected = grip.apply(bias.apply(commanded, theta[:, :1], t), theta[:, 1:], t)
    np.testing.assert_array_equal(both.apply(commanded, theta, t), expected)
    np.testing.assert_allclose(both.command_for(expected, theta, t), commanded, atol=1e-12)
    # A time-varying part makes the composite time-varying, with its table's limit.
    drift = parse_dynamics("gaussian:x:0.3&step:y:0,0.3@50")
    assert not drift.constant and drift.table_length == TABLE_LENGTH
    assert compose(parse_dynamics("none"), bias) == bias and isinstance(compose(), NoDynamics)


def test_a_grid_in_a_composite_varies_its_part_only() -> None:
    cells = parse_grid("additive:x:-0.5..0.5:3&affine:gripper:k=0.5,b=0")
    assert [(v, c.spec) for v, c in cells] == [
        (-0.5, "additive:x:=-0.5&affine:gripper:k=0.5,b=0"), (0.0, "additive:x:=0&affine:gripper:k=0.5,b=0"),
        (0.5, "additive:x:=0.5&affine:gripper:k=0.5,b=0")]
    gains = parse_grid("additive:x:U(-0.5,0.5)&affine:gripper:k=0.5..1.5:2,b=0")
    assert [c.spec for _, c in gains] == ["additive:x:U(-0.5,0.5)&affine:gripper:k=0.5,b=0",
                                          "additive:x:U(-0.5,0.5)&affine:gripper:k=1.5,b=0"]


@pytest.mark.parametrize(("spec", "match"), [
    ("additive:x:U(-0.5,0.5)&affine:x:k=1,b=0", r"both act on dim x .*on a shared dim their order would matter"),
    ("none&additive:x:U(0,1)", "'none' cannot be part of a composite"),
    ("additive:x:U(0,1)&", r"unknown family ''.*a composite is '<spec>&<spec>'"),
    ("additive:x:U(0,1)&affine:y:k=0,b=0", r"admits k <= 0"),
])
def test_a_bad_composite_names_its_part(spec: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        parse_dynamics(spec)
