"""`make demo`'s wall time, at a baseline commit and at this checkout, one after the other in one sitting.

    python benchmarks/bench_demo.py [--baseline COMMIT] [--profile default] [--out benchmarks/results/demo.json]
                                    [--keep DIR] [--smoke]

Each side runs ``icadapt demo --fresh`` (installation excluded) in a fresh interpreter: the baseline from
a temporary git worktree of ``--baseline`` (its ``src`` first on ``PYTHONPATH``, the same virtual
environment), then this checkout. Prints each side's wall time, the ratio, and each side's result bar
(in context >= 80 % at every |eps| <= 0.5, reactive < 30 % at every |eps| >= 0.3), read from the cells
its sweeps wrote; writes them as JSON. ``--keep DIR`` keeps each side's demo output (``DIR/baseline``,
``DIR/this-checkout``: runs, sweeps, report, videos) instead of removing it. ``--smoke`` runs both at the
demo's smoke profile, for tests: its numbers mean nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from worktree import git, worktree  # beside this file

from icadapt.fileio import atomic_path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
# The last commit before the demo trained and swept side by side and swept in lanes.
BASELINE = "546e7fa"


def run_demo(src: Path, out: Path, profile: str) -> float:
    env = {**os.environ, "PYTHONPATH": str(src)}
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "icadapt.cli", "demo", "--profile", profile, "--out", str(out), "--fresh",
                    "--no-progress"], check=True, env=env, cwd=out.parent)
    return time.perf_counter() - start


def result_bar(out: Path) -> dict[str, object]:
    """The demo's claim, cell by cell, from the cells.jsonl files its two sweeps wrote."""
    rates: dict[str, dict[float, tuple[int, int]]] = {}
    for name in ("in-context", "reactive"):
        cells: dict[float, list[bool]] = {}
        for line in (out / "sweeps" / name / "cells.jsonl").read_text().splitlines():
            record = json.loads(line)
            cells[float(record["value"])] = [bool(e["success"]) for e in record["records"]]
        rates[name] = {eps: (sum(s), len(s)) for eps, s in sorted(cells.items())}
    adapts = all(k >= 0.8 * n for eps, (k, n) in rates["in-context"].items() if abs(eps) <= 0.5 + 1e-9)
    fails = all(k < 0.3 * n for eps, (k, n) in rates["reactive"].items() if abs(eps) >= 0.3 - 1e-9)
    return {"met": adapts and fails, "in_context_adapts": adapts, "reactive_fails": fails,
            "cells": {name: {f"{eps:+.2f}": f"{k}/{n}" for eps, (k, n) in r.items()} for name, r in rates.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default=BASELINE, help=f"commit to compare with (default {BASELINE})")
    parser.add_argument("--profile", default="default", help="the demo's profile (default: default)")
    parser.add_argument("--out", type=Path, default=RESULTS / "demo.json")
    parser.add_argument("--keep", type=Path, help="keep each side's demo output in this directory")
    parser.add_argument("--smoke", action="store_true", help="a test that it runs: both sides at the smoke profile")
    args = parser.parse_args()
    profile = "smoke" if args.smoke else args.profile
    sides = {}
    with tempfile.TemporaryDirectory() as scratch:
        with worktree(args.baseline, Path(scratch) / "baseline") as tree:
            for name, src in (("baseline", tree / "src"), ("this checkout", ROOT / "src")):
                out = (args.keep.resolve() if args.keep else Path(scratch) / "demos") / name.replace(" ", "-")
                out.parent.mkdir(parents=True, exist_ok=True)
                seconds = run_demo(src, out, profile)
                sides[name] = {"seconds": seconds, "bar": result_bar(out)}
                print(f"{name}: {seconds:.0f} s, result bar {'met' if sides[name]['bar']['met'] else 'NOT met'}",
                      flush=True)
    ratio = sides["baseline"]["seconds"] / sides["this checkout"]["seconds"]
    print(f"\nbaseline {args.baseline}: {sides['baseline']['seconds']:.0f} s; this checkout "
          f"({git('rev-parse', '--short', 'HEAD')}): {sides['this checkout']['seconds']:.0f} s; {ratio:.2f}x faster")
    for name, side in sides.items():
        print(f"{name:>14}: " + "; ".join(f"{policy} {' '.join(f'{eps} {c}' for eps, c in cells.items())}"
                                          for policy, cells in side["bar"]["cells"].items()))
    report = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "load_average": os.getloadavg()},
              "profile": profile, "baseline": git("rev-parse", args.baseline), "commit": git("rev-parse", "HEAD"),
              "dirty": bool(git("status", "--porcelain")), "sides": sides, "speedup": ratio}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out) as tmp:  # not write_json_atomic: sorted keys would reorder the grid
        tmp.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
