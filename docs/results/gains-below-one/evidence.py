"""How the least-squares in-context estimator reads more transitions than its window held in training.

    python docs/results/gains-below-one/evidence.py --run RUN [--spans 32 48] [--windows 1024]

RUN is an in-context policy with ``estimator = "least-squares"`` trained under
``affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)`` over K transitions (``runs/icadapt-ls-K32-affine``). On windows
of its demonstrations with a full history of H transitions (H in ``--spans``, each >= K), re-expressed
under a fresh (k, b) each, its run-time estimate of k and b on x is computed three ways:

* ``window``: the last K transitions alone, as in training (``estimator_memory = "window"``);
* ``all, unscaled``: the fit's sums over all H transitions;
* ``all, as K``: the same sums scaled to K transitions' worth, which is what ``estimator_memory =
  "episode"`` does with the transitions that have left the context.

For each it prints the slope of the estimate on the truth (1: unbiased) and the root-mean-square error,
and, first, how much the run amplifies the fit on x: the diagonal of its learned map from the fit to the
estimate (``estimator_units``) divided by its calibration's gain (`DiffusionPolicy.calibrate_estimator`).
Writes ``evidence-<RUN name>.json`` beside this file.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from icadapt.checkpoint import load_policy
from icadapt.data.episodes import read_episodes
from icadapt.data.windows import WindowDataset
from icadapt.dynamics import parse_dynamics
from icadapt.fileio import write_text_atomic
from icadapt.policy.denoiser import affine_fit_sums, ridge_affine_fit
from icadapt.pretrained import source_config

HERE = Path(__file__).resolve().parent
DYNAMICS = "affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)"


@torch.no_grad()
def estimates(policy, dataset: WindowDataset, windows: int, seed: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The true (k - 1, b) on x ``(N, 2)`` and each way's estimate of them."""
    rng = np.random.default_rng(seed)
    full = np.flatnonzero(dataset.window_steps > dataset.history)
    theta = np.stack([rng.uniform(0.5, 1.5, windows), rng.uniform(-0.5, 0.5, windows)], axis=1)
    batch = dataset.windows(rng.choice(full, windows), theta)
    denoiser, k = policy.denoiser, policy.config.history
    pairs, valid = denoiser._transitions(policy.prepare_context(batch, pixels=False))
    a = policy.action_dim
    command, executed, ridge = pairs[..., :a].float(), denoiser.read_executed(pairs), denoiser.fit_ridge()
    older = affine_fit_sums(command[:, :-k], executed[:, :-k], valid[:, :-k])
    raw = {"window": ridge_affine_fit(command[:, -k:], executed[:, -k:], valid[:, -k:], ridge),
           "all, unscaled": ridge_affine_fit(command[:, -k:], executed[:, -k:], valid[:, -k:], ridge, older),
           "all, as K": ridge_affine_fit(command[:, -k:], executed[:, -k:], valid[:, -k:], ridge, older, float(k))}
    out = {}
    for name, fit in raw.items():
        estimate = policy._runtime_estimate(denoiser.estimator_units(fit)).numpy()
        out[name] = np.stack([estimate[:, 0], estimate[:, a]], axis=1)  # x's k - 1, x's b
    return np.stack([theta[:, 0] - 1.0, theta[:, 1]], axis=1), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--spans", type=int, nargs="+", default=[32, 48])
    parser.add_argument("--windows", type=int, default=1024)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    policy = load_policy(args.run)
    if policy.config.estimator != "least-squares":
        raise SystemExit(f"{args.run}: its estimator is {policy.config.estimator!r}, not least-squares")
    episodes = read_episodes(source_config(args.run).data, obs_keys=["state"])
    units, a = policy.denoiser.estimator_units.weight.detach(), policy.action_dim
    gain = policy.estimate_gain
    amplification = {"k": float(units[0, 0] / gain[0]), "b": float(units[a, a] / gain[a])}
    print(f"the fit on x is amplified {amplification['k']:.2f}x (k - 1) and {amplification['b']:.2f}x (b)\n")
    rows = []
    print("| H | fit | k: slope | k: RMSE | b: slope | b: RMSE |")
    print("| --- | --- | --- | --- | --- | --- |")
    for span in args.spans:
        if span < policy.config.history:
            raise SystemExit(f"--spans: {span} is shorter than the run's window of {policy.config.history}")
        dataset = WindowDataset(episodes, parse_dynamics(DYNAMICS), span, policy.config.horizon)
        truth, found = estimates(policy, dataset, args.windows, args.seed)
        for name, estimate in found.items():
            slope = [float(np.polyfit(truth[:, j], estimate[:, j], 1)[0]) for j in range(2)]
            rmse = [float(np.sqrt(np.mean((estimate[:, j] - truth[:, j]) ** 2))) for j in range(2)]
            rows.append({"span": span, "fit": name, "slope": slope, "rmse": rmse})
            print(f"| {span} | {name} | {slope[0]:.2f} | {rmse[0]:.3f} | {slope[1]:.2f} | {rmse[1]:.3f} |")
    record = {"run": args.run, "history": policy.config.history, "dynamics": DYNAMICS, "windows": args.windows,
              "seed": args.seed, "amplification": amplification, "rows": rows}
    write_text_atomic(HERE / f"evidence-{Path(args.run).name}.json", json.dumps(record, indent=1) + "\n",
                      durable=False)


if __name__ == "__main__":
    main()
