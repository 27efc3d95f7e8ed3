"""Train a small in-context policy on Meta-World pick-place and plot its sweep beside the scripted expert's.

    python docs/examples/train_and_sweep.py [--out train_and_sweep] [--budget small|tiny]

Only the Python API (``import icadapt``): scripted demonstrations executed with action noise (DART),
a policy trained under random x biases U(-0.5, 0.5) with icadapt's defaults, a sweep of it and of the
scripted expert over fixed biases, then both success curves in one plot with their 95% intervals and
the policy's RED. The expert replays its nominal actions, so it fails where the bias is large; the
policy reads the bias from its own history and compensates. ``--out`` must be a new directory.

The ``small`` budget (the default: 30 demonstrations, 3000 steps at batch 32, 5 cells of 10 episodes)
took 24 minutes on 2 CPU cores shared with other jobs (load average 7); there the policy scored 4/10 and
5/10 at eps = -0.5 and +0.5, where the expert scored 0/10, and 7/10 at eps = 0 (the expert 10/10): 3000
steps are a short run, `make demo` trains 6000. ``tiny`` only checks that the example runs
(tests/test_api.py), and its numbers mean nothing.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import icadapt

TASK = "metaworld/pick-place-v3"
TRAIN_DYNAMICS = "additive:x:U(-0.5,0.5)"
DELTA = 0.5  # the half-width of that training range, against which the plot shades and RED measures


@dataclass(frozen=True)
class Budget:
    demos: int
    steps: int
    batch_size: int
    grid: str
    episodes: int
    model: dict = field(default_factory=dict)  # the cpu preset's fields changed (TrainConfig.model)


BUDGETS = {
    "small": Budget(demos=30, steps=3000, batch_size=32, grid="additive:x:-1.0..1.0:5", episodes=10),
    "tiny": Budget(demos=4, steps=10, batch_size=8, grid="additive:x:-0.5..0.5:2", episodes=1,
                   model={"layers": 1, "width": 32, "num_inference_steps": 2}),
}


def sweep(policy: str, out: Path, budget: Budget) -> icadapt.Curve:
    result = icadapt.run_eval(icadapt.EvalConfig(policy=policy, task=TASK, out=out, sweep=budget.grid,
                                                 episodes=budget.episodes, workers=0, progress=False))
    return icadapt.Curve(label="scripted expert" if policy == "expert" else "in-context policy",
                         eps=tuple(c.value for c in result.cells),
                         successes=tuple(c.success.successes for c in result.cells),
                         episodes=tuple(c.success.episodes for c in result.cells),
                         delta=None if policy == "expert" else DELTA)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("train_and_sweep"))
    parser.add_argument("--budget", choices=sorted(BUDGETS), default="small")
    args = parser.parse_args()
    budget, out = BUDGETS[args.budget], args.out

    icadapt.collect(icadapt.CollectConfig(task=TASK, out=out / "demos.hdf5", episodes=budget.demos, noise=0.3,
                                          drop_noops=False, progress=False))
    # A short run: the estimator learns at 10x the learning rate, as `make demo` trains it.
    run = icadapt.train(icadapt.TrainConfig(data=str(out / "demos.hdf5"), out=str(out / "run"), obs_encoder="state",
                                            model=budget.model, train_dynamics=TRAIN_DYNAMICS, steps=budget.steps,
                                            batch_size=budget.batch_size, estimator_lr_scale=10.0,
                                            checkpoint_every=budget.steps, progress=False))
    curves = [sweep(str(run), out / "sweeps" / "policy", budget), sweep("expert", out / "sweeps" / "expert", budget)]
    plot = icadapt.plot_success_curves(curves, out / "success_curves.png", title=f"{TASK}, additive x bias")
    print(f"plot: {plot}")
    policy = curves[0]
    try:
        red = icadapt.red_from_counts(policy.eps, policy.successes, policy.episodes, DELTA)
    except ValueError as err:  # RED needs success inside the training range, and a grid reaching past it
        print(f"RED: undefined at this budget ({err})")
    else:
        print(f"RED (mean [bootstrap 95%], each side): {icadapt.format_red(red)}")


if __name__ == "__main__":
    main()
