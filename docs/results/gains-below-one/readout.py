"""How right is a least-squares run's read-out of the executed action, on its own motion in closed loop?

    python docs/results/gains-below-one/readout.py --run runs/NAME [--gain 1] [--episodes 5]
    python docs/results/gains-below-one/readout.py --table-only

The direct fit (``icadapt eval --estimator-fit direct``) fits ``executed = k c + b`` on the run's
read-out: each transition's executed action, read from the state changes by the run's learned
inverse-dynamics model. Where the read-out is off on the run's own motion, the fit is off with it.
Here RUN acts with the direct fit and the episode memory under ``affine:x:k=GAIN,b=B`` for B = -0.5,
0, +0.5 (``--episodes`` per B, episode j with env seed j, as ``icadapt eval --seed 0``). Each
transition that leaves the run's window (all but the last K of an episode) is recorded as the run
read it, and matched by its command to the simulator's trace of what it executed (the dynamics'
output clipped to the action box, as the simulator clips it). On x it reports, per B:

* the read-out's error against the truth: mean and RMS, over the transitions read inside the box;
* the slope of the read-out on the truth (1 for a right read-out);
* the episode's direct fit of k and b (the run's own objective: prior, bound rule, every transition
  recorded), on the read-out and on the truth, averaged over episodes, against the cell's k and b.

Once per run it also gives the slope of the read-out on the truth over the windows training
calibrates the estimator on (`icadapt.training.calibration_windows`: the run's demonstrations under
its training dynamics, its seed), which a calibration of the read-out fitted there, as `explicit`
fits its inverse-dynamics model's, would divide by.

Writes ``readout.json`` beside this file (``closed_loop``: one entry per run, gain and B;
``training_windows``: one per run; both kept across reruns) and prints the tables the README quotes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from icadapt.data.episodes import read_episodes
from icadapt.data.windows import WindowDataset
from icadapt.envs import make_task
from icadapt.fileio import write_text_atomic
from icadapt.policies import PolicySpec
from icadapt.policy.denoiser import affine_fit_sums, solve_affine_fit
from icadapt.policy.policy import ACTION_BOUND, DIRECT_PRIOR
from icadapt.pretrained import load_source, source_config
from icadapt.records import EpisodeJob
from icadapt.rollout import rollout
from icadapt.sweep import grid_cells
from icadapt.training import CALIBRATION_WINDOWS, calibration_windows

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "readout.json"
TASK = "metaworld/pick-place-v3"
X = 0  # the perturbed dimension


def recorded_rollout(run: str, cell, episodes: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per episode, ``(command, read-out, truth)`` of x over the transitions that left RUN's window."""
    task = make_task(TASK)
    policy = PolicySpec(run, estimator_fit="direct", estimator_memory="episode").build(task)
    if policy.config.action_scale != 1.0:
        raise SystemExit("readout.py matches commands in env units: it needs a run with action_scale 1")
    read = policy.denoiser.read_transitions
    seen: list[tuple[np.ndarray, np.ndarray]] = []

    def recording(batch, oldest=False):
        command, executed, valid = read(batch, oldest=oldest)
        if oldest:  # the transition leaving the window, once per step: each is recorded once
            unnorm = (policy.normalizer.unnormalize("action", x)[:, 0].numpy() for x in (command, executed))
            seen.extend((c, e) for c, e, v in zip(*unnorm, valid[:, 0].numpy()) if v)
        return command, executed, valid

    policy.denoiser.read_transitions = recording
    jobs = [EpisodeJob(index=j, seed=j, dynamics=cell.dynamics) for j in range(episodes)]
    results = rollout(task, policy, jobs, slots=1, workers=0, traces=True)
    by_command = {np.round(c, 5).tobytes(): e for c, e in seen}
    out = []
    for result in results:
        commanded = result.trace.commanded.astype(np.float32)
        truth = np.clip(result.trace.executed, -ACTION_BOUND, ACTION_BOUND)
        keys = [np.round(c, 5).tobytes() for c in commanded]
        hit = np.array([k in by_command for k in keys])
        readout = np.array([by_command[k][X] for k, h in zip(keys, hit) if h])
        out.append((commanded[hit, X], readout, truth[hit, X]))
    return out


def direct_fit(command: np.ndarray, executed: np.ndarray) -> tuple[float, float]:
    """The direct fit's ``(k, b)`` over one episode's transitions on x (those read at the bound left out)."""
    c, e = (torch.as_tensor(v, dtype=torch.float64).reshape(1, -1, 1) for v in (command, executed))
    sums = affine_fit_sums(c, e, e.abs() < ACTION_BOUND)
    estimate = solve_affine_fit(sums, torch.full((1,), DIRECT_PRIOR, dtype=torch.float64))[0]
    return 1.0 + float(estimate[0]), float(estimate[1])


def summary(run: str, gain: float, cell, episodes: list) -> dict:
    command, readout, truth = (np.concatenate(x) for x in zip(*episodes))
    inside = np.abs(truth) < ACTION_BOUND
    error = readout[inside] - truth[inside]
    slope = float(np.polyfit(truth[inside], readout[inside], 1)[0])
    fits = np.array([[*direct_fit(c, r), *direct_fit(c, t)] for c, r, t in episodes if len(c) > 1])
    return {"run": run, "gain": gain, "b": cell.value, "episodes": len(episodes), "transitions": int(len(truth)),
            "inside": int(inside.sum()), "error_mean": float(error.mean()), "error_rms": float(np.sqrt((error ** 2).mean())),
            "slope": slope, "k_readout": float(fits[:, 0].mean()), "b_readout": float(fits[:, 1].mean()),
            "k_truth": float(fits[:, 2].mean()), "b_truth": float(fits[:, 3].mean())}


def training_slope(run: str) -> dict:
    """The slope of RUN's read-out on the truth on x over its calibration windows."""
    config = source_config(run)
    data = Path(config.require("data", "readout.py reads the run's demonstrations"))
    policy = load_source(run)
    dataset = WindowDataset(read_episodes(data if data.is_absolute() else Path(run) / data).episodes,
                            config.train_dynamics, policy.config.history, policy.config.horizon)
    windows = calibration_windows(dataset, np.random.default_rng([int(config.train["seed"]), 2]), CALIBRATION_WINDOWS)
    with torch.no_grad():
        _, readout, valid = policy.denoiser.read_transitions(policy.prepare_context(windows, pixels=False))
    coef, a = windows["coefficients"].float(), policy.action_dim
    truth = policy.normalizer.normalize("action", coef[:, None, :a] * windows["past_actions"].float() + coef[:, None, a:])
    read, true = readout[valid][:, X].double(), truth[valid][:, X].double()
    slope = float(((true - true.mean()) * (read - read.mean())).mean() / ((true - true.mean()) ** 2).mean())
    return {"run": run, "windows": CALIBRATION_WINDOWS, "transitions": int(valid.sum()), "slope": slope}


def table(results: list[dict]) -> str:
    lines = ["| run | k | b | transitions (inside the box) | read-out error, mean / RMS | slope on the truth "
             "| fit on the read-out: k, b | fit on the truth: k, b |", "| --- |" + " --- |" * 7]
    for r in sorted(results, key=lambda r: (r["run"], r["gain"], r["b"])):
        lines.append(f"| {Path(r['run']).name} | {r['gain']:g} | {r['b']:+g} | {r['transitions']} ({r['inside']}) "
                     f"| {r['error_mean']:+.3f} / {r['error_rms']:.3f} | {r['slope']:.2f} "
                     f"| {r['k_readout']:.2f}, {r['b_readout']:+.2f} | {r['k_truth']:.2f}, {r['b_truth']:+.2f} |")
    return "\n".join(lines)


def training_table(results: list[dict]) -> str:
    lines = ["| run | calibration windows (transitions) | slope of the read-out on the truth, x |", "| --- | --- | --- |"]
    lines += [f"| {Path(r['run']).name} | {r['windows']} ({r['transitions']}) | {r['slope']:.2f} |"
              for r in sorted(results, key=lambda r: r["run"])]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="a least-squares in-context run trained under affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)")
    parser.add_argument("--gain", type=float, default=1.0)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--table-only", action="store_true", help="print the table from readout.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() else {"closed_loop": [], "training_windows": []}

    def save() -> None:
        write_text_atomic(RESULTS, json.dumps(results, indent=1) + "\n", durable=False)

    if not args.table_only:
        if not args.run:
            parser.error("--run is required unless --table-only")
        if not any(r["run"] == args.run for r in results["training_windows"]):
            results["training_windows"].append(training_slope(args.run))
            save()
        for cell in grid_cells(f"affine:x:k={args.gain:g},b=-0.5..0.5:3"):
            if any((r["run"], r["gain"], r["b"]) == (args.run, args.gain, cell.value) for r in results["closed_loop"]):
                continue
            results["closed_loop"].append(summary(args.run, args.gain, cell, recorded_rollout(args.run, cell, args.episodes)))
            save()
            print(f"{cell.label}: done", flush=True)
    print(table(results["closed_loop"]))
    print()
    print(training_table(results["training_windows"]))


if __name__ == "__main__":
    main()
