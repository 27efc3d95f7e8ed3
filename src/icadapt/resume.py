"""A training run's directory across sessions: what may resume it, what starts it over, what a reuse updates.

`resume_point` decides where `icadapt.training.train` starts: a fresh run, the newest verified
checkpoint of a run resumed with ``--resume``, or over again when a run was killed before its first
checkpoint. `check_resumable` refuses a changed config (`config_differences`: only how long and how
verbosely a run goes on, and how the policy acts, may change), and `trim_log` drops the log lines a
resumed run redoes. `update_inference_settings` is what reusing a finished run under new inference
settings writes.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path
from typing import Any

from icadapt.checkpoint import (
    CHECKPOINTS,
    CONFIG_FILE,
    RUN_PATHS,
    CheckpointError,
    latest_checkpoint,
    read_run_config,
    rewrite_run_config,
    verify_checkpoint,
)
from icadapt.config import TrainConfig
from icadapt.config.train import FIELD_OWNERS
from icadapt.errors import ExistsError, InputError, MissingError
from icadapt.fields import json_defaults
from icadapt.fileio import write_text_atomic
from icadapt.policy.config import INFERENCE_FIELDS, PolicyConfig
from icadapt.provenance import environment, kernel_differences

# Fields that may differ when a run is resumed: how long and how verbosely it goes on, where its
# directory now lies (a run copied or moved elsewhere resumes there), and how its batches are read
# (the batches are the same whoever draws them).
RESUMABLE_CHANGES = ("steps", "resume", "checkpoint_every", "keep_every", "log_every", "tensorboard", "progress",
                     "out", "num_workers")
# TrainConfig fields that only set how the trained policy acts (they resolve to PolicyConfig's INFERENCE_FIELDS):
# a run is reused, or resumed, under new values, and a reused run's config.json is updated to them.
INFERENCE_TRAIN_FIELDS = ("n_act", "n_act_warmup")
LOG_FILE = "log.jsonl"


def _absolute(train: dict[str, Any]) -> dict[str, Any]:
    return {**train, **{k: os.path.abspath(train[k]) for k in RUN_PATHS if isinstance(train.get(k), str) and train[k]}}


def config_differences(saved: dict[str, Any], cfg: TrainConfig, policy_cfg: PolicyConfig) -> list[str]:
    """How a run's saved config (``config.json``) differs from ``cfg`` and ``policy_cfg``, resumable changes aside.

    A field the saved config lacks did not exist when the run was written and is compared at its
    default: a new training field's default does what the code did before it. Inference settings
    (``INFERENCE_TRAIN_FIELDS``, PolicyConfig's ``INFERENCE_FIELDS``) are not compared: they do not
    change what is trained.
    """
    # Through JSON, as config.json holds them (a tuple reads back as a list).
    now = json.loads(json.dumps({"train": cfg.to_dict(), "policy": policy_cfg.to_dict()}))
    # Paths are compared as the files they name: the saved ones are resolved against the run directory.
    saved = {**saved, "train": _absolute(saved["train"])}
    now["train"] = _absolute(now["train"])
    defaults = {"train": json_defaults(TrainConfig), "policy": json_defaults(PolicyConfig)}
    # ``model`` and ``obs_state`` are compared as the policy they resolve to: a run written before ``model``
    # existed took the same shape from a base config, and one written before ``obs_state`` showed an image
    # policy all of the state (``state_dims`` empty, as ``--obs-state all`` resolves now).
    pairs = [("train", RESUMABLE_CHANGES + INFERENCE_TRAIN_FIELDS + ("model", "obs_state")), ("policy", INFERENCE_FIELDS)]
    owner = {f"policy.{k}": f"policy.{k} ({why.removeprefix('is ')})" for k, why in FIELD_OWNERS.items()}
    return [f"{owner.get(f'{part}.{k}', f'{part}.{k}')}: saved {saved[part].get(k, defaults[part].get(k))!r}, "
            f"now {now[part].get(k)!r}"
            for part, free in pairs for k in sorted(set(saved[part]) | set(now[part]))
            if k not in free and saved[part].get(k, defaults[part].get(k)) != now[part].get(k)]


def update_inference_settings(run: Path, saved: dict[str, Any], cfg: TrainConfig, policy_cfg: PolicyConfig) -> str:
    """Write ``cfg``'s inference settings into a finished run's config.json; says what changed ("" if nothing)."""
    train, policy = cfg.to_dict(), policy_cfg.to_dict()
    # A setting the run's config lacks did not exist when it was written, so the run acted at its default;
    # it is written only where it now differs.
    default = PolicyConfig()
    was = {k: saved["policy"].get(k, getattr(default, k)) for k in INFERENCE_FIELDS}
    kept = {k: policy[k] for k in INFERENCE_FIELDS if k in saved["policy"] or was[k] != policy[k]}
    # The train part follows only where how the run acts changes (an unset n_act that resolves to the
    # saved value leaves the file as it is).
    updated = {**saved, "train": {**saved["train"], **{k: train[k] for k in INFERENCE_TRAIN_FIELDS
                                                       if was[k] != policy[k]}},
               "policy": {**saved["policy"], **kept}}
    if updated != saved:
        rewrite_run_config(run, updated)
    return ", ".join(f"{k} {was[k]} -> {policy[k]}" for k in INFERENCE_FIELDS if was[k] != policy[k])


def check_resumable(run_dir: Path, cfg: TrainConfig, policy_cfg: PolicyConfig) -> dict[str, Any]:
    """Refuse a changed config; returns the run's provenance (its first session's commit and machine)."""
    saved = read_run_config(run_dir)
    diff = config_differences(saved, cfg, policy_cfg)
    if diff:
        raise CheckpointError(f"{run_dir / CONFIG_FILE}: cannot resume with a different config ({'; '.join(diff)})")
    if moved := kernel_differences(saved.get("environment"), environment()):
        warnings.warn(f"{run_dir / CONFIG_FILE}: resuming a run started elsewhere ({'; '.join(moved)}); its "
                      "weights will not be those an uninterrupted run on either machine gives", stacklevel=3)
    return {key: saved.get(key) for key in ("git_commit", "environment")}


def trim_log(path: Path, step: int) -> None:
    """Drop log lines past ``step``: a resumed run redoes those steps and logs them again. A torn last line
    (the process was killed while writing it) is dropped with a warning; a torn line before it is an error."""
    if not path.exists():
        return
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    kept = []
    for number, line in enumerate(lines, start=1):
        try:
            entry = json.loads(line)
            entry_step = entry["step"]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            if number < len(lines):
                raise InputError(f"{path}, line {number}: not a training log line ({exc!r})") from None
            warnings.warn(f"{path}, line {number}: dropped a torn last line (a run killed while logging)", stacklevel=3)
            continue
        if entry_step <= step:
            kept.append(line)
    write_text_atomic(path, "".join(line + "\n" for line in kept))


def start_over(run_dir: Path) -> None:
    """Remove what a run killed before its first checkpoint left: nothing it trained survives anyway."""
    warnings.warn(f"{run_dir}: holds a run that was stopped before its first checkpoint; starting it over",
                  stacklevel=3)
    for name in (CONFIG_FILE, LOG_FILE):
        (run_dir / name).unlink(missing_ok=True)
    for name in (CHECKPOINTS, "tensorboard"):
        shutil.rmtree(run_dir / name, ignore_errors=True)


def resume_point(run_dir: Path, cfg: TrainConfig) -> Path | None:
    """The checkpoint ``cfg`` continues from (None: a fresh start), after refusing what cannot go on."""
    if not (run_dir / CONFIG_FILE).exists():
        if cfg.resume:
            raise MissingError(f"{run_dir}: nothing to resume (no {CONFIG_FILE}); drop --resume to start a run")
        return None
    last = latest_checkpoint(run_dir)
    if last is None:
        start_over(run_dir)
        return None
    step = verify_checkpoint(last)["step"]
    if not cfg.resume:
        raise ExistsError(f"{run_dir} already holds a run (trained to step {step}); pass --resume to continue it, "
                          "or choose another --out")
    if cfg.steps < step:
        raise InputError(f"--steps {cfg.steps} is below the step of {last} ({step}); a run cannot be shortened, "
                         f"pass --steps {step} or more")
    return last
