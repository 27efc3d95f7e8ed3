"""Any policy under icadapt's dynamics: `sweep_policy` sweeps an object with ``reset()`` and ``select_action(obs)``.

The sweep is `icadapt.sweep.run_sweep`'s, with the engine of `icadapt.rollout.rollout`: the cells, the
episode seeds (episode k of every cell: env seed ``seed + k``, theta drawn from it), the result files,
the Wilson intervals, RED and the plot of ``icadapt eval``. Only where the policy comes from differs: the
caller's object runs in the caller's process (it need not be picklable), while the envs may run in
spawned workers. Its sweep's description records it as ``python:<label>``, so rerunning into the same
directory with the same label resumes, and ``icadapt report`` reads the directory.

A policy is single-env by default, as a gymnasium agent is: ``select_action`` gets one observation, the
dict ``gymnasium.make("icadapt/...")`` returns, and returns one action of the task's length; ``reset()``
starts each episode. With ``batched=True`` it is an icadapt `icadapt.envs.Policy` instead, stepping
``slots`` envs at once: ``reset(indices)`` and ``(N, ...)`` batches, and the `icadapt.envs.EpisodeSeeded`
and `icadapt.envs.DynamicsAware` hooks when it has them.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from icadapt.envs import Policy, Task, make_task
from icadapt.errors import InputError
from icadapt.executors import sweep_jobs
from icadapt.gym import NAMESPACE, task_name
from icadapt.policies import OBJECT, PolicySpec
from icadapt.records import EpisodeResult
from icadapt.results import SweepResult
from icadapt.rollout import rollout
from icadapt.sweep import Cell, SweepSpec, run_sweep


class SingleEnvPolicy:
    """A single-env policy as an icadapt `Policy` of one slot: row 0 of each batch in, one action out."""

    def __init__(self, policy: Any, action_dim: int) -> None:
        self.policy = policy
        self.action_dim = action_dim

    def reset(self, indices: Sequence[int] | None = None) -> None:
        self.policy.reset()

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        action = np.asarray(self.policy.select_action({key: value[0] for key, value in obs.items()}))
        if action.shape != (self.action_dim,):
            raise InputError(f"{type(self.policy).__name__}.select_action returned an action of shape {action.shape}; "
                             f"the task's actions have shape ({self.action_dim},)")
        return action[None]


@dataclass(frozen=True)
class ObjectExecutor:
    """Runs a sweep's episodes with a policy object held here, over `icadapt.rollout.rollout`'s slots and workers."""

    policy: Policy
    slots: int = 1
    workers: int = 0

    def __post_init__(self) -> None:
        if self.workers < 0 or self.slots <= 0:
            raise InputError(f"sweep_policy needs workers >= 0 and slots > 0, got {self.workers}, {self.slots}")

    def run(
        self, spec: SweepSpec, cells: Sequence[tuple[int, Cell]], on_result: Callable[[EpisodeResult], None]
    ) -> None:
        rollout(spec.task, self.policy, sweep_jobs(spec, cells), slots=self.slots, workers=self.workers,
                traces=spec.traces, on_result=on_result)


def _task(task: str | Task, obs_mode: str | None) -> Task:
    if isinstance(task, Task):
        if obs_mode is not None and obs_mode != task.obs_mode:
            raise InputError(f"sweep_policy: obs_mode {obs_mode!r} differs from the task's own, {task.obs_mode!r}")
        return task
    if not isinstance(task, str):
        raise InputError(f"sweep_policy: task must be a task name or an icadapt Task, got {type(task).__name__}")
    if task.startswith(f"{NAMESPACE}/"):
        task = task_name(task)
    return make_task(task, obs_mode=obs_mode or "state")


def sweep_policy(
    policy: Any,
    task: str | Task,
    grid: str | None = None,
    *,
    schedules: Sequence[str] = (),
    episodes: int = 20,
    seed: int = 0,
    out: str | Path | None = None,
    label: str | None = None,
    delta: float | None = None,
    obs_mode: str | None = None,
    batched: bool = False,
    slots: int | None = None,
    workers: int = 0,
    traces: bool = False,
    progress: bool = False,
    print_results: bool = False,
) -> SweepResult:
    """Sweep ``policy`` on ``task`` over ``grid`` (e.g. ``additive:x:-1.0..1.0:13``) or ``schedules``, as
    ``icadapt eval`` sweeps its own policies, and return the cells with their intervals, the plot and RED.

    ``task`` is an icadapt task name (``metaworld/pick-place-v3``), its gymnasium id
    (``icadapt/metaworld-pick-place-v3``) or a `Task`; ``obs_mode`` applies to a name. ``out`` is the sweep
    directory ``icadapt eval --out`` would write, resumed when it holds the same sweep; None writes a new
    temporary one (``result.out_dir``). ``label`` names the policy there and in the plot (default: its
    class's name). ``delta``, the half-width of the range the policy was trained on, gives RED and the
    plot's dashed out-of-distribution parts. ``batched`` and ``slots`` (default 4 batched, else 1): see
    the module's doc. ``workers`` spawned processes step the envs (0: this process; more need the
    calling script's ``if __name__ == "__main__":`` guard, as any spawned process does).
    """
    missing = [name for name in ("reset", "select_action") if not callable(getattr(policy, name, None))]
    if missing:
        raise InputError(f"sweep_policy needs an object with reset() and select_action(obs); "
                         f"{type(policy).__name__} has no {' and no '.join(missing)}")
    label = type(policy).__name__ if label is None else label
    if not label or "/" in label:
        raise InputError(f"sweep_policy: label must be a non-empty name without '/', got {label!r}")
    built = _task(task, obs_mode)
    if slots is None:
        slots = 4 if batched else 1
    elif not batched and slots != 1:
        raise InputError(f"sweep_policy: a single-env policy steps one env at a time, got slots={slots}; "
                         "pass batched=True for a policy that takes (N, ...) batches")
    spec = SweepSpec(task=built, policy=PolicySpec(source=OBJECT + label), grid=grid, schedules=tuple(schedules),
                     episodes=episodes, seed=seed, traces=traces)
    runner = policy if batched else SingleEnvPolicy(policy, built.action_dim)
    executor = ObjectExecutor(runner, slots=slots, workers=workers)
    directory = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="icadapt-sweep-"))
    return run_sweep(spec, directory, executor=executor, delta=delta, progress=progress, print_results=print_results)


__all__ = ["ObjectExecutor", "SingleEnvPolicy", "sweep_policy"]
