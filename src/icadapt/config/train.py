"""``icadapt train``'s config: `TrainConfig`, and which PolicyConfig fields it sets through ``model``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from icadapt.dynamics import parse_dynamics
from icadapt.errors import InputError
from icadapt.fields import read_fields
from icadapt.policy.config import ESTIMATORS, OBS_ENCODERS, PRESETS, PolicyConfig

# Actions per chunk where transitions are read: replanning every 2 steps lets the inverse compensation follow
# the freshest estimate of the dynamics (docs/self-delusion.md).
TRANSITIONS_N_ACT = 2



def _help(default: Any, text: str) -> Any:
    return field(default=default, metadata={"help": text})


# The PolicyConfig fields `TrainConfig.model` sets over the preset, each with its flag's help: the shape and
# the sampler. Every other PolicyConfig field has one owner elsewhere: the TrainConfig field of the same
# name, ``transition_state`` (``transition_dims``), or the evaluation (``command_units``).
MODEL_HELP = {
    "horizon": "H: actions per predicted chunk",
    "width": "the transformer's width (a multiple of heads)",
    "layers": "the denoiser's transformer decoder layers",
    "heads": "attention heads per layer",
    "dropout": "dropout in the transformer",
    "cond_layers": "self-attention layers over the context before the chunk reads it (0: Diffusion Policy's MLP)",
    "pixels_with_state": "image policies also see the state vector (which entries: obs_state)",
    "crop_ratio": "random-crop side as a fraction of the image (1 = no crop)",
    "image_steps": "the newest observation steps whose image the policy sees; older ones show the state alone (0 = all)",
    "image_state_weight": "weight of a training loss that reads each encoded image's whole state from its features "
                          "(a target only, never an input; 0 = none)",
    "causal": "causal attention within the chunk, as Diffusion Policy's transformer",
    "num_train_timesteps": "diffusion steps in training (DDPM's chain length)",
    "num_inference_steps": "DDIM steps per chunk",
    "sampler": "ddim or ddpm",
    "ddim_eta": "DDIM's noise (1 adds DDPM's posterior noise, 0 is deterministic)",
}
FIELD_OWNERS = {"transition_dims": "is set by transition_state", "state_dims": "is set by obs_state",
                "command_units": "is an evaluation setting (icadapt eval --command-units)",
                "estimator_memory": "is an evaluation setting (icadapt eval --estimator-memory)",
                "estimator_fit": "is an evaluation setting (icadapt eval --estimator-fit)"}
# Why each other PolicyConfig field is not set through TrainConfig.model.
MODEL_RESERVED = {f.name: FIELD_OWNERS.get(f.name, "is set by the TrainConfig field of the same name")
                  for f in dataclasses.fields(PolicyConfig) if f.name not in MODEL_HELP}


@dataclass(frozen=True)
class TrainConfig:
    """One training run: a field per command-line flag, and ``model``, the preset's shape and sampler
    fields this run changes (a ``--model.FIELD`` flag each). Each PolicyConfig field has one owner:
    ``model``, or the TrainConfig field of its name (`MODEL_RESERVED`).

    The defaults are icadapt's design against self-delusion (docs/self-delusion.md): an in-context
    estimator over K = 8 transitions, each a command with the two changes of the robot's own state
    after it, and commands that invert its calibrated estimate. The paper's recipe is
    ``history=1, history_encoding="actions", compensation="learned"``. With no transitions to read
    (K = 0, or past actions or observations dropped) the history is encoded as the paper does.
    """

    data: str = _help("", "the demonstrations: an episode file (HDF5), or a LeRobotDataset v3.0 directory "
                      "(icadapt export-lerobot)")
    out: str = _help("runs/policy", "run directory: config.json, log.jsonl, checkpoints/")
    preset: str = _help("cpu", f"policy shape preset, one of {sorted(PRESETS)}")
    model: dict[str, Any] = field(default_factory=dict, metadata={
        "help": "the preset's fields this run changes, a flag each (--model.width 256)",
        "nested": (PolicyConfig, MODEL_HELP, "the preset's")})
    history: int = _help(8, "K: the context holds K+1 observations and K commanded actions (0 = reactive)")
    train_dynamics: str = _help("additive:x:U(-0.5,0.5)", "dynamics family theta is drawn from, once per window")
    obs_encoder: str = _help("auto", f"observation encoder, one of {OBS_ENCODERS} or auto "
                             "(state when the data has no pixels, else the preset's image encoder)")
    drop_past_actions: bool = _help(False, "ablation: no past-action tokens")
    drop_past_obs: bool = _help(False, "ablation: only the current observation")
    action_scale: float = _help(1.0, "s: train on s x demo actions; the policy returns commands / s (paper §5.4)")
    history_encoding: str = _help("estimator", "how the past reaches the denoiser: estimator (icadapt), actions (the paper), "
                                  "or transitions")
    theta_loss_weight: float = _help(1.0, "weight of the estimator's auxiliary dynamics-prediction loss")
    history_dropout: float = _help(0.0, "probability of hiding each history token in training")
    # Only the auxiliary loss trains the estimator, and Adam divides the scale of that gradient away, so
    # theta_loss_weight cannot speed it up; its own learning rate does: raise it for short budgets
    # (docs/self-delusion.md has the measurements).
    estimator_lr_scale: float = _help(1.0, "the estimator's learning rate as a multiple of lr (raise it for short runs)")
    estimator: str = _help("deepsets", "how the estimator reads the transitions: deepsets (pooled learned features) or "
                           "least-squares (a learned read-out of each executed action, fitted to the commands in closed form)")
    transition_steps: int = _help(2, "consecutive state changes each transition token sees (2 covers a one-step lag)")
    transition_state: str = _help("proprio", "state entries a transition token shows: proprio (the robot's own), or all")
    obs_state: str = _help("auto", "state entries the observation token shows, where it shows the state: proprio (the "
                           "robot's own) or all; auto is proprio beside an image (--model.pixels-with-state), which "
                           "shows the rest, else all")
    n_act: int | None = _help(None, f"actions executed per chunk before replanning (unset: {TRANSITIONS_N_ACT} where "
                              "transitions are read, so that the compensation follows the freshest estimate; "
                              "else the preset's, Diffusion Policy's 8)")
    n_act_warmup: int | None = _help(None, "actions executed per chunk while the history is still short (0 = n_act; "
                                     f"unset: {TRANSITIONS_N_ACT} where transitions are read, else the preset's 0)")
    compensation: str = _help("inverse", "inverse (the denoiser models nominal actions, commands invert the estimate; "
                              "estimator only) or learned (the denoiser outputs compensated commands, the paper)")
    # 3000 steps at batch 64 and lr 1e-3 scored as 6000 at 3e-4 (the budget of every earlier published
    # icadapt-design result, pinned in the recipes) on push, pick-place, reach and drawer-open under an x bias
    # and window-open under a y bias, in half the time (docs/results/half-budget/).
    steps: int = _help(3000, "optimizer steps (may be raised on resume; the cosine schedule follows)")
    batch_size: int = _help(64, "windows per optimizer step and process")
    lr: float = _help(1e-3, "peak learning rate (Diffusion Policy uses 1e-4 for its 3000-epoch runs)")
    weight_decay: float = _help(1e-3, "AdamW weight decay, on Linear and attention weights only")
    warmup_steps: int = _help(200, "linear warm-up steps before the cosine decay")
    grad_clip: float = _help(1.0, "clip the gradient's global norm to this (0 = no clipping)")
    ema: bool = _help(True, "keep an exponential moving average of the weights (used for evaluation)")
    ema_power: float = _help(0.75, "EMA warm-up power: decay at update n is 1 - n^-power")
    ema_max: float = _help(0.9999, "EMA maximum decay")
    bf16: bool = _help(False, "bfloat16 autocast for the forward pass")
    seed: int = _help(0, "seed of every random draw of the run")
    normalizer_windows: int = _help(20000, "windows sampled to fit the normalizer")
    num_workers: int = _help(0, "processes that draw the training batches ahead of the loop (a torch DataLoader, "
                             "pinned memory on CUDA; 0 = in the loop): the same batches either way; "
                             "worth it for pixels on a GPU")
    checkpoint_every: int = _help(1000, "save a checkpoint every this many steps (and at the end)")
    keep_every: int = _help(0, "also keep every checkpoint whose step is a multiple of this, for a learning curve "
                            "(eval --policy RUN/checkpoints/step_N); 0 keeps only the newest two")
    log_every: int = _help(50, "write a log.jsonl line every this many steps")
    resume: bool = _help(False, "continue the run in out from its last checkpoint")
    tensorboard: bool = _help(False, "also log to TensorBoard (needs the tensorboard package)")
    progress: bool = _help(True, "show a progress bar")

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, expected: str) -> None:
            if not ok:
                raise InputError(f"TrainConfig.{name} must be {expected}, got {getattr(self, name)!r}")

        need(bool(self.data), "data", "the path of an episode file or LeRobot dataset")
        need(bool(self.out), "out", "a directory path")
        need(self.preset in PRESETS, "preset", f"one of {sorted(PRESETS)}")
        need(self.history >= 0, "history", ">= 0")
        need(self.obs_encoder in (*OBS_ENCODERS, "auto"), "obs_encoder", f"one of {(*OBS_ENCODERS, 'auto')}")
        need(self.action_scale > 0, "action_scale", "> 0")
        need(self.steps >= 1, "steps", ">= 1")
        need(self.batch_size >= 1, "batch_size", ">= 1")
        need(self.lr > 0, "lr", "> 0")
        need(self.weight_decay >= 0, "weight_decay", ">= 0")
        need(self.warmup_steps >= 0, "warmup_steps", ">= 0")
        need(self.grad_clip >= 0, "grad_clip", ">= 0")
        need(0 < self.ema_power, "ema_power", "> 0")
        need(0 < self.ema_max < 1, "ema_max", "in (0, 1)")
        need(self.normalizer_windows >= 1, "normalizer_windows", ">= 1")
        need(self.num_workers >= 0, "num_workers", ">= 0 (0 draws the batches in the training loop)")
        need(self.checkpoint_every >= 1, "checkpoint_every", ">= 1")
        need(self.keep_every >= 0, "keep_every", ">= 0 (0 keeps only the newest two checkpoints)")
        need(self.log_every >= 1, "log_every", ">= 1")
        need(self.transition_state in ("all", "proprio"), "transition_state", "'all' or 'proprio'")
        need(self.obs_state in ("auto", "all", "proprio"), "obs_state", "'auto', 'all' or 'proprio'")
        need(self.estimator_lr_scale > 0, "estimator_lr_scale", "> 0")
        need(self.estimator in ESTIMATORS, "estimator", f"one of {ESTIMATORS}")
        need(self.n_act is None or self.n_act >= 1, "n_act", ">= 1")
        need(self.n_act_warmup is None or self.n_act_warmup >= 0, "n_act_warmup", ">= 0 (0 = n_act throughout)")
        parse_dynamics(self.train_dynamics)
        object.__setattr__(self, "model", read_fields(PolicyConfig, self.model, "TrainConfig.model", InputError,
                                                      MODEL_RESERVED))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
