"""icadapt's perturbed tasks in gymnasium's registry: ``gymnasium.make("icadapt/metaworld-pick-place-v3", ...)``.

Importing this module registers one id per task: ``icadapt/metaworld-<env>`` for every Meta-World MT50
task, and ``icadapt/libero-<suite>-<index>`` for the tasks of LIBERO's five suites when LIBERO is
installed. Registration imports no simulator (the names are listed here, the entry point is a string);
a simulator is imported when an env is made. Gymnasium 1.x has no plugin entry points, so the module is
imported first, or named in the id: ``gymnasium.make("icadapt.gym:icadapt/metaworld-pick-place-v3")``.

The env is what icadapt's sweeps step: the task's env (`icadapt.envs.make_task`) inside
`icadapt.envs.wrappers.DynamicsWrapper`, so ``reset(seed=k)`` meets the episode and theta that episode k
of a sweep meets, and ``info`` reports ``commanded``, ``executed``, ``theta`` and ``t``.
"""

from __future__ import annotations

from importlib.util import find_spec
from typing import Any

import gymnasium as gym

from icadapt.dynamics import Dynamics, fits_actions, parse_dynamics
from icadapt.envs import make_task
from icadapt.envs.libero import LiberoTask
from icadapt.envs.metaworld import MetaWorldTask
from icadapt.envs.wrappers import DynamicsWrapper
from icadapt.errors import InputError

NAMESPACE = "icadapt"
RENDER_MODES = (None, "rgb_array")

# Meta-World 3.1.1's ALL_V3_ENVIRONMENTS (the MT50 tasks), listed so that registering them imports no
# simulator; tests/test_gym.py checks the list against the installed package.
METAWORLD_TASKS = (
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3", "button-press-topdown-v3",
    "button-press-topdown-wall-v3", "button-press-v3", "button-press-wall-v3", "coffee-button-v3",
    "coffee-pull-v3", "coffee-push-v3", "dial-turn-v3", "disassemble-v3", "door-close-v3", "door-lock-v3",
    "door-open-v3", "door-unlock-v3", "drawer-close-v3", "drawer-open-v3", "faucet-close-v3", "faucet-open-v3",
    "hammer-v3", "hand-insert-v3", "handle-press-side-v3", "handle-press-v3", "handle-pull-side-v3",
    "handle-pull-v3", "lever-pull-v3", "peg-insert-side-v3", "peg-unplug-side-v3", "pick-out-of-hole-v3",
    "pick-place-v3", "pick-place-wall-v3", "plate-slide-back-side-v3", "plate-slide-back-v3",
    "plate-slide-side-v3", "plate-slide-v3", "push-back-v3", "push-v3", "push-wall-v3", "reach-v3",
    "reach-wall-v3", "shelf-place-v3", "soccer-v3", "stick-pull-v3", "stick-push-v3", "sweep-into-v3",
    "sweep-v3", "window-close-v3", "window-open-v3",
)
# LIBERO's suites and how many tasks each has (the benchmark's n_tasks; checked by tests/test_gym.py).
LIBERO_SUITES = {"libero_spatial": 10, "libero_object": 10, "libero_goal": 10, "libero_10": 10, "libero_90": 90}

_TASKS: dict[str, str] = {}  # env id -> icadapt task name


def env_id(task: str) -> str:
    """The gymnasium id of an icadapt task name: ``metaworld/pick-place-v3`` -> ``icadapt/metaworld-pick-place-v3``."""
    return f"{NAMESPACE}/{task.replace('/', '-')}"


def task_name(env: str) -> str:
    """The icadapt task name of a registered id (``icadapt/metaworld-pick-place-v3`` -> ``metaworld/pick-place-v3``)."""
    if env not in _TASKS:
        raise InputError(f"{env!r} is not an icadapt env id; they look like {env_id('metaworld/pick-place-v3')!r} "
                         f"({len(_TASKS)} registered)")
    return _TASKS[env]


def env_ids() -> tuple[str, ...]:
    """Every id this module registered."""
    return tuple(_TASKS)


def _as_dynamics(dynamics: str | Dynamics) -> Dynamics:
    if isinstance(dynamics, Dynamics):
        return dynamics
    if isinstance(dynamics, str):
        return parse_dynamics(dynamics)
    raise InputError(f"dynamics must be a spec such as 'additive:x:=0.3' or an icadapt Dynamics, "
                     f"got {type(dynamics).__name__}")


def make_env(task: str, dynamics: str | Dynamics = "none", obs_mode: str = "state", render_mode: str | None = None,
             **settings: Any) -> DynamicsWrapper:
    """The entry point of every registered id: ``task`` (an icadapt task name) under ``dynamics``.

    ``obs_mode`` is ``state`` or ``pixels``; ``settings`` are the task's other settings (Meta-World:
    ``camera``, ``image_size``; LIBERO: ``image_size``, ``wrist_camera``). Episodes end at the task's
    step limit, as in icadapt's sweeps; ``gymnasium.make``'s ``max_episode_steps`` can only shorten them.
    """
    if render_mode not in RENDER_MODES:
        raise InputError(f"{env_id(task)}: render_mode must be one of {RENDER_MODES}, got {render_mode!r}")
    family = _as_dynamics(dynamics)
    built = make_task(task, obs_mode=obs_mode, **settings)
    if not fits_actions(family.dims, built.action_dim):
        raise InputError(f"{env_id(task)}: dynamics {family.spec!r} acts on action dims {family.dims}, but the task's "
                         f"actions have {built.action_dim} (0..{built.action_dim - 1}, the gripper the last)")
    raw = built.make_env()
    # The envs render on request in any mode; gymnasium reads the mode it was made with from the attribute.
    raw.render_mode = render_mode
    return DynamicsWrapper(raw, family)


def _register(task: str, max_episode_steps: int) -> None:
    ident = env_id(task)
    _TASKS[ident] = task
    if ident not in gym.registry:  # a reloaded module would otherwise warn once per id
        gym.register(ident, entry_point=f"{__name__}:make_env", max_episode_steps=max_episode_steps,
                     kwargs={"task": task})


for _name in METAWORLD_TASKS:
    _register(f"metaworld/{_name}", MetaWorldTask.max_episode_steps)
if find_spec("libero") is not None:  # finds the package without importing it
    for _suite, _count in LIBERO_SUITES.items():
        for _index in range(_count):
            _register(f"libero/{_suite}/{_index}", LiberoTask.max_episode_steps)

__all__ = ["LIBERO_SUITES", "METAWORLD_TASKS", "NAMESPACE", "env_id", "env_ids", "make_env", "task_name"]
