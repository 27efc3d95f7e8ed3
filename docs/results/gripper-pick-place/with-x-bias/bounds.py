"""How the bound on the run-time estimate decides icadapt-xg's success under an x bias and a gripper fault.

    python docs/results/gripper-pick-place/with-x-bias/bounds.py --run runs/icadapt-xg [--episodes 100]
    python docs/results/gripper-pick-place/with-x-bias/bounds.py --table-only

RUN is ``icadapt-xg`` as this directory's README trains it (its checkpoints are not published), calibrated at
d1dc62f: every entry of its estimate, ``[k - 1, b]`` per action dimension, bounded at twice the largest
coefficient seen on its calibration windows. Each variant sets other bounds on the same weights, then
plays the README's schedules on eval's episodes (100, episode k with env seed k), as ``icadapt eval
--schedules ... --seed 0 --workers 0`` does:

* ``as trained``: the bounds the run was calibrated with;
* ``gains at the trained range``: the gains' entries halved, to the largest |k - 1| seen, the biases' kept at
  twice theirs. That is the rule `DiffusionPolicy.calibrate_estimator` applies since e479373 (on the same
  windows, so the same numbers);
* ``all at the trained range``: every entry halved;
* ``gripper uncompensated``: the gripper's entries zeroed, so that only x is compensated.

Writes ``bounds.json`` beside this file (one entry per variant and schedule, kept across reruns, so an
interrupted run resumes) and prints the README's table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from icadapt.dynamics import parse_dynamics
from icadapt.envs import make_task
from icadapt.evaluate import evaluate
from icadapt.fileio import write_text_atomic
from icadapt.metrics import SuccessRate
from icadapt.policies import PolicySpec

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "bounds.json"
TASK = "metaworld/pick-place-v3"
SCHEDULES = {
    "both faults (in distribution)": "additive:x:U(-0.5,0.5)&affine:gripper:k=U(0.5,1.5),b=U(-0.5,0.5)",
    "x bias alone": "additive:x:U(-0.5,0.5)",
    "gripper fault alone": "affine:gripper:k=U(0.5,1.5),b=U(-0.5,0.5)",
}
VARIANTS = ("as trained", "gains at the trained range", "all at the trained range", "gripper uncompensated")
GRIPPER = 3  # the gripper's action dimension on Meta-World


def set_bound(policy, variant: str) -> list[float]:
    """Change ``policy``'s estimate bound in place to ``variant``'s; the bound it now has."""
    bound, a = policy.estimate_bound, policy.action_dim
    if variant == "gains at the trained range":
        bound[:a] /= 2
    elif variant == "all at the trained range":
        bound /= 2
    elif variant == "gripper uncompensated":
        bound[[GRIPPER, a + GRIPPER]] = 0.0
    elif variant != "as trained":
        raise ValueError(f"unknown variant {variant!r}; known: {VARIANTS}")
    return bound.tolist()


def table(results: list[dict]) -> str:
    """The README's table: one row per variant, one column per schedule, success with its Wilson interval."""
    cells = {(r["variant"], r["schedule"]): SuccessRate(r["successes"], r["episodes"]) for r in results}
    lines = ["| estimate bound | " + " | ".join(SCHEDULES) + " |", "| --- |" + " --- |" * len(SCHEDULES)]
    for variant in VARIANTS:
        row = [cells[variant, s].text() if (variant, s) in cells else "not run" for s in SCHEDULES]
        lines.append(f"| {variant} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="icadapt-xg, trained by the README's command")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=VARIANTS)
    parser.add_argument("--schedules", nargs="+", choices=list(SCHEDULES), default=list(SCHEDULES))
    parser.add_argument("--table-only", action="store_true", help="print the table from bounds.json")
    args = parser.parse_args()
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() else []
    if not args.table_only:
        if not args.run:
            parser.error("--run is required unless --table-only")
        task = make_task(TASK)
        for variant in args.variants:
            for name in args.schedules:
                if any(r["variant"] == variant and r["schedule"] == name for r in results):
                    continue
                policy = PolicySpec(args.run).build(task)
                bound = set_bound(policy, variant)
                start = time.perf_counter()
                episodes = evaluate(task, policy, parse_dynamics(SCHEDULES[name]), args.episodes, base_seed=0, workers=0)
                results.append({"variant": variant, "schedule": name, "spec": SCHEDULES[name], "bound": bound,
                                "successes": sum(e.success for e in episodes), "episodes": len(episodes),
                                "seconds": round(time.perf_counter() - start, 1), "run": args.run})
                write_text_atomic(RESULTS, json.dumps(results, indent=1) + "\n", durable=False)
                print(f"{variant}, {name}: {SuccessRate(results[-1]['successes'], len(episodes)).text()}", flush=True)
    print(table(results))


if __name__ == "__main__":
    main()
