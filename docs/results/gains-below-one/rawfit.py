"""Is the in-context estimator's inverse-dynamics read-out good enough for `explicit`'s least squares?

    python docs/results/gains-below-one/rawfit.py --run runs/NAME [--gain 0.5] [--prior 1.0]
    python docs/results/gains-below-one/rawfit.py --table-only

The least-squares estimator reads each transition's executed action from its state changes (a learned
inverse-dynamics model, supervised on the executed actions in training), fits ``executed = k c + b`` by
ridge regression over the K transitions of its window, and maps the fit through a learned linear layer
and a calibration to the estimate it inverts. `explicit` (online least squares around a nominal policy)
does the same fit over every transition since the episode began, with a fixed prior at k = 1, b = 0 and
with the steps whose executed action lies at the bound left out, on a linear inverse-dynamics model.

Here RUN's weights play fig5's cells ``affine:x:k=GAIN,b=-0.5..0.5:5`` (20 episodes each, on eval's
seeds: episode k with env seed k, as ``icadapt eval --sweep ... --seed 0 --workers 0``) with their
own read-out but `explicit`'s fit: in env units, over the whole episode, prior ``--prior``, steps read at
the bound dropped per dimension, and no learned map or calibration after it (the estimate is still
held within the run's trained range, as the run's own is). If that closes the gap to `explicit`, the
gap lies in the window's fit and what follows it; if not, in the read-out on the policy's own motion.
Writes ``rawfit.json`` beside this file (one entry per run, gain, prior and cell, kept across reruns)
and prints the table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from diffusers.utils.torch_utils import randn_tensor

from icadapt.envs import make_task
from icadapt.evaluate import evaluate
from icadapt.fileio import write_text_atomic
from icadapt.metrics import SuccessRate
from icadapt.policies import PolicySpec
from icadapt.policy import DiffusionPolicy
from icadapt.policy.denoiser import FIT_MEMORY
from icadapt.policy.policy import MIN_GAIN
from icadapt.policy.sampling import denoise
from icadapt.sweep import grid_cells

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "rawfit.json"
TASK = "metaworld/pick-place-v3"
BOUND = 1.0  # the action box, as `ExplicitEstimator.action_bound`


def fit_sums(policy: DiffusionPolicy, pairs: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``(B, 5, A)`` sums of 1, c, c^2, e, e c in env units over the valid transitions whose read executed
    action e lies inside the box, per dimension (`ExplicitEstimator`'s statistics)."""
    a = policy.action_dim
    command = policy.normalizer.unnormalize("action", pairs[..., :a].float())
    executed = policy.normalizer.unnormalize("action", policy.denoiser.read_executed(pairs))
    usable = (valid[..., None] & (executed.abs() < BOUND)).float()
    c, e = command * usable, executed * usable
    return torch.stack([usable.sum(1), c.sum(1), (c * c).sum(1), e.sum(1), (e * c).sum(1)], dim=1)


def solve(sums: torch.Tensor, prior: float) -> torch.Tensor:
    """``(B, 2A)`` as ``[k - 1, b]``: `ExplicitEstimator._solve`'s 2x2 normal equations with the prior at k = 1, b = 0."""
    s1, sc, scc, se, sec = sums.unbind(1)
    a11, a12, a22 = scc + prior, sc, s1 + prior
    r1, r2 = sec + prior, se
    det = a11 * a22 - a12 ** 2
    return torch.cat([(r1 * a22 - a12 * r2) / det - 1.0, (a11 * r2 - a12 * r1) / det], dim=-1)


def with_explicit_fit(policy: DiffusionPolicy, prior: float) -> DiffusionPolicy:
    """``policy`` (episode memory on) compensating with `explicit`'s fit over its own read-out."""
    if policy.config.action_scale != 1.0 or policy.config.compensation != "inverse":
        raise SystemExit("rawfit.py needs a run with action_scale 1 and inverse compensation")
    den = policy.denoiser
    den.oldest_transition_sums = lambda batch: fit_sums(policy, *(t[:, :1] for t in den._transitions(batch)))

    @torch.no_grad()
    def predict_chunk(context, generator=None):
        inputs = policy.prepare_context(context)
        ctx = den.encode(inputs)
        cfg = policy.config
        noise = randn_tensor((inputs["obs_mask"].shape[0], cfg.horizon, policy.action_dim), generator=generator,
                             device=policy.device)
        steps = cfg.num_train_timesteps if cfg.sampler == "ddpm" else cfg.num_inference_steps
        x = denoise(policy.sampler, lambda x_t, t: den(x_t, t.to(policy.device), ctx), noise, steps,
                    generator, cfg.ddim_eta)
        chunk = policy.normalizer.unnormalize("action", x.float())
        sums = fit_sums(policy, *den._transitions(inputs)) + inputs[FIT_MEMORY].float()
        estimate = solve(sums, prior)
        estimate = torch.maximum(torch.minimum(estimate, policy.estimate_bound), -policy.estimate_bound)
        a = policy.action_dim
        return (chunk - estimate[:, None, a:]) / (1.0 + estimate[:, None, :a]).clamp(min=MIN_GAIN)

    policy.predict_chunk = predict_chunk
    return policy


def table(results: list[dict]) -> str:
    """One row per run, prior and gain: each cell's successes, and the pooled count with its Wilson interval."""
    keys = sorted(dict.fromkeys((r["run"], r["prior"], r["gain"]) for r in results))
    labels = list(dict.fromkeys(r["b"] for r in results))
    lines = ["| run, `explicit`'s fit on its read-out | prior | k | " + " | ".join(f"b = {b:+g}" for b in labels)
             + " | pooled |", "| --- | --- | --- |" + " --- |" * (len(labels) + 1)]
    for run, prior, gain in keys:
        cells = {r["b"]: r for r in results if (r["run"], r["prior"], r["gain"]) == (run, prior, gain)}
        pooled = SuccessRate(sum(c["successes"] for c in cells.values()), sum(c["episodes"] for c in cells.values()))
        row = [f"{cells[c]['successes']}/{cells[c]['episodes']}" if c in cells else "not run" for c in labels]
        lines.append(f"| {Path(run).name} | {prior:g} | {gain:g} | " + " | ".join(row) + f" | {pooled.text()} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="a least-squares in-context run trained under affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)")
    parser.add_argument("--gain", type=float, default=0.5)
    parser.add_argument("--prior", type=float, default=1.0, help="the fit's prior weight, as explicit's --adapter-options prior")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--table-only", action="store_true", help="print the table from rawfit.json")
    args = parser.parse_args()
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() else []
    if not args.table_only:
        if not args.run:
            parser.error("--run is required unless --table-only")
        task = make_task(TASK)
        for cell in grid_cells(f"affine:x:k={args.gain:g},b=-0.5..0.5:5"):
            key = (args.run, args.prior, args.gain, cell.label)
            if any((r["run"], r["prior"], r["gain"], r["cell"]) == key for r in results):
                continue
            policy = with_explicit_fit(PolicySpec(args.run, estimator_memory="episode").build(task), args.prior)
            start = time.perf_counter()
            episodes = evaluate(task, policy, cell.dynamics, args.episodes, base_seed=0, workers=0)
            results.append({"run": args.run, "prior": args.prior, "gain": args.gain, "cell": cell.label,
                            "b": cell.value, "successes": sum(e.success for e in episodes), "episodes": len(episodes),
                            "seconds": round(time.perf_counter() - start, 1)})
            write_text_atomic(RESULTS, json.dumps(results, indent=1) + "\n", durable=False)
            print(f"{cell.label}: {results[-1]['successes']}/{len(episodes)}", flush=True)
    print(table(results))


if __name__ == "__main__":
    main()
