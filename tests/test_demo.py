"""`make demo` runs end to end at the smoke budget through the same code path."""

import pytest

from icadapt.demo import DemoConfig, run_demo


@pytest.mark.slow
def test_demo_smoke_writes_report_plot_and_table(tmp_path, capsys):
    report = run_demo(DemoConfig(out=tmp_path / "demo", profile="smoke", progress=False))
    text = report.read_text()
    assert "in-context (K=8, estimator + inverse)" in text and "reactive (K=0)" in text
    assert "| eps | success | 95% CI |" in text
    png = tmp_path / "demo" / "success_curve.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "demo" / "success_curve.csv").exists()
    out = capsys.readouterr().out
    assert "summary (metaworld/pick-place-v3" in out and "+0.50" in out
    # A rerun reuses every stage: the runs are finished and the sweeps complete.
    mtime = (tmp_path / "demo" / "demos.hdf5").stat().st_mtime
    run_demo(DemoConfig(out=tmp_path / "demo", profile="smoke", progress=False))
    assert (tmp_path / "demo" / "demos.hdf5").stat().st_mtime == mtime
