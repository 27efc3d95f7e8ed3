"""Every command's config: the frozen dataclasses `icadapt.cli` turns into flags and the Python API takes.

They live apart from the code that runs them, and this module imports nothing heavier than numpy (no
torch, no simulator, no matplotlib), so that ``icadapt --help`` and ``icadapt COMMAND --help`` build
every parser in well under a second, and a notebook can write a config before anything loads
(`benchmarks/bench_cli.py` times it; `tests/test_cli.py` checks that torch stays unimported).
Each command's module imports its config from here (``from icadapt.training import TrainConfig`` works).
"""

from __future__ import annotations

import dataclasses
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from icadapt.device import AUTO, DEVICE_HELP, resolve_device
from icadapt.dynamics import Additive, AdditiveFixed, parse_dynamics, parse_sweep
from icadapt.errors import InputError
from icadapt.fields import read_fields
from icadapt.policy.config import ESTIMATORS, OBS_ENCODERS, PRESETS, PolicyConfig

LANES_HELP = ("processes that each run their own copy of the policy over their share of the episodes (on a CPU, "
              "inference is most of a learned policy's time: 2 lanes use 2 cores)")

# --- collect --------------------------------------------------------------------------------------

# A bound far above any demonstration set (the paper's LIBERO task has 50), so that a typo fails at once.
MAX_COLLECT_EPISODES = 100_000


@dataclass(frozen=True)
class CollectConfig:
    task: str = field(metadata={"help": "task name, e.g. metaworld/pick-place-v3 or libero/libero_90/60"})
    out: Path = field(metadata={"help": "HDF5 file to write"})
    episodes: int = field(default=50, metadata={"help": "expert episodes to roll out (failed ones are dropped)"})
    seed: int = field(default=0, metadata={"help": "episode k uses env seed seed+k"})
    obs_mode: str = field(default="state", metadata={"help": "state or pixels"})
    noise: float = field(default=0.0, metadata={"help": "std of Gaussian noise on executed expert actions (DART); labels stay clean"})
    drop_noops: bool = field(default=True, metadata={"help": "remove no-op steps (OpenVLA's rule)"})
    overwrite: bool = field(default=False, metadata={"help": "replace an existing output file"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})

    def __post_init__(self) -> None:
        if not 0 < self.episodes <= MAX_COLLECT_EPISODES:
            raise InputError(f"--episodes must be in 1..{MAX_COLLECT_EPISODES}, got {self.episodes}")
        if self.noise < 0:
            raise InputError(f"--noise must be >= 0, got {self.noise}")


# --- import-libero, export-lerobot ----------------------------------------------------------------

@dataclass(frozen=True)
class ImportConfig:
    """``icadapt import-libero``: official LIBERO demonstrations through OpenVLA's processing."""

    src: Path = field(metadata={"help": "an official LIBERO demo file (HDF5)", "positional": True})
    out: Path = field(metadata={"help": "icadapt episode file to write"})
    task: str = field(default="libero/libero_90/60", metadata={"help": "the LIBERO task the demos belong to"})
    image_size: int = field(default=128, metadata={"help": "re-rendered image size"})
    obs_mode: str = field(default="pixels", metadata={"help": "state or pixels"})
    wrist_camera: bool = field(default=True, metadata={"help": "also re-render the eye-in-hand camera"})
    overwrite: bool = field(default=False, metadata={"help": "replace an existing output file"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})


@dataclass(frozen=True)
class ExportConfig:
    """``icadapt export-lerobot``: an episode file as a LeRobotDataset v3.0 directory."""

    episodes: Path = field(metadata={"help": "the episode file (HDF5) to export", "positional": True})
    out: Path = field(metadata={"help": "LeRobot dataset directory to write (meta/, data/)"})
    fps: int = field(default=0, metadata={"help": "frames per second for info.json and timestamps (0 = the "
                                                 "simulator's control rate: 80 Meta-World, 20 LIBERO)"})
    overwrite: bool = field(default=False, metadata={"help": "replace an existing LeRobot dataset directory"})

    def __post_init__(self) -> None:
        if self.fps < 0:
            raise InputError(f"--fps must be > 0, or 0 for the simulator's control rate; got {self.fps}")


# Actions per chunk where transitions are read: replanning every 2 steps lets the inverse compensation follow
# the freshest estimate of the dynamics (docs/self-delusion.md).
TRANSITIONS_N_ACT = 2

# --- train ----------------------------------------------------------------------------------------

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
    "pixels_with_state": "image policies also see the state vector",
    "crop_ratio": "random-crop side as a fraction of the image (1 = no crop)",
    "causal": "causal attention within the chunk, as Diffusion Policy's transformer",
    "num_train_timesteps": "diffusion steps in training (DDPM's chain length)",
    "num_inference_steps": "DDIM steps per chunk",
    "sampler": "ddim or ddpm",
    "ddim_eta": "DDIM's noise (1 adds DDPM's posterior noise, 0 is deterministic)",
}
_OWNERS = {"transition_dims": "is set by transition_state",
           "command_units": "is an evaluation setting (icadapt eval --command-units)",
           "estimator_memory": "is an evaluation setting (icadapt eval --estimator-memory)"}
# Why each other PolicyConfig field is not set through TrainConfig.model.
MODEL_RESERVED = {f.name: _OWNERS.get(f.name, "is set by the TrainConfig field of the same name")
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
    n_act: int | None = _help(None, f"actions executed per chunk before replanning (unset: {TRANSITIONS_N_ACT} where "
                              "transitions are read, so that the compensation follows the freshest estimate; "
                              "else the preset's, Diffusion Policy's 8)")
    n_act_warmup: int | None = _help(None, "actions executed per chunk while the history is still short (0 = n_act; "
                                     f"unset: {TRANSITIONS_N_ACT} where transitions are read, else the preset's 0)")
    compensation: str = _help("inverse", "inverse (the denoiser models nominal actions, commands invert the estimate; "
                              "estimator only) or learned (the denoiser outputs compensated commands, the paper)")
    # 6000 at batch 64: past the learning curve's knee on the tasks measured, and the budget of every
    # published icadapt-design result (docs/results/mt10/README.md#how-success-grows-with-training-push-and-reach).
    steps: int = _help(6000, "optimizer steps (may be raised on resume; the cosine schedule follows)")
    batch_size: int = _help(64, "windows per optimizer step and process")
    lr: float = _help(3e-4, "peak learning rate (Diffusion Policy uses 1e-4 for its 3000-epoch runs)")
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
        need(self.estimator_lr_scale > 0, "estimator_lr_scale", "> 0")
        need(self.estimator in ESTIMATORS, "estimator", f"one of {ESTIMATORS}")
        need(self.n_act is None or self.n_act >= 1, "n_act", ">= 1")
        need(self.n_act_warmup is None or self.n_act_warmup >= 0, "n_act_warmup", ">= 0 (0 = n_act throughout)")
        parse_dynamics(self.train_dynamics)
        object.__setattr__(self, "model", read_fields(PolicyConfig, self.model, "TrainConfig.model", InputError,
                                                      MODEL_RESERVED))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# --- eval -----------------------------------------------------------------------------------------

# Episodes per cell: 10,000 give a Wilson interval of +-1 point; more is a typo that would run for weeks.
MAX_EPISODES = 10_000


@dataclass(frozen=True)
class EvalConfig:
    """``icadapt eval``: one policy over a grid of fixed dynamics or a list of schedules."""

    policy: str = field(metadata={"help": "'expert', a training run directory, a pretrained directory "
                                          "(icadapt export-pretrained) or a Hugging Face Hub id owner/name[@revision]"})
    task: str = field(metadata={"help": "task name, e.g. metaworld/pick-place-v3"})
    out: Path = field(metadata={"help": "output directory (resumed when it holds the same sweep)"})
    adapter: str = field(default="none", metadata={"help": "wrap the policy as a nominal one: none, oracle (inverts the "
                                                          "true dynamics) or explicit (online least-squares estimate)"})
    adapter_options: tuple[str, ...] = field(default=(), metadata={
        "help": "the adapter's options as KEY=VALUE, e.g. forgetting=0.9 (explicit: data, forgetting)"})
    adapter_data: str = field(default="", metadata={"help": "demonstrations for the explicit estimator's "
                                                            "inverse-dynamics model (default: the run's training data; "
                                                            "the same as --adapter-options data=...)"})
    n_act: int | None = field(default=None, metadata={"help": "actions executed per chunk before replanning "
                                                           "(default: as the run was trained)"})
    n_act_warmup: int | None = field(default=None, metadata={"help": "actions per chunk while the history is short "
                                                                      "(default: as the run was trained)"})
    num_inference_steps: int | None = field(default=None, metadata={
        "help": "DDIM steps per chunk (default: as the run was trained, 10); fewer sample faster"})
    command_units: str | None = field(default=None, metadata={
        "help": "what the env receives from a run trained with --action-scale s: env (its commands divided by s) or "
                "model (undivided, s x the env's units); default: as the run was trained, env"})
    estimator_memory: str | None = field(default=None, metadata={
        "help": "what a least-squares estimator fits: window (the context's K transitions, as trained) or episode "
                "(every transition since the episode began); default: as the run was trained, window"})
    forgetting: float = field(default=1.0, metadata={"help": "the explicit estimator's per-step forgetting factor in "
                                                             "(0, 1]; below 1 tracks dynamics that drift (the same as "
                                                             "--adapter-options forgetting=...)"})
    sweep: str | None = field(default=None, metadata={"help": "grid of fixed dynamics, e.g. 'additive:x:-1.0..1.0:13'"})
    schedules: tuple[str, ...] = field(default=(), metadata={"help": "dynamics specs, e.g. 'gaussian:x:0.3' 'powerlaw:x:-0.2,0.25'"})
    episodes: int = field(default=20, metadata={"help": "episodes per cell; episode k uses seed seed+k in every cell"})
    seed: int = field(default=0, metadata={"help": "base seed"})
    obs_mode: str = field(default="state", metadata={"help": "state or pixels"})
    workers: int = field(default=2, metadata={"help": "env worker processes (0 steps envs in this process)"})
    slots: int = field(default=4, metadata={"help": "envs run at once per lane; the policy's inference is batched "
                                                    "over them"})
    lanes: int = field(default=1, metadata={"help": LANES_HELP})
    executor: str = field(default="local", metadata={"help": "local or ray"})
    address: str | None = field(default=None, metadata={"help": "Ray cluster address ('auto' joins a running one)"})
    delta: float | None = field(default=None, metadata={"help": "training range half-width for RED (read from the run when omitted)"})
    traces: bool = field(default=False, metadata={"help": "record per-step commanded and executed actions"})
    videos: tuple[str, ...] = field(default=(), metadata={"help": "cells (specs or grid values) to record mp4 videos of"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})
    device: str = field(default=AUTO, metadata={"help": DEVICE_HELP + " (not part of the sweep: it resumes on "
                                                        "another device); Ray tasks load it on their CPU"})

    def __post_init__(self) -> None:
        if self.executor not in ("local", "ray"):
            raise InputError(f"--executor must be 'local' or 'ray', got {self.executor!r}")
        if self.lanes < 1:
            raise InputError(f"--lanes must be >= 1, got {self.lanes}")
        if self.lanes > 1 and self.executor == "ray":
            raise InputError("--lanes applies to the local executor; Ray spreads episodes over its own workers")
        device = resolve_device(self.device)
        if self.executor == "ray" and device.type != "cpu" and self.device != AUTO:
            raise InputError(f"--device {self.device} applies to the local executor; Ray tasks load the policy on "
                             "their CPU (pass --device cpu or auto with --executor ray)")
        if (self.sweep is None) == (not self.schedules):
            raise InputError("give exactly one of --sweep (a grid) and --schedules")


# --- probe ----------------------------------------------------------------------------------------

def probe_dim(spec: str) -> int:
    dyn = parse_dynamics(spec)
    if not isinstance(dyn, (Additive, AdditiveFixed)) or len(dyn.dims) != 1:
        raise InputError(f"the probe reads one additive dimension; got dynamics {spec!r}")
    return dyn.dims[0]


@dataclass(frozen=True)
class ProbeConfig:
    """``icadapt probe``: the self-delusion diagnostic of a trained run."""

    run: Path = field(metadata={"help": "training run directory, pretrained directory or Hugging Face Hub id",
                                "positional": True})
    task: str = field(metadata={"help": "task to roll out in, e.g. metaworld/pick-place-v3"})
    out: Path | None = field(default=None, metadata={"help": "directory for probe.json and probe.png (default RUN/probe)"})
    data: Path | None = field(default=None, metadata={"help": "demonstrations for teacher forcing (default: the run's training data)"})
    grid: str = field(default="additive:x:-0.5..0.5:5", metadata={"help": "fixed eps values for the closed-loop rollouts"})
    episodes: int = field(default=8, metadata={"help": "closed-loop episodes per eps value"})
    windows: int = field(default=64, metadata={"help": "teacher-forced windows per step"})
    steps: int = field(default=30, metadata={"help": "steps since episode start to report"})
    seed: int = field(default=0, metadata={"help": "seed of windows, eps draws and episodes"})
    device: str = field(default=AUTO, metadata={"help": DEVICE_HELP})

    def __post_init__(self) -> None:
        resolve_device(self.device)
        if not (1 <= self.episodes <= MAX_EPISODES and 2 <= self.windows <= 100_000 and 2 <= self.steps <= 10_000):
            raise InputError(f"--episodes must be in 1..{MAX_EPISODES}, --windows in 2..100000 and --steps in 2..10000, "
                             f"got {self.episodes}, {self.windows} and {self.steps}")
        probe_dim(parse_sweep(self.grid)[0].spec)


# --- report, reproduce, demo ----------------------------------------------------------------------

@dataclass(frozen=True)
class ReportConfig:
    dir: Path = field(metadata={"help": "directory whose subdirectories hold sweeps", "positional": True})
    title: str = field(default="", metadata={"help": "report title (default: the directory name)"})
    # For a report about more than its sweeps (`icadapt demo`'s budget and videos); a reproduction has its own layout.
    out: Path | None = field(default=None, metadata={"help": "report file to write, its plot beside it (default DIR/report.md)"})
    preamble: tuple[str, ...] = field(default=(), metadata={"help": "markdown blocks under the title"})
    sections: tuple[str, ...] = field(default=(), metadata={"help": "markdown sections after the tables"})


@dataclass(frozen=True)
class ReproduceConfig:
    """``icadapt reproduce``: a shipped recipe (or a TOML file) for one task at one profile."""

    recipe: str = field(metadata={"help": "shipped recipe name (fig3, fig4, fig5, fig6, mt10, timevarying) "
                                          "or a TOML file", "positional": True})
    task: str = field(metadata={"help": "task name, e.g. metaworld/pick-place-v3 or libero/libero_90/60"})
    out: Path = field(metadata={"help": "output directory; rerunning into it resumes where it stopped"})
    profile: str = field(default="cpu", metadata={"help": "budget defined in the recipe: smoke, cpu or paper"})
    workers: int = field(default=2, metadata={"help": "env worker processes per sweep and lane (0 steps envs in the "
                                                      "lane's process)"})
    lanes: int = field(default=1, metadata={"help": LANES_HELP})
    progress: bool = field(default=True, metadata={"help": "show progress bars"})
    fresh: bool = field(default=False, metadata={"help": "delete the output directory (only ever a reproduce "
                                                 "directory) and start over"})
    only: tuple[str, ...] = field(default=(), metadata={
        "help": "run only these entries' sweeps and the trainings they evaluate (default: every policy and baseline), "
                "e.g. to extend a reproduction with a baseline added to its recipe"})
    device: str = field(default=AUTO, metadata={"help": "where the sweeps' policies run: " + DEVICE_HELP.partition(": ")[2]
                                                        + " (not part of the reproduction: it resumes on another "
                                                        "device; training runs where accelerate puts it)"})

    def __post_init__(self) -> None:
        if self.workers < 0:
            raise InputError(f"--workers must be >= 0, got {self.workers}")
        if self.lanes < 1:
            raise InputError(f"--lanes must be >= 1, got {self.lanes}")
        resolve_device(self.device)

    @property
    def command(self) -> str:
        return shlex.join(["icadapt", "reproduce", self.recipe, "--task", self.task, "--profile", self.profile,
                           "--out", str(self.out)] + (["--only", *self.only] if self.only else []))


@dataclass(frozen=True)
class DemoProfile:
    episodes: int
    steps: int
    batch_size: int
    lr: float
    estimator_lr_scale: float
    grid: str
    eval_episodes: int
    video_eps: float | None
    model: dict[str, Any] = field(default_factory=dict)  # TrainConfig.model: the preset's fields changed


PROFILES = {
    # 3000 steps at batch 32 and lr 1e-3, the estimator at 10x that, sampled in 5 DDIM steps: half the time of
    # the 6000 steps at lr 3e-4 and 10 DDIM steps it had, with the same result bar (3000 steps at 3e-4 miss
    # it); the measurements that chose them are in docs/results/demo-budget/ and docs/results/self-delusion/.
    "default": DemoProfile(episodes=60, steps=3000, batch_size=32, lr=1e-3, estimator_lr_scale=10.0,
                           grid="additive:x:-1.0..1.0:9", eval_episodes=10, video_eps=0.4,
                           model={"num_inference_steps": 5}),
    # CI: the same code path on a budget of seconds, with a one-layer, width-32 model sampled in 2 DDIM steps;
    # its numbers mean nothing.
    "smoke": DemoProfile(episodes=4, steps=20, batch_size=8, lr=3e-4, estimator_lr_scale=10.0,
                         grid="additive:x:-0.5..0.5:3", eval_episodes=1, video_eps=None,
                         model={"layers": 1, "width": 32, "num_inference_steps": 2}),
}


@dataclass(frozen=True)
class DemoConfig:
    out: Path = field(default=Path("demo_output"), metadata={"help": "output directory"})
    profile: str = field(default="default", metadata={"help": f"budget, one of {sorted(PROFILES)}"})
    fresh: bool = field(default=False, metadata={"help": "start over instead of reusing finished stages"})
    progress: bool = field(default=True, metadata={"help": "show progress bars"})

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise InputError(f"--profile must be one of {sorted(PROFILES)}, got {self.profile!r}")


# 10^6 bytes, huggingface_hub's unit: a shard of small tensors stays under it, so every file is under 5 MiB
# (the repository's limit on a tracked file) with room for the safetensors header.
MAX_SHARD_SIZE = 4_000_000
WEIGHTS = ("ema", "model")


@dataclass(frozen=True)
class ExportPretrainedConfig:
    """``icadapt export-pretrained``: a training run as a Hugging Face model directory."""

    run: Path = field(metadata={"help": "training run directory (its newest checkpoint is exported)",
                                "positional": True})
    out: Path = field(metadata={"help": "directory to write (config.json, model*.safetensors, README.md)"})
    sweep: tuple[Path, ...] = field(default=(), metadata={"help": "sweep directories of this policy (icadapt eval "
                                                                   "--out) whose cells the model card lists"})
    note: tuple[str, ...] = field(default=(), metadata={"help": "paragraphs for the model card's Notes section"})
    weights: str = field(default="ema", metadata={"help": "ema (what eval uses; the raw weights where the run kept "
                                                          "no EMA) or model (the raw weights)"})
    max_shard_mb: float = field(default=MAX_SHARD_SIZE / 1e6, metadata={
        "help": "largest weight file in MB (10^6 bytes) before the weights are split into shards"})
    overwrite: bool = field(default=False, metadata={"help": "replace an existing pretrained directory at --out"})

    def __post_init__(self) -> None:
        if self.weights not in WEIGHTS:
            raise InputError(f"--weights must be one of {WEIGHTS}, got {self.weights!r}")
        if not self.max_shard_mb > 0:
            raise InputError(f"--max-shard-mb must be > 0, got {self.max_shard_mb}")
