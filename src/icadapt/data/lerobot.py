"""LeRobot datasets in and out: an episode file as a LeRobotDataset v3.0 directory, and back.

``export_lerobot(EPISODES.hdf5, DIR)`` (``icadapt export-lerobot``) writes LeRobot's v3.0 layout::

    DIR/meta/info.json        codebase_version "v3.0", fps, robot_type, features (dtype, shape, names),
                              total_episodes / total_frames / total_tasks, chunks_size, file size limits,
                              splits, data_path and video_path (null: no videos) templates
    DIR/meta/stats.json       per feature: min, max, mean, std, count, q01, q10, q50, q90, q99
    DIR/meta/tasks.parquet    task_index and task (the task is the pandas index, as LeRobot reads it)
    DIR/meta/episodes/chunk-000/file-000.parquet
                              one row per episode: episode_index, tasks, length, data/chunk_index,
                              data/file_index, dataset_from_index, dataset_to_index, stats/<feature>/<stat>,
                              meta/episodes/chunk_index, meta/episodes/file_index
    DIR/meta/icadapt.json     what LeRobot's layout has no place for (below)
    DIR/data/chunk-XXX/file-XXX.parquet
                              one row per frame, one row group per episode, episodes whole in one file

Frame columns (the default five are LeRobot's own):

    observation.state          obs ``state`` (its entries named ``proprio_<i>`` where the task's
                               ``proprio_dims`` say they are the robot's own, ``env_<i>`` elsewhere)
    observation.images.<key>   a uint8 (H, W, C) obs such as ``pixels`` or ``wrist_pixels``: dtype "image",
                               one PNG per frame in a struct<bytes, path> column (lossless, no video codec)
    observation.<key>          any other obs, e.g. ``proprio``
    action                     the executed ``actions``
    expert_action              DART's clean expert ``labels`` (only when the episodes have them); neither
                               ``observation.*`` nor ``action*``, so that a LeRobot policy neither reads it
                               as an input nor predicts it as an output
    next.reward, next.done     ``rewards``, ``dones`` (LeRobot's names)
    sim_state                  LIBERO's flattened simulator ``states`` (only when the episodes have them)
    timestamp, frame_index, episode_index, index, task_index

``meta/icadapt.json`` holds the episode file's task name, settings and attributes, each episode's
attributes, the task's ``proprio_dims``, and which column each episode array went to (with its exact
per-step shape and dtype), so that ``read_lerobot(DIR)`` returns what ``read_episodes(EPISODES.hdf5)``
did, array for array. Without it (a dataset LeRobot wrote) the columns above are read by their names and
the task is the one in ``meta/tasks.parquet``.

The export is built in a hidden directory beside DIR and renamed onto DIR once complete: a failed or
killed export never leaves a partial dataset under DIR.
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from icadapt.config import ExportConfig
from icadapt.data.episodes import Episode, EpisodeFile, EpisodeFileError, read_episodes
from icadapt.dynamics import DIM_NAMES
from icadapt.errors import InputError, MissingPackageError
from icadapt.fileio import check_directory_out, read_json, replace_directory, temporary_path

__all__ = [
    "CODEBASE_VERSION",
    "ExportConfig",
    "ExportReport",
    "export_lerobot",
    "is_lerobot_dataset",
    "read_lerobot",
]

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


# ---------------------------------------------------------------------------
# statistics (LeRobot's keys and shapes; exact, over every frame)


def _vector_stats(values: np.ndarray) -> dict[str, list]:
    """Stats of ``(N, D)`` values per entry: lists of D numbers (count: [N])."""
    x = values.astype(np.float64)
    quantiles = np.quantile(x, QUANTILES, axis=0)
    stats = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0), "std": x.std(axis=0)}
    out = {k: v.tolist() for k, v in stats.items()}
    out["count"] = [int(len(x))]
    for key, q in zip(STAT_KEYS[5:], quantiles, strict=True):
        out[key] = q.tolist()
    return out


def _histogram_quantiles(counts: np.ndarray) -> list[float]:
    """``np.quantile`` (linear) of the values 0..255 occurring ``counts`` times, without expanding them."""
    cumulative = np.cumsum(counts)
    n = int(cumulative[-1])
    out = []
    for q in QUANTILES:
        position = q * (n - 1)
        lo, hi = math.floor(position), math.ceil(position)
        v_lo, v_hi = (int(np.searchsorted(cumulative, k, side="right")) for k in (lo, hi))
        out.append(v_lo + (position - lo) * (v_hi - v_lo))
    return out


def _channel_counts(frames: np.ndarray) -> np.ndarray:
    """``(C, 256)``: how often each value occurs in each channel of uint8 ``(N, H, W, C)`` frames."""
    channels = frames.reshape(-1, frames.shape[-1])
    return np.stack([np.bincount(channels[:, c], minlength=256) for c in range(channels.shape[1])])


def _image_stats(counts: np.ndarray, frames: int) -> dict[str, list]:
    """Per-channel stats of images with value ``counts`` (`_channel_counts`), scaled to [0, 1] and shaped
    (C, 1, 1) as LeRobot's are; the histogram gives them exactly, and sums over episodes."""
    values = np.arange(256, dtype=np.float64)
    per_channel: dict[str, list] = {k: [] for k in STAT_KEYS if k != "count"}
    for channel in counts.astype(np.float64):
        n = channel.sum()
        mean = float(channel @ values / n)
        present = np.flatnonzero(channel)
        stats = {"min": float(present[0]), "max": float(present[-1]), "mean": mean,
                 "std": float(np.sqrt(channel @ (values - mean) ** 2 / n))}
        stats.update(zip(STAT_KEYS[5:], _histogram_quantiles(channel), strict=True))
        for key, value in stats.items():
            per_channel[key].append([[value / 255.0]])
    return {**{k: per_channel[k] for k in ("min", "max", "mean", "std")}, "count": [int(frames)],
            **{k: per_channel[k] for k in STAT_KEYS[5:]}}


def _stats(numbers: Mapping[str, np.ndarray], counts: Mapping[str, np.ndarray], frames: int,
           order: Sequence[str]) -> dict[str, dict[str, list]]:
    """Every feature's stats, in ``order``: numeric ones from their values, images from their counts."""
    return {name: _image_stats(counts[name], frames) if name in counts
            else _vector_stats(numbers[name].reshape(len(numbers[name]), -1)) for name in order}


# ---------------------------------------------------------------------------
# writing


@dataclass(frozen=True)
class ExportReport:
    path: Path
    source: Path
    episodes: int
    frames: int
    fps: int
    images: tuple[str, ...]
    seconds: float

    def __str__(self) -> str:
        images = f", images {', '.join(self.images)} as PNG" if self.images else ""
        return (f"exported {self.episodes} episodes, {self.frames} frames at {self.fps} fps{images}, "
                f"{self.seconds:.1f} s -> {self.path}")


def run_export(cfg: ExportConfig) -> ExportReport:
    return export_lerobot(cfg.episodes, cfg.out, fps=cfg.fps or None, overwrite=cfg.overwrite)


def _png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(frame[..., 0] if frame.ndim == 3 and frame.shape[-1] == 1 else frame).save(buffer, format="PNG")
    return buffer.getvalue()


def _arrow_column(pa: Any, values: np.ndarray, column: _Column | None, dtype: str) -> Any:
    """One episode's values of a feature as an Arrow array of LeRobot's type for it: a scalar for shape
    (1,), a fixed-size list for a vector (what ``datasets.Sequence(length=D)`` is), struct<bytes, path>
    for an image (``datasets.Image``)."""
    if column is not None and column.image:
        data = pa.array([_png(frame) for frame in values], type=pa.binary())
        return pa.StructArray.from_arrays([data, pa.nulls(len(values), pa.string())], names=["bytes", "path"])
    flat = pa.array(np.ascontiguousarray(values).reshape(-1), type=pa.from_numpy_dtype(np.dtype(dtype)))
    size = 1 if column is None else column.lerobot_shape[0]
    return flat if size == 1 else pa.FixedSizeListArray.from_arrays(flat, size)


def _arrow_type(pa: Any, column: _Column | None, dtype: str) -> Any:
    if column is not None and column.image:
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    item = pa.from_numpy_dtype(np.dtype(dtype))
    size = 1 if column is None else column.lerobot_shape[0]
    return item if size == 1 else pa.list_(item, size)


def _prepare_out(out: Path, overwrite: bool) -> None:
    check_directory_out(out, overwrite, is_lerobot_dataset, f"a LeRobot dataset (no {INFO})")
    if not os.access(out.parent, os.W_OK | os.X_OK):
        raise PermissionError(f"cannot write LeRobot dataset {out}: directory {out.parent} is not writable")


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4) + "\n", encoding="utf-8")


def export_lerobot(source: str | Path | EpisodeFile, out: str | Path, *, fps: int | None = None,
                   overwrite: bool = False, chunks_size: int = CHUNKS_SIZE,
                   data_files_size_in_mb: float = DATA_FILES_SIZE_IN_MB) -> ExportReport:
    """Write ``source`` (an episode file, or one already read) as a LeRobotDataset v3.0 at ``out``.

    ``fps`` defaults to the simulator's control rate (`SIMULATOR_FPS`); a task from elsewhere needs it.
    ``chunks_size`` and ``data_files_size_in_mb`` are LeRobot's limits on files per chunk directory and
    on a data file's (uncompressed) size; an episode is never split between files.
    """
    start = time.perf_counter()
    pa, pq = _pyarrow()
    out = Path(out)
    _prepare_out(out, overwrite)
    target = Path(os.path.abspath(out))  # messages name ``out`` as given; the renames need its real parent
    episodes = source if isinstance(source, EpisodeFile) else read_episodes(source)
    if not episodes.episodes:
        raise InputError(f"{episodes.path}: holds no episodes; there is nothing to export")
    if chunks_size < 1 or not data_files_size_in_mb > 0:
        raise InputError(f"chunks_size must be >= 1 and data_files_size_in_mb > 0, got {chunks_size}, "
                         f"{data_files_size_in_mb}")
    simulator = episodes.task.partition("/")[0]
    if fps is None:
        if simulator not in SIMULATOR_FPS:
            raise InputError(f"{episodes.path}: task {episodes.task!r} is not one whose control rate icadapt knows; "
                             "pass --fps")
        fps = SIMULATOR_FPS[simulator]
    if not (isinstance(fps, int) and fps > 0):
        raise InputError(f"--fps must be a positive integer, got {fps!r}")
    arrays, obs = _layout(episodes)
    task = _task(episodes.task)
    proprio = list(task.proprio_dims) if task is not None else None

    ordered: list[tuple[str, _Column]] = [(f"obs/{k}", c) for k, c in obs.items() if c.feature == STATE]
    ordered += [(f"obs/{k}", c) for k, c in obs.items() if c.feature != STATE and not c.image]
    ordered += [(f"obs/{k}", c) for k, c in obs.items() if c.image]
    ordered += [(name, arrays[name]) for name in ("actions", "labels", "rewards", "dones", "states") if name in arrays]
    features: dict[str, dict[str, Any]] = {}
    for _, column in ordered:
        features[column.feature] = {"dtype": column.lerobot_dtype, "shape": list(column.lerobot_shape),
                                    "names": _names(column, task, proprio)}
    for name, dtype in DEFAULT_FEATURES.items():
        features[name] = {"dtype": dtype, "shape": [1], "names": None}
    images = {c.feature for _, c in ordered if c.image}
    schema = pa.schema([(c.feature, _arrow_type(pa, c, c.dtype.name)) for _, c in ordered]
                       + [(name, _arrow_type(pa, None, dtype)) for name, dtype in DEFAULT_FEATURES.items()])

    tmp = temporary_path(target)
    try:
        tmp.mkdir()
    except OSError as exc:  # os.access cannot see every refusal (a read-only mount, /proc, ...)
        raise OSError(exc.errno, f"cannot write LeRobot dataset {out}: cannot create a directory in "
                                 f"{target.parent} ({exc.strerror})") from exc
    try:
        rows, numbers, counts = _write_frames(pa, pq, tmp, episodes, ordered, schema, fps, chunks_size,
                                              data_files_size_in_mb * 2**20)
        total = sum(len(e) for e in episodes.episodes)
        stats = _stats(numbers, {name: sum(parts) for name, parts in counts.items()}, total, schema.names)
        for e, row in enumerate(rows):
            part = {name: values[row["dataset_from_index"]:row["dataset_to_index"]] for name, values in numbers.items()}
            episode_stats = _stats(part, {name: parts[e] for name, parts in counts.items()}, row["length"],
                                   schema.names)
            row.update({f"stats/{name}/{key}": value for name, s in episode_stats.items() for key, value in s.items()})
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        episodes_path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        episodes_path.parent.mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(rows), episodes_path, compression="snappy")
        _write_tasks(pa, pq, tmp / TASKS, [episodes.task])
        _write_json(tmp / STATS, stats)
        _write_json(tmp / INFO, {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": ROBOT_TYPES.get(simulator),
            "total_episodes": len(episodes.episodes),
            "total_frames": total,
            "total_tasks": 1,
            "chunks_size": chunks_size,
            "data_files_size_in_mb": data_files_size_in_mb,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
            "fps": fps,
            "splits": {"train": f"0:{len(episodes.episodes)}"},
            "data_path": DATA_PATH,
            "video_path": None,
            "features": features,
        })
        _write_json(tmp / ICADAPT_META, {
            "format_version": ICADAPT_FORMAT_VERSION,
            "source": str(episodes.path),
            "task": episodes.task,
            "settings": episodes.settings,
            "attrs": episodes.attrs,
            "proprio_dims": proprio,
            "arrays": {name: column.describe() for name, column in arrays.items()},
            "obs": [{"key": key, **column.describe()} for key, column in obs.items()],
            "episodes": [{"attrs": episode.attrs} for episode in episodes.episodes],
        })
        replace_directory(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ExportReport(path=out, source=Path(episodes.path), episodes=len(episodes.episodes), frames=total, fps=fps,
                        images=tuple(sorted(images)), seconds=time.perf_counter() - start)


def _write_frames(pa: Any, pq: Any, root: Path, episodes: EpisodeFile, ordered: list[tuple[str, _Column]],
                  schema: Any, fps: int, chunks_size: int, file_bytes: float
                  ) -> tuple[list[dict[str, Any]], dict[str, np.ndarray], dict[str, list[np.ndarray]]]:
    """The frame tables, one row group per episode, a new file when the next episode would pass
    ``file_bytes``; returns the episode index rows so far, the values of every numeric feature over all
    frames, and each image feature's `_channel_counts` per episode."""
    rows: list[dict[str, Any]] = []
    by_feature = {column.feature: column for _, column in ordered}
    numbers: dict[str, list[np.ndarray]] = {name: [] for name in schema.names
                                            if name not in by_feature or not by_feature[name].image}
    counts: dict[str, list[np.ndarray]] = {name: [] for name in schema.names if name not in numbers}
    chunk = file = 0
    writer, written, index = None, 0.0, 0
    try:
        for e, episode in enumerate(episodes.episodes):
            n = len(episode)
            values = {}
            for name, column in ordered:
                array = episode.obs[name[4:]] if name.startswith("obs/") else getattr(episode, name)
                values[column.feature] = np.asarray(array, dtype=column.dtype)
            frame_index = np.arange(n, dtype=np.int64)
            values.update(timestamp=(frame_index / fps).astype(np.float32), frame_index=frame_index,
                          episode_index=np.full(n, e, dtype=np.int64),
                          index=np.arange(index, index + n, dtype=np.int64), task_index=np.zeros(n, dtype=np.int64))
            arrays = [_arrow_column(pa, values[name], by_feature.get(name), str(values[name].dtype))
                      for name in schema.names]
            table = pa.Table.from_arrays(arrays, schema=schema)
            if writer is not None and written + table.nbytes > file_bytes:
                writer.close()
                writer, written = None, 0.0
                file += 1
                if file == chunks_size:
                    chunk, file = chunk + 1, 0
            if writer is None:
                path = root / DATA_PATH.format(chunk_index=chunk, file_index=file)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, schema, compression="snappy")
            writer.write_table(table)
            written += table.nbytes
            rows.append({"episode_index": e, "tasks": [episodes.task], "length": n, "data/chunk_index": chunk,
                         "data/file_index": file, "dataset_from_index": index, "dataset_to_index": index + n})
            for name, parts in numbers.items():
                parts.append(values[name])
            for name, parts in counts.items():
                parts.append(_channel_counts(values[name]))
            index += n
    finally:
        if writer is not None:
            writer.close()
    return rows, {name: np.concatenate(parts) for name, parts in numbers.items()}, counts


def _write_tasks(pa: Any, pq: Any, path: Path, tasks: list[str]) -> None:
    """``tasks.parquet`` as pandas writes LeRobot's DataFrame (``task_index``, indexed by ``task``): the
    pandas metadata makes ``task`` the index again, so that LeRobot's ``tasks.iloc[i].name`` is the task."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pandas = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                     "metadata": None},
                    {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                     "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__},
    }
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas)}), path, compression="snappy")


# ---------------------------------------------------------------------------
# reading


class _Dataset:
    """A LeRobot dataset directory being read; every error names the file (and key) at fault."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.pa, self.pq = _pyarrow()

    def fail(self, rel: str | Path, problem: str) -> EpisodeFileError:
        return EpisodeFileError(f"{self.root / rel}: {problem}")

    def table(self, rel: str | Path, columns: Sequence[str] | None = None) -> Any:
        path = self.root / rel
        if not path.is_file():
            raise self.fail(rel, "is missing")
        try:
            names = self.pq.read_schema(path).names
            if columns is not None:
                missing = [c for c in columns if c not in names]
                if missing:
                    raise self.fail(rel, f"has no column {missing[0]!r} (it has {names})")
            return self.pq.read_table(path, columns=list(columns) if columns is not None else None)
        except (OSError, self.pa.ArrowException) as exc:
            raise self.fail(rel, f"cannot be read as parquet (truncated, or not a parquet file): {exc}") from None


def _int(info: Mapping[str, Any], key: str, where: str, minimum: int = 0) -> int:
    value = info.get(key)
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise EpisodeFileError(f"{where}: {key!r} must be an integer >= {minimum}, got {value!r}")
    return value


def _numbers(ds: _Dataset, rel: str | Path, table: Any, name: str, width: int | None) -> np.ndarray:
    """A numeric column as ``(rows,)`` (scalar) or ``(rows, width)`` (list) numpy values."""
    pa = ds.pa
    column = table.column(name).combine_chunks()
    if column.null_count:
        raise ds.fail(rel, f"column {name!r} has {column.null_count} null value(s)")
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) \
            or pa.types.is_large_list(column.type):
        values = column.flatten()
        if values.null_count:
            raise ds.fail(rel, f"column {name!r} has null entries")
        values = values.to_numpy(zero_copy_only=False)
        if width is None or len(values) != len(column) * width:
            raise ds.fail(rel, f"column {name!r} holds lists of {len(values) / max(len(column), 1):g} values on "
                               f"average, its feature in {INFO} says {width}")
        if not pa.types.is_fixed_size_list(column.type):
            lengths = np.diff(column.offsets.to_numpy())
            if (lengths != width).any():
                raise ds.fail(rel, f"column {name!r} has a list of {int(lengths[lengths != width][0])} values, "
                                   f"its feature in {INFO} says {width}")
        return values.reshape(len(column), width)
    if not (pa.types.is_integer(column.type) or pa.types.is_floating(column.type) or pa.types.is_boolean(column.type)):
        raise ds.fail(rel, f"column {name!r} has type {column.type}, expected numbers or lists of numbers")
    values = column.to_numpy(zero_copy_only=False)
    return values if width in (None, 1) else values.reshape(len(column), -1)


def _images(ds: _Dataset, rel: str | Path, table: Any, name: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    column = table.column(name).combine_chunks()
    if not ds.pa.types.is_struct(column.type) or column.type.get_field_index("bytes") < 0:
        raise ds.fail(rel, f"column {name!r} has type {column.type}, expected an image (struct<bytes, path>)")
    frames = []
    for i, data in enumerate(column.field("bytes").to_pylist()):
        if data is None:
            raise ds.fail(rel, f"column {name!r}, row {i}: holds no image bytes (only a path); icadapt reads "
                               "images embedded in the parquet")
        try:
            with Image.open(io.BytesIO(data)) as image:
                frames.append(np.asarray(image))
        except (UnidentifiedImageError, OSError, ValueError) as exc:
            raise ds.fail(rel, f"column {name!r}, row {i}: is not a readable image ({exc})") from None
    shapes = {f.shape for f in frames}
    if len(shapes) > 1:
        raise ds.fail(rel, f"column {name!r}: images of different shapes {sorted(shapes)}")
    return np.stack(frames) if frames else np.zeros((0,), np.uint8)


def _finite(ds: _Dataset, rel: str | Path, key: str, values: np.ndarray) -> None:
    if values.dtype.kind == "f" and not np.isfinite(values).all():
        bad = ~np.isfinite(values)
        row = int(np.argwhere(bad)[0][0])
        raise ds.fail(rel, f"column {key!r} has {int(bad.sum())} non-finite value(s), the first in row {row}")


def read_lerobot(path: str | Path, obs_keys: Sequence[str] | None = None) -> EpisodeFile:
    """Read and validate a LeRobotDataset v3.0 directory as an `EpisodeFile`.

    One that ``export_lerobot`` wrote comes back as the episode file it was exported from. One LeRobot
    wrote reads by LeRobot's column names: ``observation.state`` as obs ``state``, ``observation.images.<k>``
    (image features; videos are not decoded) as obs ``<k>``, ``observation.<k>`` as obs ``<k>``,
    ``action`` as actions, ``next.reward`` / ``next.done`` as rewards / dones (zeros / the last frame when
    absent). ``obs_keys`` restricts which observations are loaded, as in `read_episodes`.
    """
    root = Path(path)
    if isinstance(obs_keys, str):
        raise TypeError(f"obs_keys must be a sequence of keys, not the string {obs_keys!r}")
    ds = _Dataset(root)
    info = read_json(root / INFO, "a LeRobot dataset's info (codebase_version, fps, features, ...)")
    where = str(root / INFO)
    version = info.get("codebase_version")
    if not isinstance(version, str) or not version.startswith("v3."):
        raise EpisodeFileError(f"{where}: 'codebase_version' is {version!r}; icadapt reads LeRobot's v3.x layout "
                               "(convert v2.1 datasets with lerobot.scripts.convert_dataset_v21_to_v30)")
    total_episodes = _int(info, "total_episodes", where)
    total_frames = _int(info, "total_frames", where)
    features = info.get("features")
    if not isinstance(features, dict) or not all(isinstance(v, dict) for v in features.values()):
        raise EpisodeFileError(f"{where}: 'features' must be an object of feature objects")
    for name, feature in features.items():
        if not isinstance(feature.get("dtype"), str) or not isinstance(feature.get("shape"), list) \
                or not all(isinstance(s, int) for s in feature["shape"]):
            raise EpisodeFileError(f"{where}: features[{name!r}] needs a 'dtype' string and a 'shape' list of integers")
    data_path = info.get("data_path")
    if not isinstance(data_path, str):
        raise EpisodeFileError(f"{where}: 'data_path' must be a path template string, got {data_path!r}")
    ours = (root / ICADAPT_META).is_file()
    meta = read_json(root / ICADAPT_META, "icadapt's side of an exported dataset") if ours else {}
    mapping = _mapping(ds, features, meta, ours)
    arrays, obs = mapping

    for feature in arrays.values():
        if why := _unreadable(features[feature]):
            raise EpisodeFileError(f"{where}: features[{feature!r}] is {why}")
    if obs_keys is None:
        keys = [k for k, name in obs.items() if not _unreadable(features[name])]
        skipped = [f"{name} ({_unreadable(features[name])})" for name in obs.values() if _unreadable(features[name])]
        if skipped:
            warnings.warn(f"{where}: not read: {'; '.join(skipped)}", stacklevel=3)
    else:
        keys = list(obs_keys)
        for key in keys:
            if key not in obs:
                raise EpisodeFileError(f"{where}: obs/{key}: was requested but the dataset has no such observation "
                                       f"(it has {sorted(obs)})")
            if why := _unreadable(features[obs[key]]):
                raise EpisodeFileError(f"{where}: features[{obs[key]!r}] is {why}")

    rows = _episode_rows(ds, total_episodes, total_frames)
    wanted = {name: feature for name, feature in
              [*((arrays[a], features[arrays[a]]) for a in arrays), *((obs[k], features[obs[k]]) for k in keys)]}
    episodes: list[Episode] = []
    by_file: dict[tuple[int, int], list[dict[str, Any]]] = {}
    for row in rows:
        by_file.setdefault((row["data/chunk_index"], row["data/file_index"]), []).append(row)
    loaded: dict[int, Episode] = {}
    for (chunk, file), members in by_file.items():
        try:
            rel = data_path.format(chunk_index=chunk, file_index=file)
        except (KeyError, IndexError, ValueError) as exc:
            raise EpisodeFileError(f"{where}: 'data_path' {data_path!r} is not a template of chunk_index and "
                                   f"file_index ({exc})") from None
        table = ds.table(rel, [*wanted, "episode_index", "frame_index", "index"])
        columns = {}
        for name, feature in wanted.items():
            if feature["dtype"] == "image":
                columns[name] = _images(ds, rel, table, name)
            else:
                columns[name] = _numbers(ds, rel, table, name, math.prod(feature["shape"]))
                _finite(ds, rel, name, columns[name])
        episode_of = _numbers(ds, rel, table, "episode_index", 1)
        frame_of = _numbers(ds, rel, table, "frame_index", 1)
        index_of = _numbers(ds, rel, table, "index", 1)
        for row in members:
            e = row["episode_index"]
            at = np.flatnonzero(episode_of == e)
            if len(at) != row["length"]:
                raise ds.fail(rel, f"holds {len(at)} frames of episode {e}, its row in {EPISODES_DIR} says "
                                   f"length {row['length']}")
            if (frame_of[at] != np.arange(len(at))).any():
                raise ds.fail(rel, f"column 'frame_index' of episode {e} is not 0, 1, ... {len(at) - 1} in order")
            if (index_of[at] != np.arange(row["dataset_from_index"], row["dataset_to_index"])).any():
                raise ds.fail(rel, f"column 'index' of episode {e} does not run from dataset_from_index "
                                   f"{row['dataset_from_index']} to dataset_to_index {row['dataset_to_index']}")
            loaded[e] = _episode(ds, rel, e, at, columns, arrays, obs, keys, meta, features)
    episodes = [loaded[row["episode_index"]] for row in rows]
    task, settings, attrs = _header(ds, meta, ours)
    return EpisodeFile(path=root, task=task, settings=settings, attrs=attrs, episodes=episodes)


def _unreadable(feature: Mapping[str, Any]) -> str | None:
    """Why icadapt cannot read a feature's column, or None when it can (an image, a vector, a number)."""
    dtype = feature["dtype"]
    if dtype == "video":
        return "a video: icadapt reads image features (PNG in the parquet), it has no video decoder"
    if dtype == "image":
        return None
    try:
        kind = np.dtype(dtype).kind
    except TypeError:
        kind = ""
    if kind not in ("b", "i", "u", "f"):
        return f"of dtype {dtype!r}, not numbers"
    if len(feature["shape"]) != 1:
        return f"of shape {feature['shape']}: icadapt reads vectors and numbers"
    return None


def _mapping(ds: _Dataset, features: Mapping[str, dict], meta: Mapping[str, Any], ours: bool
             ) -> tuple[dict[str, str], dict[str, str]]:
    """Which feature holds each episode array (actions, labels, rewards, dones, states) and each obs key."""
    if not ours:
        arrays = {name: feature for name, feature in
                  (("actions", ACTION), ("labels", LABEL), ("rewards", REWARD), ("dones", DONE), ("states", SIM_STATE))
                  if feature in features}
        obs = {}
        for name, feature in features.items():
            if name == STATE:
                obs["state"] = name
            elif name.startswith(IMAGES_PREFIX):
                obs[name.removeprefix(IMAGES_PREFIX)] = name
            elif name.startswith(OBS_PREFIX):
                obs.setdefault(name.removeprefix(OBS_PREFIX), name)
        if "actions" not in arrays:
            raise ds.fail(INFO, f"features has no {ACTION!r}; icadapt trains on a dataset's actions")
        if not obs:
            raise ds.fail(INFO, "features has no observation.* feature")
        return arrays, obs
    where = ds.root / ICADAPT_META
    version = meta.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise EpisodeFileError(f"{where}: 'format_version' must be a positive integer, got {version!r}")
    if version > ICADAPT_FORMAT_VERSION:
        raise EpisodeFileError(f"{where}: 'format_version' is {version}, newer than this icadapt reads "
                               f"({ICADAPT_FORMAT_VERSION}); upgrade icadapt")
    entries = meta.get("arrays")
    obs_entries = meta.get("obs")
    if not isinstance(entries, dict) or not isinstance(obs_entries, list) \
            or not all(isinstance(e, dict) and isinstance(e.get("feature"), str) for e in entries.values()) \
            or not all(isinstance(e, dict) and isinstance(e.get("key"), str) and isinstance(e.get("feature"), str)
                       for e in obs_entries):
        raise EpisodeFileError(f"{where}: 'arrays' must map names to {{feature, shape, dtype}} and 'obs' list "
                               "{key, feature, shape, dtype}")
    if "actions" not in entries:
        raise EpisodeFileError(f"{where}: 'arrays' has no 'actions'")
    arrays = {name: entry["feature"] for name, entry in entries.items()
              if name in ("actions", "labels", "rewards", "dones", "states")}
    obs = {entry["key"]: entry["feature"] for entry in obs_entries}
    for feature in [*arrays.values(), *obs.values()]:
        if feature not in features:
            raise EpisodeFileError(f"{where}: names feature {feature!r}, which {ds.root / INFO} does not have")
    return arrays, obs


def _episode_rows(ds: _Dataset, total_episodes: int, total_frames: int) -> list[dict[str, Any]]:
    """The episode index (meta/episodes/*/*.parquet), checked against itself and info.json's totals."""
    files = sorted((ds.root / EPISODES_DIR).glob("*/*.parquet"))
    if not files:
        raise ds.fail(EPISODES_DIR, "holds no chunk-XXX/file-XXX.parquet (the episode index)")
    needed = ["episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index", "data/file_index"]
    rows: list[dict[str, Any]] = []
    for path in files:
        rel = path.relative_to(ds.root)
        table = ds.table(rel, needed)
        values = {name: _numbers(ds, rel, table, name, 1) for name in needed}
        for name, column in values.items():
            if column.dtype.kind not in "iu":
                raise ds.fail(rel, f"column {name!r} has dtype {column.dtype}, expected integers")
        rows += [{name: int(values[name][i]) for name in needed} for i in range(table.num_rows)]
    rows.sort(key=lambda r: r["episode_index"])
    where = ds.root / EPISODES_DIR
    if [r["episode_index"] for r in rows] != list(range(len(rows))):
        raise EpisodeFileError(f"{where}: episode_index values are not 0, 1, ... {len(rows) - 1}")
    if len(rows) != total_episodes:
        raise EpisodeFileError(f"{where}: holds {len(rows)} episodes, {ds.root / INFO} says total_episodes "
                               f"{total_episodes}")
    at = 0
    for row in rows:
        if row["length"] < 1 or row["dataset_from_index"] != at or row["dataset_to_index"] != at + row["length"]:
            raise EpisodeFileError(f"{where}: episode {row['episode_index']}: dataset_from_index "
                                   f"{row['dataset_from_index']}, dataset_to_index {row['dataset_to_index']} and "
                                   f"length {row['length']} do not continue from the episode before (at {at})")
        at += row["length"]
    if at != total_frames:
        raise EpisodeFileError(f"{where}: episodes hold {at} frames, {ds.root / INFO} says total_frames {total_frames}")
    return rows


def _episode(ds: _Dataset, rel: str, e: int, at: np.ndarray, columns: Mapping[str, np.ndarray],
             arrays: Mapping[str, str], obs: Mapping[str, str], keys: Sequence[str], meta: Mapping[str, Any],
             features: Mapping[str, dict]) -> Episode:
    # What the episode file held, by feature (icadapt's export): the exact per-step shape and dtype.
    described = {entry["feature"]: entry for entry in [*(meta.get("arrays") or {}).values(), *(meta.get("obs") or ())]}

    def take(feature: str) -> np.ndarray:
        values = columns[feature][at]
        entry = described.get(feature)
        if entry is not None:
            shape, dtype = entry.get("shape"), entry.get("dtype")
            try:
                values = values.reshape(len(at), *shape).astype(np.dtype(dtype), copy=False)
            except (TypeError, ValueError) as exc:
                raise ds.fail(rel, f"column {feature!r} does not fit {ICADAPT_META}'s shape {shape} "
                                   f"{dtype} ({exc})") from None
        elif features[feature]["dtype"] == "image" and values.ndim == 3:
            values = values[..., None]
        return values

    n = len(at)
    actions = take(arrays["actions"]).astype(np.float32, copy=False)
    if actions.ndim == 1:
        actions = actions[:, None]
    rewards = take(arrays["rewards"]).astype(np.float32) if "rewards" in arrays else np.zeros(n, np.float32)
    if "dones" in arrays:
        dones = take(arrays["dones"])
        if dones.dtype.kind != "b" and ((dones != 0) & (dones != 1)).any():
            raise ds.fail(rel, f"column {arrays['dones']!r} of episode {e} must hold only 0/1")
        dones = dones.astype(bool)
    else:
        dones = np.arange(n) == n - 1
    labels = take(arrays["labels"]).astype(np.float32, copy=False) if "labels" in arrays else None
    states = take(arrays["states"]).astype(np.float64, copy=False) if "states" in arrays else None
    attrs: dict[str, Any] = {}
    records = meta.get("episodes")
    if records is not None:
        if not isinstance(records, list) or e >= len(records) or not isinstance(records[e], dict) \
                or not isinstance(records[e].get("attrs", {}), dict):
            raise ds.fail(ICADAPT_META, f"'episodes' must list one {{attrs}} object per episode; episode {e} has none")
        attrs = dict(records[e].get("attrs", {}))
    return Episode(actions=actions, obs={key: take(obs[key]) for key in keys}, rewards=rewards, dones=dones,
                   labels=labels, attrs=attrs, states=states)


def _header(ds: _Dataset, meta: Mapping[str, Any], ours: bool) -> tuple[str, dict[str, Any], dict[str, Any]]:
    if ours:
        task, settings, attrs = meta.get("task"), meta.get("settings", {}), meta.get("attrs", {})
        if not isinstance(task, str) or not isinstance(settings, dict) or not isinstance(attrs, dict):
            raise ds.fail(ICADAPT_META, "needs 'task' (a string), 'settings' and 'attrs' (objects)")
        return task, dict(settings), dict(attrs)
    table = ds.table(TASKS)
    names = [n for n in table.column_names if n != "task_index"]
    tasks = [t for t in table.column(names[0]).to_pylist()] if names else []
    if len(tasks) != 1 or not isinstance(tasks[0], str):
        raise ds.fail(TASKS, f"holds {len(tasks)} tasks; icadapt trains on one task's demonstrations")
    return tasks[0], {}, {}
