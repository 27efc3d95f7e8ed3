"""Evaluation throughput: learned-policy episodes per minute, in one lane and in two, side by side.

    python benchmarks/bench_eval.py [--cases NAME ...] [--episodes N] [--baseline COMMIT]
                                    [--out benchmarks/results/eval.json] [--smoke]

Each case is a policy on a task, run over the same episodes (two cells of an additive grid, episode k of
each seeded k) three times in one sitting: the way `icadapt eval` runs by default (one lane: the policy
in this process, ``--workers 2 --slots 4``); the same with twice the slots, as many envs as the next
has, so that what batching alone wins is told apart; and in two lanes (`icadapt.lanes`: each process
with its own copy of the policy and 4 env slots stepped in it). Times include starting the workers and
the lanes, as a sweep's do, so a case needs a sweep's episodes (tens, not a handful) for the ratios to
be a sweep's. Each case reports episodes/min, steps/s, each setting's ratio to the first, and how many
of the episodes agreed with the first's one by one (success, steps, theta).

``--baseline COMMIT`` first runs eval's defaults with the library of an earlier commit (a temporary git
worktree; this script, with that commit's ``src`` first on ``PYTHONPATH``, in a fresh interpreter), case
by case, so that each setting here also gets its ratio to that commit's defaults and its episode-by-
episode agreement with them.

Cases: the scripted expert and the demo's published in-context policy on Meta-World pick-place (state),
the published icadapt policy of LIBERO #60 (state), and, for pick-place pixels and LIBERO #60 pixels, a
policy of the `cpu` preset's shape (icadapt's design) trained for one step on two expert
demonstrations, since no pixel policy is published that succeeds. Its weights do
not change what a step costs, but an untrained policy fails every episode, so its episodes are cut
at ``--step-cap`` steps (a benchmark's budget, not the task's limit): compare steps/s across cases,
episodes/min within one. Prints a table and writes the numbers as JSON. ``--smoke`` runs one episode
per cell of the first case with a published policy, cut at 20 steps, for tests: its numbers mean nothing.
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
from contextlib import nullcontext
from dataclasses import dataclass, replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from worktree import git, worktree  # noqa: E402  (beside this file)

import icadapt  # noqa: E402
from icadapt.envs import make_task  # noqa: E402  (after OMP_NUM_THREADS, which numpy reads on import)
from icadapt.fileio import atomic_path  # noqa: E402
from icadapt.lanes import rollout_lanes  # noqa: E402
from icadapt.policies import PolicySpec  # noqa: E402
from icadapt.records import episode_jobs  # noqa: E402
from icadapt.rollout import rollout  # noqa: E402
from icadapt.sweep import grid_cells  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
GRID = "additive:x:-0.3..0.3:2"


@dataclass(frozen=True)
class Case:
    name: str
    task: str
    obs_mode: str
    policy: str  # "expert", "untrained" (built here) or a published pretrained directory in the repository
    episodes: int  # per cell


CASES = (
    Case("pick-place expert", "metaworld/pick-place-v3", "state", "expert", 16),
    Case("pick-place state", "metaworld/pick-place-v3", "state", "docs/results/demo/pretrained/in-context", 24),
    Case("pick-place pixels", "metaworld/pick-place-v3", "pixels", "untrained", 16),
    Case("libero #60 state", "libero/libero_90/60", "state",
         "docs/results/fig3-libero-60-epyc/pretrained/A-icadapt", 8),
    Case("libero #60 pixels", "libero/libero_90/60", "pixels", "untrained", 8),
)
SETTINGS = (
    {"lanes": 1, "workers": 2, "slots": 4},  # icadapt eval's defaults: the baseline
    {"lanes": 1, "workers": 2, "slots": 8},
    {"lanes": 2, "workers": 0, "slots": 4},
)


def untrained_run(case: Case, root: Path) -> str:
    """A run of the `cpu` preset trained one step on two expert episodes of ``case``'s task and observations."""
    from icadapt.config import CollectConfig, TrainConfig
    from icadapt.data.collect import collect
    from icadapt.policy.config import PRESETS
    from icadapt.training import train

    data = root / f"{case.task.replace('/', '_')}-{case.obs_mode}.hdf5"
    collect(CollectConfig(task=case.task, out=data, episodes=2, obs_mode=case.obs_mode, progress=False))
    # As the recipes train on images: the estimator reads state changes, so it sees the state beside the pixels.
    base = PRESETS["cpu"].replace(pixels_with_state=case.obs_mode == "pixels")
    return str(train(TrainConfig(data=str(data), out=str(data.with_suffix("")), preset="cpu", steps=1,
                                 batch_size=4, progress=False, log_every=1, checkpoint_every=1), base))


def policy_source(case: Case, scratch: Path) -> str:
    if case.policy == "expert":
        return "expert"
    return untrained_run(case, scratch) if case.policy == "untrained" else str(ROOT / case.policy)


def measure(case: Case, spec: PolicySpec, episodes: int, step_cap: int | None, lanes: int, workers: int,
            slots: int) -> tuple[dict, list]:
    task = make_task(case.task, obs_mode=case.obs_mode)
    if step_cap is not None:
        task = replace(task, max_episode_steps=min(step_cap, task.max_episode_steps))
    jobs = [job for i, c in enumerate(grid_cells(GRID)) for job in episode_jobs(c.dynamics, episodes, cell=i)]
    start = time.perf_counter()
    if lanes == 1:
        results = rollout(task, spec.build(task), jobs, slots=slots, workers=workers)
    else:
        results = rollout_lanes(task, spec, jobs, lanes=lanes, slots=slots, workers=workers)
    seconds = time.perf_counter() - start
    steps = sum(r.steps for r in results)
    row = {"case": case.name, "task": case.task, "obs_mode": case.obs_mode, "policy": case.policy,
           "max_episode_steps": task.max_episode_steps, "lanes": lanes, "workers": workers, "slots": slots, "episodes": len(results),
           "successes": sum(r.success for r in results), "errors": sum(r.error is not None for r in results),
           "seconds": seconds, "steps": steps, "episodes_per_minute": 60.0 * len(results) / seconds,
           "steps_per_second": steps / seconds}
    # Through JSON, as a baseline's outcomes arrive: a tuple and the list it is written as compare alike.
    return row, json.loads(json.dumps([r.outcome() for r in results]))


def run_baseline(tree: Path, case: Case, args: argparse.Namespace, out: Path) -> tuple[dict, list]:
    """Eval's defaults for ``case`` with the library in the worktree ``tree``, in a fresh interpreter."""
    command = [sys.executable, str(Path(__file__).resolve()), "--defaults-only", "--out", str(out),
               "--step-cap", str(args.step_cap), "--cases", case.name]
    if args.episodes:
        command += ["--episodes", str(args.episodes)]
    if args.smoke:
        command.append("--smoke")
    subprocess.run(command, check=True, env={**os.environ, "PYTHONPATH": str(tree / "src")})
    report = json.loads(out.read_text())
    if Path(report["library"]) != (tree / "src" / "icadapt").resolve():
        raise RuntimeError(f"the baseline ran the library at {report['library']}, not the worktree's")
    return report["results"][0], report["outcomes"][0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", choices=[c.name for c in CASES], help="default: all")
    parser.add_argument("--episodes", type=int, help="episodes per cell for every case (default: each case's)")
    parser.add_argument("--step-cap", type=int, default=60, help="steps an untrained policy's episode is cut at")
    parser.add_argument("--out", type=Path, default=RESULTS / "eval.json")
    parser.add_argument("--baseline", help="also time eval's defaults with the library of this commit")
    parser.add_argument("--defaults-only", action="store_true", help=argparse.SUPPRESS)  # how a baseline runs
    parser.add_argument("--smoke", action="store_true", help="a test that it runs: one episode per cell of the "
                                                             "first published policy's case, cut at 20 steps")
    args = parser.parse_args()
    settings = SETTINGS[:1] if args.defaults_only else SETTINGS
    cases = [c for c in CASES if args.cases is None or c.name in args.cases]
    if args.smoke:
        cases, args.episodes = [c for c in cases if c.policy not in ("expert", "untrained")][:1], 1
    rows, outcomes_of, comparisons, baselines = [], [], [], []
    load = [os.getloadavg()]
    with tempfile.TemporaryDirectory() as scratch:
        baseline = worktree(args.baseline, Path(scratch) / "baseline") if args.baseline else nullcontext()
        with baseline as tree:
            for case in cases:
                # The baseline first, then this checkout, case by case: the load changes over minutes.
                base_row = run_baseline(tree, case, args, Path(scratch) / "baseline.json") if tree else None
                source = policy_source(case, Path(scratch))
                cap = 20 if args.smoke else args.step_cap if case.policy == "untrained" else None
                measured = [measure(case, PolicySpec(source), args.episodes or case.episodes, cap, **setting)
                            for setting in settings]
                references = [("", "the first", *measured[0])]
                if base_row is not None:
                    baselines.append(base_row[0])
                    references.append(("baseline_", "the baseline", *base_row))
                for row, outcomes in measured:
                    rows.append(row)
                    outcomes_of.append(outcomes)
                    c = {"case": case.name, "lanes": row["lanes"], "slots": row["slots"], "episodes": len(outcomes)}
                    against = ""
                    for prefix, label, ref, ref_outcomes in references:
                        same = sum(a == b for a, b in zip(ref_outcomes, outcomes))
                        speedup = row["episodes_per_minute"] / ref["episodes_per_minute"]
                        c[f"{prefix}same_outcomes"], c[f"{prefix}speedup"] = same, speedup
                        against += f"  {speedup:.2f}x, same {same}/{len(outcomes)} as {label}"
                    comparisons.append(c)
                    side = "baseline " if args.defaults_only else ""
                    print(f"{side}{row['case']:>20}  lanes {row['lanes']}  workers {row['workers']}  "
                          f"slots {row['slots']}  {row['episodes']:>3} episodes  {row['seconds']:7.1f} s  "
                          f"{row['episodes_per_minute']:6.1f} episodes/min  {row['steps_per_second']:6.1f} steps/s  "
                          f"success {row['successes']}{against}")
                load.append(os.getloadavg())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # The load averages (before, then after each case) say how much of the machine other processes took.
    machine = {"cpus": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
               "load_average": load}
    # Which library ran: this checkout's, or a baseline's worktree (--defaults-only under --baseline).
    report = {"machine": machine, "grid": GRID, "settings": settings, "results": rows, "comparisons": comparisons,
              "outcomes": outcomes_of, "library": str(Path(icadapt.__file__).resolve().parent)}
    if args.baseline:
        report["baseline"] = {"commit": git("rev-parse", args.baseline), "results": baselines}
    with atomic_path(args.out) as tmp:  # not write_json_atomic: sorted keys would reorder the grid
        tmp.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
