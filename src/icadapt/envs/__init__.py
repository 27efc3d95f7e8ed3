"""The task registry: ``make_task("metaworld/pick-place-v3", obs_mode="state")``.

Simulator packages are imported only when an environment is built, so that
listing or pickling tasks is cheap and a spawned worker builds its own.
"""

from __future__ import annotations

import os

# Headless by default: MuJoCo reads MUJOCO_GL when it is first imported. Set it to osmesa to render without EGL.
os.environ.setdefault("MUJOCO_GL", "egl")

from dataclasses import fields
from typing import Any, Callable

from icadapt.envs.base import DynamicsAware, EpisodeSeeded, Policy, ScriptedExpert, Task
from icadapt.envs.libero import LiberoTask
from icadapt.envs.metaworld import MetaWorldTask
from icadapt.errors import InputError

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


__all__ = ["DynamicsAware", "EpisodeSeeded", "Policy", "ScriptedExpert", "Task", "make_task", "register_family", "task_families"]
