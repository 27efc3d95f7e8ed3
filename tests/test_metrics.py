import json
import math
from pathlib import Path

import numpy as np
import pytest

from icadapt.errors import InputError
from icadapt.metrics import SuccessRate, wilson_interval
from icadapt.red import (
    REDResult,
    SideRED,
    format_mean,
    format_red,
    format_side,
    in_distribution_mean,
    red_bootstrap,
    red_from_counts,
    relative_extrapolation_distance,
)

# ---------------------------------------------------------------- Wilson intervals


@pytest.mark.parametrize(
    ("successes", "episodes", "expected"),
    [
        (0, 10, (0.0, 0.2775)),
        (5, 10, (0.2366, 0.7634)),
        (10, 10, (0.7225, 1.0)),
        (17, 20, (0.6396, 0.9476)),
        (1, 1, (0.2065, 1.0)),
    ],
)
def test_wilson_known_values(successes, episodes, expected):
    lo, hi = wilson_interval(successes, episodes)
    assert lo == pytest.approx(expected[0], abs=1e-4)
    assert hi == pytest.approx(expected[1], abs=1e-4)


def test_wilson_bounds_exact_at_extremes_and_symmetric():
    assert wilson_interval(0, 7)[0] == 0.0
    assert wilson_interval(7, 7)[1] == 1.0
    # where round-off would land just inside: 100/100 computes 0.9999999999999999
    assert all(wilson_interval(n, n)[1] == 1.0 and wilson_interval(0, n)[0] == 0.0 for n in range(1, 1001))
    lo, hi = wilson_interval(3, 11)
    lo2, hi2 = wilson_interval(8, 11)
    assert lo == pytest.approx(1 - hi2)
    assert hi == pytest.approx(1 - lo2)


def test_wilson_no_episodes_is_whole_unit_interval():
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_wilson_monotone_in_successes_and_narrows_with_episodes():
    n = 30
    bounds = [wilson_interval(s, n) for s in range(n + 1)]
    lows = [b[0] for b in bounds]
    highs = [b[1] for b in bounds]
    assert all(a < b for a, b in zip(lows, lows[1:]))
    assert all(a < b for a, b in zip(highs, highs[1:]))
    for s, (lo, hi) in enumerate(bounds):
        assert 0.0 <= lo <= s / n <= hi <= 1.0
    widths = []
    for m in (10, 40, 160):
        lo, hi = wilson_interval(m // 2, m)
        widths.append(hi - lo)
    assert widths[0] > widths[1] > widths[2]
    # A larger z means a wider interval.
    lo90, hi90 = wilson_interval(5, 10, z=1.645)
    lo95, hi95 = wilson_interval(5, 10)
    assert lo95 < lo90 and hi90 < hi95


def test_wilson_accepts_numpy_integers():
    assert wilson_interval(np.int64(5), np.int32(10)) == pytest.approx((0.2366, 0.7634), abs=1e-4)


@pytest.mark.parametrize(
    ("successes", "episodes", "z", "error", "match"),
    [
        (11, 10, 1.96, ValueError, "0 <= successes <= episodes"),
        (-1, 10, 1.96, ValueError, "0 <= successes <= episodes"),
        (0, -1, 1.96, ValueError, "episodes must be >= 0"),
        (1, 2, 0.0, ValueError, "z must be"),
        (1, 2, math.nan, ValueError, "z must be"),
        (1.5, 2, 1.96, TypeError, "successes must be an integer"),
        (1, 2.0, 1.96, TypeError, "episodes must be an integer"),
        (True, 2, 1.96, TypeError, "bool"),
    ],
)
def test_wilson_rejects_bad_input(successes, episodes, z, error, match):
    with pytest.raises(error, match=match):
        wilson_interval(successes, episodes, z)


# ---------------------------------------------------------------- SuccessRate


def test_success_rate_properties_and_str():
    sr = SuccessRate(17, 20)
    assert sr.rate == 0.85
    assert sr.interval == wilson_interval(17, 20)
    assert str(sr) == "85.0% [64.0, 94.8] (17/20)"


def test_success_rate_without_episodes():
    sr = SuccessRate(0, 0)
    assert math.isnan(sr.rate)
    assert sr.interval == (0.0, 1.0)
    assert str(sr) == "n/a (0/0)"


def test_success_rate_validates():
    with pytest.raises(ValueError, match="0 <= successes <= episodes"):
        SuccessRate(3, 2)


# ---------------------------------------------------------------- in-distribution mean


def test_in_distribution_mean_uses_only_training_range():
    # The o.o.d. cells (|eps| > 0.5) have rate 1.0; they must not leak into S_in.
    eps = [-1.0, -0.75, -0.5, 0.0, 0.5, 0.75, 1.0]
    rate = [1.0, 1.0, 0.2, 0.6, 0.4, 1.0, 1.0]
    assert in_distribution_mean(eps, rate, 0.5) == pytest.approx(0.4)


def test_in_distribution_mean_tolerates_float_grid_roundoff():
    # 0.1 * 3 = 0.30000000000000004 must still count as inside delta = 0.3.
    eps = [0.1 * k for k in range(-4, 5)]
    rate = [0.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.0]
    assert in_distribution_mean(eps, rate, 0.3) == pytest.approx(0.5)


def test_in_distribution_mean_needs_a_cell_in_range():
    with pytest.raises(ValueError, match=r"no grid cell lies in the training range \|eps\| <= 0.5"):
        in_distribution_mean([-1.0, 1.0], [0.5, 0.5], 0.5)


# ---------------------------------------------------------------- RED


def _policy_a_curve():
    # delta 0.5, S_in 0.4, threshold 0.2; crossing between 0.7 (0.35) and 0.8 (0.15):
    # 0.7 + (0.35 - 0.2) / (0.35 - 0.15) * 0.1 = 0.775 -> RED (0.775 - 0.5) / 0.5 = 0.55.
    eps = [-1.0, -0.9, -0.8, -0.7, -0.6, -0.5, -0.25, 0.0, 0.25, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
    rate = [0.0, 0.05, 0.15, 0.35, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.35, 0.15, 0.05, 0.0]
    return eps, rate


def test_red_policy_a_is_55_percent():
    eps, rate = _policy_a_curve()
    res = relative_extrapolation_distance(eps, rate, 0.5)
    assert res.s_in == pytest.approx(0.4)
    assert res.threshold == pytest.approx(0.2)
    assert res.delta == 0.5
    for side in (res.negative, res.positive):
        assert side.eps50 == pytest.approx(0.775)
        assert side.red == pytest.approx(0.55)
        assert side.lower_bound is False
    assert res.mean == pytest.approx(0.55)
    assert res.lower_bound is False


def test_red_policy_b_is_20_percent():
    # delta 1.0, S_in 0.4; crossing between 1.0 (0.4) and 1.25 (0.15):
    # 1.0 + 0.2 / 0.25 * 0.25 = 1.2 -> RED 0.2.
    eps = [-1.5, -1.25, -1.0, -0.5, 0.0, 0.5, 1.0, 1.25, 1.5]
    rate = [0.0, 0.15, 0.4, 0.4, 0.4, 0.4, 0.4, 0.15, 0.0]
    res = relative_extrapolation_distance(eps, rate, 1.0)
    assert res.negative.eps50 == pytest.approx(1.2)
    assert res.positive.eps50 == pytest.approx(1.2)
    assert res.mean == pytest.approx(0.2)


def test_red_is_independent_of_input_order():
    eps, rate = _policy_a_curve()
    perm = np.random.default_rng(0).permutation(len(eps))
    shuffled = relative_extrapolation_distance(np.asarray(eps)[perm], np.asarray(rate)[perm], 0.5)
    assert shuffled == relative_extrapolation_distance(eps, rate, 0.5)


def test_red_asymmetric_curve_by_hand():
    # delta 0.5, in-distribution cells -0.5, 0, 0.5 with rates 0.6, 0.8, 0.7 -> S_in 0.7,
    # threshold 0.35.
    # Negative side: -0.5 (0.6) -> -0.75 (0.5) -> -1.0 (0.1): crossing between 0.75 and 1.0
    #   at 0.75 + (0.5 - 0.35) / (0.5 - 0.1) * 0.25 = 0.84375 -> red 0.6875.
    # Positive side: 0.5 (0.7) -> 0.75 (0.3): crossing at 0.5 + 0.35 / 0.4 * 0.25 = 0.71875
    #   -> red 0.4375.
    eps = [-1.0, -0.75, -0.5, 0.0, 0.5, 0.75, 1.0]
    rate = [0.1, 0.5, 0.6, 0.8, 0.7, 0.3, 0.0]
    res = relative_extrapolation_distance(eps, rate, 0.5)
    assert res.s_in == pytest.approx(0.7)
    assert res.negative == SideRED(eps50=pytest.approx(0.84375), red=pytest.approx(0.6875), lower_bound=False,
                                   bracket=(0.75, 1.0), red_bracket=(0.5, 1.0))
    assert res.positive == SideRED(eps50=pytest.approx(0.71875), red=pytest.approx(0.4375), lower_bound=False,
                                   bracket=(0.5, 0.75), red_bracket=(0.0, 0.5))
    assert res.red_bracket == (0.25, 0.75)
    assert res.mean == pytest.approx((0.6875 + 0.4375) / 2)


def test_red_ignores_recovery_after_first_crossing():
    eps = [-0.5, 0.0, 0.5, 0.75, 1.0, 1.25]
    rate = [0.4, 0.4, 0.4, 0.1, 0.4, 0.4]
    res = relative_extrapolation_distance(eps, rate, 0.5)
    # 0.5 + (0.4 - 0.2) / (0.4 - 0.1) * 0.25
    assert res.positive.eps50 == pytest.approx(0.5 + 0.2 / 0.3 * 0.25)
    assert res.positive.lower_bound is False


def test_red_lower_bound_when_never_below_threshold():
    eps = [-1.0, -0.5, 0.0, 0.5, 0.75, 1.0]
    rate = [0.1, 0.4, 0.4, 0.4, 0.3, 0.25]
    res = relative_extrapolation_distance(eps, rate, 0.5)
    # Never below inside the grid: the crossing lies somewhere past the last cell.
    assert res.positive == SideRED(eps50=1.0, red=1.0, lower_bound=True, bracket=(1.0, math.inf),
                                   red_bracket=(1.0, math.inf))
    assert res.negative.lower_bound is False
    assert res.lower_bound is True
    d = res.to_dict()
    # JSON has no infinity: an unbounded end is null.
    assert d["positive"] == {"eps50": 1.0, "red": 1.0, "lower_bound": True, "bracket": [1.0, None],
                             "red_bracket": [1.0, None]}
    assert d["lower_bound"] is True
    assert d["mean"] == pytest.approx(res.mean)
    assert set(d) == {"s_in", "threshold", "delta", "negative", "positive", "mean", "lower_bound", "red_bracket"}
    assert REDResult.from_dict(json.loads(json.dumps(d))) == res


def test_red_rate_equal_to_threshold_is_not_below():
    # S_in = mean(0.4, 0.4, 0.4) may round to 0.4000000000000001; 0.2 must still count as "at".
    eps = [-0.5, 0.0, 0.5, 1.0, 1.5]
    rate = [0.4, 0.4, 0.4, 0.2, 0.0]
    res = relative_extrapolation_distance(eps, rate, 0.5)
    # The crossing lies between 1.0 (0.2, at threshold) and 1.5 (0.0): exactly at 1.0.
    assert res.positive.eps50 == pytest.approx(1.0)


def test_red_clamps_to_zero_when_failing_at_the_training_edge():
    # The edge cell itself is below threshold: the crossing lies inside the training range.
    eps = [-1.0, -0.5, 0.0, 0.5, 1.0]
    rate = [0.0, 0.1, 0.9, 0.8, 0.0]
    res = relative_extrapolation_distance(eps, rate, 0.5)
    assert res.s_in == pytest.approx(0.6)
    assert res.negative == SideRED(eps50=0.5, red=0.0, lower_bound=False, bracket=(0.5, 0.5), red_bracket=(0.0, 0.0))
    # Positive: 0.5 (0.8) -> 1.0 (0.0), threshold 0.3 -> 0.5 + 0.5/0.8 * 0.5.
    assert res.positive.eps50 == pytest.approx(0.5 + 0.5 / 0.8 * 0.5)


def test_red_grid_without_point_at_delta_starts_from_last_inside_cell():
    # delta 0.5 but the grid has 0.4 and 0.8: S_in over -0.4, 0, 0.4 = 0.5, threshold 0.25.
    # Positive: 0.4 (0.5) -> 0.8 (0.0): crossing at 0.4 + 0.25 / 0.5 * 0.4 = 0.6 -> red 0.2.
    # Negative: -0.4 (0.5) -> -0.8 (0.4) -> -1.2 (0.0): 0.8 + 0.15 / 0.4 * 0.4 = 0.95 -> red 0.9.
    eps = [-1.2, -0.8, -0.4, 0.0, 0.4, 0.8]
    rate = [0.0, 0.4, 0.5, 0.5, 0.5, 0.0]
    res = relative_extrapolation_distance(eps, rate, 0.5)
    assert res.positive.eps50 == pytest.approx(0.6)
    assert res.positive.red == pytest.approx(0.2)
    assert res.negative.eps50 == pytest.approx(0.95)
    assert res.negative.red == pytest.approx(0.9)


def test_red_crossing_inside_training_range_is_clamped():
    # S_in = (0.9 + 0.9 + 0.5) / 3, threshold 23/60 ~ 0.3833. Start 0.4 (0.5) -> 0.8 (0.0):
    # the interpolated crossing 0.4 + (0.5 - 0.3833) / 0.5 * 0.4 ~ 0.493 lies inside
    # delta = 0.5, so eps50 is clamped to delta.
    eps = [-0.4, 0.0, 0.4, 0.8]
    rate = [0.9, 0.9, 0.5, 0.0]
    res = relative_extrapolation_distance(eps, rate, 0.5)
    assert res.threshold == pytest.approx(23 / 60)
    # Clamped to delta: it lies between delta and the cell past it.
    assert res.positive == SideRED(eps50=0.5, red=0.0, lower_bound=False, bracket=(0.5, 0.8),
                                   red_bracket=(0.0, pytest.approx(0.6)))


def test_red_one_sided_grid_is_a_lower_bound_on_the_empty_side():
    # Only positive cells: the negative side's edge is eps = 0, inside delta.
    eps = [0.0, 0.5, 1.0]
    rate = [0.6, 0.6, 0.0]
    res = relative_extrapolation_distance(eps, rate, 0.5)
    assert res.negative == SideRED(eps50=0.5, red=0.0, lower_bound=True, bracket=(0.5, math.inf),
                                   red_bracket=(0.0, math.inf))
    assert res.positive.eps50 == pytest.approx(0.5 + 0.3 / 0.6 * 0.5)


def test_red_result_is_frozen():
    eps, rate = _policy_a_curve()
    res = relative_extrapolation_distance(eps, rate, 0.5)
    assert isinstance(res, REDResult)
    with pytest.raises(AttributeError):
        res.delta = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("eps", "rate", "delta", "match"),
    [
        ([0.0, 0.5], [0.5], 0.5, "same length"),
        ([], [], 0.5, "empty"),
        ([0.0, 0.5], [0.5, 1.5], 0.5, r"rate must be success fractions in \[0, 1\]"),
        ([0.0, 0.5], [0.5, -0.1], 0.5, r"rate must be success fractions in \[0, 1\]"),
        ([0.0, 0.5], [0.5, math.nan], 0.5, r"rate must be success fractions"),
        ([0.0, math.inf], [0.5, 0.5], 0.5, "eps must be finite"),
        ([0.0, 0.5], [0.5, 0.5], 0.0, "delta .* must be a positive finite number"),
        ([0.0, 0.5], [0.5, 0.5], -1.0, "delta .* must be a positive finite number"),
        ([0.0, 0.5, 0.5], [0.5, 0.5, 0.2], 0.5, r"duplicate grid values \[0.5\]"),
        ([[0.0, 0.5]], [[0.5, 0.5]], 0.5, "1-d"),
        ([-1.0, 1.0], [0.5, 0.5], 0.5, "no grid cell lies in the training range"),
        ([-0.5, 0.0, 0.5, 1.0], [0.0, 0.0, 0.0, 0.3], 0.5, "RED is undefined when in-distribution success is 0"),
    ],
)
def test_red_rejects_bad_input(eps, rate, delta, match):
    with pytest.raises(ValueError, match=match):
        relative_extrapolation_distance(eps, rate, delta)


# ---------------------------------------------------------------- RED's uncertainty


def _counts(rate, n):
    return [round(r * n) for r in rate], [n] * len(rate)


def test_red_from_counts_brackets_and_bootstraps_the_point_value():
    eps, rate = _policy_a_curve()
    k, n = _counts(rate, 100)
    res = red_from_counts(eps, k, n, 0.5)
    point = relative_extrapolation_distance(eps, rate, 0.5)
    assert (res.negative, res.positive, res.mean) == (point.negative, point.positive, point.mean)
    # 0.775 lies between the cells at 0.7 and 0.8: RED 40% and 60%.
    assert res.negative.red_bracket == pytest.approx((0.4, 0.6))
    boot = res.bootstrap
    assert (boot.resamples, boot.seed, boot.level, boot.undefined) == (2000, 0, 0.95, 0)
    for interval in (boot.negative, boot.positive, boot.mean):
        assert interval.low <= 0.55 <= interval.high and not interval.open_high
    # More episodes per cell: a narrower interval around the same value.
    wide = red_from_counts(eps, *_counts(rate, 20), 0.5).bootstrap.mean
    narrow = red_from_counts(eps, *_counts(rate, 2000), 0.5).bootstrap.mean
    assert narrow.high - narrow.low < boot.mean.high - boot.mean.low < wide.high - wide.low
    assert narrow.low <= 0.55 <= narrow.high and narrow.high - narrow.low < 0.05


def test_red_bootstrap_is_seeded():
    eps, rate = _policy_a_curve()
    k, n = _counts(rate, 20)
    assert red_bootstrap(eps, k, n, 0.5) == red_bootstrap(eps, k, n, 0.5)
    assert red_bootstrap(eps, k, n, 0.5, seed=1) != red_bootstrap(eps, k, n, 0.5)
    # The order of the cells does not matter either.
    perm = np.random.default_rng(0).permutation(len(eps))
    assert red_bootstrap(np.asarray(eps)[perm], np.asarray(k)[perm], np.asarray(n)[perm], 0.5) == \
        red_bootstrap(eps, k, n, 0.5)


def test_red_bootstrap_draws_what_resampling_the_episodes_would():
    # Resampling a cell's episodes with replacement, literally, gives the same interval up to Monte Carlo error.
    eps, rate = _policy_a_curve()
    k, n = _counts(rate, 40)
    rng = np.random.default_rng(123)
    outcomes = [np.r_[np.ones(ki), np.zeros(ni - ki)] for ki, ni in zip(k, n)]
    reds = []
    for _ in range(2000):
        r = [rng.choice(o, size=o.size, replace=True).mean() for o in outcomes]
        try:
            reds.append(relative_extrapolation_distance(eps, r, 0.5).mean)
        except ValueError:
            reds.append(0.0)
    literal = np.quantile(reds, [0.025, 0.975])
    ours = red_bootstrap(eps, k, n, 0.5).mean
    assert (ours.low, ours.high) == pytest.approx(tuple(literal), abs=0.03)


def test_red_bootstrap_collapses_where_no_cell_can_vary():
    # Every cell at 0/n or n/n resamples to itself: the interval is the point.
    res = red_from_counts([-1.0, -0.5, 0.0, 0.5, 1.0], [0, 20, 20, 20, 0], [20] * 5, 0.5)
    assert (res.bootstrap.mean.low, res.bootstrap.mean.high) == (res.mean, res.mean)


def test_red_bootstrap_marks_an_upper_end_the_grid_cannot_bound():
    flat = red_from_counts([-1.0, -0.5, 0.0, 0.5, 1.0], [12] * 5, [20] * 5, 0.5)
    assert flat.lower_bound and flat.bootstrap.mean.open_high
    assert format_mean(flat) == "≥100% [100%, ≥100%], grid 100%–∞"


def test_red_bootstrap_counts_resamples_without_in_distribution_success_as_zero():
    # 1 success in 60 in-distribution episodes: about a third of the resamples have none.
    res = red_from_counts([-1.0, -0.5, 0.0, 0.5, 1.0], [0, 0, 1, 0, 0], [20] * 5, 0.5)
    assert 500 < res.bootstrap.undefined < 900
    assert res.bootstrap.mean.low == 0.0


def test_red_formats_value_interval_and_bracket():
    eps, rate = _policy_a_curve()
    res = red_from_counts(eps, *_counts(rate, 100), 0.5)
    lo, hi = res.bootstrap.negative.low, res.bootstrap.negative.high
    assert format_side(res.negative, res.bootstrap.negative) == f"55% [{100 * lo:.0f}%, {100 * hi:.0f}%], grid 40%–60%"
    assert format_red(res).endswith("grid 40%–60% (− 55% / + 55%)")


@pytest.mark.parametrize(("successes", "episodes", "match"), [
    ([1, 2], [10, 10, 10], "same length"),
    ([1, 0, 3], [10, 0, 10], "has no episodes"),
    ([1, 12, 3], [10, 10, 10], "successes must satisfy"),
])
def test_red_from_counts_rejects_bad_counts(successes, episodes, match):
    with pytest.raises(ValueError, match=match):
        red_from_counts([-0.5, 0.0, 0.5], successes, episodes, 0.5)


def test_red_json_round_trips_with_its_uncertainty():
    eps, rate = _policy_a_curve()
    res = red_from_counts(eps, *_counts(rate, 20), 0.5)
    assert REDResult.from_dict(json.loads(json.dumps(res.to_dict()))) == res
    with pytest.raises(ValueError, match="records no RED"):
        REDResult.from_dict({"delta": 0.5, "error": "RED is undefined"})


RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


@pytest.mark.parametrize("path", sorted(RESULTS.glob("**/red.json")), ids=lambda p: str(p.relative_to(RESULTS)))
def test_published_red_json_loads_and_matches_its_cells(path):
    # Files written before the brackets and the bootstrap existed still load, and agree with their own cells.
    import csv

    data = json.loads(path.read_text())
    if "error" in data:
        return
    res = REDResult.from_dict(data)
    with open(path.parent / "cells.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    again = relative_extrapolation_distance([float(r["value"]) for r in rows],
                                            [int(r["successes"]) / int(r["episodes"]) for r in rows], res.delta)
    assert res.mean == pytest.approx(again.mean, abs=1e-12)
    assert (res.negative.red, res.positive.red) == pytest.approx((again.negative.red, again.positive.red), abs=1e-12)
    assert res.lower_bound == again.lower_bound == data["lower_bound"]


def test_a_sweeps_red_json_carries_the_brackets_and_the_bootstrap(tmp_path):
    from icadapt.plots import Curve
    from icadapt.results import RED_FILE, load_red, write_red

    eps, rate = _policy_a_curve()
    k, n = _counts(rate, 20)
    red = write_red(tmp_path, Curve("a", tuple(eps), tuple(k), tuple(n), delta=0.5))
    data = json.loads((tmp_path / RED_FILE).read_text())
    assert data["negative"]["red_bracket"] == pytest.approx([0.4, 0.6])
    assert data["bootstrap"]["resamples"] == 2000 and set(data["bootstrap"]["mean"]) == {"low", "high", "open_high"}
    assert REDResult.from_dict(data) == red == red_from_counts(eps, k, n, 0.5)
    # Read back exactly: the report, the claims and the plots use what the sweep recorded.
    assert load_red(tmp_path, eps, k, n).red == red


def test_load_red_reads_what_a_sweep_recorded_and_fills_in_an_old_files_interval(tmp_path):
    from icadapt.plots import Curve
    from icadapt.results import RED_FILE, load_red, write_red

    eps, rate = _policy_a_curve()
    k, n = _counts(rate, 20)
    assert load_red(tmp_path, eps, k, n) is None  # no red.json: no RED recorded
    red = write_red(tmp_path, Curve("a", tuple(eps), tuple(k), tuple(n), delta=0.5))
    data = json.loads((tmp_path / RED_FILE).read_text())
    del data["bootstrap"]  # as written before icadapt recorded the interval
    (tmp_path / RED_FILE).write_text(json.dumps(data))
    assert load_red(tmp_path, eps, k, n).red == red
    # RED undefined (no in-distribution success): the file says so, and the range is kept.
    write_red(tmp_path, Curve("dead", tuple(eps), (0,) * len(eps), tuple(n), delta=0.5))
    recorded = load_red(tmp_path, eps, (0,) * len(eps), n)
    assert recorded.delta == 0.5 and recorded.red is None
    (tmp_path / RED_FILE).write_text(json.dumps({"s_in": 0.5}))
    with pytest.raises(InputError, match=r"red\.json: not a RED written by icadapt eval"):
        load_red(tmp_path, eps, k, n)
