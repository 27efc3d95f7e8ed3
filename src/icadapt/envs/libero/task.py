"""`LiberoTask`: the picklable ``libero/<suite>/<index>`` task that builds envs and experts."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from icadapt.envs.base import Task
from icadapt.envs.libero.env import PROPRIO_DIM, LiberoEnv
from icadapt.envs.libero.expert import EXPERT_RECIPES, LiberoExpert
from icadapt.errors import InputError


@dataclass(frozen=True)
class LiberoTask(Task):
    """``libero/<suite>/<index>``, e.g. ``libero/libero_90/60``.

    The default step limit, 300, is about three times the scripted expert's
    90–100 steps on libero_90 #60: room for a policy that adapts late, while a
    failed episode costs 3/4 of the 400 that OpenVLA and lerobot allow (their
    limit fits the longest human libero_90 demo; pass 400 to reproduce
    their protocol).
    """

    max_episode_steps: int = 300
    image_size: int = 128
    wrist_camera: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        parts = self.name.split("/")
        if len(parts) != 3 or parts[0] != "libero" or not parts[1] or not parts[2].isdigit():
            raise InputError(
                f"LIBERO task names look like 'libero/<suite>/<index>', e.g. 'libero/libero_90/60'; got {self.name!r}"
            )
        if self.image_size < 8:
            raise InputError(f"task {self.name!r}: image_size must be >= 8, got {self.image_size}")

    @property
    def suite(self) -> str:
        return self.name.split("/")[1]

    @property
    def index(self) -> int:
        return int(self.name.split("/")[2])

    @property
    def action_dim(self) -> int:
        return 7

    @property
    def motion_dims(self) -> tuple[int, ...]:
        return (0, 1, 2, 3, 4, 5)

    @property
    def proprio_dims(self) -> tuple[int, ...]:
        return tuple(range(PROPRIO_DIM))

    @property
    def gripper_dims(self) -> tuple[int, ...]:
        return (6,)

    def make_env(self) -> LiberoEnv:
        return LiberoEnv(self)

    def make_expert(self, noise: float = 0.0, seed: int = 0) -> LiberoExpert:
        recipe = EXPERT_RECIPES.get((self.suite, self.index))
        if recipe is None:
            known = ", ".join(f"libero/{s}/{i}" for s, i in sorted(EXPERT_RECIPES))
            raise InputError(f"no scripted expert for task {self.name!r}; experts exist for: {known}")
        return LiberoExpert(recipe, noise, seed)

    def settings(self) -> dict[str, Any]:
        return {**super().settings(), "image_size": self.image_size, "wrist_camera": self.wrist_camera}
