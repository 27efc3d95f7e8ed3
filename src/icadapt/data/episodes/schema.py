"""What the episode file's writer and reader share: the format version, reserved attribute names,
array checks and attribute encoding (the layout is in `icadapt.data.episodes`)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import h5py
import numpy as np

FORMAT_VERSION: int = 1

_JSON_ATTRS = "_json_attrs"
_FILE_RESERVED = frozenset(
    {"task", "settings", "format_version", "num_demos", "total", "env_args", _JSON_ATTRS}
)
_DEMO_RESERVED = frozenset({"num_samples", _JSON_ATTRS})
# Kinds (numpy dtype.kind) each dataset may have, with the words used in errors.
_FLOAT = ("f", "floating point")
_NUMERIC = ("biuf", "numeric (bool, integer or float)")
_FLAG = ("biu", "bool or integer 0/1")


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
