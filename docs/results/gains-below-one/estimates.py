"""What each estimator believes, step by step, when the arm is slowed (k = 0.5 on x) or sped up.

    python docs/results/gains-below-one/estimates.py --run RUN [--gain 0.5] [--episodes 20] [--steps 80]
    python docs/results/gains-below-one/estimates.py --gain 0.5 --plot-only

RUN is an in-context policy trained under ``affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)`` (here
``runs/icadapt-ls-K32-affine``: its checkpoints are not published, so it is retrained by the command in
README.md). Both estimators act in closed loop under ``affine:x:k=GAIN,b=B`` for B = -0.5 .. +0.5
(``--episodes`` per B, episode j with env seed j, all in lockstep for ``--steps`` steps):

* the in-context policy's estimator (``current_estimate``: its [k - 1, b] for every action dimension),
  over its window of K transitions, as trained;
* the same estimator fitting every transition since the episode began (``--estimator-memory episode``);
* the classical online least-squares estimator (`icadapt.adapters.ExplicitEstimator`, the README's
  ``explicit``), wrapped here around the scripted expert so that only its estimate differs from the
  expert's commands; it fits its inverse-dynamics model on RUN's training demonstrations.

Each step records the estimates of k and b on x, and the compensation error they leave: a policy that
wants to execute a* commands (a* - b^) / max(k^, MIN_GAIN) (both estimators bound the gain they divide
by, `icadapt.policy.policy.MIN_GAIN`), which executes k / max(k^, MIN_GAIN) (a* - b^) + b, so at a* = 0
the executed action is off by ``b - k b^ / max(k^, MIN_GAIN)``. Writes ``estimates-k<GAIN>.json`` (per B and step: the
mean and standard deviation over episodes) and ``estimates-k<GAIN>.png`` beside this file, and prints
the table the README quotes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from icadapt.dynamics import parse_dynamics
from icadapt.envs import make_task
from icadapt.envs.wrappers import DynamicsWrapper
from icadapt.fileio import atomic_path, write_text_atomic
from icadapt.policies import ExplicitOptions, PolicySpec
from icadapt.policy.policy import MIN_GAIN
from icadapt.pretrained import source_config

HERE = Path(__file__).resolve().parent
TASK = "metaworld/pick-place-v3"
BIASES = (-0.5, -0.25, 0.0, 0.25, 0.5)
REPORTED = (2, 5, 10, 20, 40, 79)  # steps the table shows


def rollout(spec: PolicySpec, gain: float, episodes: int, steps: int) -> dict[str, np.ndarray]:
    """Closed-loop estimates of k and b on x, ``(len(BIASES), episodes, steps)`` each."""
    task = make_task(TASK)
    policy = spec.build(task)
    envs = [DynamicsWrapper(task.make_env(), parse_dynamics(f"affine:x:k={gain:g},b={b:g}"))
            for b in BIASES for _ in range(episodes)]
    try:
        obs = [env.reset(seed=j % episodes)[0] for j, env in enumerate(envs)]
        policy.reset()
        torch.manual_seed(0)  # the sampler's noise, so that a rerun repeats the rollouts
        k_hat, b_hat = [], []
        for _ in range(steps):
            batch = {key: np.stack([o[key] for o in obs]) for key in obs[0]}
            commanded = policy.select_action(batch)
            estimate = np.asarray(policy.current_estimate())
            k_hat.append(estimate[:, 0] + 1.0)  # [k - 1, b] over every action dim: x's k, then x's b
            b_hat.append(estimate[:, commanded.shape[1]])
            obs = [env.step(a)[0] for env, a in zip(envs, commanded)]
    finally:
        for env in envs:
            env.close()
    shape = (len(BIASES), episodes, steps)
    return {"k": np.stack(k_hat, axis=1).reshape(shape), "b": np.stack(b_hat, axis=1).reshape(shape)}


def summarize(est: dict[str, np.ndarray], gain: float) -> dict[str, dict[str, list]]:
    bias = np.asarray(BIASES)[:, None, None]
    error = bias - gain * est["b"] / np.maximum(est["k"], MIN_GAIN)  # what inversion leaves on x at a* = 0
    return {name: {"mean": values.mean(axis=1).tolist(), "sd": values.std(axis=1).tolist()}
            for name, values in (("k", est["k"]), ("b", est["b"]), ("error", error))}


def plot(record: dict, png: Path) -> None:
    """The three panels of ``record`` (k^, b^ and the offset per step, one line per estimator and b)."""
    gain, results = record["gain"], record["estimators"]
    fig = Figure(figsize=(11, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(1, 3, i + 1) for i in range(3)]
    colours = {b: c for b, c in zip(BIASES, ("tab:blue", "tab:cyan", "tab:gray", "tab:orange", "tab:red"))}
    for (name, res), style in zip(results.items(), ("-", "-.", "--")):
        for ax, key, label in zip(axes, ("k", "b", "error"), (f"estimated k on x (true {gain:g})", "estimated b on x",
                                                               "b - k b^ / max(k^, MIN_GAIN) on x")):
            for i, b in enumerate(BIASES):
                ax.plot(res[key]["mean"][i], linestyle=style, color=colours[b],
                        label=f"{name.split(' (')[0]}, b = {b:+g}" if key == "b" else None)
            ax.set_xlabel("steps since episode start")
            ax.set_title(label, fontsize=9)
            ax.grid(alpha=0.3)
    axes[0].axhline(gain, color="black", linewidth=0.8, linestyle=":")
    for b in BIASES:
        axes[1].axhline(b, color=colours[b], linewidth=0.6, linestyle=":")
    axes[2].axhline(0.0, color="black", linewidth=0.8, linestyle=":")
    fig.legend(*axes[1].get_legend_handles_labels(), loc="outside lower center", ncol=5, fontsize=6)
    fig.suptitle(f"pick-place, k = {gain:g} on x: per-step estimates, mean over {record['episodes']} episodes per b "
                 "(solid: in-context window, dash-dot: in-context episode, dashed: explicit)", fontsize=9)
    with atomic_path(png, durable=False) as tmp:
        fig.savefig(tmp, format="png", dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="an in-context run trained under an affine x range")
    parser.add_argument("--gain", type=float, default=0.5, help="the true k on x")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--steps", type=int, default=80)
    parser.add_argument("--plot-only", action="store_true", help="redraw the figure from estimates-k<GAIN>.json")
    args = parser.parse_args()
    stem = f"estimates-k{args.gain:g}"  # not Path.with_suffix: k0.5 has a dot of its own
    if args.plot_only:
        plot(json.loads((HERE / f"{stem}.json").read_text()), HERE / f"{stem}.png")
        return
    if not args.run:
        parser.error("--run is required unless --plot-only")
    data = source_config(args.run).data
    name = Path(args.run).name
    policies = {f"in-context, window ({name})": PolicySpec(args.run),
                f"in-context, episode ({name})": PolicySpec(args.run, estimator_memory="episode"),
                "explicit (least squares)": PolicySpec("expert", adapter="explicit", options=ExplicitOptions(data=data))}
    gain = args.gain
    results = {name: summarize(rollout(spec, gain, args.episodes, args.steps), gain) for name, spec in policies.items()}
    record = {"task": TASK, "gain": gain, "biases": list(BIASES), "episodes": args.episodes, "steps": args.steps,
              "run": args.run, "estimators": results}
    write_text_atomic(HERE / f"{stem}.json", json.dumps(record, indent=1) + "\n", durable=False)

    print(f"k = {gain:g}:")
    print("| estimator | true b | " + " | ".join(f"step {s}: k^, b^, error" for s in REPORTED) + " |")
    print("| --- | --- |" + " --- |" * len(REPORTED))
    for name, res in results.items():
        for i, b in enumerate(BIASES):
            cells = [f"{res['k']['mean'][i][s]:.2f}, {res['b']['mean'][i][s]:+.2f}, {res['error']['mean'][i][s]:+.2f}"
                     for s in REPORTED if s < args.steps]
            print(f"| {name} | {b:+g} | " + " | ".join(cells) + " |")
    plot(record, HERE / f"{stem}.png")


if __name__ == "__main__":
    main()
