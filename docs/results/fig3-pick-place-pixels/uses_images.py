"""Does a pixel policy use its images? For each run, its diffusion loss (the denoiser's alone) and the mean absolute error of its
first sampled action (x, y, z) against the demonstrated nominal one, on 256 demonstration windows with each
window's own frames, with the frames shuffled across the windows, and with grey frames. A policy that reads
where things are from its images does worse on someone else's frames; one that ignores them does not. A run
trained with an image-state loss also gets ``image_state_error``: the mean absolute error, per state entry
and in the state's units, of what its head reads from each window's newest frame.

    python uses_images.py OUT.json LABEL=RUN:DATA [LABEL=RUN:DATA ...]
    python uses_images.py --table OUT.json    # the README's table (tests/test_doc_numbers.py checks it)

Every draw is seeded: the same runs give the same numbers on the same machine.
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch

from icadapt.checkpoint import load_policy
from icadapt.data.episodes import read_episodes
from icadapt.data.windows import WindowDataset
from icadapt.dynamics import parse_dynamics
from icadapt.fileio import write_text_atomic


def measure(run: str, data: str, windows: int = 256) -> dict[str, dict[str, float]]:
    torch.manual_seed(0)
    policy = load_policy(run)
    pc = policy.config
    keys = (["state"] if pc.uses_state else []) + (["pixels"] if pc.uses_pixels else [])
    ds = WindowDataset(read_episodes(data), parse_dynamics("none"), pc.history, pc.horizon, keys,
                       pc.drop_past_actions, pc.drop_past_obs, pc.action_scale)
    batch = ds.sample_batch(np.random.default_rng(0), windows)
    variants = {"own": batch}
    if pc.uses_pixels:
        variants["shuffled"] = {**batch, "pixels": batch["pixels"][torch.randperm(windows)]}
        variants["grey"] = {**batch, "pixels": torch.full_like(batch["pixels"], 128)}
    out = {}
    with torch.no_grad():
        for name, b in variants.items():
            parts = [policy.forward(b, torch.Generator().manual_seed(s))[1] for s in range(4)]
            loss = np.mean([p.get("diffusion_loss", p["loss"]).item() for p in parts])
            chunk = policy.predict_chunk(b, torch.Generator().manual_seed(0))
            error = (chunk[:, 0, :3] - b["nominal"][:, 0, :3]).abs().mean().item()
            out[name] = {"diffusion_loss": round(float(loss), 4), "first_action_error": round(error, 3)}
        context = policy.denoiser.encode(policy.prepare_context(batch))
        if context.image_state is not None:
            # What the image-state head reads from the newest frame, per state entry, in the state's units.
            read = policy.normalizer.unnormalize("state", context.image_state[:, -1].float())
            miss = (read - batch["state"][:, -1].float()).abs().mean(0)
            out["image_state_error"] = [round(float(x), 4) for x in miss]
    return out


def table(results: dict[str, dict]) -> str:
    """The markdown table of ``results`` (as OUT.json holds them), a row per run."""
    def cell(values: dict[str, float] | None) -> str:
        return "" if values is None else f"loss {values['diffusion_loss']:.4f}, error {values['first_action_error']:.3f}"

    lines = ["| run | own frames | shuffled frames | grey frames |", "| --- | --- | --- | --- |"]
    lines += [f"| {label} | {cell(r['own'])} | {cell(r.get('shuffled'))} | {cell(r.get('grey'))} |"
              for label, r in results.items()]
    return "\n".join(lines)


if __name__ == "__main__":
    if sys.argv[1] == "--table":
        print(table(json.loads(Path(sys.argv[2]).read_text())))
        sys.exit()
    results = {}
    for item in sys.argv[2:]:
        label, _, paths = item.partition("=")
        run, _, data = paths.partition(":")
        results[label] = {"run": run, "data": data, **measure(run, data)}
        print(label, results[label])
    write_text_atomic(Path(sys.argv[1]), json.dumps(results, indent=2) + "\n")
