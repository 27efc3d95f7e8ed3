"""The rollout engine: N env slots at once, one batched policy call per step, envs in spawned workers.

This is the one place where a policy meets a simulator: evaluation, the expert's demonstrations
(`icadapt.data.collect`) and the probe's closed loop (`icadapt.probe`) all run `rollout`. The policy
lives in the calling process and sees a batch with one row per env slot; the envs live in
``workers`` processes started with the ``spawn`` context (MuJoCo GL contexts do
not survive a fork), each building its envs lazily from the picklable `Task`
and wrapping them in `DynamicsWrapper`. ``workers=0`` steps them in-process.
`icadapt.lanes` runs several of these, each in its own process with its own policy.
A `Recorder` sees every reset and step of every slot: what collect and the probe keep of an
episode beyond its `EpisodeResult`.

Determinism: episode k of a cell is ``env.reset(seed=base_seed + k)`` and its
theta is ``dynamics.sample(np.random.default_rng(base_seed + k))`` (the wrapper
draws it from the reset seed). A slot's env is reused across episodes, which is
safe because a seeded reset fixes the whole episode. A sampling policy that is
`EpisodeSeeded` (the diffusion policy, and the adapters around it) draws each
episode's noise from a generator seeded with the episode's seed, so, like the
noiseless scripted expert, it plays episode k of a cell the same whichever
episodes ran before or beside it: in another sweep's grid, or after a sweep
resumed. That is exact to the last bit with one slot; with several, which rows
are sampled together varies, and a batched forward pass's arithmetic can depend
on its batch's size.

Faults: an exception from an env, a non-finite observation or a non-finite
commanded action fails that episode with a reason; the slot's env is rebuilt and
the run goes on. A worker process that dies takes all its slots' episodes with it,
and which one killed it cannot be told: each is rerun from its reset (same seed,
same episode) alone on a fresh worker, after the other episodes, and only one that
kills its worker again fails, with the reason. An exception from the policy stops
the run: it is a bug, not an outcome. Workers exit with the process that started
them, however it ends (Linux's parent-death signal).
"""

from __future__ import annotations

import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import numpy as np

from icadapt.envpool import Pool, Reply, Reset, Step
from icadapt.envs import DynamicsAware, EpisodeSeeded, Policy, Task
from icadapt.errors import InputError
from icadapt.records import EpisodeJob, EpisodeResult, Trace


class Recorder(Protocol):
    """Sees each slot's episode as it runs: its reset, then each step, the action sent with the reply it got
    (a reply with ``done`` and an ``error`` ends the episode with no observation). An episode rerun after
    its worker died is reset again."""

    def on_reset(self, slot: int, job: EpisodeJob, reply: Reply) -> None: ...

    def on_step(self, slot: int, job: EpisodeJob, action: np.ndarray, reply: Reply) -> None: ...


@dataclass
class _Running:
    order: int
    job: EpisodeJob
    start: float
    started: float
    theta: tuple[float, ...] = ()
    steps: int = 0
    t: list[int] = field(default_factory=list)
    commanded: list[np.ndarray] = field(default_factory=list)
    executed: list[np.ndarray] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    alone: bool = False  # a rerun of an episode whose worker died, with no other episode running


def _stack(rows: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {key: np.stack([np.asarray(r[key]) for r in rows]) for key in rows[0]}


def rollout(
    task: Task,
    policy: Policy,
    jobs: Sequence[EpisodeJob],
    *,
    slots: int = 4,
    workers: int = 2,
    traces: bool = False,
    render: bool = False,
    on_result: Callable[[EpisodeResult], None] | None = None,
    recorder: Recorder | None = None,
    info_keys: Sequence[str] = (),
    max_steps: int | None = None,
) -> list[EpisodeResult]:
    """Run ``jobs`` on ``slots`` envs and return their results in job order.

    The policy gets one ``select_action`` call per step with one row per slot
    (row i is always slot i, so a policy's per-slot context stays aligned; rows
    of slots between episodes carry their last observation and their actions are
    dropped) and ``reset([slot])`` when a slot starts a new episode, before it
    sees that episode's first observation. ``traces`` records per-step commanded
    and executed actions; ``render`` keeps the episode's frames. ``on_result`` is
    called as each episode finishes; an exception from it stops the run. ``recorder``
    sees every reset and step, each reply carrying the env's ``info_keys`` entries; an episode
    ends after ``max_steps`` steps (default: the task's ``max_episode_steps``).
    """
    jobs = list(jobs)
    if slots <= 0:
        raise InputError(f"slots must be positive, got {slots}")
    if workers < 0:
        raise InputError(f"workers must be >= 0, got {workers}")
    if not jobs:
        return []
    n = min(slots, len(jobs))
    pending = deque(enumerate(jobs))
    suspects: deque[tuple[int, EpisodeJob]] = deque()  # episodes whose worker died, to rerun alone
    running: list[_Running | None] = [None] * n
    last_obs: list[dict[str, np.ndarray] | None] = [None] * n
    results: dict[int, EpisodeResult] = {}

    def finish(run: _Running, error: str | None, success: bool) -> None:
        trace = None
        if traces:
            trace = Trace(
                t=np.asarray(run.t, dtype=np.int64),
                commanded=np.asarray(run.commanded, dtype=np.float64).reshape(-1, task.action_dim),
                executed=np.asarray(run.executed, dtype=np.float64).reshape(-1, task.action_dim),
            )
        result = EpisodeResult(
            index=run.job.index,
            seed=run.job.seed,
            success=success and error is None,
            steps=run.steps,
            dynamics=run.job.dynamics.spec,
            theta=run.theta,
            wall_time=time.perf_counter() - run.start,
            started=run.started,
            error=error,
            cell=run.job.cell,
            trace=trace,
            frames=np.stack(run.frames) if render and run.frames else None,
        )
        results[run.order] = result
        if on_result is not None:
            on_result(result)

    def start(slot: int, requests: dict[int, Reset | Step]) -> None:
        running[slot] = None
        alone = not pending and suspects and all(r is None for r in running)
        if pending or alone:
            i, job = (pending if pending else suspects).popleft()
            running[slot] = _Running(order=i, job=job, start=time.perf_counter(), started=time.time(), alone=alone)
            requests[slot] = Reset(job)

    pool = Pool(task, n, workers, render, tuple(info_keys), max_steps)
    try:
        policy.reset()
        # For a sampling policy that is not EpisodeSeeded and draws from torch's global generator:
        # seeded from the jobs, a rerun of the same jobs on the same slots repeats every episode.
        # Only where torch is loaded: a policy that samples with it has imported it, and a scripted expert's
        # collection need not load it.
        if "torch" in sys.modules:
            sys.modules["torch"].manual_seed(jobs[0].seed)
        requests: dict[int, Reset | Step] = {}
        for slot in range(n):
            start(slot, requests)
        while requests:
            replies = pool.run(requests)
            sent, requests = requests, {}
            stepping: list[int] = []
            for slot, reply in replies.items():
                run = running[slot]
                assert run is not None
                if reply.frame is not None:
                    run.frames.append(reply.frame)
                if reply.theta:
                    run.theta = reply.theta
                if reply.commanded is not None:
                    run.steps += 1
                    if traces:
                        run.t.append(reply.t)
                        run.commanded.append(reply.commanded)
                        run.executed.append(reply.executed)
                if recorder is not None:
                    if isinstance(sent[slot], Reset):
                        recorder.on_reset(slot, run.job, reply)
                    else:
                        recorder.on_step(slot, run.job, sent[slot].action, reply)
                if reply.worker_died and not run.alone:
                    suspects.append((run.order, run.job))
                    start(slot, requests)
                    continue
                if reply.done:
                    finish(run, reply.error, reply.success)
                    start(slot, requests)
                    continue
                if isinstance(sent[slot], Reset):
                    policy.reset([slot])  # a fresh episode on this slot: forget the previous one
                    if isinstance(policy, EpisodeSeeded):
                        policy.seed_episode(slot, run.job.seed)
                    if isinstance(policy, DynamicsAware):
                        policy.set_dynamics(slot, run.job.dynamics, np.asarray(run.theta))
                last_obs[slot] = reply.obs
                stepping.append(slot)
            if stepping:
                # A slot whose first reset faulted has no observation yet; any stands in, its row is dropped.
                fill = last_obs[stepping[0]]
                actions = np.asarray(policy.select_action(_stack([fill if o is None else o for o in last_obs])))
                if actions.shape[0] != n:
                    raise InputError(f"policy returned {actions.shape[0]} actions for a batch of {n} slots")
                for slot in stepping:
                    requests[slot] = Step(np.asarray(actions[slot], dtype=np.float64))
    finally:
        pool.close()
    return [results[i] for i in range(len(jobs))]
