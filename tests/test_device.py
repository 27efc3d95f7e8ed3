"""--device of eval, probe and reproduce: checked before anything runs, the policy loaded there, the
environments on the CPU, and never part of what identifies a sweep or a reproduction.

This machine may have no GPU: where a test needs a device other than the CPU, the meta device (tensors
with shapes and no data) stands for it, and CUDA's availability is set by monkeypatching.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import icadapt.checkpoint
from icadapt.checkpoint import load_policy, save_checkpoint, write_run_config
from icadapt.cli import main
from icadapt.device import resolve_device
from icadapt.envs import make_task
from icadapt.errors import InputError
from icadapt.policies import PolicySpec
from icadapt.policy.config import PolicyConfig
from icadapt.policy.normalizer import Normalizer
from icadapt.policy.policy import DiffusionPolicy
from icadapt.probe import ProbeConfig, run_probe
from icadapt.recipe_parse import load_recipe
from icadapt.reproduce import ReproduceConfig, _identity
from icadapt.sweep import CELLS_FILE, SWEEP_FILE, EvalConfig, LocalExecutor

TASK = "metaworld/pick-place-v3"


@pytest.fixture()
def no_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


@pytest.fixture()
def run(tmp_path) -> Path:
    """An untrained tiny run of pick-place's shapes (4 actions, 21 state entries)."""
    run = tmp_path / "run"
    run.mkdir()
    config = PolicyConfig(history=1, horizon=4, n_act=2, width=16, layers=1, heads=2, num_inference_steps=2)
    torch.manual_seed(0)
    policy = DiffusionPolicy(config, Normalizer(torch.full((4,), -1.5), torch.full((4,), 1.5),
                                                torch.full((21,), -1.0), torch.ones(21)), 4, 21)
    optimizer = torch.optim.SGD(policy.parameters(), lr=0.0)
    write_run_config(run, {"train_dynamics": "additive:x:U(-0.1,0.1)", "data": ""}, config,
                     {"action_dim": 4, "state_dim": 21, "image_shape": None})
    save_checkpoint(run, 1, policy, None, optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, lambda _: 1.0))
    return run


def test_a_device_name_resolves_or_is_refused_naming_the_flag(monkeypatch, no_cuda):
    assert resolve_device("auto") == resolve_device("cpu") == torch.device("cpu")
    for bad in ("gpu", "tpu", "", "cuda:x", "meta"):
        with pytest.raises(InputError, match="--device must be auto, cpu, cuda or cuda:N"):
            resolve_device(bad)
    for cuda in ("cuda", "cuda:0"):
        with pytest.raises(InputError, match=f"--device {cuda}: CUDA is not available on this machine"):
            resolve_device(cuda)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert resolve_device("auto") == torch.device("cuda") and resolve_device("cuda:0") == torch.device("cuda:0")
    with pytest.raises(InputError, match=r"--device cuda:1: this machine has 1 CUDA device\(s\)"):
        resolve_device("cuda:1")


def test_a_policy_is_built_on_the_device_asked_and_moves_numpy_observations_there(run):
    for policy in (load_policy(run, device="meta"), PolicySpec(str(run)).build(make_task(TASK), device="meta")):
        assert {t.device.type for t in (*policy.parameters(), *policy.buffers())} == {"meta"}
        obs = policy._obs_tensors({"state": np.zeros((3, 21), np.float64)})  # as an env returns it
        assert obs["state"].device.type == "meta" and obs["state"].dtype == torch.float32
    assert PolicySpec(str(run)).build(make_task(TASK)).device.type == "cpu"  # the default stays the CPU


def outcomes(out: Path) -> list:
    cells = [json.loads(line) for line in (out / CELLS_FILE).read_text().splitlines()]
    return [(c["cell"], [(r["seed"], r["success"], r["steps"], r["theta"]) for r in c["records"]]) for c in cells]


def test_eval_runs_the_policy_on_its_device_and_a_sweep_resumes_on_another(run, tmp_path, monkeypatch, capsys, no_cuda):
    real_load = icadapt.checkpoint.load_policy
    devices = []

    def spy(*args, device="cpu", **kwargs):
        devices.append(torch.device(device))
        return real_load(*args, device=device, **kwargs)

    monkeypatch.setattr(icadapt.checkpoint, "load_policy", spy)
    out = tmp_path / "sweep"
    argv = ["eval", "--policy", str(run), "--task", TASK, "--sweep", "additive:x:-0.1..0.1:2", "--episodes", "2",
            "--workers", "0", "--slots", "2", "--out", str(out), "--no-progress",
            # Six-step episodes: Meta-World's own length, 500 steps, would take a minute.
            "--task-options", "max_episode_steps=6"]
    assert main([*argv, "--device", "cpu"]) == 0
    assert devices == [torch.device("cpu")]
    first = outcomes(out)
    assert len(first) == 2 and all(steps == 6 for _, records in first for _, _, steps, _ in records)
    description = json.loads((out / SWEEP_FILE).read_text())
    assert "device" not in json.dumps(description)  # how it ran is not what it is

    files = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    capsys.readouterr()
    assert main([*argv, "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--device cuda: CUDA is not available" in err and "Traceback" not in err
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == files  # nothing touched
    assert devices == [torch.device("cpu")]

    # Interrupted after its first cell, the sweep resumes under another --device value: the cell it kept stands.
    cells = (out / CELLS_FILE).read_text().splitlines()
    (out / CELLS_FILE).write_text(cells[0] + "\n")
    assert main([*argv, "--device", "auto"]) == 0
    assert devices == [torch.device("cpu")] * 2
    assert outcomes(out) == first
    assert (out / CELLS_FILE).read_text().splitlines()[0] == cells[0]  # kept, not rerun (same wall times)


def test_ray_and_the_local_executor_check_their_device(no_cuda):
    with pytest.raises(InputError, match="the local executor's device must be"):
        LocalExecutor(device="gpu")
    common = dict(policy="expert", task=TASK, out=Path("unused"), sweep="additive:x:0..0.1:2")
    assert EvalConfig(**common, executor="ray", device="cpu").device == "cpu"
    with pytest.raises(InputError, match="--device must be"):
        EvalConfig(**common, device="cuda:zero")


class Loaded(Exception):
    pass


def test_probe_loads_the_policy_on_its_device(run, monkeypatch, no_cuda):
    with pytest.raises(InputError, match="--device cuda: CUDA is not available"):
        ProbeConfig(run=run, task=TASK, device="cuda")

    def spy(path, device="cpu", **kwargs):
        raise Loaded(torch.device(device))

    monkeypatch.setattr(icadapt.checkpoint, "load_policy", spy)
    # The run records no demonstrations: the probe says so before it loads anything.
    with pytest.raises(InputError, match=r"run/config.json: records no train.data; pass --data"):
        run_probe(ProbeConfig(run=run, task=TASK, device="cpu"))
    for name in ("cpu", "auto"):
        with pytest.raises(Loaded) as loaded:
            run_probe(ProbeConfig(run=run, task=TASK, device=name, data=run / "demos.hdf5"))
        assert loaded.value.args == (torch.device("cpu"),)


def test_a_reproduction_is_the_same_on_any_device(tmp_path, no_cuda):
    recipe = load_recipe("fig3")
    on = {d: ReproduceConfig(recipe="fig3", task=TASK, out=tmp_path, device=d) for d in ("cpu", "auto")}
    assert on["cpu"].command == on["auto"].command and "device" not in on["cpu"].command
    assert _identity(recipe, on["cpu"]) == _identity(recipe, on["auto"])
    with pytest.raises(InputError, match="--device cuda: CUDA is not available"):
        ReproduceConfig(recipe="fig3", task=TASK, out=tmp_path, device="cuda")
