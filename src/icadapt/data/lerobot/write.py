"""Writing: an episode file as a LeRobotDataset v3.0 directory (``export_lerobot``)."""

from __future__ import annotations

import io
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from icadapt.config import ExportConfig
from icadapt.data.episodes import EpisodeFile, read_episodes
from icadapt.data.lerobot.layout import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILES_SIZE_IN_MB,
    DATA_PATH,
    DEFAULT_FEATURES,
    EPISODES_PATH,
    ICADAPT_FORMAT_VERSION,
    ICADAPT_META,
    INFO,
    ROBOT_TYPES,
    SIMULATOR_FPS,
    STATE,
    STATS,
    TASKS,
    VIDEO_FILES_SIZE_IN_MB,
    _Column,
    _layout,
    _names,
    _pyarrow,
    _task,
    is_lerobot_dataset,
)
from icadapt.data.lerobot.stats import _channel_counts, _stats
from icadapt.errors import InputError
from icadapt.fileio import check_directory_out, replace_directory, temporary_path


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
