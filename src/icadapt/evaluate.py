"""Rollouts: N env slots at once, one batched policy call per step, envs in spawned workers.

This is the one place where a policy meets a simulator. The policy lives in the
calling process and sees a batch with one row per env slot; the envs live in
``workers`` processes started with the ``spawn`` context (MuJoCo GL contexts do
not survive a fork), each building its envs lazily from the picklable `Task`
and wrapping them in `DynamicsWrapper`. ``workers=0`` steps them in-process.
`icadapt.lanes` runs several of these, each in its own process with its own policy.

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

import contextlib
import multiprocessing as mp
import os
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import torch

from icadapt.dynamics import Dynamics
from icadapt.envs import DynamicsAware, EpisodeSeeded, Policy, Task
from icadapt.envs.wrappers import DynamicsWrapper
from icadapt.errors import InputError, StateError
from icadapt.fileio import atomic_path
from icadapt.policies import PolicySpec

_READY = "ready"  # a worker's first message: it started and can unpickle tasks
# Seconds a worker gets to exit after being asked before it is terminated.
_JOIN_TIMEOUT = 5.0


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to run: env seed, dynamics, and the cell it belongs to (for grouping)."""

    index: int
    seed: int
    dynamics: Dynamics
    cell: int = 0


def episode_jobs(dynamics: Dynamics, episodes: int, base_seed: int = 0, cell: int = 0) -> list[EpisodeJob]:
    """The ``episodes`` jobs of one cell: episode k gets env seed ``base_seed + k``."""
    if episodes <= 0:
        raise InputError(f"episodes must be positive, got {episodes}")
    return [EpisodeJob(index=k, seed=base_seed + k, dynamics=dynamics, cell=cell) for k in range(episodes)]


@dataclass(frozen=True)
class Trace:
    """Per-step actions of one episode: step index t, commanded and executed (T, A)."""

    t: np.ndarray
    commanded: np.ndarray
    executed: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        return {"t": self.t.tolist(), "commanded": self.commanded.tolist(), "executed": self.executed.tolist()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Trace:
        return cls(
            t=np.asarray(data["t"], dtype=np.int64),
            commanded=np.asarray(data["commanded"], dtype=np.float64),
            executed=np.asarray(data["executed"], dtype=np.float64),
        )


@dataclass(frozen=True)
class EpisodeResult:
    """The record of one finished episode. ``error`` is None unless the episode faulted.

    ``steps`` counts the steps taken without a fault; ``started`` is the Unix time of
    the episode's reset and ``wall_time`` its duration in seconds.

    ``frames`` (T+1, H, W, 3) is kept only when rendering was asked for and is
    never serialised.
    """

    index: int
    seed: int
    success: bool
    steps: int
    dynamics: str
    theta: tuple[float, ...]
    wall_time: float
    started: float = 0.0
    error: str | None = None
    cell: int = 0
    trace: Trace | None = None
    frames: np.ndarray | None = field(default=None, compare=False, repr=False)

    def outcome(self) -> tuple[Any, ...]:
        """Everything but timing: what must agree between two runs of the same episode."""
        return (self.index, self.seed, self.success, self.steps, self.dynamics, self.theta, self.error)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "index": self.index,
            "seed": self.seed,
            "success": self.success,
            "steps": self.steps,
            "dynamics": self.dynamics,
            "theta": list(self.theta),
            "wall_time": self.wall_time,
            "started": self.started,
            "error": self.error,
        }
        if self.trace is not None:
            out["trace"] = self.trace.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], cell: int = 0) -> EpisodeResult:
        trace = data.get("trace")
        return cls(
            index=int(data["index"]),
            seed=int(data["seed"]),
            success=bool(data["success"]),
            steps=int(data["steps"]),
            dynamics=str(data["dynamics"]),
            theta=tuple(float(x) for x in data["theta"]),
            wall_time=float(data["wall_time"]),
            started=float(data["started"]),
            error=data["error"],
            cell=cell,
            trace=None if trace is None else Trace.from_dict(trace),
        )


# --- the env side: runs in a worker process, or in-process with workers=0 -------------------


@dataclass(frozen=True)
class _Reset:
    job: EpisodeJob


@dataclass(frozen=True)
class _Step:
    action: np.ndarray


@dataclass(frozen=True)
class _Reply:
    """What one slot reports after a reset or a step."""

    obs: dict[str, np.ndarray] | None
    done: bool = False
    success: bool = False
    error: str | None = None
    theta: tuple[float, ...] = ()
    t: int = -1
    commanded: np.ndarray | None = None
    executed: np.ndarray | None = None
    frame: np.ndarray | None = None
    worker_died: bool = False


def _non_finite_key(obs: dict[str, np.ndarray]) -> str | None:
    for key, value in obs.items():
        arr = np.asarray(value)
        if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
            return key
    return None


def _describe(err: BaseException) -> str:
    try:
        text = str(err)
    except Exception:  # some C-extension errors (e.g. PyOpenGL's EGLError) fail to format themselves
        text = repr(err.args)
    return f"{type(err).__name__}: {text}"


class _Slots:
    """The envs of some slots, built lazily and rebuilt after a fault."""

    def __init__(self, task: Task, render: bool) -> None:
        self.task = task
        self.render = render
        self._raw: dict[int, Any] = {}
        self._env: dict[int, DynamicsWrapper] = {}
        self._steps: dict[int, int] = {}

    def _frame(self, slot: int, obs: dict[str, np.ndarray]) -> np.ndarray | None:
        if not self.render:
            return None
        if "pixels" in obs:
            return np.asarray(obs["pixels"])
        return np.asarray(self._env[slot].render())

    def _discard(self, slot: int) -> None:
        raw = self._raw.pop(slot, None)
        self._env.pop(slot, None)
        if raw is not None:
            with contextlib.suppress(Exception):  # the env is already broken; closing is best effort
                raw.close()

    def _reset(self, slot: int, job: EpisodeJob) -> _Reply:
        try:
            if slot not in self._raw:
                self._raw[slot] = self.task.make_env()
            env = self._env.get(slot)
            if env is None or env.dynamics != job.dynamics:
                env = self._env[slot] = DynamicsWrapper(self._raw[slot], job.dynamics)
            obs, info = env.reset(seed=job.seed)
            theta = tuple(float(x) for x in np.asarray(info["theta"]).ravel())
            self._steps[slot] = 0
            bad = _non_finite_key(obs)
            if bad is not None:
                self._discard(slot)
                return _Reply(None, done=True, theta=theta, error=f"non-finite observation {bad!r} at reset")
            return _Reply(obs, theta=theta, frame=self._frame(slot, obs))
        except Exception as err:
            self._discard(slot)
            return _Reply(None, done=True, error=f"{_describe(err)} (at reset)")

    def _step(self, slot: int, action: np.ndarray) -> _Reply:
        t = self._steps[slot]
        if not np.all(np.isfinite(action)):
            return _Reply(None, done=True, t=t, error=f"non-finite commanded action at step {t}")
        try:
            obs, _, terminated, truncated, info = self._env[slot].step(action)
            self._steps[slot] = t + 1
            bad = _non_finite_key(obs)
            if bad is not None:
                self._discard(slot)
                return _Reply(None, done=True, t=t, error=f"non-finite observation {bad!r} at step {t}")
            return _Reply(
                obs,
                done=bool(terminated or truncated) or t + 1 >= self.task.max_episode_steps,
                success=bool(info.get("success", False)),
                t=int(info["t"]),
                commanded=np.asarray(info["commanded"], dtype=np.float64),
                executed=np.asarray(info["executed"], dtype=np.float64),
                frame=self._frame(slot, obs),
            )
        except Exception as err:
            self._discard(slot)
            return _Reply(None, done=True, t=t, error=f"{_describe(err)} (at step {t})")

    def handle(self, requests: dict[int, _Reset | _Step]) -> dict[int, _Reply]:
        return {
            slot: self._reset(slot, req.job) if isinstance(req, _Reset) else self._step(slot, req.action)
            for slot, req in requests.items()
        }

    def close(self) -> None:
        for slot in list(self._raw):
            self._discard(slot)


def exit_with_parent(parent: int) -> None:
    """Ask Linux to SIGTERM this process when its parent dies (a killed parent cannot stop its workers)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    PR_SET_PDEATHSIG = 1
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:  # the parent died before the request was made
        os._exit(1)


def _worker_main(conn: Any, task: Task, render: bool, parent: int) -> None:
    exit_with_parent(parent)
    # OMP_NUM_THREADS=1 is already in this process's environment (set before spawn, so it
    # held when numpy loaded); torch reads its own setting, if a policy module pulled it in.
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    slots = _Slots(task, render)
    conn.send(_READY)
    try:
        while True:
            requests = conn.recv()
            if requests is None:
                break
            conn.send(slots.handle(requests))
    except (EOFError, KeyboardInterrupt):
        pass  # the parent went away or was interrupted; just exit
    finally:
        slots.close()


@contextlib.contextmanager
def one_thread_environ() -> Iterator[None]:
    """Spawned children inherit os.environ as it is at start(); several simulators on two
    cores slow six-fold when each uses all cores, so each worker gets one thread."""
    saved = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        yield
    finally:
        if saved is None:
            del os.environ["OMP_NUM_THREADS"]
        else:
            os.environ["OMP_NUM_THREADS"] = saved


class _Worker:
    def __init__(self, task: Task, render: bool) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child, task, render, os.getpid()), daemon=True)
        with one_thread_environ():
            self.process.start()
        child.close()

    def wait_ready(self) -> None:
        """Block until the worker has started; one that dies on the way would die again if replaced."""
        try:
            ready = self.conn.recv()
        except (EOFError, OSError):
            ready = None
        if ready != _READY:
            self.process.join(_JOIN_TIMEOUT)
            raise StateError(
                f"env worker process exited with code {self.process.exitcode} while starting; see its traceback "
                "above (a script that runs rollouts needs an `if __name__ == '__main__':` guard, because "
                "spawned workers import the main module)"
            )

    def close(self) -> None:
        with contextlib.suppress(OSError, BrokenPipeError):
            self.conn.send(None)
        self.process.join(_JOIN_TIMEOUT)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(_JOIN_TIMEOUT)
        self.conn.close()


class _Pool:
    """Slot s lives in worker ``s % workers``; a worker that dies is replaced, and its slots reply
    ``worker_died``."""

    def __init__(self, task: Task, slots: int, workers: int, render: bool) -> None:
        self.task = task
        self.render = render
        self.workers = min(workers, slots)
        self._local = _Slots(task, render) if self.workers == 0 else None
        self._procs = [_Worker(task, render) for _ in range(self.workers)]
        try:
            for proc in self._procs:
                proc.wait_ready()
        except BaseException:
            self.close()
            raise

    def run(self, requests: dict[int, _Reset | _Step]) -> dict[int, _Reply]:
        if self._local is not None:
            return self._local.handle(requests)
        groups: dict[int, dict[int, _Reset | _Step]] = {}
        for slot, req in requests.items():
            groups.setdefault(slot % self.workers, {})[slot] = req
        sent: list[int] = []
        replies: dict[int, _Reply] = {}
        for w, group in groups.items():
            try:
                self._procs[w].conn.send(group)
                sent.append(w)
            except (OSError, BrokenPipeError):
                replies.update(self._replace(w, group))
        for w in sent:
            try:
                replies.update(self._procs[w].conn.recv())
            except (EOFError, OSError):
                replies.update(self._replace(w, groups[w]))
        return replies

    def _replace(self, w: int, group: dict[int, _Reset | _Step]) -> dict[int, _Reply]:
        dead = self._procs[w]
        dead.process.join(_JOIN_TIMEOUT)
        reason = f"worker process died (exit code {dead.process.exitcode})"
        dead.close()
        self._procs[w] = _Worker(self.task, self.render)
        self._procs[w].wait_ready()
        return {slot: _Reply(None, done=True, error=reason, worker_died=True) for slot in group}

    def close(self) -> None:
        if self._local is not None:
            self._local.close()
        for proc in self._procs:
            proc.close()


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
) -> list[EpisodeResult]:
    """Run ``jobs`` on ``slots`` envs and return their results in job order.

    The policy gets one ``select_action`` call per step with one row per slot
    (row i is always slot i, so a policy's per-slot context stays aligned; rows
    of slots between episodes carry their last observation and their actions are
    dropped) and ``reset([slot])`` when a slot starts a new episode, before it
    sees that episode's first observation. ``traces`` records per-step commanded
    and executed actions; ``render`` keeps the episode's frames. ``on_result`` is
    called as each episode finishes; an exception from it stops the run.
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

    def start(slot: int, requests: dict[int, _Reset | _Step]) -> None:
        running[slot] = None
        alone = not pending and suspects and all(r is None for r in running)
        if pending or alone:
            i, job = (pending if pending else suspects).popleft()
            running[slot] = _Running(order=i, job=job, start=time.perf_counter(), started=time.time(), alone=alone)
            requests[slot] = _Reset(job)

    pool = _Pool(task, n, workers, render)
    try:
        policy.reset()
        # For a sampling policy that is not EpisodeSeeded and draws from torch's global generator:
        # seeded from the jobs, a rerun of the same jobs on the same slots repeats every episode.
        torch.manual_seed(jobs[0].seed)
        requests: dict[int, _Reset | _Step] = {}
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
                if reply.worker_died and not run.alone:
                    suspects.append((run.order, run.job))
                    start(slot, requests)
                    continue
                if reply.done:
                    finish(run, reply.error, reply.success)
                    start(slot, requests)
                    continue
                if isinstance(sent[slot], _Reset):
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
                    requests[slot] = _Step(np.asarray(actions[slot], dtype=np.float64))
    finally:
        pool.close()
    return [results[i] for i in range(len(jobs))]


def evaluate(
    task: Task,
    policy: Policy | PolicySpec,
    dynamics: Dynamics,
    episodes: int,
    *,
    base_seed: int = 0,
    slots: int = 4,
    workers: int = 2,
    traces: bool = False,
    on_result: Callable[[EpisodeResult], None] | None = None,
    device: str | torch.device = "cpu",
) -> list[EpisodeResult]:
    """Episodes ``0..episodes-1`` of one cell (env seed ``base_seed + k``) under ``dynamics``; a `PolicySpec`
    is built with its policy on ``device``."""
    if isinstance(policy, PolicySpec):
        policy = policy.build(task, device)
    return rollout(
        task,
        policy,
        episode_jobs(dynamics, episodes, base_seed),
        slots=slots,
        workers=workers,
        traces=traces,
        on_result=on_result,
    )


def record_videos(
    task: Task,
    policy_spec: PolicySpec,
    dynamics: Dynamics,
    episodes: int,
    out_dir: str | Path,
    *,
    base_seed: int = 0,
    fps: int = 20,
    workers: int = 1,
    device: str | torch.device = "cpu",
) -> list[Path]:
    """Write one mp4 per episode (``<dynamics>_ep<k>.mp4``) of the cell's first ``episodes`` episodes.

    Frames are the task's ``pixels`` observations in pixels mode, else
    ``env.render()``. With ``workers >= 1`` rendering happens in a spawned
    process, which picks its GL backend from ``MUJOCO_GL`` at start. A run's policy runs on ``device``.
    """
    import imageio.v2 as imageio

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    policy = policy_spec.build(task, device)
    results = rollout(
        task, policy, episode_jobs(dynamics, episodes, base_seed), slots=1, workers=workers, render=True
    )
    stem = _slug(dynamics.spec)
    paths = []
    for res in results:
        if res.frames is None:
            raise StateError(f"no frames for episode {res.index} of {dynamics.spec!r}: {res.error}")
        path = out / f"{stem}_ep{res.index}.mp4"
        # macro_block_size=1: keep the env's frame size (64x64 is not what ffmpeg would pick).
        with atomic_path(path, durable=False, keep_suffix=True) as tmp, imageio.get_writer(
                tmp, fps=fps, codec="libx264", macro_block_size=1, quality=8) as writer:
            for frame in res.frames:
                writer.append_data(frame)
        paths.append(path)
    return paths


def _slug(text: str) -> str:
    """A file-name-safe version of a dynamics spec."""
    return "".join(c if c.isalnum() or c in "-_.=" else "_" for c in text)
