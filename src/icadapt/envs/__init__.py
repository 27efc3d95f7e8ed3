"""The task registry: ``make_task("metaworld/pick-place-v3", obs_mode="state")``.

Simulator packages are imported only when an environment is built, so that
listing or pickling tasks is cheap and a spawned worker builds its own.
"""

from __future__ import annotations

import os

# Headless by default: MuJoCo reads MUJOCO_GL when it is first imported. Set it to osmesa to render without EGL.
os.environ.setdefault("MUJOCO_GL", "egl")

import typing
from dataclasses import fields
from typing import Any, Callable, Mapping, Sequence

from icadapt.envs.base import DynamicsAware, EpisodeSeeded, Policy, ScriptedExpert, Task
from icadapt.envs.libero import LiberoTask
from icadapt.envs.metaworld import MetaWorldTask
from icadapt.errors import InputError
from icadapt.fields import parse_key_values

_FAMILIES: dict[str, Callable[..., Task]] = {"metaworld": MetaWorldTask}


def register_family(prefix: str, factory: Callable[..., Task]) -> None:
    """Make ``<prefix>/...`` task names resolve to ``factory(name=..., **settings)``."""
    _FAMILIES[prefix] = factory


register_family("libero", LiberoTask)


def task_families() -> tuple[str, ...]:
    """The simulator prefixes task names may start with (``metaworld``, ``libero``, and any registered)."""
    return tuple(sorted(_FAMILIES))


def make_task(name: str, **settings: Any) -> Task:
    """Build a task from its registry name and settings (as `Task.settings` returns them)."""
    prefix, sep, rest = name.partition("/")
    if not sep or not rest:
        raise InputError(f"task name {name!r} must look like '<simulator>/<task>', e.g. 'metaworld/pick-place-v3'")
    if prefix not in _FAMILIES:
        raise InputError(f"unknown simulator {prefix!r} in task {name!r}; known: {', '.join(sorted(_FAMILIES))}")
    factory = _FAMILIES[prefix]
    known = {f.name for f in fields(factory)} if isinstance(factory, type) else None
    if known is not None:
        unknown = set(settings) - known
        if unknown:
            raise InputError(f"task {name!r}: unknown settings {sorted(unknown)}; known: {sorted(known - {'name'})}")
    return factory(name=name, **settings)


def _option_fields(name: str) -> dict[str, Any] | None:
    """The settings of task ``name`` that ``--task-options`` and recorded data may set, with their types;
    None for a simulator icadapt does not know. ``name`` and ``obs_mode`` have flags of their own."""
    factory = _FAMILIES.get(name.partition("/")[0])
    if not isinstance(factory, type):
        return None
    own = {f.name for f in fields(factory)} - {"name", "obs_mode"}
    return {k: v for k, v in typing.get_type_hints(factory).items() if k in own}


def recorded_settings(name: str, settings: Mapping[str, Any]) -> dict[str, Any]:
    """The entries of ``settings`` (an episode file's, which also names its noise and seed) that rebuild
    task ``name`` as the data was recorded: its camera and image size, for one."""
    known = _option_fields(name) or {}
    return {k: v for k, v in settings.items() if k in known}


def parse_task_options(name: str, items: Sequence[str], where: str = "--task-options") -> dict[str, Any]:
    """``KEY=VALUE`` texts as settings of task ``name``, each read by its field's type, e.g.
    ``("camera=workspace", "image_size=96")`` for a Meta-World task. ``name`` and ``obs_mode`` have flags of
    their own and are refused here."""
    hints = _option_fields(name)
    if hints is None:
        if items:
            raise InputError(f"{where}: task {name!r} takes no options (unknown or unregistered simulator)")
        return {}
    return parse_key_values(items, hints, where, f"{sorted(hints)} for task {name!r}")


def task_as_recorded(name: str, obs_mode: str, recorded: Mapping[str, Any], options: Sequence[str] = ()) -> Task:
    """Task ``name`` as a run's data was recorded (``recorded``: its settings, of which `recorded_settings`
    keeps the camera and image size, for one), each ``KEY=VALUE`` of ``options`` (``--task-options``)
    replacing its own setting: the task that ``collect --policy``, ``eval`` and ``probe`` run a policy in."""
    options = parse_task_options(name, options)
    return make_task(name, obs_mode=obs_mode, **{**recorded_settings(name, recorded), **options})


__all__ = ["DynamicsAware", "EpisodeSeeded", "Policy", "ScriptedExpert", "Task", "make_task", "parse_task_options", "recorded_settings", "register_family", "task_as_recorded", "task_families"]
