"""What icadapt-xg's estimator believes, step by step, under one fault at a time.

    python docs/results/gripper-pick-place/with-x-bias/estimates.py --run runs/icadapt-xg [--episodes 10] [--steps 120]
    python docs/results/gripper-pick-place/with-x-bias/estimates.py --table-only

RUN is ``icadapt-xg`` as this directory's README trains it. For each bound variant of ``bounds.py`` given
(``--variants``), the policy acts in closed loop for ``--steps`` steps in each fixed cell below
(``--episodes`` per cell, episode j with env seed j, all in lockstep), and each step records its run-time
estimate (``current_estimate``, what it inverts): x's bias and the gripper's gain and bias, in the
estimator's (normalized) units. "x bias -0.5" is eps = -0.5, which executes the command plus 0.5 (the
paper's convention, executed = commanded - eps), so its b reads about +0.5. Writes ``estimates.json`` beside this file (per variant, cell and step, the mean over the
episodes, and each cell's successes within the steps) and prints the README's table.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from bounds import HERE, TASK, VARIANTS, set_bound

from icadapt.dynamics import parse_dynamics
from icadapt.envs import make_task
from icadapt.envs.wrappers import DynamicsWrapper
from icadapt.fileio import write_text_atomic
from icadapt.policies import PolicySpec

RESULTS = HERE / "estimates.json"
CELLS = {
    "x bias -0.5": "additive:x:=-0.5",
    "no fault": "additive:x:=0",
    "x bias +0.5": "additive:x:=0.5",
    "gripper k 0.5": "affine:gripper:k=0.5,b=0",
    "gripper b -0.5": "affine:gripper:k=1,b=-0.5",
    "gripper b +0.5": "affine:gripper:k=1,b=0.5",
}
X, GRIPPER = 0, 3
REPORTED = (5, 20, 40, 79, 119)  # steps the table shows


def rollout(policy, episodes: int, steps: int) -> dict[str, dict]:
    """Per cell: the mean over episodes of x's b, the gripper's k and b at each step, and the successes."""
    task = make_task(TASK)
    envs = [DynamicsWrapper(task.make_env(), parse_dynamics(spec)) for spec in CELLS.values() for _ in range(episodes)]
    a = policy.action_dim
    try:
        obs = [env.reset(seed=j % episodes)[0] for j, env in enumerate(envs)]
        policy.reset()
        torch.manual_seed(0)  # the sampler's noise, so that a rerun repeats the rollouts
        estimates, succeeded = [], np.zeros(len(envs), dtype=bool)
        for _ in range(steps):
            commanded = policy.select_action({key: np.stack([o[key] for o in obs]) for key in obs[0]})
            estimates.append(np.asarray(policy.current_estimate()))
            stepped = [env.step(action) for env, action in zip(envs, commanded)]
            obs = [s[0] for s in stepped]
            succeeded |= np.array([bool(s[4].get("success", False)) for s in stepped])
    finally:
        for env in envs:
            env.close()
    est = np.stack(estimates, axis=1).reshape(len(CELLS), episodes, steps, 2 * a)
    won = succeeded.reshape(len(CELLS), episodes)
    return {name: {"x_b": est[i, :, :, a + X].mean(0).tolist(),
                   "gripper_k": (1.0 + est[i, :, :, GRIPPER]).mean(0).tolist(),
                   "gripper_b": est[i, :, :, a + GRIPPER].mean(0).tolist(),
                   "successes": int(won[i].sum()), "episodes": episodes}
            for i, name in enumerate(CELLS)}


def table(record: dict) -> str:
    """One row per variant and cell: its successes, then x's b^ and the gripper's k^, b^ at the reported steps."""
    steps = [s for s in REPORTED if s < record["steps"]]
    lines = ["| estimate bound | cell | successes | " + " | ".join(f"step {s}: x b^, gripper k^, b^" for s in steps) + " |",
             "| --- | --- | --- |" + " --- |" * len(steps)]
    for variant, cells in record["variants"].items():
        for name, c in cells.items():
            values = [f"{c['x_b'][s]:+.2f}, {c['gripper_k'][s]:.2f}, {c['gripper_b'][s]:+.2f}" for s in steps]
            lines.append(f"| {variant} | {name} | {c['successes']}/{c['episodes']} | " + " | ".join(values) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="icadapt-xg, trained by the README's command")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=["as trained", "gains at the trained range"])
    parser.add_argument("--table-only", action="store_true", help="print the table from estimates.json")
    args = parser.parse_args()
    if args.table_only:
        print(table(json.loads(RESULTS.read_text())))
        return
    if not args.run:
        parser.error("--run is required unless --table-only")
    record = {"task": TASK, "run": args.run, "episodes": args.episodes, "steps": args.steps, "variants": {}}
    for variant in args.variants:
        policy = PolicySpec(args.run).build(make_task(TASK))
        set_bound(policy, variant)
        record["variants"][variant] = rollout(policy, args.episodes, args.steps)
    write_text_atomic(RESULTS, json.dumps(record, indent=1) + "\n", durable=False)
    print(table(record))


if __name__ == "__main__":
    main()
