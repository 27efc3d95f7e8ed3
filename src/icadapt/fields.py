"""Dataclass fields from parsed TOML: the one type check that recipes and the claims they bind share.

`typed` checks one value as ``tomllib`` gives it (bool, int, float, str, arrays, tables) against a
field's annotation; `read_fields` checks a table against a dataclass's fields, naming the file's key
(``where``) in every error. The command line needs neither: argparse converts each flag by its
field's type (`icadapt.cli`).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from icadapt.errors import InputError


def _without_none(annotation: Any) -> Any:
    """``int | None`` -> ``int``; other annotations unchanged."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(annotation) if a is not type(None)]
        return options[0] if len(options) == 1 else annotation
    return annotation


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def typed(value: Any, annotation: Any, where: str, error: type[InputError] = InputError) -> Any:
    """``value`` checked against ``annotation`` (an int is a float too; a list is a tuple); a dataclass
    annotation reads the value as a table with exactly its fields."""
    annotation = _without_none(annotation)
    if dataclasses.is_dataclass(annotation):
        return build(annotation, read_fields(annotation, value, where, error, complete=True), where, error)
    if annotation == tuple[str, ...]:
        if isinstance(value, list) and all(isinstance(v, str) and v for v in value):
            return tuple(value)
        raise error(f"{where}: expected a list of names, got {value!r}")
    if annotation == tuple[float, float]:
        if isinstance(value, list) and len(value) == 2 and all(_is_number(v) for v in value):
            return (float(value[0]), float(value[1]))
        raise error(f"{where}: expected [lo, hi] (two numbers), got {value!r}")
    if annotation is bool:
        ok = isinstance(value, bool)
    elif annotation is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif annotation is float:
        ok = _is_number(value)
        value = float(value) if ok else value
    elif annotation in (str, Path):
        ok = isinstance(value, str)
    else:
        raise error(f"{where}: a field of type {annotation} cannot be set from a file")
    if not ok:
        name = getattr(annotation, "__name__", str(annotation))
        raise error(f"{where}: expected {name}, got {type(value).__name__} {value!r}")
    return value


def parse_key_values(items: Sequence[str], hints: Mapping[str, Any], where: str, keys: str) -> dict[str, Any]:
    """``KEY=VALUE`` texts (a flag's, ``where``) as a table, each VALUE read by ``hints[KEY]`` (bool, int,
    float; anything else stays text). A KEY not in ``hints`` or a VALUE that does not read is an
    `InputError` naming ``where``; ``keys`` says which KEYs there are (e.g. "['camera', 'image_size'] for
    task 'metaworld/reach-v3'")."""
    readers = {bool: lambda t: {"true": True, "false": False}[t.lower()], int: int, float: float}
    values: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or key not in hints:
            raise InputError(f"{where}: expected KEY=VALUE with KEY one of {keys}, got {item!r}")
        kind = hints[key]
        try:
            values[key] = readers.get(kind, str)(text)
        except (KeyError, ValueError):
            raise InputError(f"{where}: {key} must be {getattr(kind, '__name__', kind)}, got {text!r}") from None
    return values


def json_defaults(cls: type) -> dict[str, Any]:
    """Each field's default as its JSON form (a tuple as a list), as a config file records it; a field
    without a default has none here."""
    return json.loads(json.dumps({f.name: f.default_factory() if f.default is dataclasses.MISSING else f.default
                                  for f in dataclasses.fields(cls)
                                  if f.default is not dataclasses.MISSING
                                  or f.default_factory is not dataclasses.MISSING}))


def read_fields(cls: type, table: Any, where: str, error: type[InputError] = InputError,
                reserved: Mapping[str, str] = {}, complete: bool = False) -> dict[str, Any]:
    """A table of ``cls`` field values, each checked to be a field of ``cls`` of the right type; a key in
    ``reserved`` is refused with the caller's reason (e.g. "is set by icadapt reproduce (--task)").
    ``complete``: every field without a default must be there (a table that is a whole ``cls``, not
    overrides of one)."""
    if not isinstance(table, Mapping):
        raise error(f"{where}: expected a table, got {type(table).__name__} {table!r}")
    hints = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls) if f.name not in reserved]
    checked = {}
    for key, value in table.items():
        if key in reserved:
            raise error(f"{where}: {key!r} {reserved[key]}")
        if key not in known:
            raise error(f"{where}: unknown {cls.__name__} field {key!r}; known fields: {known}")
        checked[key] = typed(value, hints[key], f"{where}.{key}", error)
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if complete and (missing := [n for n in required if n not in checked]):
        raise error(f"{where}: missing {missing}; expected the keys {known}")
    return checked


def build(cls: type, table: Mapping[str, Any], where: str, error: type[InputError] = InputError) -> Any:
    """``cls(**table)``, its own validation's errors (a ValueError or TypeError) prefixed with ``where``."""
    try:
        return cls(**table)
    except (ValueError, TypeError) as err:
        raise error(f"{where}: {err}") from None
