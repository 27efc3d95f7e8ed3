"""Training under ``accelerate launch`` with two CPU processes (gloo): each process draws its own batches,
only the main one writes, and a run the main process refuses stops every process instead of leaving
the others waiting at a barrier.

accelerate 1.x's ``accelerate launch --cpu --num_processes 2`` starts one process unless MPI is set up
(``--mpirun_hostfile``); its torchrun path (``--multi_gpu``) with ``ACCELERATE_USE_CPU=1`` starts two
that train together on CPUs. Without that variable, on a machine without a GPU, accelerate would run
each alone, and ``train`` refuses that.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import icadapt
from icadapt.checkpoint import latest_checkpoint, load_policy, read_run_config
from icadapt.data.episodes import Episode, EpisodeWriter
from icadapt.data.windows import WindowDataset
from icadapt.dynamics import parse_dynamics
from icadapt.training import TrainConfig, train

pytestmark = pytest.mark.slow  # each launch starts two interpreters that import torch


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def toy_episodes() -> list[Episode]:
    rng = np.random.default_rng(0)
    return [Episode(actions=rng.uniform(-1, 1, (10, 2)).astype(np.float32),
                    obs={"state": rng.normal(size=(10, 3)).astype(np.float32)},
                    rewards=np.zeros(10, np.float32), dones=np.eye(10, dtype=np.uint8)[-1]) for _ in range(2)]


@pytest.fixture()
def data(tmp_path) -> Path:
    path = tmp_path / "demos.hdf5"
    with EpisodeWriter(path, task="toy", settings={}) as writer:
        for ep in toy_episodes():
            writer.add(ep)
    return path


# The default history encoding, the in-context estimator (the toy task has no proprioceptive state to name).
FLAGS = dict(steps=2, batch_size=8, checkpoint_every=2, log_every=1, normalizer_windows=200, history=2,
             transition_state="all", progress=False)


def argv(data: Path, out: Path, **changes) -> list[str]:
    words = ["--data", str(data), "--out", str(out)]
    for key, value in {**FLAGS, **changes}.items():
        flag = "--" + key.replace("_", "-")
        words += [flag if value else f"--no-{key.replace('_', '-')}"] if isinstance(value, bool) else [flag, str(value)]
    return words


def launch(args: list[str], *, cpu: bool = True, timeout: float = 240) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(Path(icadapt.__file__).parents[1]), os.environ.get("PYTHONPATH", "")])}
    env.pop("ACCELERATE_USE_CPU", None)
    if cpu:
        env["ACCELERATE_USE_CPU"] = "1"
    command = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
               "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no",
               "--main_process_port", str(free_port()), "-m", "icadapt.cli", "train", *args]
    # A timeout is a deadlock: a process waiting at a barrier for one that has gone.
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=timeout)


def log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


def test_two_processes_split_the_batches_and_only_the_main_one_writes(data, tmp_path):
    run = tmp_path / "run"
    done = launch(argv(data, run))
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("run directory:") == 2  # both processes trained

    # One writer: what one process writes, once (a second writer would have doubled the log lines).
    alone = train(TrainConfig(**FLAGS, data=str(data), out=str(tmp_path / "alone")))
    assert sorted(p.name for p in run.iterdir()) == sorted(p.name for p in alone.iterdir())
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest", "step_00000002"]
    lines = log(run)
    assert [r["step"] for r in lines] == [1, 2]
    assert read_run_config(run)["train"] == {**read_run_config(alone)["train"], "out": str(run)}

    # Each process drew its own batches: process 0 those a single process draws (same seed, same first
    # weights), process 1 others. The log's loss is their mean.
    first = lines[0]
    assert len(first["process_losses"]) == 2 and first["process_losses"][0] != first["process_losses"][1]
    assert first["process_losses"][0] == pytest.approx(log(alone)[0]["loss"], rel=1e-5)
    assert first["loss"] == pytest.approx(np.mean(first["process_losses"]), rel=1e-5)
    assert "process_losses" not in log(alone)[0]

    # The checkpoint loads and samples.
    policy = load_policy(run)
    ds = WindowDataset(toy_episodes(), parse_dynamics("additive:x:U(-0.5,0.5)"), 2, policy.config.horizon)
    chunk = policy.predict_chunk(ds.sample_batch(np.random.default_rng(0), 4), torch.Generator().manual_seed(0))
    assert chunk.shape == (4, policy.config.horizon, 2) and torch.isfinite(chunk).all()

    # A run the main process refuses stops both processes, each with the error; none waits at a barrier.
    files = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    refused = launch(argv(data, run), timeout=120)
    assert refused.returncode != 0 and refused.stderr.count("already holds a run (trained to step 2)") == 2
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == files

    # Resumed by both: the other process learns the checkpoint from the main one, and goes on from it.
    resumed = launch(argv(data, run, steps=4, checkpoint_every=4, resume=True))
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert [r["step"] for r in log(run)] == [1, 2, 3, 4] and log(run)[:2] == lines
    assert latest_checkpoint(run).name == "step_00000004"


def test_processes_that_accelerate_would_run_alone_are_refused(data, tmp_path):
    if torch.cuda.is_available():
        pytest.skip("with a GPU, accelerate runs the processes together")
    done = launch(argv(data, tmp_path / "run"), cpu=False, timeout=120)
    assert done.returncode != 0
    assert done.stderr.count("launched as 2 processes, but accelerate runs each alone") == 2
    assert not (tmp_path / "run" / "config.json").exists()
