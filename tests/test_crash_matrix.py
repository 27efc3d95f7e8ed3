"""SIGKILL at several moments of collect, train, eval and reproduce: the plain rerun finishes and gives the
result an uninterrupted run gives, and the killed process's env workers do not outlive it.

Each command to kill runs as `icadapt` would from a shell, in its own process group, and is killed (with its
workers) the moment a file shows it reached the moment the case names. The uninterrupted reference and the
plain rerun go through the CLI's entry point in this process: a fresh interpreter would spend most of their
time importing torch. Results are compared where they are deterministic on one machine: episode arrays,
checkpoint weights, cells episode by episode.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from icadapt.checkpoint import latest_checkpoint
from icadapt.cli import main
from icadapt.data.episodes import read_episodes

pytestmark = pytest.mark.slow

TASK = "metaworld/pick-place-v3"
GRID = "additive:x:-0.2..0.2:3"


def icadapt(*args: str | Path) -> list[str]:
    return [sys.executable, "-m", "icadapt.cli", *map(str, args)]


def env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def run(argv: list[str]) -> None:
    """``argv`` (an `icadapt` command line) through the CLI's entry point, in this process."""
    assert argv[:3] == icadapt(), argv
    assert main(argv[3:]) == 0, argv


def kill_when(argv: list[str], reached: Callable[[], bool], timeout: float = 300) -> None:
    """Start ``argv`` and SIGKILL its process group as soon as ``reached()``; fail if it finishes first."""
    proc = subprocess.Popen(argv, env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + timeout
    try:
        while not reached():
            if proc.poll() is not None:
                pytest.fail(f"finished (status {proc.returncode}) before the moment to kill it: {proc.stderr.read()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail("never reached the moment to kill it")
            time.sleep(0.01)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL


def collect_args(out: Path) -> list[str]:
    return icadapt("collect", "--task", TASK, "--episodes", "6", "--noise", "0.3", "--no-drop-noops",
                   "--out", out, "--no-progress")


def train_args(data: Path, out: Path, *extra: str) -> list[str]:
    return icadapt("train", "--data", data, "--out", out, "--steps", "30", "--batch-size", "8",
                   "--checkpoint-every", "10", "--normalizer-windows", "200", "--no-progress", *extra)


def eval_args(policy: Path | str, out: Path) -> list[str]:
    return icadapt("eval", "--policy", policy, "--task", TASK, "--sweep", GRID, "--episodes", "2",
                   "--workers", "1", "--slots", "2", "--out", out, "--no-progress")


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict[str, Path]:
    """Each command once, uninterrupted."""
    root = tmp_path_factory.mktemp("reference")
    run(collect_args(root / "demos.hdf5"))
    run(train_args(root / "demos.hdf5", root / "run"))
    run(eval_args("expert", root / "sweep"))
    return {"demos": root / "demos.hdf5", "run": root / "run", "sweep": root / "sweep"}


def same_episodes(a: Path, b: Path) -> None:
    left, right = read_episodes(a), read_episodes(b)
    assert len(left.episodes) == len(right.episodes)
    for x, y in zip(left.episodes, right.episodes, strict=True):
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.obs["state"], y.obs["state"])


def same_weights(a: Path, b: Path) -> None:
    ca, cb = latest_checkpoint(a), latest_checkpoint(b)
    assert ca.name == cb.name
    for name in ("model.safetensors", "ema.safetensors"):
        x, y = load_file(ca / name), load_file(cb / name)
        for key in x:
            assert torch.allclose(x[key], y[key], atol=1e-6), (name, key)


def cells(sweep: Path) -> list[tuple]:
    return [(c["cell"], [(r["seed"], r["success"], r["steps"]) for r in c["records"]])
            for c in map(json.loads, (sweep / "cells.jsonl").read_text().splitlines())]


def leftovers(directory: Path) -> list[str]:
    return [p.name for p in directory.rglob("*") if p.name.endswith(".tmp") or p.name.startswith(".tmp_")]


def test_collect_killed_mid_collection_reruns_to_the_same_episodes(reference, tmp_path):
    out = tmp_path / "demos.hdf5"
    kill_when(collect_args(out), lambda: any(tmp_path.glob(".demos.hdf5.*.tmp")))
    assert not out.exists()
    run(collect_args(out))
    same_episodes(out, reference["demos"])


@pytest.mark.parametrize("moment", ["before its first checkpoint", "after its first checkpoint"])
def test_train_killed_reruns_to_the_same_weights(reference, tmp_path, moment):
    out = tmp_path / "run"
    first = moment == "after its first checkpoint"
    kill_when(train_args(reference["demos"], out),
              (lambda: (out / "checkpoints" / "latest").exists()) if first else (lambda: (out / "config.json").exists()))
    run(train_args(reference["demos"], out, *(["--resume"] if first else [])))
    same_weights(out, reference["run"])
    assert not leftovers(out)
    log = [json.loads(line)["step"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert log == sorted(set(log)) and log[-1] == 30


@pytest.mark.parametrize("moment", ["before its first cell", "after its first cell"])
def test_eval_killed_reruns_to_the_same_cells(reference, tmp_path, moment):
    out = tmp_path / "sweep"
    file = "cells.jsonl" if moment == "after its first cell" else "sweep.json"
    kill_when(eval_args("expert", out), lambda: (out / file).exists())
    run(eval_args("expert", out))
    assert cells(out) == cells(reference["sweep"])
    assert not leftovers(out)


def _children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        found += [int(c) for c in (task / "children").read_text().split()]
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_env_workers_exit_when_their_sweep_process_is_killed(tmp_path):
    proc = subprocess.Popen(eval_args("expert", tmp_path / "sweep"), env=env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not (tmp_path / "sweep" / "cells.jsonl").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        workers = _children(proc.pid)
        assert workers, "the sweep had no worker process to check"
        proc.send_signal(signal.SIGKILL)  # the sweep alone, as the OOM killer would
        proc.wait(timeout=30)
        deadline = time.monotonic() + 5
        while any(Path(f"/proc/{w}").exists() and "zombie" not in _state(w) for w in workers):
            assert time.monotonic() < deadline, f"workers {workers} outlived their sweep"
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            proc.kill()


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/status").read_text().split("State:")[1].split("\n")[0].lower()
    except (FileNotFoundError, IndexError):
        return "zombie"
