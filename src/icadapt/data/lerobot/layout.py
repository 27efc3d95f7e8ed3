"""LeRobot's v3.0 layout: its paths and feature names, and which frame column each episode array goes to."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from icadapt.data.episodes import EpisodeFile
from icadapt.dynamics import DIM_NAMES
from icadapt.errors import InputError, MissingPackageError

CODEBASE_VERSION = "v3.0"
ICADAPT_FORMAT_VERSION = 1
INFO = "meta/info.json"
STATS = "meta/stats.json"
TASKS = "meta/tasks.parquet"
ICADAPT_META = "meta/icadapt.json"
EPISODES_DIR = "meta/episodes"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"  # the template LeRobot names; icadapt writes no video
CHUNKS_SIZE = 1000  # LeRobot's defaults: files per chunk directory, and MB per data / video file
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200

ACTION = "action"
LABEL = "expert_action"
REWARD = "next.reward"
DONE = "next.done"
SIM_STATE = "sim_state"
STATE = "observation.state"
OBS_PREFIX = "observation."
IMAGES_PREFIX = "observation.images."
DEFAULT_FEATURES = {  # LeRobot's five, in its order, after every other feature
    "timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64", "task_index": "int64",
}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
STAT_KEYS = ("min", "max", "mean", "std", "count", *(f"q{round(q * 100):02d}" for q in QUANTILES))
IMAGE_NAMES = ["height", "width", "channels"]

# Frames per second of a simulator's control step, for ``timestamp`` and info.json's ``fps``: Meta-World
# steps MuJoCo 5 x 2.5 ms (80 Hz, its render_fps), LIBERO's robosuite controller runs at 20 Hz.
SIMULATOR_FPS = {"metaworld": 80, "libero": 20}
ROBOT_TYPES = {"metaworld": "sawyer", "libero": "panda"}


def _pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise MissingPackageError("LeRobot datasets are read and written with pyarrow, which is not installed: "
                                  "pip install 'icadapt[lerobot]'") from None
    return pa, pq


def is_lerobot_dataset(path: str | Path) -> bool:
    """Whether ``path`` is a directory with a ``meta/info.json``, as every LeRobot dataset has."""
    return (Path(path) / INFO).is_file()


# ---------------------------------------------------------------------------
# what goes where


@dataclass(frozen=True)
class _Column:
    """One episode array as a frame column: its feature name, per-step shape and dtype in the episode,
    and the LeRobot feature (dtype name, shape) it is stored as."""

    feature: str
    step_shape: tuple[int, ...]
    dtype: np.dtype
    image: bool = False

    @property
    def lerobot_shape(self) -> tuple[int, ...]:
        if self.image:
            return (*self.step_shape[:2], self.step_shape[2] if len(self.step_shape) == 3 else 1)
        return (int(np.prod(self.step_shape, dtype=np.int64)),)

    @property
    def lerobot_dtype(self) -> str:
        return "image" if self.image else self.dtype.name

    def describe(self) -> dict[str, Any]:
        return {"feature": self.feature, "shape": list(self.step_shape), "dtype": self.dtype.name}


def obs_feature(key: str, image: bool) -> str:
    """The LeRobot feature an observation is stored as: ``state`` is ``observation.state``, an image
    ``observation.images.<key>``, anything else ``observation.<key>``."""
    if key == "state":
        return STATE
    return (IMAGES_PREFIX if image else OBS_PREFIX) + key


def _is_image(array: np.ndarray) -> bool:
    return array.dtype == np.uint8 and array.ndim == 4 and array.shape[-1] in (1, 3, 4)


def _layout(source: EpisodeFile) -> tuple[dict[str, _Column], dict[str, _Column]]:
    """The columns of the episode arrays (actions, labels, rewards, dones, states) and of the observations,
    checked to be the same in every episode (one frame table holds them all)."""
    first = source.episodes[0]
    obs: dict[str, _Column] = {}
    for key, array in first.obs.items():
        image = _is_image(array)
        if array.ndim > 2 and not image:
            raise InputError(f"{source.path}: demo 0: obs/{key} has per-step shape {array.shape[1:]} {array.dtype}; "
                             "a LeRobot frame column holds a vector, a number or a uint8 (H, W, 1|3|4) image")
        obs[key] = _Column(obs_feature(key, image), tuple(array.shape[1:]), array.dtype, image)
    arrays = {"actions": _Column(ACTION, first.actions.shape[1:], first.actions.dtype),
              "rewards": _Column(REWARD, (), first.rewards.dtype),
              "dones": _Column(DONE, (), np.dtype(bool))}
    if first.labels is not None:
        arrays["labels"] = _Column(LABEL, first.labels.shape[1:], first.labels.dtype)
    if first.states is not None:
        arrays["states"] = _Column(SIM_STATE, first.states.shape[1:], first.states.dtype)
    features = [c.feature for c in [*obs.values(), *arrays.values()]]
    if len(set(features)) != len(features):
        raise InputError(f"{source.path}: obs keys {list(first.obs)} map to the same LeRobot feature twice ({features})")
    for i, episode in enumerate(source.episodes):
        for name in ("labels", "states"):
            if (getattr(episode, name) is None) == (name in arrays):
                has, lacks = ("demo 0", f"demo {i}") if name in arrays else (f"demo {i}", "demo 0")
                raise InputError(f"{source.path}: {name}: {has} has them and {lacks} has none; a LeRobot frame "
                                 "table has one set of columns for every episode")
        for name, column in arrays.items():
            array = getattr(episode, name)
            if array.shape[1:] != column.step_shape or (name != "dones" and array.dtype != column.dtype):
                raise InputError(f"{source.path}: demo {i}: {name} is {array.shape[1:]} {array.dtype} per step, "
                                 f"demo 0's {column.step_shape} {column.dtype}")
        layout = {k: (v.shape[1:], v.dtype) for k, v in episode.obs.items()}
        want = {k: (c.step_shape, c.dtype) for k, c in obs.items()}
        if layout != want:
            raise InputError(f"{source.path}: demo {i}: obs {layout} differ from demo 0's {want}")
    return arrays, obs


def _action_names(task: Any, dims: int) -> list[str]:
    gripper = tuple(getattr(task, "gripper_dims", ()))
    names = []
    for d in range(dims):
        if d in gripper:
            names.append("gripper" if len(gripper) == 1 else f"gripper_{gripper.index(d)}")
        else:
            names.append(DIM_NAMES[d] if d < len(DIM_NAMES) else f"a{d}")
    return names


def _names(column: _Column, task: Any, proprio: Sequence[int] | None) -> list[str] | None:
    if column.image:
        return list(IMAGE_NAMES)
    size = column.lerobot_shape[0]
    if column.feature in (ACTION, LABEL):
        return _action_names(task, size)
    if column.feature == STATE:
        if proprio is None:
            return [f"state_{i}" for i in range(size)]
        return [f"proprio_{i}" if i in set(proprio) else f"env_{i}" for i in range(size)]
    if column.feature in (REWARD, DONE, SIM_STATE) or column.lerobot_shape == (1,):
        return None
    return [f"{column.feature.removeprefix(OBS_PREFIX)}_{i}" for i in range(size)]


def _task(name: str) -> Any:
    """The icadapt task the episode file names, or None if icadapt cannot build it."""
    from icadapt.envs import make_task, task_families

    if name.partition("/")[0] not in task_families():
        return None
    try:
        return make_task(name)
    except InputError:
        return None
