"""The validating HDF5 episode reader, `read_episodes` (the layout is in `icadapt.data.episodes`)."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from icadapt.data.episodes.model import Episode, EpisodeFile, EpisodeFileError
from icadapt.data.episodes.schema import (
    _DEMO_RESERVED,
    _FILE_RESERVED,
    _FLAG,
    _FLOAT,
    _NUMERIC,
    FORMAT_VERSION,
    _check_actions,
    _check_finite,
    _check_flags,
    _check_layout,
    _decode_attrs,
    _Invalid,
    _load_json,
    _plain,
)
from icadapt.errors import MissingError

_DEMO_NAME = re.compile(r"demo_(\d+)")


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
