"""How the tests run a benchmark: as `make bench` starts it, in a fresh interpreter, at its ``--smoke`` budget."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def run_benchmark(script: str, out: Path, timeout: float = 300, *args: str) -> dict:
    """Run ``benchmarks/<script> --smoke --out OUT ARGS`` and return the JSON it wrote."""
    # One thread, as the suite runs (conftest.py); the benchmark itself reads OMP_NUM_THREADS.
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, str(BENCHMARKS / script), "--smoke", "--out", str(out), *args], check=True,
                   env=env, timeout=timeout)
    return json.loads(out.read_text())
