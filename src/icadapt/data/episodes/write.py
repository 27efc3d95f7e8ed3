"""The atomic HDF5 episode writer, `EpisodeWriter` (the layout is in `icadapt.data.episodes`)."""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import h5py
import numpy as np

from icadapt.data.episodes.model import Episode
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
    _encode_attrs,
    _Invalid,
)
from icadapt.errors import ExistsError, InputError, MissingError, StateError
from icadapt.fileio import fsync_path

_GZIP_LEVEL = 4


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
