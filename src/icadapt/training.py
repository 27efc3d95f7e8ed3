"""Training of the history-conditioned diffusion policy, the whole loop in one function.

``train(TrainConfig(data=..., out=...))`` reads the demonstrations, draws one
theta per training window from ``train_dynamics`` (``icadapt.data.windows``),
fits the normalizer on those commanded actions, and optimizes the diffusion
loss with AdamW, a cosine schedule with warm-up, gradient clipping and an EMA
of the weights. It runs through ``accelerate``: one CPU as is, several GPUs
under ``accelerate launch`` (each process draws its own batches; only the main
process writes). Every random draw of step ``i`` comes from generators seeded
by ``(seed, process, i)``, so a resumed run takes the same batches it would
have taken without the interruption.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from accelerate import Accelerator
from accelerate.utils import broadcast_object_list, get_int_from_env, set_seed
from diffusers.optimization import get_cosine_schedule_with_warmup
from torch import nn

from icadapt.checkpoint import (
    CHECKPOINTS,
    CONFIG_FILE,
    latest_checkpoint,
    load_training_state,
    read_normalizer,
    read_run_config,
    save_checkpoint,
    write_run_config,
)
from icadapt.config import TRANSITIONS_N_ACT, TrainConfig
from icadapt.data.batches import StepBatches, step_batches
from icadapt.data.episodes import read_episodes
from icadapt.data.windows import WindowDataset
from icadapt.dynamics import parse_dynamics
from icadapt.ema import EMA
from icadapt.envs import Task, make_task, recorded_settings, task_families
from icadapt.errors import IcadaptError, InputError, StateError
from icadapt.fileio import DirectoryLock, remove_temporaries
from icadapt.policy.config import PRESETS, PolicyConfig
from icadapt.policy.normalizer import Normalizer
from icadapt.policy.policy import DiffusionPolicy
from icadapt.progress import progress_bar
from icadapt.resume import (
    LOG_FILE,
    check_resumable,
    config_differences,
    resume_point,
    trim_log,
    update_inference_settings,
)

# Demonstration windows the estimator is calibrated on at every checkpoint (`calibrate`).
CALIBRATION_WINDOWS = 2048


def reads_transitions(cfg: TrainConfig) -> bool:
    """Whether the run's history encoding reads (command, state change) transitions: it asks for one and
    the context has both past commands and past observations."""
    return cfg.history_encoding != "actions" and cfg.history > 0 and not (cfg.drop_past_actions or cfg.drop_past_obs)


def resolve_policy_config(cfg: TrainConfig, has_pixels: bool, base: PolicyConfig | None = None,
                          proprio_dims: tuple[int, ...] = ()) -> PolicyConfig:
    """The preset (or ``base``) with ``cfg.model`` over it, then the run's history, ablations, action scale,
    observation encoder and chunking; ``proprio_dims`` are the data's task's (`Task.proprio_dims`), for
    ``transition_state="proprio"`` and ``obs_state``'s proprio. Without transitions to read
    (`reads_transitions`) the history is the paper's: action tokens."""
    try:
        preset = (PRESETS[cfg.preset] if base is None else base).replace(**cfg.model)
    except InputError as err:
        over = f"the {cfg.preset!r} preset" if base is None else "the base config"
        raise InputError(f"TrainConfig.model over {over}: {err}") from None
    encoder = cfg.obs_encoder
    if encoder == "auto":
        encoder = preset.obs_encoder if has_pixels else "state"
    # The robot's own state entries, where transitions read them and where the observation token shows them.
    obs_state = cfg.obs_state
    if obs_state == "auto":
        obs_state = "all" if encoder == "state" else "proprio"  # beside an image, which shows the rest
    wants = {"transition_state": reads_transitions(cfg) and cfg.transition_state == "proprio",
             "obs_state": preset.replace(obs_encoder=encoder).uses_state and obs_state == "proprio"}
    asked = [flag for flag, want in wants.items() if want]
    if asked and not proprio_dims:
        settings = ", ".join(f"{flag}={getattr(cfg, flag)!r}" for flag in asked)
        flags = " and ".join(f"--{flag.replace('_', '-')} all" for flag in asked)
        raise InputError(f"TrainConfig {settings} reads the robot's own state entries (Task.proprio_dims), "
                         f"and the data's task is not one icadapt can build, so none are known; pass {flags}")
    proprio = tuple(proprio_dims)
    history = dict(history_encoding="actions", compensation="learned")
    chunking = dict(n_act=preset.n_act, n_act_warmup=preset.n_act_warmup)
    if reads_transitions(cfg):
        history = dict(history_encoding=cfg.history_encoding, compensation=cfg.compensation, estimator=cfg.estimator,
                       transition_steps=cfg.transition_steps,
                       transition_dims=proprio if wants["transition_state"] else ())
        chunking = dict(n_act=TRANSITIONS_N_ACT, n_act_warmup=TRANSITIONS_N_ACT)
    chunking = {k: v if getattr(cfg, k) is None else getattr(cfg, k) for k, v in chunking.items()}
    return preset.replace(history=cfg.history, obs_encoder=encoder, state_dims=proprio if wants["obs_state"] else (),
                          drop_past_actions=cfg.drop_past_actions, drop_past_obs=cfg.drop_past_obs,
                          action_scale=cfg.action_scale,
                          theta_loss_weight=cfg.theta_loss_weight, history_dropout=cfg.history_dropout,
                          **history, **chunking)


def fit_normalizer(dataset: WindowDataset, generator: np.random.Generator, num_windows: int) -> Normalizer:
    """Fit on what is trained on: the commanded actions (past and target) and states of sampled windows."""
    keys = [k for k in ("state",) if k in dataset.obs_keys]
    actions, states, deltas = [], [], []
    for start in range(0, num_windows, 4096):  # in pieces, to bound memory
        batch = dataset.sample_batch(generator, min(4096, num_windows - start), keys)
        actions += [batch["actions"][batch["action_mask"]], batch["past_actions"][batch["past_action_mask"]]]
        if keys:
            states.append(batch["state"][batch["obs_mask"]])
            if dataset.obs_steps > 1:
                both = batch["obs_mask"][:, 1:] & batch["obs_mask"][:, :-1]
                deltas.append((batch["state"][:, 1:] - batch["state"][:, :-1])[both])
    return Normalizer.fit(torch.cat(actions), torch.cat(states) if keys else None,
                          torch.cat(deltas) if deltas else None)


def param_groups(policy: DiffusionPolicy, weight_decay: float, lr: float,
                 estimator_lr_scale: float = 1.0) -> list[dict[str, Any]]:
    """Diffusion Policy's grouping (weight decay on Linear and attention weights, none elsewhere), with
    the in-context estimator's parameters at ``estimator_lr_scale`` x ``lr``."""
    decay = set()
    for module in policy.modules():
        if isinstance(module, nn.Linear):
            decay.add(id(module.weight))
        elif isinstance(module, nn.MultiheadAttention):
            decay.add(id(module.in_proj_weight))
    estimator = {id(p) for p in policy.denoiser.estimator_parameters()}
    groups = []
    for in_estimator in (False, True):
        for decays in (True, False):
            params = [p for p in policy.parameters() if p.requires_grad
                      and (id(p) in estimator) == in_estimator and (id(p) in decay) == decays]
            if params:
                groups.append({"params": params, "weight_decay": weight_decay if decays else 0.0,
                               "lr": lr * (estimator_lr_scale if in_estimator else 1.0)})
    return groups


def calibration_windows(dataset: WindowDataset, generator: np.random.Generator, num_windows: int) -> dict[str, torch.Tensor]:
    """Windows whose history is full (every past command and the change after it observed), with fresh theta."""
    full = np.flatnonzero(dataset.window_steps > dataset.history)
    if not len(full):
        raise InputError(f"no demonstration is longer than the history ({dataset.history} steps): nothing to calibrate on")
    index = generator.choice(full, size=num_windows)
    keys = [k for k in dataset.obs_keys if k != "pixels"]  # the estimator reads state changes, never images
    return dataset.windows(index, dataset.dynamics.sample(generator, size=num_windows), keys)


@torch.no_grad()
def calibrate(policy: DiffusionPolicy, ema: EMA | None, windows: dict[str, torch.Tensor]) -> None:
    """`DiffusionPolicy.calibrate_estimator` on the weights used at run time (the EMA's when there is one)."""
    target = policy
    if ema is not None:
        target = copy.deepcopy(policy)
        target.load_state_dict(ema.state)
    was_training = policy.training
    target.eval()
    target.calibrate_estimator(windows)
    for name in ("estimate_gain", "estimate_offset", "estimate_bound"):
        value = getattr(target, name)
        getattr(policy, name).copy_(value)
        if ema is not None:
            ema.state[name].copy_(value)
    policy.train(was_training)


def _data_task(data: str, name: str, settings: dict[str, Any]) -> Task | None:
    """The task an episode file names, with the settings it was recorded with (its camera, for one); None,
    with a warning, for a name no simulator icadapt knows claims (data made outside icadapt: it trains, but
    cannot be evaluated or probed by that name). A known simulator with an unknown task is refused."""
    simulator = name.partition("/")[0]
    if simulator not in task_families():
        warnings.warn(f"{data}: its task {name!r} is not one icadapt can build; evaluate the run with --task",
                      stacklevel=3)
        return None
    try:
        return make_task(name, **recorded_settings(name, settings))
    except InputError as err:
        raise InputError(f"{data}: attribute 'task' names {name!r}, which icadapt cannot build ({err})") from None


def train(cfg: TrainConfig, base_policy: PolicyConfig | None = None) -> Path:
    """Train a policy as ``cfg`` says; returns the run directory (see ``icadapt.checkpoint``).

    ``base_policy`` replaces the preset ``cfg.preset`` names (programmatic use, e.g. a tiny model in
    tests); ``cfg``'s history, ablation, action-scale and encoder fields apply to it all the same.
    The main process holds the run directory's lock (`icadapt.fileio.DirectoryLock`) throughout, so a
    second train into the same directory is refused instead of mixing with this one. Under
    ``accelerate launch`` only the main process looks at the directory and writes to it; the others
    learn from it where to start, or the error that stops the run, and raise that error too rather
    than wait for a main process that has given up.
    """
    # Mixed precision stays out of the Accelerator: its state is one per process and would refuse
    # a second train() call in the same process with another setting; bf16 is an autocast below.
    accelerator = Accelerator(mixed_precision="no")
    launched = get_int_from_env(["WORLD_SIZE", "PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "MV2_COMM_WORLD_SIZE"], 1)
    if launched > 1 and accelerator.num_processes == 1:
        # torchrun (or accelerate launch --multi_gpu) without a GPU: accelerate runs each process alone, and
        # every one of them would train the whole run into the same directory.
        raise StateError(f"launched as {launched} processes, but accelerate runs each alone (no GPU it can use); "
                         "to train on CPUs across processes set ACCELERATE_USE_CPU=1 (gloo), or launch one process")
    run_dir = Path(cfg.out)
    with contextlib.ExitStack() as held:
        def look() -> Path | None:
            held.enter_context(DirectoryLock(run_dir, "training run"))
            remove_temporaries(run_dir)
            remove_temporaries(run_dir / CHECKPOINTS)
            return resume_point(run_dir, cfg)

        return _train(cfg, base_policy, accelerator, _on_main(accelerator, look))


def _on_main(accelerator: Accelerator, work: Callable[[], Any]) -> Any:
    """``work()`` run on the main process; every process returns its result, or raises the error it raised
    on purpose (an `IcadaptError` or an OS error: one the command line reports)."""
    outcome: list[Any] = [None, None]
    if accelerator.is_main_process:
        try:
            outcome = [work(), None]
        except (IcadaptError, OSError) as err:
            outcome = [None, err]
    if accelerator.num_processes > 1:
        outcome = broadcast_object_list(outcome, from_process=0)
    result, error = outcome
    if error is not None:
        raise error
    return result


def _train(cfg: TrainConfig, base_policy: PolicyConfig | None, accelerator: Accelerator,
           resume_from: Path | None) -> Path:
    """The run, on every process, from ``resume_from`` (the main process's `icadapt.resume.resume_point`)."""
    main = accelerator.is_main_process
    run_dir = Path(cfg.out)
    set_seed(cfg.seed)

    # Data: windows re-expressed under one theta each, drawn from the training dynamics.
    episodes = read_episodes(cfg.data)
    has_pixels = bool(episodes.episodes) and "pixels" in episodes.episodes[0].obs
    task = _data_task(cfg.data, episodes.task, episodes.settings)
    policy_cfg = resolve_policy_config(cfg, has_pixels, base_policy, task.proprio_dims if task is not None else ())
    provenance = check_resumable(run_dir, cfg, policy_cfg) if resume_from is not None else None
    obs_keys = policy_cfg.obs_keys
    dataset = WindowDataset(episodes, parse_dynamics(cfg.train_dynamics), policy_cfg.history, policy_cfg.horizon,
                            obs_keys, policy_cfg.drop_past_actions, policy_cfg.drop_past_obs, policy_cfg.action_scale)
    obs_shapes = dataset.obs_shapes
    shapes = {"action_dim": dataset.action_dim, "state_dim": obs_shapes["state"][0] if "state" in obs_shapes else None,
              "image_shape": obs_shapes.get("pixels"), "obs_keys": obs_keys,
              "task_settings": {} if task is None else recorded_settings(task.name, task.settings())}
    if resume_from is not None:
        normalizer = read_normalizer(resume_from)
    else:
        normalizer = fit_normalizer(dataset, np.random.default_rng([cfg.seed, 1]), cfg.normalizer_windows)

    # Model, optimizer, schedule, EMA; restored from the last checkpoint when resuming.
    policy = DiffusionPolicy(policy_cfg, normalizer, shapes["action_dim"], shapes["state_dim"], shapes["image_shape"])
    optimizer = torch.optim.AdamW(param_groups(policy, cfg.weight_decay, cfg.lr, cfg.estimator_lr_scale),
                                  lr=cfg.lr, betas=(0.9, 0.95),
                                  foreach=True)
    schedule = get_cosine_schedule_with_warmup(optimizer, cfg.warmup_steps, cfg.steps)
    start, ema_state = 0, None
    if resume_from is not None:
        start, ema_state = load_training_state(resume_from, policy, optimizer, schedule)
    model, optimizer = accelerator.prepare(policy, optimizer)
    unwrapped: DiffusionPolicy = accelerator.unwrap_model(model)
    # After prepare: its shadow weights live where the model now does (accelerator.device), not on the CPU.
    ema = EMA(unwrapped, cfg.ema_power, cfg.ema_max, ema_state, updates=start) if cfg.ema else None

    # Logging, on the main process only; a resumed run forgets what it logged after its checkpoint.
    stack = contextlib.ExitStack()
    log_file = writer = None
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_run_config(run_dir, cfg.to_dict(), policy_cfg, shapes, provenance)
        trim_log(run_dir / LOG_FILE, start)
        log_file = stack.enter_context(open(run_dir / LOG_FILE, "a"))
        if cfg.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise ImportError(
                    "tensorboard=True needs the tensorboard package (pip install icadapt[tensorboard])"
                ) from None
            writer = stack.enter_context(SummaryWriter(str(run_dir / "tensorboard")))
    bar = stack.enter_context(progress_bar(total=cfg.steps, initial=start, disable=not (main and cfg.progress), desc="train"))
    samples_per_step = cfg.batch_size * accelerator.num_processes
    tick, tick_step, losses = time.perf_counter(), start, {}

    windows = None
    if policy_cfg.history_encoding == "estimator":
        windows = calibration_windows(dataset, np.random.default_rng([cfg.seed, 2]), CALIBRATION_WINDOWS)

    def checkpoint(step: int) -> None:
        accelerator.wait_for_everyone()
        if main:
            if windows is not None:
                calibrate(unwrapped, ema, windows)
            save_checkpoint(run_dir, step, unwrapped, ema.state if ema else None, optimizer, schedule,
                            keep_every=cfg.keep_every)

    # Step i's batch and noise from a generator seeded by (seed, process, i), drawn here or by loader workers.
    device = accelerator.device
    pinned = cfg.num_workers > 0 and device.type == "cuda"
    batches = stack.enter_context(contextlib.closing(step_batches(
        StepBatches(dataset, cfg.seed, accelerator.process_index, cfg.batch_size), range(start, cfg.steps),
        cfg.num_workers, pin_memory=pinned)))

    model.train()
    with stack:
        for step, (noise_seed, batch) in zip(range(start, cfg.steps), batches):
            noise_gen = torch.Generator(device).manual_seed(noise_seed)
            batch = {k: v.to(device, non_blocking=pinned) for k, v in batch.items()}  # on the CPU: the same tensors
            with torch.autocast(accelerator.device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
                loss, parts = model(batch, generator=noise_gen)
            accelerator.backward(loss)
            grad_norm = accelerator.clip_grad_norm_(model.parameters(), cfg.grad_clip) if cfg.grad_clip else None
            optimizer.step()
            schedule.step()
            optimizer.zero_grad(set_to_none=True)
            if ema is not None:
                ema.update(unwrapped)
            for key, value in parts.items():  # "loss", plus each part of a composite loss
                losses.setdefault(key, []).append(value)

            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                now = time.perf_counter()
                means = {k: float(accelerator.reduce(torch.stack(v).mean(), reduction="mean")) for k, v in losses.items()}
                record = {"step": done, **means, "lr": schedule.get_last_lr()[0],
                          "samples_per_s": samples_per_step * (done - tick_step) / max(now - tick, 1e-9),
                          "grad_norm": None if grad_norm is None else float(grad_norm)}
                if accelerator.num_processes > 1:
                    # Each process's own mean: equal only if the processes drew the same batches and noise.
                    own = torch.stack(losses["loss"]).mean().reshape(1).to(device)
                    record["process_losses"] = [float(x) for x in accelerator.gather(own)]
                tick, tick_step, losses = now, done, {}
                bar.set_postfix(loss=f"{record['loss']:.4f}", sps=f"{record['samples_per_s']:.0f}")
                if main:
                    log_file.write(json.dumps(record) + "\n")
                    log_file.flush()
                    if writer is not None:
                        for key in (*means, "lr", "samples_per_s"):
                            writer.add_scalar(f"train/{key}", record[key], done)
            bar.update(1)
            if done % cfg.checkpoint_every == 0 or done == cfg.steps:
                checkpoint(done)
    accelerator.wait_for_everyone()
    return run_dir


def train_or_reuse(cfg: TrainConfig, policy_cfg: PolicyConfig, base_policy: PolicyConfig | None = None) -> str:
    """Train ``cfg``, resume it from its last checkpoint, or reuse it when it reached its last step; says which.

    ``policy_cfg`` is what ``cfg`` resolves to (`resolve_policy_config`): a finished run trained with
    another config, e.g. under older code defaults, is refused rather than reused.
    """
    run = Path(cfg.out)
    # A run killed before its first checkpoint has nothing to keep: train starts it over.
    last = latest_checkpoint(run) if (run / CONFIG_FILE).exists() else None
    if last is not None:
        saved = read_run_config(run)
        diff = config_differences(saved, cfg, policy_cfg)
        if diff:
            raise InputError(f"{run / CONFIG_FILE} was trained with another config ({'; '.join(diff)}); "
                             "start over in a fresh directory")
        if last.name == f"step_{cfg.steps:08d}":
            changed = update_inference_settings(run, saved, cfg, policy_cfg)
            return f"reused, now with {changed}" if changed else "reused"
    train(dataclasses.replace(cfg, resume=last is not None), base_policy=base_policy)
    return "trained" if last is None else "resumed"
