"""benchmarks/gpu.sh, whose numbers need a GPU, runs end to end on a CPU at its --tiny budget.

Only that it completes and what it writes is checked, never a speed: a tiny run's numbers mean nothing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

GPU_SH = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu.sh"


def test_the_gpu_script_parses_and_refuses_an_unknown_argument():
    subprocess.run(["bash", "-n", str(GPU_SH)], check=True)
    done = subprocess.run(["bash", str(GPU_SH), "--fast"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "unknown argument --fast" in done.stderr


@pytest.mark.slow
def test_the_gpu_script_runs_at_its_tiny_budget(tmp_path):
    env = {**os.environ, "PYTHON": sys.executable, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(["bash", str(GPU_SH), "--tiny", "--out", str(tmp_path)], env=env, capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads((tmp_path / "gpu.json").read_text())
    assert result["tiny"] is True and {"device", "torch", "git_commit", "environment"} <= set(result)
    assert [t["num_workers"] for t in result["training"]] == [0, 1]
    assert all(t["samples_per_s"] > 0 and t["batch_size"] == 4 for t in result["training"])
    assert set(result["chunks"]) == {f"chunk_ms_{s}_b{b}" for s in ("ddpm100", "ddim10") for b in (1, 2)}
    assert all(ms > 0 for ms in result["chunks"].values())
    reference = result["against_reference"]
    assert set(reference["models"]) == {"reference", "paper"}, reference  # benchmarks/reference_dpt.py's
    assert all(v > 0 for figures in reference["models"].values() for v in figures.values())
    assert "--num-workers 1:" in done.stdout and "chunk_ms_ddim10_b1" in done.stdout
