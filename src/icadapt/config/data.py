"""The configs of what moves demonstrations and policies in and out: ``icadapt collect``, ``import-libero``,
``export-lerobot`` and ``export-pretrained``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from icadapt.dynamics import parse_dynamics
from icadapt.errors import InputError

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
    task_options: tuple[str, ...] = field(default=(), metadata={
        "help": "the task's settings as KEY=VALUE, e.g. camera=workspace image_size=96 (Meta-World pixels)"})
    noise: float = field(default=0.0, metadata={"help": "std of Gaussian noise on executed expert actions (DART); labels stay clean"})
    policy: str = field(default="expert", metadata={
        "help": "who acts: 'expert' (the task's scripted expert), or a training run or pretrained directory, which "
                "then acts while the scripted expert labels every state it visits (DAgger); its failed episodes "
                "are kept too unless --no-keep-failed"})
    dynamics: str = field(default="none", metadata={
        "help": "the action dynamics the episodes run under, theta drawn from each episode's seed, e.g. "
                "'affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)'; the executed actions are stored"})
    include: Path | None = field(default=None, metadata={
        "help": "an episode file of the same task whose episodes are written first (DAgger's aggregate: "
                "the demonstrations, then the new rollouts)"})
    keep_failed: bool = field(default=True, metadata={
        "help": "with --policy a run, keep its failed episodes too (they hold the states the demonstrations never "
                "show); --no-keep-failed keeps only its successful ones. The expert's failed episodes are always "
                "dropped"})
    drop_noops: bool = field(default=True, metadata={"help": "remove no-op steps (OpenVLA's rule)"})
    overwrite: bool = field(default=False, metadata={"help": "replace an existing output file"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})

    def __post_init__(self) -> None:
        if not 0 < self.episodes <= MAX_COLLECT_EPISODES:
            raise InputError(f"--episodes must be in 1..{MAX_COLLECT_EPISODES}, got {self.episodes}")
        if self.noise < 0:
            raise InputError(f"--noise must be >= 0, got {self.noise}")
        if not isinstance(self.policy, str) or not self.policy:
            raise InputError(f"--policy must be 'expert' or a run directory, got {self.policy!r}")
        if self.noise and self.policy != "expert":
            raise InputError(f"--noise applies to the scripted expert, not to --policy {self.policy!r} (a run "
                             "acting is already off the expert's distribution)")
        parse_dynamics(self.dynamics)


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



# --- export-pretrained ------------------------------------------------------------------------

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
