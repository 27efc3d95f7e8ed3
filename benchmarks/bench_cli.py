"""Command-line start-up: seconds until ``icadapt --help`` and each ``icadapt COMMAND --help`` have answered.

    python benchmarks/bench_cli.py [--repeats 5] [--out benchmarks/results/cli.json] [--smoke]

Each call runs in a fresh interpreter, as a shell starts ``icadapt``, so the time is what a user waits:
the interpreter's start, icadapt's imports and building every parser from the config dataclasses. The
median over ``--repeats`` calls is set against the 2 s target (reported, not asserted). Prints a table and
writes the numbers as JSON. ``--smoke`` runs one call each, for tests: its numbers mean nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

from icadapt.cli import _commands

RESULTS = Path(__file__).resolve().parent / "results"
TARGET_S = 2.0
REPEATS = {"full": 5, "smoke": 1}
# What the `icadapt` console script runs, without needing it on PATH.
ENTRY = "import sys; from icadapt.cli import main; sys.exit(main())"


def seconds(args: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", ENTRY, *args], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, help=f"calls per command line, median taken (default {REPEATS['full']})")
    parser.add_argument("--out", type=Path, default=RESULTS / "cli.json")
    parser.add_argument("--smoke", action="store_true", help=f"a test that it runs: {REPEATS['smoke']} call each")
    args = parser.parse_args()
    repeats = args.repeats or REPEATS["smoke" if args.smoke else "full"]

    rows = []
    print(f"{'command line':<32} {'median s':>9} {'min s':>7} {'max s':>7}  target {TARGET_S:g} s")
    for command in [[], *([name] for name in _commands())]:
        line = ["--help"] if not command else [*command, "--help"]
        times = [seconds(line) for _ in range(repeats)]
        row = {"command": " ".join(["icadapt", *line]), "seconds": times, "median_s": statistics.median(times),
               "met": statistics.median(times) < TARGET_S}
        rows.append(row)
        print(f"{row['command']:<32} {row['median_s']:9.2f} {min(times):7.2f} {max(times):7.2f}  "
              f"{'met' if row['met'] else 'NOT MET'}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # The load average says how much of the machine other processes took while this ran.
    machine = {"cpus": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
               "python": platform.python_version(), "load_average": os.getloadavg()}
    report = {"machine": machine, "target_s": TARGET_S, "repeats": repeats, "results": rows}
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
