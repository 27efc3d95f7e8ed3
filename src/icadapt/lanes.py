"""Rollouts in several processes, each with its own copy of the policy (its "lane").

`icadapt.rollout.rollout` runs the policy in one process: env workers step beside it, but inference,
most of a learned policy's time on a CPU (measurements: ``benchmarks/README.md``), stays on one core.
A lane is a spawned process that rebuilds the policy from its `PolicySpec` and runs `rollout` over its
share of the episodes, with its own ``slots`` and env ``workers``; while one lane samples a chunk, the
other's envs step or it samples its own. Episode k of the jobs goes to lane ``k % lanes``, so each lane
gets a share of every cell.

Each episode is the same as with one lane wherever `rollout` makes it so (an `EpisodeSeeded` policy
draws an episode's noise from the episode's seed, whichever episodes share its batch; a test checks
the traces step for step). A policy that is not `EpisodeSeeded` draws from torch's global generator,
seeded in each lane from that lane's first job, so its episodes depend on the number of lanes.

Faults: an episode's faults, and env workers that die, are handled inside its lane as `rollout`
handles them. An exception in a lane (from the policy, say) stops the run and is raised here, with the
lane's traceback in a note; a lane process that dies is a `StateError`. Lanes exit with the process
that started them.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from dataclasses import dataclass
from multiprocessing.connection import wait
from typing import Any, Callable, Sequence

import torch

from icadapt.envpool import exit_with_parent, one_thread_environ
from icadapt.envs import Task
from icadapt.errors import InputError, StateError
from icadapt.policies import PolicySpec
from icadapt.records import EpisodeJob, EpisodeResult
from icadapt.rollout import rollout

_JOIN_TIMEOUT = 5.0


@dataclass(frozen=True)
class _Done:
    """A lane's last message: for each of its jobs in order, which of its streamed results it was."""

    order: list[int]


@dataclass(frozen=True)
class _Failed:
    error: BaseException
    traceback: str


def _lane_main(conn: Any, task: Task, spec: PolicySpec, device: str, jobs: list[EpisodeJob], slots: int,
               workers: int, traces: bool, parent: int) -> None:
    exit_with_parent(parent)
    torch.set_num_threads(1)  # OMP_NUM_THREADS=1 is in the environment too; torch keeps its own setting
    streamed: list[int] = []

    def send(result: EpisodeResult) -> None:
        streamed.append(id(result))
        conn.send(result)

    try:
        results = rollout(task, spec.build(task, device), jobs, slots=slots, workers=workers, traces=traces,
                          on_result=send)
        position = {key: i for i, key in enumerate(streamed)}
        conn.send(_Done([position[id(r)] for r in results]))
    except BaseException as err:  # noqa: BLE001  (reported to the parent, which raises it)
        try:
            conn.send(_Failed(err, traceback.format_exc()))
        except Exception:  # the error does not pickle: send what it said
            conn.send(_Failed(StateError(f"{type(err).__name__}: {err}"), traceback.format_exc()))
    finally:
        conn.close()


def rollout_lanes(
    task: Task,
    spec: PolicySpec,
    jobs: Sequence[EpisodeJob],
    *,
    lanes: int = 2,
    slots: int = 4,
    workers: int = 0,
    traces: bool = False,
    device: str = "cpu",
    on_result: Callable[[EpisodeResult], None] | None = None,
) -> list[EpisodeResult]:
    """Run ``jobs`` over ``lanes`` processes, each building the policy of ``spec`` on ``device`` and running
    `rollout` with ``slots`` envs in ``workers`` env processes; return the results in job order.
    ``on_result`` is called here as each episode finishes; an exception from it stops every lane."""
    jobs = list(jobs)
    if lanes <= 0:
        raise InputError(f"lanes must be positive, got {lanes}")
    if spec.is_object:
        raise StateError(f"policy {spec.source!r} is a Python object that only this process can run; "
                         "run it in one lane (lanes=1)")
    shares = [jobs[i::lanes] for i in range(lanes) if jobs[i::lanes]]
    ctx = mp.get_context("spawn")
    conns, procs = [], []
    finished = False
    try:
        with one_thread_environ():
            for share in shares:
                conn, child = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_lane_main, daemon=False,
                                   args=(child, task, spec, device, share, slots, workers, traces, os.getpid()))
                proc.start()
                child.close()
                conns.append(conn)
                procs.append(proc)
        streamed: list[list[EpisodeResult]] = [[] for _ in shares]
        ordered: list[list[EpisodeResult] | None] = [None] * len(shares)
        lane_of = {conn: lane for lane, conn in enumerate(conns)}
        while any(r is None for r in ordered):
            for conn in wait([c for c in conns if ordered[lane_of[c]] is None]):
                lane = lane_of[conn]
                try:
                    message = conn.recv()
                except EOFError:
                    procs[lane].join(_JOIN_TIMEOUT)
                    raise StateError(f"rollout lane {lane} exited with code {procs[lane].exitcode} before finishing "
                                     "its episodes; see its output above") from None
                if isinstance(message, _Failed):
                    message.error.add_note(f"raised in rollout lane {lane}:\n{message.traceback}")
                    raise message.error
                if isinstance(message, _Done):
                    ordered[lane] = [streamed[lane][i] for i in message.order]
                    continue
                streamed[lane].append(message)
                if on_result is not None:
                    on_result(message)
        finished = True
    finally:
        for proc in procs:
            if finished:  # each lane has sent its last message and is exiting by itself
                proc.join(_JOIN_TIMEOUT)
            if proc.is_alive():
                proc.terminate()  # a lane still running when the run stops: its env workers follow it
                proc.join(_JOIN_TIMEOUT)
        for conn in conns:
            conn.close()
    results: list[EpisodeResult] = [None] * len(jobs)  # type: ignore[list-item]
    for lane, share in enumerate(ordered):
        assert share is not None
        results[lane::lanes] = share
    return results
