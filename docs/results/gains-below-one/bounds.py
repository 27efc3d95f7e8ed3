"""Does holding the gain estimate within the trained range (e479373) change the k = 0.5 cells?

    python docs/results/gains-below-one/bounds.py --run runs/icadapt-ls-K8-affine [--gain 0.5]
    python docs/results/gains-below-one/bounds.py --table-only

RUN was calibrated before e479373, with every entry of its estimate bounded at twice the largest
coefficient seen in training. Here the gains' entries are halved, to the largest |k - 1| seen, which
is the rule `DiffusionPolicy.calibrate_estimator` applies since e479373 on the same windows, and the
policy plays fig5's cells ``affine:x:k=GAIN,b=-0.5..0.5:5``, 20 episodes each, on eval's seeds
(episode k with env seed k, as ``icadapt eval --sweep ... --seed 0 --workers 0``). Writes
``bounds.json`` beside this file (one entry per run, gain and cell, kept across reruns) and prints the
README's table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from icadapt.envs import make_task
from icadapt.evaluate import evaluate
from icadapt.fileio import write_text_atomic
from icadapt.metrics import SuccessRate
from icadapt.policies import PolicySpec
from icadapt.sweep import grid_cells

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "bounds.json"
TASK = "metaworld/pick-place-v3"


def table(results: list[dict]) -> str:
    """One row per run and gain: each cell's successes, and the pooled count with its Wilson interval."""
    keys = sorted(dict.fromkeys((r["run"], r["gain"]) for r in results))
    labels = list(dict.fromkeys(r["b"] for r in results))
    lines = ["| run, gains at the trained range | k | " + " | ".join(f"b = {b:+g}" for b in labels) + " | pooled |",
             "| --- | --- |" + " --- |" * (len(labels) + 1)]
    for run, gain in keys:
        cells = {r["b"]: r for r in results if (r["run"], r["gain"]) == (run, gain)}
        pooled = SuccessRate(sum(c["successes"] for c in cells.values()), sum(c["episodes"] for c in cells.values()))
        row = [f"{cells[c]['successes']}/{cells[c]['episodes']}" if c in cells else "not run" for c in labels]
        lines.append(f"| {Path(run).name} | {gain:g} | " + " | ".join(row) + f" | {pooled.text()} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="an in-context run trained under affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)")
    parser.add_argument("--gain", type=float, default=0.5)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--table-only", action="store_true", help="print the table from bounds.json")
    args = parser.parse_args()
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() else []
    if not args.table_only:
        if not args.run:
            parser.error("--run is required unless --table-only")
        task = make_task(TASK)
        for cell in grid_cells(f"affine:x:k={args.gain:g},b=-0.5..0.5:5"):
            if any((r["run"], r["gain"], r["cell"]) == (args.run, args.gain, cell.label) for r in results):
                continue
            policy = PolicySpec(args.run).build(task)
            policy.estimate_bound[: policy.action_dim] /= 2
            start = time.perf_counter()
            episodes = evaluate(task, policy, cell.dynamics, args.episodes, base_seed=0, workers=0)
            results.append({"run": args.run, "gain": args.gain, "cell": cell.label, "b": cell.value,
                            "successes": sum(e.success for e in episodes), "episodes": len(episodes),
                            "bound": policy.estimate_bound.tolist(), "seconds": round(time.perf_counter() - start, 1)})
            write_text_atomic(RESULTS, json.dumps(results, indent=1) + "\n", durable=False)
            print(f"{cell.label}: {results[-1]['successes']}/{len(episodes)}", flush=True)
    print(table(results))


if __name__ == "__main__":
    main()
