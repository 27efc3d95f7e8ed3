"""The paper's claims and numbers, judged on hand-made cell counts: each rule both ways."""

import math

import pytest

from icadapt.claims import (
    INCONCLUSIVE,
    MET,
    NOT_MET,
    NOT_REPRODUCED,
    REPRODUCED,
    CellCounts,
    ClaimBinding,
    Evaluated,
    beats,
    does_not_beat,
    judge_target,
    red_range,
)
from icadapt.errors import InputError
from icadapt.metrics import SuccessRate
from icadapt.papernumbers import PaperNumber
from icadapt.red import red_from_counts

GRID = [-1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0]


def curve(rates: list[float], n: int = 100, delta: float | None = 0.5, grid: list[float] = GRID) -> Evaluated:
    """A finished sweep, with the RED its sweep would have recorded (`icadapt.results.write_red`)."""
    cells = tuple(CellCounts(f"additive:x:={v:g}", v, round(r * n), n) for v, r in zip(grid, rates))
    try:
        red = None if delta is None else red_from_counts(grid, [c.successes for c in cells], [n] * len(grid), delta)
    except ValueError:  # undefined: no in-distribution success
        red = None
    return Evaluated(cells, delta, red=red)


def flat(rate: float, n: int = 100, delta: float | None = 0.5) -> Evaluated:
    return curve([rate] * len(GRID), n, delta)


@pytest.mark.parametrize(("a", "b", "outcome"), [
    (SuccessRate(18, 20), SuccessRate(1, 20), REPRODUCED),        # intervals separate the claimed way
    (SuccessRate(1, 20), SuccessRate(18, 20), NOT_REPRODUCED),    # they separate the other way
    (SuccessRate(200, 400), SuccessRate(200, 400), NOT_REPRODUCED),  # precise enough to rule out 10 points
    (SuccessRate(0, 1), SuccessRate(0, 1), INCONCLUSIVE),         # a smoke budget decides nothing
    (SuccessRate(6, 10), SuccessRate(3, 10), INCONCLUSIVE),
])
def test_beats_separates_rules_out_or_abstains(a, b, outcome):
    assert beats(a, b) == outcome


def test_does_not_beat_swaps_the_decisive_outcomes():
    assert does_not_beat(SuccessRate(200, 400), SuccessRate(200, 400)) == REPRODUCED
    assert does_not_beat(SuccessRate(18, 20), SuccessRate(1, 20)) == NOT_REPRODUCED
    assert does_not_beat(SuccessRate(0, 1), SuccessRate(0, 1)) == INCONCLUSIVE


def history_claim(worse=("no-past-actions", "no-past-obs")) -> ClaimBinding:
    return ClaimBinding.parse("history-needs-obs-and-actions",
                              {"sweep": "additive", "policy": "full", "worse": list(worse), "abs_eps": [0.2, 0.5]},
                              "test")


def test_history_claim_reproduced_when_the_full_method_beats_both_ablations_where_adaptation_is_needed():
    results = {"additive": {"full": flat(0.6), "no-past-actions": flat(0.05), "no-past-obs": flat(0.1)}}
    verdict = history_claim().judge(results)
    assert verdict.outcome == REPRODUCED
    # Only 0.25 and 0.5 on each side lie in 0.2 <= |eps| <= 0.5: 4 cells of 100 episodes.
    assert "on 0.2 ≤ |eps| ≤ 0.5: full 240/400 (60%)" in verdict.evidence


def test_history_claim_not_reproduced_when_one_ablation_does_as_well():
    results = {"additive": {"full": flat(0.6), "no-past-actions": flat(0.05), "no-past-obs": flat(0.6)}}
    assert history_claim().judge(results).outcome == NOT_REPRODUCED


def test_a_claim_with_no_cell_in_its_range_or_a_missing_policy_is_inconclusive():
    coarse = {name: curve([0.9, 0.1, 0.9], grid=[-1.0, 0.0, 1.0]) for name in ("full", "no-past-actions", "no-past-obs")}
    verdict = history_claim().judge({"additive": coarse})
    assert verdict.outcome == INCONCLUSIVE and "no cell with 0.2 ≤ |eps| ≤ 0.5" in verdict.evidence
    verdict = history_claim().judge({"additive": {"full": flat(0.6)}})
    assert verdict.outcome == INCONCLUSIVE and "no-past-actions on additive" in verdict.evidence


def partial(result: Evaluated, keep) -> Evaluated:
    """``result`` as a sweep still running: only the cells whose grid value ``keep`` accepts are in."""
    cells = tuple(c for c in result.cells if keep(c.value))
    return Evaluated(cells, result.delta, tuple((c.label, c.value) for c in result.cells if not keep(c.value)))


def test_a_partial_sweep_is_judged_when_the_cells_a_claim_pools_are_all_in():
    results = {"additive": {"full": flat(0.6), "no-past-actions": flat(0.05), "no-past-obs": flat(0.1)}}
    inside_only = {n: partial(e, lambda v: abs(v) <= 0.5) for n, e in results["additive"].items()}
    assert not inside_only["full"].complete
    assert history_claim().judge({"additive": inside_only}) == history_claim().judge(results)
    # One pooled cell (eps = 0.25) of one ablation still to run: no verdict on the cells so far.
    inside_only["no-past-obs"] = partial(results["additive"]["no-past-obs"], lambda v: v != 0.25)
    verdict = history_claim().judge({"additive": inside_only})
    assert verdict.outcome == INCONCLUSIVE
    assert verdict.evidence == "cells it needs not evaluated (yet): no-past-obs on additive (1 cell)"


# The paper's Fig. 3 shape: A (delta 0.5) holds its level to |eps| = 0.75 and B (delta 1) falls right past 1.
A_RATES = [0.0, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.0]
B_RATES = [0.0, 0.0, 0.4, 0.4, 0.4, 0.4, 0.4, 0.0, 0.0, 0.0, 0.0]
B_GRID = [-1.5, -1.25, -1.0, -0.5, 0.0, 0.5, 1.0, 1.25, 1.5, 1.75, 2.0]


def range_claim() -> ClaimBinding:
    return ClaimBinding.parse("wider-range-no-further", {"sweep": "additive", "narrow": "A", "wide": "B"}, "test")


def test_red_range_is_the_bootstrap_interval_around_the_point_estimate():
    point, low, high = red_range(curve(A_RATES, n=200))
    assert low <= point <= high
    boot = red_from_counts(GRID, [round(r * 200) for r in A_RATES], [200] * len(GRID), 0.5).bootstrap
    assert (low, high) == (boot.mean.low, boot.mean.high)  # one computation, in icadapt.red
    assert point == pytest.approx(0.75)  # crosses 20% halfway between 0.75 and 1.0 on both sides
    assert red_range(flat(0.0)) is None  # no in-distribution success: RED is undefined
    assert red_range(flat(0.5, delta=None)) is None
    assert math.isinf(red_range(flat(0.5))[2])  # never falls inside the grid: only a lower bound
    # Almost no success anywhere (fig3's paper-recipe policies on pick-place, 20 episodes per cell): the
    # range is ordered and spans zero, so two such policies cannot "separate".
    grid = [-1.5 + 0.25 * i for i in range(13)]
    sparse = curve([0, 0, 0, 0, 0, 4 / 20, 6 / 20, 1 / 20, 0, 0, 0, 0, 0], n=20, grid=grid)
    point, low, high = red_range(sparse)
    assert low <= point <= high and low == 0.0


def test_red_is_what_the_finished_sweep_recorded_and_a_running_one_has_none():
    a = curve(A_RATES, n=200)
    with pytest.raises(InputError, match="with 4 cells missing"):
        Evaluated(a.cells[:5], a.delta, tuple((c.label, c.value) for c in a.cells[5:]), a.red)
    with pytest.raises(InputError, match="against its delta 1.0; got one against 0.5"):
        Evaluated(a.cells, 1.0, red=a.red)
    running = partial(a, lambda v: v <= 0.5)
    results = {"additive": {"A": running, "B": curve(B_RATES, n=200, delta=1.0, grid=B_GRID)}}
    verdict = range_claim().judge(results)
    assert verdict.outcome == INCONCLUSIVE and "not evaluated (yet): A on additive (2 cells)" in verdict.evidence


def test_range_claim_reproduced_when_the_wide_policy_extrapolates_less_relative_to_its_range():
    results = {"additive": {"A": curve(A_RATES, n=200), "B": curve(B_RATES, n=200, delta=1.0, grid=B_GRID)}}
    verdict = range_claim().judge(results)
    assert verdict.outcome == REPRODUCED
    assert "RED A (delta 0.5) 75%" in verdict.evidence and "RED B (delta 1) 12%" in verdict.evidence


def test_range_claim_not_reproduced_when_the_wide_policy_extrapolates_further():
    narrow = curve([0.0, 0.0, 0.4, 0.4, 0.4, 0.4, 0.4, 0.0, 0.0], n=200)  # RED 0: falls right past 0.5
    wide = curve([0.4] * 8 + [0.4, 0.4, 0.0], n=200, delta=1.0, grid=B_GRID)  # holds to 1.75: RED 75%
    assert range_claim().judge({"additive": {"A": narrow, "B": wide}}).outcome == NOT_REPRODUCED


def fig5_claim() -> ClaimBinding:
    return ClaimBinding.parse("longer-history-two-variable", {
        "single": {"sweeps": ["additive"], "short": "K1", "long": "K8"},
        "two": {"sweeps": ["affine-k0.5", "affine-k1.5"], "short": "K1-affine", "long": "K8-affine"},
    }, "test")


def test_history_length_claim_both_ways():
    good = {"additive": {"K1": flat(0.5, n=200), "K8": flat(0.48, n=200)},
            "affine-k0.5": {"K1-affine": flat(0.1), "K8-affine": flat(0.6)},
            "affine-k1.5": {"K1-affine": flat(0.2), "K8-affine": flat(0.5)}}
    assert fig5_claim().judge(good).outcome == REPRODUCED
    helps_everywhere = {**good, "additive": {"K1": flat(0.1), "K8": flat(0.6)}}
    assert fig5_claim().judge(helps_everywhere).outcome == NOT_REPRODUCED


def test_paper_numbers_are_measured_where_the_recipe_says():
    schedules = Evaluated((CellCounts("gaussian:x:0.3", None, 9, 20), CellCounts("powerlaw:x:-0.2,0.25", None, 1, 20)))
    results = {"schedules": {"A": schedules}, "additive": {"A": flat(0.4, n=20)}}
    gaussian = PaperNumber("gaussian", "schedules", "A", "cell", 0.467, "q", cell="gaussian:x:0.3")
    assert gaussian.measure(results) == ("9/20 (45%) [26, 66]", "yes")
    power = PaperNumber("power law", "schedules", "A", "cell", 0.551, "q", cell="powerlaw:x:-0.2,0.25")
    assert power.measure(results)[1] == "no"
    # In distribution: the 5 cells with |eps| <= 0.5 of 20 episodes each.
    inside = PaperNumber("A in distribution", "additive", "A", "in_distribution", 0.4, "q")
    assert inside.measure(results) == ("40/100 (40%) [31, 50]", "yes")
    assert PaperNumber("x", "additive", "B", "red", 0.2, "q").measure(results) == ("not evaluated", "—")
    # A sweep still running: in distribution needs only |eps| <= 0.5, RED needs every cell.
    running = {"additive": {"A": partial(flat(0.4, n=20), lambda v: abs(v) <= 0.5)}}
    assert inside.measure(running) == ("40/100 (40%) [31, 50]", "yes")
    red = PaperNumber("x", "additive", "A", "red", 0.55, "q")
    assert red.measure(running) == ("not evaluated (yet): 4 of its cells", "—")
    running = {"schedules": {"A": Evaluated(schedules.cells[:1], missing=(("powerlaw:x:-0.2,0.25", None),))}}
    assert gaussian.measure(running)[1] == "yes" and power.measure(running)[0].startswith("not evaluated (yet)")


def test_claim_and_number_tables_are_checked_key_by_key():
    with pytest.raises(ValueError, match="unknown claim 'history'; known claims"):
        ClaimBinding.parse("history", {}, "fig4.toml [claims.history]")
    with pytest.raises(ValueError, match=r"\[claims.randomization-needed\]: missing \['abs_eps'\]; expected the keys"):
        ClaimBinding.parse("randomization-needed", {"sweep": "s", "policy": "a", "worse": ["b"]},
                           "[claims.randomization-needed]")
    with pytest.raises(ValueError, match=r"abs_eps: expected \[lo, hi\]"):
        ClaimBinding.parse("randomization-needed", {"sweep": "s", "policy": "a", "worse": ["b"], "abs_eps": [0.2]}, "c")
    with pytest.raises(ValueError, match="metric must be one of"):
        PaperNumber.parse({"what": "w", "sweep": "s", "policy": "p", "metric": "mean", "value": 0.4, "quote": "q"}, "p")
    with pytest.raises(ValueError, match="unknown PaperNumber field 'policyy'"):
        PaperNumber.parse({"policyy": "p"}, "p")
    number = {"what": "w", "sweep": "s", "policy": "p", "metric": "red", "value": 0.4, "quote": "q"}
    with pytest.raises(ValueError, match=r"p.value: expected float, got str '0.4'"):
        PaperNumber.parse({**number, "value": "0.4"}, "p")
    with pytest.raises(ValueError, match=r"p: missing \['quote'\]; expected the keys"):
        PaperNumber.parse({k: v for k, v in number.items() if k != "quote"}, "p")
    assert PaperNumber.parse(number, "p").value == 0.4


@pytest.mark.parametrize(("low", "high", "outcome"), [
    (0.69, 1.13, MET),            # the interval's lower bound reaches the target
    (0.40, 1.11, INCONCLUSIVE),   # the value does (0.80), its interval does not
    (0.0, 0.11, NOT_MET),         # even the upper bound falls short
    (0.55, 0.55, MET),            # at the target is meeting it
])
def test_a_target_is_judged_on_the_interval_not_the_value(low, high, outcome):
    assert judge_target(low, high, 0.55) == outcome
