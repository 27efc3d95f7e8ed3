"""Policy speed: training samples/s and ms per sampled chunk, for both presets and against the field's reference.

    python benchmarks/bench_policy.py [--out benchmarks/results/policy.json] [--smoke]

Training: state observations (Meta-World-like: 21-d state, 4-d actions, additive x dynamics),
batch 64, the step training.py takes (window sampling, forward, backward, clipping, AdamW, EMA),
in fp32 and with bf16 autocast. Sampling: ms per ``predict_chunk`` at batch 1 and 16 with full
DDPM (100 steps) and the few-step DDIM (10 steps). Pixels: the same for 64-px frames with each
image encoder (the small conv net, ResNet-18 with GroupNorm), the cost of each set against the
conv net's in rounds timed side by side.

Against the field's reference (``reference_dpt.py``, a denoiser in the shape of Diffusion
Policy's transformer, which the ``paper`` preset shares): fp32 training samples/s at batch 64
and chunk latency at batch 1 (the reference's DDPM-100; icadapt's default DDIM-10 and its
DDPM-100) of the ``paper`` preset with the paper's history (K = 1, one action token) and with
the history ``icadapt train`` gives by default (an estimator over K = 8 transitions), as ratios
to the reference, and the cost of one denoising step (the denoiser's evaluation at batch 1). The
targets icadapt aims at (training >= 1x, a DDPM step <= 1x, the default chunk <= 1/20 of the
reference's DDPM-100 chunk) are reported, not asserted: the numbers depend on the machine.

Each number is the median over a few dozen steps (a few chunks) after warm-up, since the
machine's cores may be shared; the models compared with each other take turns, and a ratio is
the median over rounds of the ratio within one, so that load that comes and goes over seconds
cancels. ``--smoke`` runs everything once at tiny batches, for tests:
its numbers mean nothing. Runs on CUDA when available, else on the CPU with torch's thread
count (set OMP_NUM_THREADS).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from reference_dpt import ReferenceDenoiser, ReferencePolicy
from torch import nn

from icadapt.data.episodes import Episode
from icadapt.data.windows import WindowDataset
from icadapt.dynamics import parse_dynamics
from icadapt.ema import EMA
from icadapt.envs import make_task
from icadapt.fileio import atomic_path
from icadapt.policy import PRESETS, DiffusionPolicy, PolicyConfig
from icadapt.provenance import record
from icadapt.training import TrainConfig, fit_normalizer, param_groups, resolve_policy_config

STATE_DIM, ACTION_DIM = 21, 4
# The optimizer and EMA settings a training run gets by default.
TRAIN = TrainConfig(data="(synthetic windows)")
DDPM_STEPS = PRESETS["paper"].num_train_timesteps
RESULTS = Path(__file__).resolve().parent / "results"


@dataclass(frozen=True)
class Budget:
    """The batch sizes, and how often each measurement repeats: ``warmup`` times untimed, then up to
    ``train_steps``, ``ddim_chunks``, ``ddpm_chunks`` or ``denoiser_calls`` timed rounds, stopping after
    ``seconds`` once ``min_rounds`` are done (a bf16 training step on a CPU without bf16 instructions
    takes many seconds)."""

    train_batch: int
    chunk_batches: tuple[int, ...]
    warmup: int
    train_steps: int
    ddim_chunks: int
    ddpm_chunks: int
    denoiser_calls: int
    min_rounds: int
    seconds: float


BUDGETS = {
    "full": Budget(train_batch=64, chunk_batches=(1, 16), warmup=1, train_steps=20, ddim_chunks=20, ddpm_chunks=6,
                   denoiser_calls=300, min_rounds=3, seconds=60.0),
    "smoke": Budget(train_batch=4, chunk_batches=(1, 2), warmup=0, train_steps=1, ddim_chunks=1, ddpm_chunks=1,
                    denoiser_calls=1, min_rounds=1, seconds=0.0),
}

# The robot's own state entries, which icadapt's estimator reads transitions of: Meta-World's.
PROPRIO_DIMS = make_task("metaworld/pick-place-v3").proprio_dims
# Against the reference: the paper preset with the paper's history, and with icadapt train's default one.
ICADAPT_MODELS = {
    "paper": PRESETS["paper"].replace(obs_encoder="state"),
    "paper-estimator": resolve_policy_config(
        dataclasses.replace(TRAIN, preset="paper", obs_encoder="state"), has_pixels=False, proprio_dims=PROPRIO_DIMS),
}
# Pixels as `icadapt train` builds them on Meta-World's pixels mode (its 64-px upright frames): the cpu preset
# with each image encoder, icadapt's default history, and the state beside the image, where the estimator
# reads the robot's transitions (the recipes' `pixels_with_state`); each with the image of every one of the
# K + 1 observation steps encoded, and of the newest 2 only (`image_steps`, "-i2").
IMAGE_SIZE = 64
PIXEL_MODELS = {
    encoder + ("-i2" if image_steps else ""): resolve_policy_config(
        dataclasses.replace(TRAIN, obs_encoder=encoder), has_pixels=True,
        base=PRESETS[TRAIN.preset].replace(pixels_with_state=True, image_steps=image_steps), proprio_dims=PROPRIO_DIMS)
    for encoder in ("conv", "resnet18") for image_steps in (0, 2)
}
# What icadapt's paper preset aims at, relative to the reference: (ratio, comparison, bound).
TARGETS = (("train_throughput", ">=", 1.0), ("step_cost", "<=", 1.0), ("chunk_default_b1", "<=", 1 / 20))


def synthetic_dataset(history: int, horizon: int, pixels: bool = False) -> WindowDataset:
    rng = np.random.default_rng(0)
    eps = []
    for _ in range(20):
        obs = {"state": rng.normal(size=(60, STATE_DIM)).astype(np.float32)}
        if pixels:
            obs["pixels"] = rng.integers(0, 256, (60, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
        eps.append(Episode(actions=rng.uniform(-1, 1, (60, ACTION_DIM)).astype(np.float32), obs=obs,
                           rewards=np.zeros(60, np.float32), dones=np.zeros(60, np.uint8)))
    return WindowDataset(eps, parse_dynamics(TRAIN.train_dynamics), history, horizon, tuple(eps[0].obs))


def build(config: PolicyConfig, device: torch.device) -> tuple[DiffusionPolicy, WindowDataset]:
    ds = synthetic_dataset(config.history, config.horizon, pixels=config.uses_pixels)
    torch.manual_seed(0)
    image = (IMAGE_SIZE, IMAGE_SIZE, 3) if config.uses_pixels else None
    policy = DiffusionPolicy(config, fit_normalizer(ds, np.random.default_rng(0), 2000), ACTION_DIM, STATE_DIM, image)
    return policy.to(device), ds


def build_reference(device: torch.device) -> tuple[ReferencePolicy, WindowDataset]:
    """The reference, normalized by the ranges icadapt's paper preset is fitted to."""
    paper, ds = build(ICADAPT_MODELS["paper"], torch.device("cpu"))
    norm = paper.normalizer
    torch.manual_seed(0)
    reference = ReferencePolicy(ReferenceDenoiser(STATE_DIM, ACTION_DIM), (norm.state_min, norm.state_max),
                                (norm.action_min, norm.action_max))
    return reference.to(device), ds


def train_step(model: nn.Module, loss: Callable[[dict[str, torch.Tensor]], torch.Tensor], ds: WindowDataset,
               optimizer: torch.optim.Optimizer, batch: int, bf16: bool, device: torch.device) -> Callable[[], None]:
    """One training step as training.py takes it, on a fresh batch of ``batch`` windows each call."""
    model.train()
    ema = EMA(model, TRAIN.ema_power, TRAIN.ema_max)
    rng = np.random.default_rng(0)

    def step() -> None:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            value = loss(ds.sample_batch(rng, batch))
        value.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), TRAIN.grad_clip)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        ema.update(model)

    return step


def icadapt_train_step(policy: DiffusionPolicy, ds: WindowDataset, batch: int, bf16: bool,
                       device: torch.device) -> Callable[[], None]:
    opt = torch.optim.AdamW(param_groups(policy, TRAIN.weight_decay, TRAIN.lr, TRAIN.estimator_lr_scale),
                            lr=TRAIN.lr, betas=(0.9, 0.95), foreach=True)
    return train_step(policy, lambda windows: policy(windows)[0], ds, opt, batch, bf16, device)


def reference_train_step(reference: ReferencePolicy, ds: WindowDataset, batch: int,
                         device: torch.device) -> Callable[[], None]:
    # One weight-decay group: how the parameters are grouped does not change a step's cost.
    opt = torch.optim.AdamW(reference.parameters(), lr=TRAIN.lr, betas=(0.9, 0.95),
                            weight_decay=TRAIN.weight_decay, foreach=True)
    return train_step(reference, reference, ds, opt, batch, False, device)


def icadapt_chunk(policy: DiffusionPolicy, ds: WindowDataset, sampler: str, batch: int,
                  device: torch.device) -> Callable[[], object]:
    """One ``predict_chunk`` with ``sampler`` (its preset's steps for DDIM, all of them for DDPM)."""
    policy.set_inference(sampler=sampler)
    policy.eval()
    context = ds.sample_batch(np.random.default_rng(1), batch)
    gen = torch.Generator(device).manual_seed(0)
    return lambda: policy.predict_chunk(context, gen)


def reference_chunk(reference: ReferencePolicy, ds: WindowDataset, batch: int,
                    device: torch.device) -> Callable[[], object]:
    reference.eval()
    context = ds.sample_batch(np.random.default_rng(1), batch)
    gen = torch.Generator(device).manual_seed(0)
    return lambda: reference.predict_chunk(context, gen)


def icadapt_denoiser_call(policy: DiffusionPolicy, ds: WindowDataset, device: torch.device) -> Callable[[], object]:
    """One denoising step's network evaluation at batch 1, on a context encoded once, as ``predict_chunk`` does."""
    policy.eval()
    with torch.no_grad():
        context = policy.denoiser.encode(policy.prepare_context(ds.sample_batch(np.random.default_rng(1), 1)))
    noisy = torch.randn(1, policy.config.horizon, ACTION_DIM, device=device)
    step = torch.tensor(DDPM_STEPS // 2, device=device)
    return torch.no_grad()(lambda: policy.denoiser(noisy, step, context))


def reference_denoiser_call(reference: ReferencePolicy, ds: WindowDataset,
                            device: torch.device) -> Callable[[], object]:
    reference.eval()
    obs = reference.normalize_obs(ds.sample_batch(np.random.default_rng(1), 1))
    noisy = torch.randn(1, reference.denoiser.horizon, ACTION_DIM, device=device)
    step = torch.full((1,), DDPM_STEPS // 2, device=device)
    return torch.no_grad()(lambda: reference.denoiser(noisy, step, obs))


def timed_rounds(fns: dict[str, Callable[[], object]], rounds: int, budget: Budget, device: torch.device,
                 capped: bool = True) -> dict[str, np.ndarray]:
    """Wall seconds of each of ``fns`` in each of up to ``rounds`` rounds, in which they take turns (so that
    a burst of load on the shared cores falls on all alike); ``capped``: stopping after ``budget.seconds``
    once ``budget.min_rounds`` are done."""
    for fn in fns.values():
        for _ in range(budget.warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    started = time.perf_counter()
    for done in range(rounds):
        if capped and done >= budget.min_rounds and time.perf_counter() - started > budget.seconds:
            break
        for name, fn in fns.items():
            sync(device)
            t0 = time.perf_counter()
            fn()
            sync(device)
            times[name].append(time.perf_counter() - t0)
    return {name: np.array(t) for name, t in times.items()}


def median(times: np.ndarray) -> float:
    """Robust to other jobs briefly taking the shared cores."""
    return float(np.median(times))


def median_seconds(fns: dict[str, Callable[[], object]], rounds: int, budget: Budget,
                   device: torch.device) -> dict[str, float]:
    """Median wall time of each of ``fns`` (`timed_rounds`)."""
    return {name: median(t) for name, t in timed_rounds(fns, rounds, budget, device).items()}


def paired_ratio(numerator: np.ndarray, denominator: np.ndarray) -> float:
    """Median over rounds of the ratio of two calls timed side by side: the load on the shared cores, which
    changes over seconds, cancels in each round's ratio, where a ratio of medians keeps it."""
    return float(np.median(numerator / denominator))


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def preset_row(preset: str, budget: Budget, device: torch.device) -> dict[str, object]:
    config = PRESETS[preset].replace(obs_encoder="state")
    row: dict[str, object] = {"preset": preset}
    for bf16 in (False, True):
        step = icadapt_train_step(*build(config, device), budget.train_batch, bf16, device)
        seconds = median_seconds({"train": step}, budget.train_steps, budget, device)["train"]
        row["train_samples_per_s_" + ("bf16" if bf16 else "fp32")] = budget.train_batch / seconds
    for sampler, steps, repeats in (("ddim", config.num_inference_steps, budget.ddim_chunks),
                                    ("ddpm", config.num_train_timesteps, budget.ddpm_chunks)):
        for batch in budget.chunk_batches:
            chunk = icadapt_chunk(*build(config, device), sampler, batch, device)
            seconds = median_seconds({"chunk": chunk}, repeats, budget, device)["chunk"]
            row[f"chunk_ms_{sampler}{steps}_b{batch}"] = 1000 * seconds
    return row


def pixel_rows(budget: Budget, device: torch.device) -> list[dict[str, object]]:
    """Training samples/s (fp32) and DDIM chunk latency at batch 1 of each `PIXEL_MODELS` model, the
    models taking turns, and each one's cost as a ratio to the small conv net's on every frame."""
    train = timed_rounds({name: icadapt_train_step(*build(config, device), budget.train_batch, False, device)
                          for name, config in PIXEL_MODELS.items()}, budget.train_steps, budget, device)
    chunks = timed_rounds({name: icadapt_chunk(*build(config, device), config.sampler, 1, device)
                           for name, config in PIXEL_MODELS.items()}, budget.ddim_chunks, budget, device)
    rows = []
    for name, config in PIXEL_MODELS.items():
        steps = f"{config.sampler}{config.num_inference_steps}"
        rows.append({"encoder": name, "image_size": IMAGE_SIZE, "train_batch": budget.train_batch,
                     "train_samples_per_s_fp32": budget.train_batch / median(train[name]),
                     f"chunk_ms_{steps}_b1": 1000 * median(chunks[name]),
                     "train_step_cost_vs_conv": paired_ratio(train[name], train["conv"]),
                     "chunk_cost_vs_conv": paired_ratio(chunks[name], chunks["conv"])})
    return rows


def print_pixels(rows: list[dict[str, object]]) -> None:
    keys = [k for k in rows[0] if k not in ("encoder", "image_size", "train_batch")]
    print(f"\npixels ({rows[0]['image_size']} px, state beside them, batch {rows[0]['train_batch']}; "
          "cost ratios to the conv net timed side by side)")
    print(f"{'encoder':<10}" + "".join(f"{k:>26}" for k in keys))
    for row in rows:
        print(f"{row['encoder']:<10}" + "".join(f"{row[k]:>26.2f}" for k in keys))


def against_reference(budget: Budget, device: torch.device) -> dict[str, object]:
    """Training throughput and batch-1 chunk latency of ``ICADAPT_MODELS`` beside the reference's, with ratios."""
    # Fresh models for each measurement (the same weights: `build` seeds them), so that none is left in
    # another's sampler or training mode.
    train = timed_rounds(
        {"reference": reference_train_step(*build_reference(device), budget.train_batch, device)}
        | {name: icadapt_train_step(*build(config, device), budget.train_batch, False, device)
           for name, config in ICADAPT_MODELS.items()},
        budget.train_steps, budget, device)
    # All batch-1 chunks in one group, so that each ratio compares chunks timed side by side, and all its
    # rounds: with fewer chunk-long samples, the load would decide the ratios.
    chunks = timed_rounds(
        {"reference": reference_chunk(*build_reference(device), 1, device)}
        | {f"{name} {sampler}": icadapt_chunk(*build(config, device), sampler, 1, device)
           for name, config in ICADAPT_MODELS.items() for sampler in ("ddpm", config.sampler)},
        budget.ddpm_chunks, budget, device, capped=False)
    # The cost of one denoising step: the network evaluation, many short calls taking turns (the
    # schedulers' own step is the same diffusers code for both).
    calls = timed_rounds(
        {"reference": reference_denoiser_call(*build_reference(device), device)}
        | {name: icadapt_denoiser_call(*build(config, device), device) for name, config in ICADAPT_MODELS.items()},
        budget.denoiser_calls, budget, device, capped=False)
    ref_chunk = chunks["reference"]
    models: dict[str, dict[str, float]] = {
        "reference": {"train_samples_per_s": budget.train_batch / median(train["reference"]),
                      "chunk_ms_ddpm100_b1": 1000 * median(ref_chunk),
                      "step_ms_b1": 1000 * median(calls["reference"])},
    }
    ratios: dict[str, dict[str, float]] = {}
    for name, config in ICADAPT_MODELS.items():
        ddpm, default = chunks[f"{name} ddpm"], chunks[f"{name} {config.sampler}"]
        models[name] = {"train_samples_per_s": budget.train_batch / median(train[name]),
                        "chunk_ms_ddpm100_b1": 1000 * median(ddpm),
                        "chunk_ms_default_b1": 1000 * median(default),
                        "step_ms_b1": 1000 * median(calls[name])}
        ratios[name] = {"train_throughput": paired_ratio(train["reference"], train[name]),
                        "step_cost": paired_ratio(calls[name], calls["reference"]),
                        "chunk_ddpm100_b1": paired_ratio(ddpm, ref_chunk),
                        "chunk_default_b1": paired_ratio(default, ref_chunk)}
    paper = ratios["paper"]
    targets = [{"ratio": key, "target": f"{op} {bound:.3g}",
                "measured": paper[key], "met": paper[key] >= bound if op == ">=" else paper[key] <= bound}
               for key, op, bound in TARGETS]
    default_sampler = f"{ICADAPT_MODELS['paper'].sampler}{ICADAPT_MODELS['paper'].num_inference_steps}"
    return {"reference": "reference_dpt.py: DP-T shape, 8 layers, width 256, 4 heads, To 2, H 16, DDPM-100",
            "train_batch": budget.train_batch,
            "icadapt_models": {name: config.to_dict() for name, config in ICADAPT_MODELS.items()},
            "default_sampler": default_sampler, "models": models, "ratios": ratios, "targets": targets}


def print_presets(rows: list[dict[str, object]]) -> None:
    keys = list(rows[0])[1:]
    print(f"{'preset':<8}" + "".join(f"{k:>26}" for k in keys))
    for row in rows:
        print(f"{row['preset']:<8}" + "".join(f"{row[k]:>26.1f}" for k in keys))


def print_comparison(result: dict[str, object]) -> None:
    models, ratios, default = result["models"], result["ratios"], result["default_sampler"].upper()
    batch = result["train_batch"]
    # (label, icadapt's metric, the reference's, ratio, format): chunks are set against DDPM-100's.
    lines = [(f"training samples/s, batch {batch}, fp32", "train_samples_per_s", "train_samples_per_s",
              "train_throughput", "{:.1f}"),
             ("chunk ms, batch 1, DDPM-100", "chunk_ms_ddpm100_b1", "chunk_ms_ddpm100_b1", "chunk_ddpm100_b1",
              "{:.0f}"),
             (f"chunk ms, batch 1, {default} (default)", "chunk_ms_default_b1", "chunk_ms_ddpm100_b1",
              "chunk_default_b1", "{:.0f}"),
             ("ms per denoising step, batch 1", "step_ms_b1", "step_ms_b1", "step_cost", "{:.2f}")]
    names = list(ratios)
    print("\nagainst the reference (median; ratio: icadapt / reference, median over rounds timed side by side; "
          "chunks against its DDPM-100 chunk)")
    print(f"{'':<40}{'reference':>10}" + "".join(f"{n:>17}{'ratio':>8}" for n in names))
    for label, metric, ref_metric, ratio, fmt in lines:
        print(f"{label:<40}{fmt.format(models['reference'][ref_metric]):>10}"
              + "".join(f"{fmt.format(models[n][metric]):>17}{ratios[n][ratio]:>7.3f}x" for n in names))
    for t in result["targets"]:
        verdict = "met" if t["met"] else "not met"
        print(f"target, paper preset: {t['ratio']} {t['target']}: {t['measured']:.3f}, {verdict}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=RESULTS / "policy.json")
    parser.add_argument("--smoke", action="store_true", help="run every measurement once (a test that it runs)")
    args = parser.parse_args()
    budget = BUDGETS["smoke" if args.smoke else "full"]
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    started, load_before = time.perf_counter(), os.getloadavg()[0]
    rows = [preset_row(preset, budget, device) for preset in ("cpu", "paper")]
    print_presets(rows)
    pixels = pixel_rows(budget, device)
    print_pixels(pixels)
    comparison = against_reference(budget, device)
    print_comparison(comparison)
    provenance = record()
    result = {
        "device": torch.cuda.get_device_name() if device.type == "cuda" else provenance["environment"]["cpu"],
        "torch": torch.__version__, "threads": torch.get_num_threads(),
        "state_dim": STATE_DIM, "action_dim": ACTION_DIM, "budget": dataclasses.asdict(budget),
        "seconds": time.perf_counter() - started,
        # Other jobs on the same cores slow two-thread runs many-fold; a load above ~2 taints the numbers.
        "load_average_before_after": [load_before, os.getloadavg()[0]], "rows": rows, "pixels": pixels,
        "against_reference": comparison, **provenance,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out) as tmp:
        tmp.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out} ({result['seconds']:.0f} s, {result['threads']} threads, {result['device']})")


if __name__ == "__main__":
    main()
