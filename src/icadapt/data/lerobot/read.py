"""Reading: a LeRobotDataset v3.0 directory as an `EpisodeFile` (``read_lerobot``)."""

from __future__ import annotations

import io
import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from icadapt.data.episodes import Episode, EpisodeFile, EpisodeFileError
from icadapt.data.lerobot.layout import (
    ACTION,
    DONE,
    EPISODES_DIR,
    ICADAPT_FORMAT_VERSION,
    ICADAPT_META,
    IMAGES_PREFIX,
    INFO,
    LABEL,
    OBS_PREFIX,
    REWARD,
    SIM_STATE,
    STATE,
    TASKS,
    _pyarrow,
)
from icadapt.fileio import read_json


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
