"""HDF5 episode store in the robomimic / LIBERO layout.

One file holds one task's demonstrations::

    data                 attrs: task, settings (JSON), format_version, num_demos, total,
                                env_args (JSON, robomimic-style), plus the file's own attrs
    data/demo_<i>        attrs: num_samples, plus the episode's attrs
        actions          (T, A) float32   executed action
        obs/<key>        (T, ...)         observation before each action
        rewards          (T,)   float32
        dones            (T,)   uint8
        labels           (T, A) float32   clean expert action (optional)
        states           (T, S) float64   flattened simulator states, LIBERO's (optional)

Attribute values that are not bool / int / float / str are stored as JSON
strings, and their names are listed in the JSON attr ``_json_attrs`` so that a
plain string such as ``"123"`` reads back as a string.

The writer builds the file under a temporary name beside the target and
renames it only once it is complete, so a collection that dies part-way never
leaves a file under the final name. The reader validates everything it returns
and reports each problem as an ``EpisodeFileError`` naming file, demo and key.
Files written by LIBERO's own scripts (no ``format_version``) read too, and so
does a LeRobotDataset v3.0 directory (`icadapt.data.lerobot`).
"""

from __future__ import annotations

import json
import os
import re
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import h5py
import numpy as np

from icadapt.errors import ExistsError, InputError, MissingError, StateError
from icadapt.fileio import fsync_path

__all__ = [
    "FORMAT_VERSION",
    "Episode",
    "EpisodeFile",
    "EpisodeFileError",
    "EpisodeWriter",
    "read_episodes",
]

FORMAT_VERSION: int = 1

_JSON_ATTRS = "_json_attrs"
_FILE_RESERVED = frozenset(
    {"task", "settings", "format_version", "num_demos", "total", "env_args", _JSON_ATTRS}
)
_DEMO_RESERVED = frozenset({"num_samples", _JSON_ATTRS})
_DEMO_NAME = re.compile(r"demo_(\d+)")
# Kinds (numpy dtype.kind) each dataset may have, with the words used in errors.
_FLOAT = ("f", "floating point")
_NUMERIC = ("biuf", "numeric (bool, integer or float)")
_FLAG = ("biu", "bool or integer 0/1")
_GZIP_LEVEL = 4


class EpisodeFileError(InputError):
    """A problem found in an episode file; the message names the file, the demo and the key."""


@dataclass
class Episode:
    """One demonstration: T steps of observation, executed action, reward and done flag."""

    actions: np.ndarray
    obs: dict[str, np.ndarray]
    rewards: np.ndarray
    dones: np.ndarray
    labels: np.ndarray | None = None
    attrs: dict[str, Any] = field(default_factory=dict)
    states: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.actions.shape[0])


def episode_from_steps(actions: Sequence[np.ndarray], frames: Mapping[str, Sequence[np.ndarray]],
                       rewards: Sequence[float], *, labels: Sequence[np.ndarray] | None = None,
                       states: Sequence[np.ndarray] | None = None, attrs: dict[str, Any] | None = None) -> Episode:
    """An `Episode` from per-step lists as a rollout collects them; the last step is the only done one."""
    dones = np.zeros(len(actions), dtype=bool)
    dones[-1] = True
    return Episode(
        actions=np.asarray(actions, dtype=np.float32),
        obs={k: np.stack(v) for k, v in frames.items()},
        rewards=np.asarray(rewards, dtype=np.float32),
        dones=dones,
        labels=None if labels is None else np.asarray(labels, dtype=np.float32),
        attrs=dict(attrs or {}),
        states=None if states is None else np.asarray(states, dtype=np.float64),
    )


@dataclass
class EpisodeFile:
    """The contents of one episode file."""

    path: Path
    task: str
    settings: dict[str, Any]
    attrs: dict[str, Any]
    episodes: list[Episode]


class _Invalid(Exception):
    """A problem with one key; the caller adds the file and demo to the message."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(f"{key}: {problem}")
        self.key = key
        self.problem = problem


# ---------------------------------------------------------------------------
# array checks shared by writer and reader


def _check_layout(
    key: str,
    dtype: np.dtype,
    shape: tuple[int, ...],
    kinds: tuple[str, str],
    ndim: int | None,
    steps: int | None,
) -> None:
    """Check dtype kind and shape from metadata alone, so the reader can refuse before loading."""
    if dtype.kind not in kinds[0]:
        raise _Invalid(key, f"has dtype {dtype}, expected {kinds[1]}")
    if len(shape) == 0:
        raise _Invalid(key, "is a scalar, expected an array with one row per step")
    if ndim is not None and len(shape) != ndim:
        raise _Invalid(key, f"has shape {shape} ({len(shape)}-d), expected {ndim}-d")
    if steps is not None and shape[0] != steps:
        raise _Invalid(key, f"has {shape[0]} steps but actions has {steps}")


def _check_finite(key: str, array: np.ndarray) -> None:
    if array.dtype.kind != "f":
        return
    bad = ~np.isfinite(array)
    if bad.any():
        step = int(np.argwhere(bad)[0][0])
        raise _Invalid(key, f"has {int(bad.sum())} non-finite value(s), the first at step {step}")


def _check_flags(key: str, array: np.ndarray) -> None:
    if array.dtype.kind != "b" and ((array != 0) & (array != 1)).any():
        raise _Invalid(key, f"must hold only 0/1, found {sorted(set(np.unique(array).tolist()))}")


def _check_actions(key: str, dtype: np.dtype, shape: tuple[int, ...]) -> int:
    _check_layout(key, dtype, shape, _FLOAT, 2, None)
    if shape[0] == 0:
        raise _Invalid(key, "has 0 steps; an episode needs at least one")
    return int(shape[0])


# ---------------------------------------------------------------------------
# attributes


def _plain(value: Any) -> Any:
    """An h5py attribute value as plain Python (numpy scalars, arrays and bytes converted)."""
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.tolist()]
    if isinstance(value, list):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    return value


def _encode_attrs(attrs: Mapping[str, Any], reserved: frozenset[str]) -> dict[str, Any]:
    if not isinstance(attrs, Mapping):
        raise _Invalid("attrs", f"must be a dict, got {type(attrs).__name__}")
    out: dict[str, Any] = {}
    json_keys = []
    for key, value in attrs.items():
        if not isinstance(key, str) or not key:
            raise _Invalid("attrs", f"names must be non-empty strings, got {key!r}")
        if key in reserved:
            raise _Invalid(
                f"attrs[{key!r}]", f"is reserved by the file format ({sorted(reserved)})"
            )
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, (bool, int, float, str)):
            out[key] = value
            continue
        try:
            out[key] = json.dumps(value)
        except (TypeError, ValueError) as exc:
            raise _Invalid(f"attrs[{key!r}]", f"is not JSON-serialisable ({exc})") from None
        json_keys.append(key)
    if json_keys:
        out[_JSON_ATTRS] = json.dumps(sorted(json_keys))
    return out


def _load_json(key: str, text: Any) -> Any:
    if not isinstance(text, str):
        raise _Invalid(key, f"must be a JSON string, got {type(text).__name__}")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise _Invalid(key, f"is not valid JSON ({exc})") from None


def _decode_attrs(attrs: h5py.AttributeManager, skip: frozenset[str]) -> dict[str, Any]:
    json_keys: set[str] = set()
    if _JSON_ATTRS in attrs:
        names = _load_json(f"attrs[{_JSON_ATTRS!r}]", _plain(attrs[_JSON_ATTRS]))
        if not isinstance(names, list):
            raise _Invalid(f"attrs[{_JSON_ATTRS!r}]", f"must be a JSON list, got {names!r}")
        json_keys = set(names)
    out: dict[str, Any] = {}
    for key in attrs:
        if key in skip or key == _JSON_ATTRS:
            continue
        try:
            value = _plain(attrs[key])
        except (OSError, TypeError) as exc:
            raise _Invalid(f"attrs[{key!r}]", f"cannot be read ({exc})") from None
        out[key] = _load_json(f"attrs[{key!r}]", value) if key in json_keys else value
    return out


# ---------------------------------------------------------------------------
# writing


class EpisodeWriter:
    """Writes episodes to ``path`` atomically; use as a context manager.

    Episodes are streamed into a temporary file beside ``path`` as they are
    added; ``close()`` renames it onto ``path``. Leaving the ``with`` block by
    an exception deletes the temporary file instead.
    """

    def __init__(
        self,
        path: str | Path,
        task: str,
        settings: dict[str, Any],
        attrs: dict[str, Any] | None = None,
        overwrite: bool = False,
    ) -> None:
        self.path = Path(path)
        if not isinstance(task, str) or not task:
            raise InputError(f"{self.path}: task must be a non-empty string, got {task!r}")
        if not isinstance(settings, Mapping):
            raise InputError(f"{self.path}: settings must be a dict, got {type(settings).__name__}")
        try:
            settings_json = json.dumps(dict(settings))
        except (TypeError, ValueError) as exc:
            raise InputError(f"{self.path}: settings are not JSON-serialisable ({exc})") from None
        try:
            file_attrs = _encode_attrs(attrs or {}, _FILE_RESERVED)
        except _Invalid as exc:
            raise InputError(f"{self.path}: {exc}") from None

        if self.path.is_dir():
            raise IsADirectoryError(f"cannot write episode file {self.path}: it is a directory")
        if self.path.exists() and not overwrite:
            raise ExistsError(
                f"episode file {self.path} already exists; pass overwrite=True to replace it"
            )
        parent = self.path.parent
        if not parent.is_dir():
            raise MissingError(
                f"cannot write episode file {self.path}: {parent} is not an existing directory"
            )
        if not os.access(parent, os.W_OK | os.X_OK):
            raise PermissionError(
                f"cannot write episode file {self.path}: directory {parent} is not writable"
            )
        # Same directory, so the final rename stays on one filesystem and is atomic.
        self._tmp = parent / f".{self.path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
        try:
            self._file = h5py.File(self._tmp, "x")
        except OSError as exc:
            # os.access cannot see every refusal (root on a read-only mount, sysfs, ...);
            # OSError(errno, ...) keeps the specific subclass, e.g. PermissionError.
            raise OSError(
                exc.errno,
                f"cannot write episode file {self.path}: cannot create a file in directory "
                f"{parent} ({exc})",
            ) from exc
        self._overwrite = overwrite
        self._state = "open"
        self._num_demos = 0
        self._total = 0
        self._action_dim: int | None = None
        self._obs_layout: dict[str, tuple[tuple[int, ...], np.dtype]] | None = None
        try:
            self._data = self._file.create_group("data")
            self._data.attrs["task"] = task
            self._data.attrs["settings"] = settings_json
            self._data.attrs["format_version"] = FORMAT_VERSION
            self._data.attrs["env_args"] = json.dumps({"env_name": task, "env_kwargs": dict(settings)})
            self._data.attrs.update(file_attrs)
        except BaseException:
            self._discard()
            raise

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        elif self._state == "open":
            self._discard()

    def add(self, episode: Episode) -> None:
        """Validate ``episode`` and append it as ``data/demo_<n>``, n counting from 0."""
        if self._state != "open":
            raise StateError(f"{self.path}: writer is {self._state}; cannot add episodes")
        demo = f"demo_{self._num_demos}"
        try:
            arrays, obs, attrs = self._validated(episode)
        except _Invalid as exc:
            raise InputError(f"{self.path}: episode {self._num_demos} ({demo}): {exc}") from None
        try:
            group = self._data.create_group(demo)
            for key, array in arrays.items():
                group.create_dataset(key, data=array)
            # track_order: obs keys read back in the order they were given.
            obs_group = group.create_group("obs", track_order=True)
            for key, array in obs.items():
                if array.dtype == np.uint8 and array.ndim >= 3:
                    # One chunk per frame: windows read a few frames, and only those decompress.
                    obs_group.create_dataset(
                        key,
                        data=array,
                        chunks=(1, *array.shape[1:]),
                        compression="gzip",
                        compression_opts=_GZIP_LEVEL,
                    )
                else:
                    obs_group.create_dataset(key, data=array)
            group.attrs["num_samples"] = len(arrays["actions"])
            group.attrs.update(attrs)
        except BaseException:
            # A half-written demo would poison the file; nothing may reach the final name.
            self._discard()
            raise
        self._num_demos += 1
        self._total += len(arrays["actions"])

    def _validated(
        self, episode: Episode
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict[str, Any]]:
        if not isinstance(episode, Episode):
            raise _Invalid("episode", f"expected an Episode, got {type(episode).__name__}")
        actions = np.asarray(episode.actions)
        steps = _check_actions("actions", actions.dtype, actions.shape)
        actions = actions.astype(np.float32)
        _check_finite("actions", actions)
        if self._action_dim is not None and actions.shape[1] != self._action_dim:
            raise _Invalid(
                "actions", f"has {actions.shape[1]} dims but demo_0 has {self._action_dim}"
            )
        arrays = {"actions": actions}

        rewards = np.asarray(episode.rewards)
        _check_layout("rewards", rewards.dtype, rewards.shape, _NUMERIC, 1, steps)
        arrays["rewards"] = rewards.astype(np.float32)
        _check_finite("rewards", arrays["rewards"])

        dones = np.asarray(episode.dones)
        _check_layout("dones", dones.dtype, dones.shape, _FLAG, 1, steps)
        _check_flags("dones", dones)
        arrays["dones"] = dones.astype(np.uint8)

        if episode.labels is not None:
            labels = np.asarray(episode.labels)
            _check_layout("labels", labels.dtype, labels.shape, _FLOAT, 2, steps)
            if labels.shape != actions.shape:
                raise _Invalid("labels", f"has shape {labels.shape}, actions has {actions.shape}")
            arrays["labels"] = labels.astype(np.float32)
            _check_finite("labels", arrays["labels"])

        if episode.states is not None:
            states = np.asarray(episode.states)
            _check_layout("states", states.dtype, states.shape, _FLOAT, 2, steps)
            arrays["states"] = states.astype(np.float64)
            _check_finite("states", arrays["states"])

        if not isinstance(episode.obs, Mapping) or not episode.obs:
            raise _Invalid("obs", "must be a non-empty dict of per-step arrays")
        obs = {}
        for key, value in episode.obs.items():
            if not isinstance(key, str) or not key or "/" in key:
                raise _Invalid("obs", f"keys must be non-empty strings without '/', got {key!r}")
            array = np.ascontiguousarray(value)
            _check_layout(f"obs/{key}", array.dtype, array.shape, _NUMERIC, None, steps)
            _check_finite(f"obs/{key}", array)
            obs[key] = array
        layout = {key: (a.shape[1:], a.dtype) for key, a in obs.items()}
        if self._obs_layout is not None and layout != self._obs_layout:
            raise _Invalid(
                "obs",
                f"keys/shapes/dtypes {_describe(layout)} differ from demo_0's "
                f"{_describe(self._obs_layout)}",
            )
        attrs = _encode_attrs(episode.attrs, _DEMO_RESERVED)
        self._action_dim = actions.shape[1]
        self._obs_layout = layout
        return arrays, obs, attrs

    def close(self) -> Path:
        """Finish the file and rename it onto the final path; returns that path."""
        if self._state == "closed":
            return self.path
        if self._state != "open":
            raise StateError(f"{self.path}: writer was {self._state}; nothing was written")
        try:
            self._data.attrs["num_demos"] = self._num_demos
            self._data.attrs["total"] = self._total
            self._file.close()
            fsync_path(self._tmp)
            # Re-checked because the file may have appeared while episodes were collected.
            if not self._overwrite and self.path.exists():
                raise ExistsError(
                    f"episode file {self.path} appeared while writing; pass overwrite=True "
                    "to replace it"
                )
            os.replace(self._tmp, self.path)
        except BaseException:
            self._discard()
            raise
        # Persist the rename itself, not only the file's bytes.
        fsync_path(self.path.parent)
        self._state = "closed"
        return self.path

    def _discard(self) -> None:
        self._state = "discarded"
        try:
            self._file.close()
        finally:
            self._tmp.unlink(missing_ok=True)


def _describe(layout: Mapping[str, tuple[tuple[int, ...], np.dtype]]) -> str:
    return "{" + ", ".join(f"{k}: {s} {d}" for k, (s, d) in layout.items()) + "}"


# ---------------------------------------------------------------------------
# reading


def _dataset(group: h5py.Group, key: str) -> h5py.Dataset | None:
    item = group.get(key)
    if item is not None and not isinstance(item, h5py.Dataset):
        raise _Invalid(key, f"is a {type(item).__name__}, expected a dataset")
    return item


def _required(group: h5py.Group, key: str) -> h5py.Dataset:
    item = _dataset(group, key)
    if item is None:
        raise _Invalid(key, "is missing")
    return item


def _load(key: str, dataset: h5py.Dataset) -> np.ndarray:
    try:
        return dataset[()]
    except (OSError, RuntimeError) as exc:
        raise _Invalid(key, f"cannot be read ({exc})") from None


def _read_demo(group: h5py.Group, obs_keys: Sequence[str] | None, ours: bool) -> Episode:
    actions_ds = _required(group, "actions")
    steps = _check_actions("actions", actions_ds.dtype, actions_ds.shape)
    obs_group = group.get("obs")
    if obs_group is None:
        raise _Invalid("obs", "is missing")
    if not isinstance(obs_group, h5py.Group):
        raise _Invalid("obs", f"is a {type(obs_group).__name__}, expected a group")
    rewards_ds = _required(group, "rewards")
    dones_ds = _required(group, "dones")
    labels_ds = _dataset(group, "labels")
    states_ds = _dataset(group, "states")

    _check_layout("rewards", rewards_ds.dtype, rewards_ds.shape, _NUMERIC, 1, steps)
    _check_layout("dones", dones_ds.dtype, dones_ds.shape, _FLAG, 1, steps)
    if labels_ds is not None:
        _check_layout("labels", labels_ds.dtype, labels_ds.shape, _FLOAT, 2, steps)
        if labels_ds.shape != actions_ds.shape:
            raise _Invalid(
                "labels", f"has shape {labels_ds.shape}, actions has {actions_ds.shape}"
            )
    if states_ds is not None:
        _check_layout("states", states_ds.dtype, states_ds.shape, _FLOAT, 2, steps)
    # Every obs key's length is checked, also those not loaded: metadata is cheap.
    for key in obs_group:
        ds = _required(obs_group, key)
        _check_layout(f"obs/{key}", ds.dtype, ds.shape, _NUMERIC, None, steps)
    if obs_keys is None:
        keys = list(obs_group)
    else:
        keys = list(obs_keys)
        for key in keys:
            if key not in obs_group:
                raise _Invalid(
                    f"obs/{key}", f"was requested but is not in the file (has {sorted(obs_group)})"
                )

    if "num_samples" in group.attrs:
        num_samples = _plain(group.attrs["num_samples"])
        if num_samples != steps:
            raise _Invalid("num_samples", f"attr says {num_samples} steps but actions has {steps}")
    elif ours:
        raise _Invalid("num_samples", "attr is missing")

    actions = _load("actions", actions_ds).astype(np.float32, copy=False)
    _check_finite("actions", actions)
    rewards = _load("rewards", rewards_ds).astype(np.float32, copy=False)
    _check_finite("rewards", rewards)
    dones = _load("dones", dones_ds)
    _check_flags("dones", dones)
    labels = None
    if labels_ds is not None:
        labels = _load("labels", labels_ds).astype(np.float32, copy=False)
        _check_finite("labels", labels)
    states = None
    if states_ds is not None:
        states = _load("states", states_ds).astype(np.float64, copy=False)
        _check_finite("states", states)
    obs = {}
    for key in keys:
        obs[key] = _load(f"obs/{key}", obs_group[key])
        _check_finite(f"obs/{key}", obs[key])
    return Episode(
        actions=actions,
        obs=obs,
        rewards=rewards,
        dones=dones.astype(bool),
        labels=labels,
        attrs=_decode_attrs(group.attrs, _DEMO_RESERVED),
        states=states,
    )


def _libero_header(attrs: h5py.AttributeManager) -> tuple[str, dict[str, Any], dict[str, Any]]:
    """Task, settings and attrs of a file written by LIBERO's (or robomimic's) own scripts."""
    other = _decode_attrs(attrs, frozenset({"num_demos", "total"}))
    for key in ("problem_info", "env_args"):
        if key in other:
            other[key] = _load_json(f"attrs[{key!r}]", other[key])
    problem_info = other.get("problem_info")
    env_args = other.get("env_args")
    task = ""
    if isinstance(other.get("env_name"), str):
        task = other["env_name"]
    elif isinstance(problem_info, dict) and isinstance(problem_info.get("problem_name"), str):
        task = problem_info["problem_name"]
    elif isinstance(env_args, dict) and isinstance(env_args.get("env_name"), str):
        task = env_args["env_name"]
    # Our writer stores settings as env_args["env_kwargs"]; read LIBERO's the same way.
    settings: dict[str, Any] = {}
    if isinstance(env_args, dict) and isinstance(env_args.get("env_kwargs"), dict):
        settings = env_args["env_kwargs"]
    return task, settings, other


def _header(attrs: h5py.AttributeManager) -> tuple[str, dict[str, Any], dict[str, Any], bool]:
    """Task, settings, other attrs, and whether the file is in icadapt's own layout."""
    if "format_version" not in attrs:
        return (*_libero_header(attrs), False)
    version = _plain(attrs["format_version"])
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise _Invalid("attrs['format_version']", f"must be a positive integer, got {version!r}")
    if version > FORMAT_VERSION:
        raise _Invalid(
            "attrs['format_version']",
            f"is {version}, newer than this icadapt reads ({FORMAT_VERSION}); upgrade icadapt",
        )
    for key in ("task", "settings", "num_demos", "total"):
        if key not in attrs:
            raise _Invalid(f"attrs[{key!r}]", "is missing")
    task = _plain(attrs["task"])
    if not isinstance(task, str):
        raise _Invalid("attrs['task']", f"must be a string, got {type(task).__name__}")
    settings = _load_json("attrs['settings']", _plain(attrs["settings"]))
    if not isinstance(settings, dict):
        raise _Invalid("attrs['settings']", f"must be a JSON object, got {type(settings).__name__}")
    return task, settings, _decode_attrs(attrs, _FILE_RESERVED), True


def read_episodes(path: str | Path, obs_keys: Sequence[str] | None = None) -> EpisodeFile:
    """Read and validate every demo of an episode file.

    ``obs_keys`` restricts which observation keys are loaded (all when None);
    a requested key missing from a demo is an error. Demos come back in
    numeric order (demo_10 after demo_9). A directory with a ``meta/info.json``
    is read as a LeRobotDataset v3.0 (`icadapt.data.lerobot.read_lerobot`).
    """
    path = Path(path)
    if isinstance(obs_keys, str):
        raise TypeError(f"obs_keys must be a sequence of keys, not the string {obs_keys!r}")
    if path.is_dir():
        from icadapt.data.lerobot import is_lerobot_dataset, read_lerobot

        if is_lerobot_dataset(path):
            return read_lerobot(path, obs_keys)
        raise EpisodeFileError(f"{path}: is a directory without meta/info.json, neither an HDF5 episode file nor "
                               "a LeRobot dataset")
    if not path.is_file():
        raise MissingError(f"episode file {path} does not exist")
    try:
        handle = h5py.File(path, "r")
    except OSError as exc:
        raise EpisodeFileError(
            f"{path}: cannot be opened as HDF5 (truncated, or not an HDF5 file): {exc}"
        ) from None
    with handle:
        data = handle.get("data")
        if not isinstance(data, h5py.Group):
            raise EpisodeFileError(f"{path}: data: group is missing (not a robomimic/LIBERO file)")
        try:
            task, settings, attrs, ours = _header(data.attrs)
        except _Invalid as exc:
            raise EpisodeFileError(f"{path}: data: {exc}") from None

        indexed = []
        for name in data:
            match = _DEMO_NAME.fullmatch(name)
            if match:
                indexed.append((int(match.group(1)), name))
        episodes = []
        for _, name in sorted(indexed):
            try:
                group = data[name]
                if not isinstance(group, h5py.Group):
                    raise _Invalid(name, f"is a {type(group).__name__}, expected a group")
                episode = _read_demo(group, obs_keys, ours)
                if episodes and episode.actions.shape[1] != episodes[0].actions.shape[1]:
                    raise _Invalid(
                        "actions",
                        f"has {episode.actions.shape[1]} dims but "
                        f"{sorted(indexed)[0][1]} has {episodes[0].actions.shape[1]}",
                    )
            except _Invalid as exc:
                raise EpisodeFileError(f"{path}: {name}: {exc}") from None
            except (OSError, KeyError, RuntimeError) as exc:
                raise EpisodeFileError(f"{path}: {name}: cannot be read ({exc})") from None
            episodes.append(episode)

        for key, actual in (("num_demos", len(episodes)), ("total", sum(map(len, episodes)))):
            if key in data.attrs:
                claimed = _plain(data.attrs[key])
                if claimed != actual:
                    raise EpisodeFileError(
                        f"{path}: data: attrs[{key!r}] says {claimed} but the file holds {actual}"
                    )
    return EpisodeFile(path=path, task=task, settings=settings, attrs=attrs, episodes=episodes)
