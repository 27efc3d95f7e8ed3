"""The Python half of benchmarks/gpu.sh: figures of the pixel runs it trained, and of the field's reference.

    python benchmarks/bench_gpu.py --data DEMOS --runs RUN_W0 RUN_WN --out gpu.json [--tiny]

* Training samples/s of each run (``icadapt train``'s own log.jsonl: the median over its log lines
  after the first, which holds the warm-up), one trained with the batches drawn in the loop
  (``--num-workers 0``) and one with DataLoader workers.
* Chunk latency of the first run's policy (the ``paper`` preset on pixels) at batch 1 and 16 (2 with
  ``--tiny``), full DDPM (100 steps) and DDIM-10, on windows of the demonstrations.
* The same figures for the reference in the shape of Diffusion Policy's transformer
  (``reference_dpt.py``, state observations, DDPM-100 as Diffusion Policy samples) beside icadapt's
  ``paper`` preset on the same state inputs, through bench_policy.py's harness (a checkout without
  it says so and skips that part).

Runs on CUDA when available, else on the CPU. ``--tiny`` times each figure once (a smoke test of
the script: its numbers mean nothing).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from icadapt.checkpoint import load_policy
from icadapt.data.episodes import read_episodes
from icadapt.data.windows import WindowDataset
from icadapt.dynamics import parse_dynamics
from icadapt.provenance import record

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench_policy and reference_dpt, beside this file

CHUNK_BATCHES = {False: (1, 16), True: (1, 2)}  # by --tiny


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def median_ms(fn, repeats: int, device: torch.device, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        sync(device)
        start = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - start)
    return 1000 * float(np.median(times))


def training_rate(run: Path) -> dict[str, object]:
    """Samples/s of a run as its log says (the first line, with the warm-up, left out when there are more)."""
    lines = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if line.strip()]
    config = json.loads((run / "config.json").read_text())["train"]
    rates = [line["samples_per_s"] for line in (lines[1:] or lines)]
    return {"run": str(run), "num_workers": config["num_workers"], "batch_size": config["batch_size"],
            "steps": config["steps"], "samples_per_s": float(np.median(rates))}


def chunk_latencies(run: Path, data: Path, device: torch.device, tiny: bool) -> dict[str, float]:
    """ms per ``predict_chunk`` of the run's policy on ``device``, DDPM-100 and DDIM-10, at each batch."""
    policy = load_policy(run, device=device)
    pc = policy.config
    keys = (["state"] if pc.uses_state else []) + (["pixels"] if pc.uses_pixels else [])
    ds = WindowDataset(read_episodes(data), parse_dynamics("none"), pc.history, pc.horizon, keys,
                       pc.drop_past_actions, pc.drop_past_obs, pc.action_scale)
    out = {}
    for sampler, steps, repeats in (("ddpm", pc.num_train_timesteps, 5), ("ddim", 10, 20)):
        policy.set_inference(sampler=sampler, num_inference_steps=10)
        for batch in CHUNK_BATCHES[tiny]:
            context = ds.sample_batch(np.random.default_rng(1), batch)
            gen = torch.Generator(device).manual_seed(0)
            out[f"chunk_ms_{sampler}{steps}_b{batch}"] = median_ms(
                lambda: policy.predict_chunk(context, gen), 1 if tiny else repeats, device, warmup=0 if tiny else 1)
    return out


def against_reference(device: torch.device, tiny: bool) -> dict[str, object]:
    """bench_policy.py's reference and icadapt's paper preset on state inputs, in bench_policy's harness."""
    try:
        import bench_policy as bench
        needed = ("build", "build_reference", "reference_train_step", "reference_chunk", "icadapt_train_step",
                  "icadapt_chunk", "timed_rounds", "BUDGETS", "ICADAPT_MODELS")
        missing = [name for name in needed if not hasattr(bench, name)]
        if missing:
            raise ImportError(f"bench_policy.py lacks {missing}")
    except ImportError as err:
        return {"skipped": f"no reference in this checkout ({err}): it needs benchmarks/reference_dpt.py and "
                           "bench_policy.py's reference harness"}
    full = bench.BUDGETS["full"]
    budget = bench.BUDGETS["smoke"] if tiny else dataclasses.replace(full, seconds=20.0)
    config = bench.ICADAPT_MODELS["paper"]
    batch = budget.train_batch
    train = bench.timed_rounds(
        {"reference": bench.reference_train_step(*bench.build_reference(device), batch, device),
         "paper": bench.icadapt_train_step(*bench.build(config, device), batch, False, device)},
        budget.train_steps, budget, device)
    models: dict[str, dict[str, float]] = {name: {f"train_samples_per_s_b{batch}": batch / float(np.median(t))}
                                           for name, t in train.items()}
    for b in CHUNK_BATCHES[tiny]:
        chunks = bench.timed_rounds(
            {"reference ddpm100": bench.reference_chunk(*bench.build_reference(device), b, device),
             "paper ddpm100": bench.icadapt_chunk(*bench.build(config, device), "ddpm", b, device),
             "paper ddim10": bench.icadapt_chunk(*bench.build(config.replace(num_inference_steps=10), device),
                                                 "ddim", b, device)},
            budget.ddpm_chunks, budget, device, capped=False)
        for name, t in chunks.items():
            model, sampler = name.split()
            models[model][f"chunk_ms_{sampler}_b{b}"] = 1000 * float(np.median(t))
    return {"reference": "reference_dpt.py: DP-T shape, 8 layers, width 256, 4 heads, To 2, H 16, DDPM-100; "
                         "state observations, as is icadapt's paper preset beside it",
            "models": models}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="the pixel demonstrations the runs trained on")
    parser.add_argument("--runs", type=Path, nargs="+", required=True, help="runs trained without and with workers")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--tiny", action="store_true", help="time each figure once (a smoke test)")
    args = parser.parse_args()
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    started = time.perf_counter()
    training = [training_rate(run) for run in args.runs]
    chunks = chunk_latencies(args.runs[0], args.data, device, args.tiny)
    reference = against_reference(device, args.tiny)

    print(f"\n== pixels, paper preset ({device})")
    for t in training:
        print(f"training, batch {t['batch_size']}, --num-workers {t['num_workers']}: {t['samples_per_s']:.1f} samples/s")
    for key, value in chunks.items():
        print(f"{key}: {value:.1f} ms")
    print("\n== against the reference, state observations")
    if "skipped" in reference:
        print(reference["skipped"])
    else:
        for name, figures in reference["models"].items():
            print(f"{name:<10}" + "  ".join(f"{k} {v:.1f}" for k, v in figures.items()))
    provenance = record()
    result = {"device": torch.cuda.get_device_name() if device.type == "cuda" else provenance["environment"]["cpu"],
              "torch": torch.__version__, "tiny": args.tiny, "training": training, "chunks": chunks,
              "against_reference": reference, "seconds": time.perf_counter() - started, **provenance}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
