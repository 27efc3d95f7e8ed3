"""The configs of the commands that run a whole experiment: ``icadapt report``, ``reproduce`` and ``demo``."""

from __future__ import annotations

import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from icadapt.config.evaluate import LANES_HELP
from icadapt.device import AUTO, DEVICE_HELP, resolve_device
from icadapt.errors import InputError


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
