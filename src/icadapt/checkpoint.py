"""Run directories and checkpoints: safetensors + JSON, written atomically, verified on load.

Layout of a run directory::

    config.json                      TrainConfig (its paths relative to the run), resolved PolicyConfig,
                                     data shapes
    log.jsonl                        training log (training.py)
    checkpoints/latest               name of the newest complete checkpoint
    checkpoints/step_00001000/
        model.safetensors            policy weights
        ema.safetensors              EMA weights (when training kept an EMA)
        normalizer.safetensors       fitted action/state ranges
        training_state.pt            optimizer + LR schedule + torch RNG, and CUDA's where it was used
                                     (tensors, on the CPU, and plain values only)
        meta.json                    step, and the SHA-256 of every file above

A checkpoint is built in a hidden temporary directory and renamed into place,
then ``latest`` is replaced (write + rename), so a crash never leaves a
half-written checkpoint under a real name. Loading checks every file's digest
and every tensor's name and shape, and never unpickles arbitrary objects
(``torch.load(weights_only=True)``); any problem is a ``CheckpointError``
naming the file.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
import secrets
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from icadapt import fileio
from icadapt.errors import IcadaptError, InputError
from icadapt.policy.config import PolicyConfig
from icadapt.policy.normalizer import Normalizer
from icadapt.policy.policy import DiffusionPolicy
from icadapt.provenance import record
from icadapt.runconfig import RunConfig

# 2: the run's paths (RUN_PATHS) are stored relative to the run directory, so that a run moved or copied with
# its demonstrations resumes there; 1 (still read): as they were given.
FORMAT_VERSION = 2
READ_FORMATS = (1, 2)
RUN_PATHS = ("data", "out")
CONFIG_FILE = "config.json"
CHECKPOINTS = "checkpoints"
LATEST = "latest"
CHECKPOINT_FILES = frozenset({"model.safetensors", "ema.safetensors", "normalizer.safetensors", "training_state.pt"})
_STEP_NAME = re.compile(r"step_\d{8,}")


class CheckpointError(IcadaptError, RuntimeError):
    """A checkpoint or run directory that cannot be used; the message names the file."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _fsync_write(path: Path, text: str) -> None:
    with open(path, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def read_json(path: Path) -> dict[str, Any]:
    try:
        return fileio.read_json(path)
    except IcadaptError as exc:
        raise CheckpointError(str(exc)) from None


def write_run_config(run_dir: Path, train: dict[str, Any], policy: PolicyConfig, shapes: dict[str, Any],
                     provenance: dict[str, Any] | None = None) -> None:
    """``config.json``: the TrainConfig (as a dict), the resolved PolicyConfig, the data shapes, and the
    commit and machine the run was started with (`icadapt.provenance`: the same seed gives the same weights
    only where the kernels are the same). ``provenance`` (``git_commit``, ``environment``) defaults to this
    process's; a resumed run passes its first session's."""
    provenance = provenance or record()
    rewrite_run_config(run_dir, {
        "format_version": FORMAT_VERSION, "train": train, "policy": policy.to_dict(), "shapes": shapes,
        "git_commit": provenance.get("git_commit"), "environment": provenance.get("environment"),
    })


def rewrite_run_config(run_dir: Path, config: dict[str, Any]) -> None:
    """Write ``config`` (as `read_run_config` returns one) to ``run_dir``'s config.json, its paths stored as its
    format stores them."""
    if config["format_version"] != 1:
        train = config["train"]
        config = {**config, "train": {**train, **{k: fileio.relative_path(train[k], run_dir)
                                                  for k in RUN_PATHS if train.get(k)}}}
    fileio.write_json_atomic(Path(run_dir) / CONFIG_FILE, config)


def read_run_config(run_dir: Path) -> dict[str, Any]:
    """``run_dir``'s config.json, checked, with its paths (``train.data``, ``train.out``) as this process
    names them: resolved against the run directory where the file stores them relative to it."""
    path = Path(run_dir) / CONFIG_FILE
    data = read_json(path)
    missing = [k for k in ("format_version", "train", "policy", "shapes") if k not in data]
    if missing:
        raise CheckpointError(f"{path}: lacks {missing}; is this a run directory written by icadapt train?")
    if data["format_version"] not in READ_FORMATS:
        raise CheckpointError(f"{path}: format_version {data['format_version']!r}, this code reads {READ_FORMATS}")
    wrong = [k for k in ("train", "policy", "shapes") if not isinstance(data[k], dict)]
    if wrong:
        raise CheckpointError(f"{path}: {wrong} must each be a JSON object, got "
                              f"{[type(data[k]).__name__ for k in wrong]}")
    if data["format_version"] != 1:
        train = data["train"]
        bad = [k for k in RUN_PATHS if not isinstance(train.get(k, ""), str)]
        if bad:
            raise CheckpointError(f"{path}: train.{bad[0]} must be a path (a string), got {train[bad[0]]!r}")
        data["train"] = {**train, **{k: fileio.resolve_path(train[k], run_dir) for k in RUN_PATHS if train.get(k)}}
    return data


def read_run(run_dir: Path) -> RunConfig:
    """``run_dir``'s config.json, typed (`icadapt.runconfig.RunConfig`); any problem is a CheckpointError."""
    try:
        return RunConfig.from_dict(read_run_config(run_dir), Path(run_dir) / CONFIG_FILE)
    except InputError as exc:
        raise CheckpointError(str(exc)) from None


def run_of(path: str | Path) -> tuple[Path, Path | None]:
    """``path`` as a run directory and the checkpoint it names: a run itself (None: its newest checkpoint),
    or one of its checkpoints, ``RUN/checkpoints/step_<N>`` (a learning curve evaluates several)."""
    path = Path(path)
    run = path.parent.parent
    if _STEP_NAME.fullmatch(path.name) and path.parent.name == CHECKPOINTS and (run / CONFIG_FILE).is_file():
        return run, path
    return path, None


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest complete checkpoint directory, or None when the run has none yet."""
    pointer = Path(run_dir) / CHECKPOINTS / LATEST
    if not pointer.exists():
        return None
    try:
        name = pointer.read_text().strip()
    except UnicodeDecodeError:
        raise CheckpointError(f"{pointer}: not text; it should name a checkpoint directory") from None
    path = pointer.parent / name
    # A plain name only: a pointer must not lead out of the run (step_1/../../elsewhere).
    if not _STEP_NAME.fullmatch(name) or not path.is_dir():
        raise CheckpointError(f"{pointer}: names {name!r}, which is not a checkpoint directory in {pointer.parent}")
    return path


def save_checkpoint(run_dir: Path, step: int, policy: DiffusionPolicy, ema: dict[str, torch.Tensor] | None,
                    optimizer: torch.optim.Optimizer, scheduler: torch.optim.lr_scheduler.LRScheduler,
                    keep: int = 2, keep_every: int = 0) -> Path:
    """Write ``checkpoints/step_<step>`` atomically, point ``latest`` at it, keep the newest ``keep`` and,
    where ``keep_every`` is set, every step that is a multiple of it."""
    root = Path(run_dir) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{step:08d}"
    tmp = root / f".tmp_{final.name}_{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        save_file(_contiguous(policy.state_dict()), tmp / "model.safetensors")
        if ema is not None:
            save_file(_contiguous(ema), tmp / "ema.safetensors")
        save_file(policy.normalizer.state_tensors(), tmp / "normalizer.safetensors")
        state = {"optimizer": _on_cpu(optimizer.state_dict()), "scheduler": scheduler.state_dict(),
                 "torch_rng": torch.get_rng_state()}
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            # On a GPU, dropout and augmentation draw from CUDA's generator: a resumed run needs it back.
            state["cuda_rng"] = torch.cuda.get_rng_state()
        torch.save(state, tmp / "training_state.pt")
        files = {p.name: _sha256(p) for p in sorted(tmp.iterdir())}
        _fsync_write(tmp / "meta.json", json.dumps({"step": step, "sha256": files}, indent=2))
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fileio.write_text_atomic(root / LATEST, final.name)
    for old in sorted(p for p in root.glob("step_*") if p.is_dir())[:-keep]:
        if not (keep_every and _STEP_NAME.fullmatch(old.name) and int(old.name[5:]) % keep_every == 0):
            shutil.rmtree(old)
    return final


def _on_cpu(value: Any) -> Any:
    """``value`` with every tensor in it (in dicts, lists and tuples) on the CPU: an optimizer's state on a GPU."""
    if torch.is_tensor(value):
        return value.cpu()
    if isinstance(value, dict):
        return {k: _on_cpu(v) for k, v in value.items()}
    if type(value) in (list, tuple):
        return type(value)(_on_cpu(v) for v in value)
    return value


def _contiguous(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in tensors.items()}


def verify_checkpoint(ckpt: Path) -> dict[str, Any]:
    """``meta.json`` of ``ckpt`` after checking every listed file against its SHA-256."""
    meta = read_json(ckpt / "meta.json")
    digests = meta.get("sha256")
    if not isinstance(meta.get("step"), int) or not isinstance(digests, dict) or "model.safetensors" not in digests:
        raise CheckpointError(f"{ckpt / 'meta.json'}: expected 'step' (int) and 'sha256' listing model.safetensors")
    for name, digest in digests.items():
        if name not in CHECKPOINT_FILES:
            raise CheckpointError(f"{ckpt / 'meta.json'}: lists {name!r}, not one of a checkpoint's files "
                                  f"{sorted(CHECKPOINT_FILES)}")
        path = ckpt / name
        if not path.is_file():
            raise CheckpointError(f"{path}: missing from the checkpoint")
        if _sha256(path) != digest:
            raise CheckpointError(f"{path}: corrupted or truncated (SHA-256 differs from {ckpt / 'meta.json'})")
    return meta


def read_tensors(path: Path, expected: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """Load a safetensors file; with ``expected``, refuse unless names and shapes match it exactly."""
    try:
        tensors = load_file(path)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing") from None
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable safetensors file ({exc})") from None
    if expected is not None:
        missing = sorted(set(expected) - set(tensors))
        extra = sorted(set(tensors) - set(expected))
        wrong = [f"{k}: file {tuple(tensors[k].shape)}, model {tuple(v.shape)}"
                 for k, v in expected.items() if k in tensors and tensors[k].shape != v.shape]
        if missing or extra or wrong:
            raise CheckpointError(
                f"{path}: does not match the configured model (missing {missing[:5]}, unexpected {extra[:5]}, "
                f"shape mismatches {wrong[:5]}); was it written with another config?"
            )
    return tensors


def load_training_state(ckpt: Path, policy: DiffusionPolicy, optimizer: torch.optim.Optimizer,
                        scheduler: torch.optim.lr_scheduler.LRScheduler) -> tuple[int, dict[str, torch.Tensor] | None]:
    """Restore weights, optimizer, schedule and torch RNG (and CUDA's, when the checkpoint has it and CUDA is
    here) from ``ckpt``; returns (step, EMA tensors or None)."""
    meta = verify_checkpoint(ckpt)
    expected = policy.state_dict()
    policy.load_state_dict(read_tensors(ckpt / "model.safetensors", expected))
    ema = read_tensors(ckpt / "ema.safetensors", expected) if (ckpt / "ema.safetensors").exists() else None
    path = ckpt / "training_state.pt"
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        if "cuda_rng" in state and torch.cuda.is_available():  # written on a GPU, resumed on one
            torch.cuda.set_rng_state(state["cuda_rng"])
    except (pickle.UnpicklingError, RuntimeError, KeyError, ValueError, EOFError, TypeError, OSError) as exc:
        raise CheckpointError(f"{path}: cannot restore the optimizer/schedule state ({exc})") from None
    return meta["step"], ema


def read_normalizer(ckpt: Path) -> Normalizer:
    path = ckpt / "normalizer.safetensors"
    try:
        return Normalizer.from_tensors(read_tensors(path), source=str(path))
    except ValueError as exc:
        raise CheckpointError(str(exc)) from None


def load_policy(run_dir: str | Path, use_ema: bool = True, device: str | torch.device = "cpu",
                run: RunConfig | None = None, **inference: Any) -> DiffusionPolicy:
    """The run's newest checkpoint, or the checkpoint ``run_dir`` names (`run_of`), as a policy in eval mode.

    ``use_ema`` takes the EMA weights when the run kept an EMA (``ema=False`` runs have only
    the raw weights, which are then used). ``run`` is the run's config where the caller has read it
    already (`read_run`). ``inference`` may override the inference-only settings
    (`icadapt.policy.config.INFERENCE_FIELDS`: ``sampler``, ``num_inference_steps``, ``n_act``, ...).
    """
    run_dir, ckpt = run_of(run_dir)
    run = run or read_run(run_dir)
    ckpt = ckpt or latest_checkpoint(run_dir)
    if ckpt is None:
        raise CheckpointError(f"{run_dir / CHECKPOINTS}: no checkpoint yet")
    verify_checkpoint(ckpt)
    try:
        policy = run.build_policy(read_normalizer(ckpt))
    except InputError as exc:
        raise CheckpointError(str(exc)) from None
    name = "ema.safetensors" if use_ema and (ckpt / "ema.safetensors").exists() else "model.safetensors"
    policy.load_state_dict(read_tensors(ckpt / name, policy.state_dict()))
    if inference:
        policy.set_inference(**inference)
    return policy.to(device).eval()
