"""Policy speed: training samples/s and ms per sampled chunk, for both presets.

    python benchmarks/bench_policy.py [out.json]      (default benchmarks/results/policy.json)

Training: state observations (Meta-World-like: 21-d state, 4-d actions, additive x dynamics),
batch 64, the step train.py takes (window sampling, forward, backward, clipping, AdamW, EMA),
in fp32 and with bf16 autocast. Sampling: ms per ``predict_chunk`` at batch 1 and 16 with full
DDPM (100 steps) and the few-step DDIM (10 steps). Each number is the median over a few dozen
steps (a few chunks) after warm-up, since the machine's cores may be shared.
Runs on CUDA when available, else on the CPU with torch's thread count (set OMP_NUM_THREADS).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from icadapt.data.episodes import Episode
from icadapt.data.windows import WindowDataset
from icadapt.dynamics import parse_dynamics
from icadapt.policy import PRESETS, DiffusionPolicy
from icadapt.train import EMA, TrainConfig, fit_normalizer, param_groups

STATE_DIM, ACTION_DIM, BATCH = 21, 4, 64
TRAIN_STEPS = {"paper": 10, "cpu": 30}
WARMUP_STEPS = 3
CHUNK_REPEATS = {"ddpm": 2, "ddim": 10}
# The optimizer and EMA settings a training run gets by default.
TRAIN = {f.name: f.default for f in dataclasses.fields(TrainConfig)}


def synthetic_dataset(history: int, horizon: int) -> WindowDataset:
    rng = np.random.default_rng(0)
    eps = [Episode(actions=rng.uniform(-1, 1, (60, ACTION_DIM)).astype(np.float32),
                   obs={"state": rng.normal(size=(60, STATE_DIM)).astype(np.float32)},
                   rewards=np.zeros(60, np.float32), dones=np.zeros(60, np.uint8)) for _ in range(20)]
    return WindowDataset(eps, parse_dynamics("additive:x:U(-0.5,0.5)"), history, horizon)


def build(preset: str, device: torch.device) -> tuple[DiffusionPolicy, WindowDataset]:
    config = PRESETS[preset].replace(obs_encoder="state")
    ds = synthetic_dataset(config.history, config.horizon)
    torch.manual_seed(0)
    policy = DiffusionPolicy(config, fit_normalizer(ds, np.random.default_rng(0), 2000), ACTION_DIM, STATE_DIM)
    return policy.to(device), ds


def train_rate(preset: str, bf16: bool, device: torch.device) -> float:
    policy, ds = build(preset, device)
    policy.train()
    opt = torch.optim.AdamW(param_groups(policy, TRAIN["weight_decay"], TRAIN["lr"]), lr=TRAIN["lr"],
                            betas=(0.9, 0.95), foreach=True)
    ema = EMA(policy, TRAIN["ema_power"], TRAIN["ema_max"])
    rng = np.random.default_rng(0)

    def step() -> None:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            loss, _ = policy(ds.sample_batch(rng, BATCH))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), TRAIN["grad_clip"])
        opt.step()
        opt.zero_grad(set_to_none=True)
        ema.update(policy)

    for _ in range(WARMUP_STEPS):
        step()
    return BATCH / median_seconds(step, TRAIN_STEPS[preset], device)


def chunk_ms(preset: str, sampler: str, batch: int, device: torch.device) -> float:
    policy, ds = build(preset, device)
    policy.set_inference(sampler=sampler)
    policy.eval()
    context = ds.sample_batch(np.random.default_rng(1), batch)
    gen = torch.Generator(device).manual_seed(0)
    policy.predict_chunk(context, gen)
    return 1000 * median_seconds(lambda: policy.predict_chunk(context, gen), CHUNK_REPEATS[sampler], device)


def median_seconds(fn, repeats: int, device: torch.device) -> float:
    """Median wall time of ``fn``: robust to other jobs briefly taking the shared cores."""
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "benchmarks/results/policy.json")
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    started, load_before = time.perf_counter(), os.getloadavg()[0]
    rows = []
    for preset in ("cpu", "paper"):
        row = {"preset": preset}
        for bf16 in (False, True):
            row["train_samples_per_s_" + ("bf16" if bf16 else "fp32")] = train_rate(preset, bf16, device)
        for sampler, steps in (("ddim", PRESETS[preset].num_inference_steps), ("ddpm", 100)):
            for batch in (1, 16):
                row[f"chunk_ms_{sampler}{steps}_b{batch}"] = chunk_ms(preset, sampler, batch, device)
        rows.append(row)
    keys = list(rows[0])[1:]
    print(f"{'preset':<8}" + "".join(f"{k:>26}" for k in keys))
    for row in rows:
        print(f"{row['preset']:<8}" + "".join(f"{row[k]:>26.1f}" for k in keys))
    result = {
        "device": torch.cuda.get_device_name() if device.type == "cuda" else platform.processor() or "cpu",
        "torch": torch.__version__, "threads": torch.get_num_threads(), "batch": BATCH,
        "state_dim": STATE_DIM, "action_dim": ACTION_DIM, "seconds": time.perf_counter() - started,
        # Other jobs on the same cores slow two-thread runs many-fold; a load above ~2 taints the numbers.
        "load_average_before_after": [load_before, os.getloadavg()[0]], "rows": rows,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out} ({result['seconds']:.0f} s, {result['threads']} threads, {result['device']})")


if __name__ == "__main__":
    main()
