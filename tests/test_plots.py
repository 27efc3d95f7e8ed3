import csv
import os

import matplotlib.image
import numpy as np
import pytest

from icadapt.errors import InputError
from icadapt.metrics import wilson_interval
from icadapt.plots import (
    Curve,
    LearningCurve,
    plot_learning_curves,
    plot_schedule_bars,
    plot_success_curves,
    shared_delta,
)
from icadapt.plots.curves import _red_text
from icadapt.red import format_mean, red_from_counts

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
EPS = (-1.0, -0.8, -0.6, -0.5, -0.25, 0.0, 0.25, 0.5, 0.6, 0.8, 1.0)


def _policy_a() -> Curve:
    return Curve("policy A", EPS, (0, 2, 7, 8, 9, 8, 8, 8, 6, 3, 0), (20,) * len(EPS), delta=0.5)


def _check_png(path):
    data = path.read_bytes()
    assert data.startswith(PNG_MAGIC)
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300
    # A blank or single-colour canvas would have (near) zero variance.
    assert float(np.std(img[..., :3])) > 0.05


def _read_csv(path):
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def test_success_curves_write_png_and_matching_csv(tmp_path):
    a = _policy_a()
    # Unsorted input and a policy with no training range (scripted expert).
    expert = Curve("expert", (0.5, -0.5, 0.0), (0, 1, 10), (10, 10, 10))
    out = plot_success_curves([a, expert], tmp_path / "fig3.png", title="Policy A")
    assert out == tmp_path / "fig3.png"
    _check_png(out)
    rows = _read_csv(tmp_path / "fig3.csv")
    assert list(rows[0]) == ["label", "eps", "successes", "episodes", "rate", "ci_low", "ci_high"]
    assert len(rows) == len(EPS) + 3
    for row, e, s, n in zip(rows, a.eps, a.successes, a.episodes):
        assert row["label"] == "policy A"
        assert float(row["eps"]) == e
        assert (int(row["successes"]), int(row["episodes"])) == (s, n)
        assert float(row["rate"]) == s / n
        assert (float(row["ci_low"]), float(row["ci_high"])) == wilson_interval(s, n)
    expert_rows = rows[len(EPS) :]
    assert [float(r["eps"]) for r in expert_rows] == [-0.5, 0.0, 0.5]
    assert [int(r["successes"]) for r in expert_rows] == [1, 10, 0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig3.csv", "fig3.png"]


def test_success_curves_overlay_with_lower_bound_and_zero_success(tmp_path):
    flat = Curve("flat", EPS, (12,) * len(EPS), (20,) * len(EPS), delta=0.5)
    dead = Curve("no history", EPS, (0,) * len(EPS), (20,) * len(EPS), delta=0.5)
    # "flat" never halves (RED is a lower bound); "no history" has S_in = 0 (RED undefined):
    # both are legitimate results and must plot.
    out = plot_success_curves(
        [_policy_a(), flat, dead], tmp_path / "sub" / "fig4.png", shade_delta=0.5, xlabel="eps"
    )
    _check_png(out)
    assert len(_read_csv(tmp_path / "sub" / "fig4.csv")) == 3 * len(EPS)


def test_red_text_gives_the_interval_and_bracket_and_marks_lower_bounds():
    # Negative side halves at 0.5 + 0.2 / 0.4 * 0.5 = 0.75 (RED 50 %, between the cells at 0.5 and 1.0: 0-100 %);
    # positive never does (≥100 %, past the grid's edge).
    lower = red_from_counts([-1.0, -0.5, 0.0, 0.5, 1.0], [0, 8, 8, 8, 6], [20] * 5, 0.5)
    mean = lower.bootstrap.mean
    assert _red_text(lower) == (f"RED ≥75% [{100 * mean.low:.0f}%, ≥{100 * mean.high:.0f}%], grid 50%–∞"
                                "\n− 50% / + ≥100%")
    a = _policy_a()
    res = red_from_counts(a.eps, a.successes, a.episodes, 0.5)
    assert _red_text(res).splitlines()[1] == f"− {100 * res.negative.red:.0f}% / + {100 * res.positive.red:.0f}%"
    # The plot's numbers are the ones the report and red.json give: the same function, the same seed.
    assert f"RED {format_mean(res)}" == _red_text(res).splitlines()[0]


def test_success_curves_replace_existing_atomically(tmp_path):
    out = tmp_path / "fig.png"
    out.write_bytes(b"old")
    (tmp_path / "fig.csv").write_text("old")
    plot_success_curves([_policy_a()], out)
    assert out.read_bytes().startswith(PNG_MAGIC)
    assert (tmp_path / "fig.csv").read_text().startswith("label,")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.csv", "fig.png"]


def test_failed_write_leaves_no_temp_files(tmp_path):
    # A directory where the CSV should go makes the final rename fail for real.
    (tmp_path / "fig.csv").mkdir()
    with pytest.raises(OSError):
        plot_success_curves([_policy_a()], tmp_path / "fig.png")
    assert [p.name for p in tmp_path.iterdir()] == ["fig.csv"]
    assert not any((tmp_path / "fig.csv").iterdir())


def test_output_files_keep_umask_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        out = plot_success_curves([_policy_a()], tmp_path / "fig.png")
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "fig.csv").stat().st_mode & 0o777 == 0o644


def test_schedule_bars_write_png_and_matching_csv(tmp_path):
    labels = ["gaussian 0.3", "power-law drift"]
    groups = {"ours": [(14, 30), (100, 100)], "reactive": [(3, 30), (0, 30)]}  # 100/100: a bar at the top
    out = plot_schedule_bars(labels, groups, tmp_path / "bars.png", title="time-varying")
    _check_png(out)
    rows = _read_csv(tmp_path / "bars.csv")
    assert list(rows[0]) == ["policy", "schedule", "successes", "episodes", "rate", "ci_low", "ci_high"]
    expected = [(p, lab, s, n) for p, cells in groups.items() for lab, (s, n) in zip(labels, cells)]
    assert [(r["policy"], r["schedule"], int(r["successes"]), int(r["episodes"])) for r in rows] == expected
    for r, (_, _, s, n) in zip(rows, expected):
        assert float(r["rate"]) == s / n
        assert (float(r["ci_low"]), float(r["ci_high"])) == wilson_interval(s, n)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bars.csv", "bars.png"]


def test_curve_coerces_sequences_to_tuples():
    c = Curve("c", np.array([0.0, 0.5]), [np.int64(1), 2], np.array([4, 4]), delta=1)
    assert c.eps == (0.0, 0.5) and c.successes == (1, 2) and c.episodes == (4, 4)
    assert c.delta == 1.0 and isinstance(c.delta, float)
    assert all(type(s) is int for s in c.successes)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"eps": (0.0, 0.5), "successes": (1,), "episodes": (2, 2)}, ValueError, "same length"),
        ({"eps": (), "successes": (), "episodes": ()}, ValueError, "eps is empty"),
        ({"eps": (0.0,), "successes": (3,), "episodes": (2,)}, ValueError, r"at eps=0.*0 <= successes <= episodes"),
        ({"eps": (0.0,), "successes": (0,), "episodes": (0,)}, ValueError, "episodes must be > 0"),
        ({"eps": (0.0, 0.0), "successes": (1, 1), "episodes": (2, 2)}, ValueError, "duplicate"),
        ({"eps": (float("nan"),), "successes": (1,), "episodes": (2,)}, ValueError, "finite"),
        ({"eps": (0.0,), "successes": (1.5,), "episodes": (2,)}, TypeError, "integer count"),
        ({"eps": (0.0,), "successes": (1,), "episodes": (2,), "delta": 0.0}, ValueError, "delta must be"),
        ({"eps": (0.0,), "successes": (1,), "episodes": (2,), "label": ""}, ValueError, "label"),
    ],
)
def test_curve_rejects_bad_input(kwargs, error, match):
    kwargs = {"label": "c", **kwargs}
    with pytest.raises(error, match=match):
        Curve(**kwargs)


def test_success_curves_reject_bad_input(tmp_path):
    with pytest.raises(ValueError, match="curves is empty"):
        plot_success_curves([], tmp_path / "x.png")
    with pytest.raises(ValueError, match="labels must be unique"):
        plot_success_curves([_policy_a(), _policy_a()], tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"must be a path ending in \.png"):
        plot_success_curves([_policy_a()], tmp_path / "x.svg")
    with pytest.raises(ValueError, match="shade_delta"):
        plot_success_curves([_policy_a()], tmp_path / "x.png", shade_delta=-1.0)
    with pytest.raises(TypeError, match="Curve objects"):
        plot_success_curves([(EPS, (1,) * len(EPS))], tmp_path / "x.png")
    ood_only = Curve("far", (1.0, 2.0), (1, 1), (2, 2), delta=0.5)
    with pytest.raises(ValueError, match="Curve 'far': no grid cell lies in the training range"):
        plot_success_curves([ood_only], tmp_path / "x.png")
    assert list(tmp_path.iterdir()) == []


def test_schedule_bars_reject_bad_input(tmp_path):
    out = tmp_path / "b.png"
    with pytest.raises(ValueError, match="labels is empty"):
        plot_schedule_bars([], {"p": []}, out)
    with pytest.raises(ValueError, match="groups is empty"):
        plot_schedule_bars(["a"], {}, out)
    with pytest.raises(ValueError, match=r"groups\['p'\] has 1 .* but there are 2 schedule labels"):
        plot_schedule_bars(["a", "b"], {"p": [(1, 2)]}, out)
    with pytest.raises(ValueError, match="unique"):
        plot_schedule_bars(["a", "a"], {"p": [(1, 2), (1, 2)]}, out)
    with pytest.raises(ValueError, match=r"groups\['p'\] at schedule 'a': successes must satisfy"):
        plot_schedule_bars(["a"], {"p": [(3, 2)]}, out)
    with pytest.raises(ValueError, match="pair"):
        plot_schedule_bars(["a"], {"p": [(1, 2, 3)]}, out)
    with pytest.raises(ValueError, match="episodes must be > 0"):
        plot_schedule_bars(["a"], {"p": [(0, 0)]}, out)
    with pytest.raises(ValueError, match=r"\.png"):
        plot_schedule_bars(["a"], {"p": [(1, 2)]}, tmp_path / "b.pdf")
    assert list(tmp_path.iterdir()) == []


def test_the_shaded_range_is_the_one_the_curves_share_and_none_when_they_differ(tmp_path):
    a = _policy_a()
    expert = Curve("expert", EPS, (0,) * 5 + (20,) + (0,) * 5, (20,) * len(EPS))
    wide = Curve("s0.1", EPS, (0,) * 7 + (1, 1, 0, 0), (20,) * len(EPS), delta=5.0)  # fig6: a range wider than the grid
    assert shared_delta([expert, a]) == 0.5 and shared_delta([expert]) is None
    assert shared_delta([a, wide]) is None
    png = plot_success_curves([a, wide, expert], tmp_path / "fig6.png")
    _check_png(png)


def test_a_curve_draws_the_red_its_sweep_recorded(tmp_path):
    a = _policy_a()
    recorded = red_from_counts(a.eps, a.successes, a.episodes, 0.5)
    assert Curve(a.label, a.eps, a.successes, a.episodes, 0.5, recorded).red is recorded
    with pytest.raises(InputError, match="red was measured against delta 0.5, the curve has 1.0"):
        Curve(a.label, a.eps, a.successes, a.episodes, 1.0, recorded)
    plot_success_curves([Curve(a.label, a.eps, a.successes, a.episodes, 0.5, recorded)], tmp_path / "a.png")
    _check_png(tmp_path / "a.png")


def test_learning_curves_write_png_and_matching_csv(tmp_path):
    push = LearningCurve("push", (1000, 2000, 3000), (21, 34, 83), (100, 100, 100))
    reach = LearningCurve("reach", [1000, 3000], [np.int64(100), 100], np.array([100, 100]))
    png = plot_learning_curves([push, reach], tmp_path / "curve.png", title="t", references={"paper": 0.4},
                               log_steps=True)
    _check_png(png)
    rows = _read_csv(tmp_path / "curve.csv")
    assert [(r["label"], int(r["step"]), int(r["successes"])) for r in rows] == [
        ("push", 1000, 21), ("push", 2000, 34), ("push", 3000, 83), ("reach", 1000, 100), ("reach", 3000, 100)]
    lo, hi = wilson_interval(83, 100)
    assert (float(rows[2]["ci_low"]), float(rows[2]["ci_high"])) == pytest.approx((lo, hi))
    assert reach.steps == (1000, 3000) and type(reach.successes[0]) is int


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"steps": (1000, 1000), "successes": (1, 2), "episodes": (4, 4)}, "positive and increasing"),
    ({"steps": (0,), "successes": (1,), "episodes": (4,)}, "positive and increasing"),
    ({"steps": (1.5,), "successes": (1,), "episodes": (4,)}, "steps must be integers"),
    ({"steps": (), "successes": (), "episodes": ()}, "at least one checkpoint"),
    ({"steps": (1,), "successes": (5,), "episodes": (4,)}, "at step 1"),
    ({"steps": (1, 2), "successes": (1,), "episodes": (4, 4)}, "same length"),
])
def test_a_learning_curve_names_what_is_wrong(kwargs, match):
    with pytest.raises((InputError, ValueError), match=match):
        LearningCurve("run", **kwargs)


def test_learning_curve_plot_checks_its_arguments(tmp_path):
    run = LearningCurve("run", (1,), (1,), (2,))
    with pytest.raises(InputError, match="needs at least one LearningCurve"):
        plot_learning_curves([], tmp_path / "x.png")
    with pytest.raises(InputError, match="labels must be unique"):
        plot_learning_curves([run, run], tmp_path / "x.png")
    with pytest.raises(InputError, match=r"references\['paper'\] must be a success rate in \[0, 1\], got 40"):
        plot_learning_curves([run], tmp_path / "x.png", references={"paper": 40})
    with pytest.raises(InputError, match="ending in .png"):
        plot_learning_curves([run], tmp_path / "x.pdf")
    assert not list(tmp_path.iterdir())  # nothing half-written
