"""Evaluation throughput: episodes per minute of a sweep with the rollout engine.

    python benchmarks/bench_eval.py [--run RUN_DIR] [--workers 2] [--slots 4] [--out benchmarks/results/eval.json]
                                    [--smoke]

Measures the scripted expert on Meta-World pick-place (and a trained policy when
``--run`` names its run directory) over the cells of a small additive grid, so
that both successful (short) and failing (full-length) episodes count, once
in-process with one slot, then with the worker configuration asked for and with
twice its slots. Times include starting the workers, as a sweep's do.
Prints a table and writes the numbers as JSON. ``--smoke`` shrinks the budget to a few episodes
on one worker, for tests: its numbers mean nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from icadapt.envs import make_task  # noqa: E402  (after OMP_NUM_THREADS, which numpy reads on import)
from icadapt.evaluate import PolicySpec, episode_jobs, rollout  # noqa: E402
from icadapt.sweep import grid_cells  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


@dataclass(frozen=True)
class Budget:
    """The defaults of the flags that set how much is run."""

    grid: str
    episodes: int
    run_episodes: int
    workers: int
    slots: int


BUDGETS = {
    "full": Budget(grid="additive:x:-0.2..0.2:5", episodes=20, run_episodes=2, workers=2, slots=4),
    "smoke": Budget(grid="additive:x:-0.2..0.2:2", episodes=1, run_episodes=1, workers=1, slots=1),
}


def measure(task_name: str, policy: PolicySpec, grid: str, episodes: int, workers: int, slots: int) -> dict:
    task = make_task(task_name)
    jobs = [job for i, c in enumerate(grid_cells(grid)) for job in episode_jobs(c.dynamics, episodes, cell=i)]
    built = policy.build(task)
    start = time.perf_counter()
    results = rollout(task, built, jobs, slots=slots, workers=workers)
    seconds = time.perf_counter() - start
    steps = sum(r.steps for r in results)
    return {
        "task": task_name,
        "policy": policy.label,
        "grid": grid,
        "episodes": len(results),
        "successes": sum(r.success for r in results),
        "errors": sum(r.error is not None for r in results),
        "workers": workers,
        "slots": slots,
        "seconds": seconds,
        "steps": steps,
        "episodes_per_minute": 60.0 * len(results) / seconds,
        "steps_per_second": steps / seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    full = BUDGETS["full"]
    parser.add_argument("--task", default="metaworld/pick-place-v3")
    parser.add_argument("--grid", help=f"cells the episodes are spread over (default {full.grid})")
    parser.add_argument("--episodes", type=int, help=f"episodes per cell for the expert (default {full.episodes})")
    parser.add_argument("--run", type=Path, default=None, help="a training run directory to measure as well")
    parser.add_argument("--run-episodes", type=int, help=f"episodes per cell for --run (default {full.run_episodes})")
    parser.add_argument("--workers", type=int, help=f"default {full.workers}")
    parser.add_argument("--slots", type=int, help=f"default {full.slots}")
    parser.add_argument("--out", type=Path, default=RESULTS / "eval.json")
    parser.add_argument("--smoke", action="store_true",
                        help=f"a test that it runs: the defaults become {asdict(BUDGETS['smoke'])}")
    args = parser.parse_args()
    # A flag given wins over the budget's default.
    for name, value in asdict(BUDGETS["smoke" if args.smoke else "full"]).items():
        if getattr(args, name) is None:
            setattr(args, name, value)

    cases = [(PolicySpec(), args.episodes)]
    if args.run is not None:
        cases.append((PolicySpec(str(args.run)), args.run_episodes))
    rows = []
    for policy, episodes in cases:
        for workers, slots in ((0, 1), (args.workers, args.slots), (args.workers, 2 * args.slots)):
            rows.append(measure(args.task, policy, args.grid, episodes, workers, slots))
            r = rows[-1]
            print(f"{r['policy']:>24}  workers {workers}  slots {slots:>2}  {r['episodes']:>4} episodes  "
                  f"{r['seconds']:7.1f} s  {r['episodes_per_minute']:7.1f} episodes/min  "
                  f"{r['steps_per_second']:7.0f} steps/s  success {r['successes']}/{r['episodes']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # The load average says how much of the machine other processes took while this ran.
    machine = {"cpus": os.cpu_count(), "platform": platform.platform(), "load_average": os.getloadavg()}
    report = {"machine": machine, "results": rows}
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
