"""The configs of evaluating a trained policy: ``icadapt eval`` (a sweep) and ``icadapt probe``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from icadapt.device import AUTO, DEVICE_HELP, resolve_device
from icadapt.dynamics import Additive, AdditiveFixed, parse_dynamics, parse_sweep
from icadapt.errors import InputError

LANES_HELP = ("processes that each run their own copy of the policy over their share of the episodes (on a CPU, "
              "inference is most of a learned policy's time: 2 lanes with --workers 0 use 2 cores, up to 1.8x "
              "the episodes/min of one lane on a 2-core machine)")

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
    estimator_fit: str | None = field(default=None, metadata={
        "help": "how a least-squares estimator's fit becomes the estimate it inverts: learned (its learned map and "
                "calibration, as trained) or direct (online least squares on its read-out, as the explicit adapter "
                "fits; with --estimator-memory episode, over the whole episode); default: as trained, learned"})
    forgetting: float = field(default=1.0, metadata={"help": "the explicit estimator's per-step forgetting factor in "
                                                             "(0, 1]; below 1 tracks dynamics that drift (the same as "
                                                             "--adapter-options forgetting=...)"})
    sweep: str | None = field(default=None, metadata={"help": "grid of fixed dynamics, e.g. 'additive:x:-1.0..1.0:13'"})
    schedules: tuple[str, ...] = field(default=(), metadata={"help": "dynamics specs, e.g. 'gaussian:x:0.3' 'powerlaw:x:-0.2,0.25'"})
    episodes: int = field(default=20, metadata={"help": "episodes per cell; episode k uses seed seed+k in every cell"})
    seed: int = field(default=0, metadata={"help": "base seed"})
    obs_mode: str = field(default="state", metadata={"help": "state or pixels"})
    task_options: tuple[str, ...] = field(default=(), metadata={
        "help": "the task's settings as KEY=VALUE, e.g. camera=workspace image_size=96 (Meta-World pixels)"})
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
    obs_mode: str = field(default="state", metadata={"help": "state or pixels, as for icadapt eval"})
    task_options: tuple[str, ...] = field(default=(), metadata={
        "help": "the task's settings as KEY=VALUE (default: those the run's data was recorded with)"})
    device: str = field(default=AUTO, metadata={"help": DEVICE_HELP})

    def __post_init__(self) -> None:
        resolve_device(self.device)
        if not (1 <= self.episodes <= MAX_EPISODES and 2 <= self.windows <= 100_000 and 2 <= self.steps <= 10_000):
            raise InputError(f"--episodes must be in 1..{MAX_EPISODES}, --windows in 2..100000 and --steps in 2..10000, "
                             f"got {self.episodes}, {self.windows} and {self.steps}")
        probe_dim(parse_sweep(self.grid)[0].spec)
