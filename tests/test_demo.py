"""`make demo` runs end to end at the smoke budget through the same code path, and so does its benchmark."""

import multiprocessing
import re
import subprocess
from dataclasses import replace
from pathlib import Path

import pytest
from smoke_benchmarks import run_benchmark

from icadapt.data.collect import CollectConfig, collect
from icadapt.demo import DemoConfig, _train_and_sweep, run_demo
from icadapt.envs import make_task
from icadapt.policies import PolicySpec
from icadapt.sweep import SweepSpec
from icadapt.training import TrainConfig, resolve_policy_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_demo_smoke_writes_report_plot_and_table_and_its_benchmark_compares_two_commits(tmp_path, capfd,
                                                                                       monkeypatch):
    # One smoke demo serves both checks (each costs most of a minute): benchmarks/bench_demo.py runs the
    # demo's CLI at a baseline commit and at this checkout, as `make bench-demo` does, and keeps their output.
    # The baseline is HEAD: the same worktree path as the default commit's, at this code's smoke cost. Its
    # scratch directory, the worktree's parent, goes under tmp_path, so that the worktree checked for below is
    # this benchmark's and not the eval benchmark's, which another test process may hold at the same time.
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setenv("TMPDIR", str(scratch))
    kept = tmp_path / "kept"
    result = run_benchmark("bench_demo.py", tmp_path / "demo.json", 900, "--baseline", "HEAD", "--keep", str(kept))
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()
    assert result["profile"] == "smoke" and result["baseline"] == head and result["speedup"] > 0
    assert set(result["sides"]) == {"baseline", "this checkout"}
    for side in result["sides"].values():
        assert side["seconds"] > 0 and isinstance(side["bar"]["met"], bool)
        assert set(side["bar"]["cells"]) == {"in-context", "reactive"}
        assert list(side["bar"]["cells"]["reactive"]) == ["-0.50", "+0.00", "+0.50"]  # the smoke grid
    trees = subprocess.run(["git", "-C", str(ROOT), "worktree", "list", "--porcelain"],
                           capture_output=True, text=True, check=True).stdout
    assert not [line for line in trees.splitlines() if line.startswith(f"worktree {scratch.resolve()}")]  # removed
    assert not any(scratch.iterdir())  # and so is its scratch directory
    assert (kept / "baseline" / "report.md").is_file()

    out = kept / "this-checkout"
    text = (out / "report.md").read_text()
    assert text.startswith("# icadapt demo: metaworld/pick-place-v3")
    assert "Profile `smoke`: 4 noisy-execution demonstrations, 20 training steps" in text
    assert "- `in-context`: K=8, estimator + inverse" in text and "- `reactive`: K=0" in text
    # The shared report's table: every cell with its Wilson interval, then RED with its bootstrap interval.
    assert "RED, mean of both sides [bootstrap 95%] |" in text
    for name in ("in-context", "reactive"):
        row = re.search(rf"^\| {name} \|(.*)\|$", text, flags=re.MULTILINE)
        assert row is not None, f"no table row for {name}"
        assert len(re.findall(r"\d+/1 \(\d+%\) \[\d+, \d+\]", row.group(1))) == 3  # the smoke grid's 3 cells
    assert "![success curves](success_curves.png)" in text
    assert (out / "success_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "success_curves.csv").read_text().startswith("label,eps,successes,episodes")
    printed = capfd.readouterr().out  # the demos' own summaries, printed by `icadapt demo` in the benchmark
    assert "summary (metaworld/pick-place-v3" in printed and "+0.50" in printed
    assert "in-context (K=8, estimator + inverse)" in printed
    # A rerun, here in this process through the same code path, reuses every stage: the runs are finished
    # and the sweeps complete.
    mtime = (out / "demos.hdf5").stat().st_mtime
    assert run_demo(DemoConfig(out=out, profile="smoke", progress=False)) == out / "report.md"
    assert (out / "demos.hdf5").stat().st_mtime == mtime


@pytest.mark.timeout(120)  # waiting for the long run instead of stopping it would take hours
def test_a_failed_run_stops_the_run_beside_it_and_raises_its_error(tmp_path):
    data = tmp_path / "demos.hdf5"
    collect(CollectConfig(task="metaworld/reach-v3", out=data, episodes=2, seed=0, progress=False))
    long = TrainConfig(data=str(data), out=str(tmp_path / "long"), preset="cpu", obs_encoder="state", history=0,
                       steps=10**6, batch_size=8, normalizer_windows=256, progress=False)
    broken = replace(long, data=str(tmp_path / "missing.hdf5"), out=str(tmp_path / "broken"))
    runs = {name: (c, resolve_policy_config(c, False)) for name, c in {"long": long, "broken": broken}.items()}
    sweeps = {name: (SweepSpec(task=make_task("metaworld/reach-v3"), policy=PolicySpec.of_run(c.out, p),
                               grid="additive:x:-0.5..0.5:2", episodes=1), tmp_path / "sweeps" / name)
              for name, (c, p) in runs.items()}
    with pytest.raises(Exception, match="missing.hdf5"):
        _train_and_sweep(runs, sweeps, progress=False)
    assert multiprocessing.active_children() == []
