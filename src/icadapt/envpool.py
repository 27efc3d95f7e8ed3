"""The env side of a rollout: the envs of some slots, in spawned worker processes or in-process.

Each slot's env is built lazily from the picklable `Task`, wrapped in `DynamicsWrapper`, and rebuilt
after a fault; a slot replies to a reset or a step with what happened (`Reply`), the ``info``
entries it was asked for included (a replayable simulator's ``sim_state``, which collect records).
`Pool` puts slot s in worker ``s % workers`` (``workers=0``: in this process) and replaces a worker
that dies, whose slots then reply ``worker_died``. Workers exit with the process that started them (Linux's parent-death
signal), and each uses one thread.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import sys
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from icadapt.envs import Task
from icadapt.envs.wrappers import DynamicsWrapper
from icadapt.errors import StateError
from icadapt.records import EpisodeJob

_READY = "ready"  # a worker's first message: it started and can unpickle tasks
# Seconds a worker gets to exit after being asked before it is terminated.
_JOIN_TIMEOUT = 5.0


@dataclass(frozen=True)
class Reset:
    job: EpisodeJob


@dataclass(frozen=True)
class Step:
    action: np.ndarray


@dataclass(frozen=True)
class Reply:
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
    reward: float = 0.0
    info: dict[str, Any] | None = None  # the entries of the env's info the pool was asked for (`Pool.info_keys`)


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

    def __init__(self, task: Task, render: bool, info_keys: tuple[str, ...], max_steps: int) -> None:
        self.task = task
        self.render = render
        self.info_keys = info_keys
        self.max_steps = max_steps
        self._raw: dict[int, Any] = {}
        self._env: dict[int, DynamicsWrapper] = {}
        self._steps: dict[int, int] = {}

    def _frame(self, slot: int, obs: dict[str, np.ndarray]) -> np.ndarray | None:
        if not self.render:
            return None
        if "pixels" in obs:
            return np.asarray(obs["pixels"])
        return np.asarray(self._env[slot].render())

    def _info(self, info: dict[str, Any]) -> dict[str, Any] | None:
        return {k: info[k] for k in self.info_keys if k in info} if self.info_keys else None

    def _discard(self, slot: int) -> None:
        raw = self._raw.pop(slot, None)
        self._env.pop(slot, None)
        if raw is not None:
            with contextlib.suppress(Exception):  # the env is already broken; closing is best effort
                raw.close()

    def _reset(self, slot: int, job: EpisodeJob) -> Reply:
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
                return Reply(None, done=True, theta=theta, error=f"non-finite observation {bad!r} at reset")
            return Reply(obs, theta=theta, frame=self._frame(slot, obs), info=self._info(info))
        except Exception as err:
            self._discard(slot)
            return Reply(None, done=True, error=f"{_describe(err)} (at reset)")

    def _step(self, slot: int, action: np.ndarray) -> Reply:
        t = self._steps[slot]
        if not np.all(np.isfinite(action)):
            return Reply(None, done=True, t=t, error=f"non-finite commanded action at step {t}")
        try:
            obs, reward, terminated, truncated, info = self._env[slot].step(action)
            self._steps[slot] = t + 1
            bad = _non_finite_key(obs)
            if bad is not None:
                self._discard(slot)
                return Reply(None, done=True, t=t, error=f"non-finite observation {bad!r} at step {t}")
            return Reply(
                obs,
                done=bool(terminated or truncated) or t + 1 >= self.max_steps,
                success=bool(info.get("success", False)),
                t=int(info["t"]),
                commanded=np.asarray(info["commanded"], dtype=np.float64),
                executed=np.asarray(info["executed"], dtype=np.float64),
                frame=self._frame(slot, obs),
                reward=float(reward),
                info=self._info(info),
            )
        except Exception as err:
            self._discard(slot)
            return Reply(None, done=True, t=t, error=f"{_describe(err)} (at step {t})")

    def handle(self, requests: dict[int, Reset | Step]) -> dict[int, Reply]:
        return {
            slot: self._reset(slot, req.job) if isinstance(req, Reset) else self._step(slot, req.action)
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


def _worker_main(conn: Any, task: Task, render: bool, info_keys: tuple[str, ...], max_steps: int, parent: int) -> None:
    exit_with_parent(parent)
    # OMP_NUM_THREADS=1 is already in this process's environment (set before spawn, so it
    # held when numpy loaded); torch reads its own setting, if a policy module pulled it in.
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    slots = _Slots(task, render, info_keys, max_steps)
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
    def __init__(self, task: Task, render: bool, info_keys: tuple[str, ...], max_steps: int) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child, task, render, info_keys, max_steps, os.getpid()),
                                   daemon=True)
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


class Pool:
    """Slot s lives in worker ``s % workers``; a worker that dies is replaced, and its slots reply
    ``worker_died``. ``render`` keeps each step's frame, ``info_keys`` names the env's info entries each
    reply carries, and an episode ends after ``max_steps`` steps (default: the task's)."""

    def __init__(self, task: Task, slots: int, workers: int, render: bool, info_keys: tuple[str, ...] = (),
                 max_steps: int | None = None) -> None:
        self.task = task
        self._settings = (render, tuple(info_keys), max_steps or task.max_episode_steps)
        self.workers = min(workers, slots)
        self._local = _Slots(task, *self._settings) if self.workers == 0 else None
        self._procs = [_Worker(task, *self._settings) for _ in range(self.workers)]
        try:
            for proc in self._procs:
                proc.wait_ready()
        except BaseException:
            self.close()
            raise

    def run(self, requests: dict[int, Reset | Step]) -> dict[int, Reply]:
        if self._local is not None:
            return self._local.handle(requests)
        groups: dict[int, dict[int, Reset | Step]] = {}
        for slot, req in requests.items():
            groups.setdefault(slot % self.workers, {})[slot] = req
        sent: list[int] = []
        replies: dict[int, Reply] = {}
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

    def _replace(self, w: int, group: dict[int, Reset | Step]) -> dict[int, Reply]:
        dead = self._procs[w]
        dead.process.join(_JOIN_TIMEOUT)
        reason = f"worker process died (exit code {dead.process.exitcode})"
        dead.close()
        self._procs[w] = _Worker(self.task, *self._settings)
        self._procs[w].wait_ready()
        return {slot: Reply(None, done=True, error=reason, worker_died=True) for slot in group}

    def close(self) -> None:
        if self._local is not None:
            self._local.close()
        for proc in self._procs:
            proc.close()
