"""Every benchmark runs end to end, as `make bench` runs it, at its ``--smoke`` budget, and writes its JSON.

Only that they complete and what they write is checked, never a speed: the numbers of a smoke
run mean nothing. Each runs in a fresh interpreter, as `make bench` starts it. The demo's benchmark
runs in tests/test_demo.py, whose smoke demo it is.
"""

from __future__ import annotations

import pytest
from smoke_benchmarks import run_benchmark


@pytest.mark.slow
def test_policy_benchmark_runs_and_sets_icadapt_against_the_reference(tmp_path):
    result = run_benchmark("bench_policy.py", tmp_path / "policy.json")
    assert {"device", "torch", "threads", "budget", "rows", "against_reference", "git_commit",
            "environment"} <= set(result)
    assert [row["preset"] for row in result["rows"]] == ["cpu", "paper"]
    batches = result["budget"]["chunk_batches"]
    chunks = {f"chunk_ms_{sampler}_b{b}" for sampler in ("ddim10", "ddpm100") for b in batches}
    for row in result["rows"]:
        assert set(row) - {"preset"} == {"train_samples_per_s_fp32", "train_samples_per_s_bf16"} | chunks
        assert all(value > 0 for key, value in row.items() if key != "preset")
    assert [row["encoder"] for row in result["pixels"]] == ["conv", "conv-i2", "resnet18", "resnet18-i2"]
    for row in result["pixels"]:
        assert {"train_samples_per_s_fp32", "chunk_ms_ddim10_b1", "train_step_cost_vs_conv",
                "chunk_cost_vs_conv"} <= set(row) and all(row[k] > 0 for k in row if k != "encoder")
    assert result["pixels"][0]["train_step_cost_vs_conv"] == 1.0
    comparison = result["against_reference"]
    models, ratios = comparison["models"], comparison["ratios"]
    assert set(models) == {"reference", "paper", "paper-estimator"}
    assert set(ratios) == {"paper", "paper-estimator"}
    for name, ratio in ratios.items():
        assert set(ratio) == {"train_throughput", "step_cost", "chunk_ddpm100_b1", "chunk_default_b1"}
        assert all(value > 0 for value in [*ratio.values(), *models[name].values()])
    assert [t["ratio"] for t in comparison["targets"]] == ["train_throughput", "step_cost", "chunk_default_b1"]
    assert all(isinstance(t["met"], bool) for t in comparison["targets"])


@pytest.mark.slow
def test_eval_benchmark_runs_each_policy_in_one_lane_and_in_two_and_a_baseline_commit(tmp_path):
    # The baseline at HEAD: a worktree of this commit, so its episodes are this checkout's.
    result = run_benchmark("bench_eval.py", tmp_path / "eval.json", 600, "--baseline", "HEAD")
    assert {"machine", "grid", "settings", "results", "comparisons", "outcomes", "baseline"} <= set(result)
    settings = [(s["lanes"], s["slots"]) for s in result["settings"]]
    assert settings == [(1, 4), (1, 8), (2, 4)]
    cases = ("pick-place state",)
    rows = result["results"]
    assert [(r["case"], r["lanes"], r["slots"]) for r in rows] == [(c, *s) for c in cases for s in settings]
    for r in rows:
        assert r["episodes"] == 2 and r["errors"] == 0 and r["episodes_per_minute"] > 0
    # The same seeds in one lane and in two, and with the baseline's library: the same episodes.
    assert all(c["same_outcomes"] == 2 and c["baseline_same_outcomes"] == 2 for c in result["comparisons"])
    assert [r["case"] for r in result["baseline"]["results"]] == list(cases)
    assert all((r["lanes"], r["slots"]) == (1, 4) for r in result["baseline"]["results"])


def test_cli_benchmark_times_the_help_of_every_command(tmp_path):
    from icadapt.cli import _commands

    result = run_benchmark("bench_cli.py", tmp_path / "cli.json")
    assert set(result) == {"machine", "target_s", "repeats", "results"} and result["repeats"] == 1
    assert [r["command"] for r in result["results"]] == ["icadapt --help", *(f"icadapt {name} --help"
                                                                              for name in _commands())]
    assert all(len(r["seconds"]) == 1 and r["median_s"] > 0 and isinstance(r["met"], bool) for r in result["results"])
