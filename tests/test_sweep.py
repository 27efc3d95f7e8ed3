"""Sweeps on real Meta-World: cells, result files, resume, refusal of a different sweep, Ray = local."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from icadapt.envs import make_task
from icadapt.executors import LocalExecutor, RayExecutor
from icadapt.policies import PolicySpec
from icadapt.provenance import environment, git_commit
from icadapt.records import EpisodeResult
from icadapt.results import CELLS_FILE, CSV_FILE, SWEEP_FILE, CellResult, format_table, load_cells
from icadapt.sweep import CURVE_FILE, SweepSpec, grid_cells, run_sweep, schedule_cells, training_delta

GRID = "additive:x:-0.2..0.2:3"
LOCAL = LocalExecutor(workers=0, slots=2)


def tiny_sweep(**changes) -> SweepSpec:
    settings = {"task": make_task("metaworld/pick-place-v3", max_episode_steps=80), "grid": GRID, "episodes": 2}
    return SweepSpec(**{**settings, **changes})


def quiet(spec: SweepSpec, out: Path, **kwargs):
    return run_sweep(spec, out, progress=False, print_results=False, **{"executor": LOCAL, **kwargs})


def outcomes(cells) -> list[tuple]:
    return [(c.cell, c.value, [r.outcome() for r in c.records]) for c in cells]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The tiny sweep run once without interruption."""
    out = tmp_path_factory.mktemp("reference")
    return quiet(tiny_sweep(), out)


def test_grid_cells_carry_the_grid_value():
    cells = grid_cells("additive:x:-1.0..1.0:21")
    assert len(cells) == 21 and cells[10].label == "additive:x:=0" and cells[10].value == 0.0
    assert [c.value for c in cells[:3]] == [-1.0, -0.9, -0.8]
    assert [c.value for c in grid_cells("affine:x:k=0.5..1.5:3,b=0")] == [0.5, 1.0, 1.5]
    assert [c.value for c in schedule_cells(["gaussian:x:0.3", "step:x:0,0.4@50"])] == [None, None]


def test_a_sweep_needs_exactly_one_of_grid_and_schedules():
    task = make_task("metaworld/pick-place-v3")
    with pytest.raises(ValueError, match="exactly one of grid"):
        SweepSpec(task=task)
    with pytest.raises(ValueError, match="exactly one of grid"):
        SweepSpec(task=task, grid=GRID, schedules=("none",))


def test_sweep_writes_cells_csv_plot_and_description(reference):
    out = reference.out_dir
    lines = (out / CELLS_FILE).read_text().splitlines()
    assert [json.loads(line)["cell"] for line in lines] == ["additive:x:=-0.2", "additive:x:=0", "additive:x:=0.2"]
    middle = json.loads(lines[1])
    assert middle["value"] == 0.0 and middle["successes"] == 2 and middle["episodes"] == 2 and middle["rate"] == 1.0
    assert [r["seed"] for r in middle["records"]] == [0, 1] and middle["records"][0]["theta"] == [0.0]
    with open(out / CSV_FILE, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["successes"]) for r in rows] == [c.success.successes for c in reference.cells]
    assert (out / CURVE_FILE).exists() and (out / CURVE_FILE).with_suffix(".csv").exists()
    description = json.loads((out / SWEEP_FILE).read_text())
    assert description["task"]["name"] == "metaworld/pick-place-v3" and description["grid"] == GRID
    assert description["episodes"] == 2 and description["policy"]["source"] == "expert"
    assert reference.cells[1].success.successes == 2 and reference.cells[2].success.successes == 0


def test_an_interrupted_sweep_resumes_to_the_same_table_without_rerunning_cells(reference, tmp_path):
    class Interrupt(Exception):
        pass

    def stop(cell: CellResult) -> None:
        raise Interrupt(cell.cell)

    with pytest.raises(Interrupt):
        quiet(tiny_sweep(), tmp_path, on_cell=stop)
    first = load_cells(tmp_path, tiny_sweep())
    assert len(first) == 1

    rerun: list[str] = []
    resumed = quiet(tiny_sweep(), tmp_path, on_cell=lambda c: rerun.append(c.cell))
    assert resumed.skipped == 1 and len(rerun) == 2 and not set(rerun) & set(first)
    assert format_table(resumed.cells) == format_table(reference.cells)
    assert outcomes(resumed.cells) == outcomes(reference.cells)
    (label, kept), = first.items()
    assert next(c for c in resumed.cells if c.cell == label).records == kept.records  # same wall times: not rerun


def test_a_directory_holding_a_different_sweep_is_refused(reference):
    with pytest.raises(ValueError, match=r"sweep\.json describes a different sweep \(episodes: 2 there, 3 now"):
        quiet(tiny_sweep(episodes=3), reference.out_dir)
    with pytest.raises(ValueError, match="policy"):
        quiet(tiny_sweep(policy=PolicySpec(noise=0.1)), reference.out_dir)


def test_a_sweep_records_its_machine_and_warns_when_resumed_on_another(reference, tmp_path):
    recorded = json.loads((reference.out_dir / SWEEP_FILE).read_text())
    assert recorded["environment"] == environment() and recorded["git_commit"] == git_commit()
    elsewhere = {**recorded["environment"], "cpu": "another CPU"}
    (tmp_path / SWEEP_FILE).write_text(json.dumps({**recorded, "environment": elsewhere}))
    (tmp_path / CELLS_FILE).write_text((reference.out_dir / CELLS_FILE).read_text())
    with pytest.warns(UserWarning, match=r"its first cells ran elsewhere \(machine: another CPU; OpenBLAS"):
        resumed = quiet(tiny_sweep(), tmp_path)
    assert resumed.skipped == 3  # a warning, not a refusal: the finished cells stand


def test_a_corrupt_cells_file_is_named_with_its_line(reference, tmp_path):
    for name in (SWEEP_FILE, CELLS_FILE):
        (tmp_path / name).write_text((reference.out_dir / name).read_text())
    with open(tmp_path / CELLS_FILE, "a") as f:
        f.write('{"cell": "additive:x:=0.2", "records": \n')
    with pytest.raises(ValueError, match=r"cells\.jsonl, line 4: not a finished cell"):
        load_cells(tmp_path, tiny_sweep())


def test_schedule_sweep_writes_bars(tmp_path):
    spec = tiny_sweep(grid=None, schedules=("gaussian:x:0.1", "step:x:0,0.5@20"), episodes=1)
    result = quiet(spec, tmp_path)
    assert [c.value for c in result.cells] == [None, None]
    assert result.plot == tmp_path / "schedules.png" and result.plot.exists()
    records = result.cells[0].records
    assert len(records[0].theta) == spec.cells[0].dynamics.param_dim


_KILLED_SWEEP = """
import sys
from icadapt.envs import make_task
from icadapt.sweep import LocalExecutor, SweepSpec, run_sweep
spec = SweepSpec(task=make_task("metaworld/pick-place-v3", max_episode_steps=80), grid="{grid}", episodes=2)
run_sweep(spec, sys.argv[1], executor=LocalExecutor(workers={workers}, slots=2), progress=False, print_results=False)
"""


@pytest.mark.slow
def test_a_killed_sweep_process_resumes_to_the_same_table(reference, tmp_path):
    script = _KILLED_SWEEP.format(grid=GRID, workers=1)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1] / "src"), *sys.path])}
    proc = subprocess.Popen([sys.executable, "-c", script, str(tmp_path)], env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / CELLS_FILE).exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its worker, mid-sweep
    finally:
        proc.wait()
    finished = load_cells(tmp_path, tiny_sweep())
    assert 1 <= len(finished) <= 3
    resumed = quiet(tiny_sweep(), tmp_path)
    assert resumed.skipped == len(finished)
    assert outcomes(resumed.cells) == outcomes(reference.cells)


@pytest.mark.slow
def test_ray_executor_gives_the_local_table(reference, tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        result = quiet(tiny_sweep(), tmp_path, executor=RayExecutor(batch=1))
    finally:
        ray.shutdown()
    assert format_table(result.cells) == format_table(reference.cells)
    assert outcomes(result.cells) == outcomes(reference.cells)
    assert all(isinstance(r, EpisodeResult) for c in result.cells for r in c.records)


@pytest.mark.slow
def untrained_run(run: Path) -> Path:
    """A run directory holding an untrained policy for pick-place's state (its checkpoint at step 1)."""
    torch = pytest.importorskip("torch")
    from icadapt.checkpoint import save_checkpoint, write_run_config
    from icadapt.policy.config import PolicyConfig
    from icadapt.policy.normalizer import Normalizer
    from icadapt.policy.policy import DiffusionPolicy

    run.mkdir(parents=True)
    config = PolicyConfig(history=1, horizon=4, n_act=2, width=16, layers=1, heads=2, num_inference_steps=2)
    normalizer = Normalizer(torch.full((4,), -1.5), torch.full((4,), 1.5), torch.full((21,), -1.0), torch.ones(21))
    policy = DiffusionPolicy(config, normalizer, 4, 21)
    optimizer = torch.optim.SGD(policy.parameters(), lr=0.0)
    write_run_config(run, {"train_dynamics": "additive:x:U(-0.1,0.1)"}, config,
                     {"action_dim": 4, "state_dim": 21, "image_shape": None})
    save_checkpoint(run, 1, policy, None, optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, lambda _: 1.0))
    return run


def run_sweep_spec(run: Path) -> SweepSpec:
    return tiny_sweep(task=make_task("metaworld/pick-place-v3", max_episode_steps=6), policy=PolicySpec(str(run)),
                      episodes=2)


def test_a_run_directory_policy_is_swept_with_the_delta_from_its_config(tmp_path):
    spec = run_sweep_spec(untrained_run(tmp_path / "run"))
    assert training_delta(spec.policy) == 0.1
    result = quiet(spec, tmp_path / "sweep", executor=LocalExecutor(workers=0, slots=2))
    assert [r.steps for c in result.cells for r in c.records] == [6] * 6
    red = json.loads((tmp_path / "sweep" / "red.json").read_text())
    assert red["delta"] == 0.1 and "undefined" in red["error"]  # an untrained policy never succeeds


def test_a_sweep_moved_with_its_run_resumes_there_and_an_older_sweep_file_resumes_in_place(tmp_path):
    from icadapt.results import read_description

    first = tmp_path / "first"
    spec = run_sweep_spec(untrained_run(first / "runs" / "a"))
    quiet(spec, first / "sweeps" / "a", executor=LocalExecutor(workers=0, slots=2))
    recorded = json.loads((first / "sweeps" / "a" / SWEEP_FILE).read_text())
    assert recorded["format_version"] == 2 and recorded["policy"]["source"] == "../../runs/a"
    moved = Path(shutil.move(first, tmp_path / "moved"))
    assert read_description(moved / "sweeps" / "a")["policy"]["source"] == str(moved / "runs" / "a")
    resumed = quiet(run_sweep_spec(moved / "runs" / "a"), moved / "sweeps" / "a")
    assert resumed.skipped == 3
    # Written before the format: the source as given, compared as given.
    old = {k: v for k, v in recorded.items() if k != "format_version"}
    (moved / "sweeps" / "a" / SWEEP_FILE).write_text(json.dumps({**old, "policy": {
        **old["policy"], "source": str(moved / "runs" / "a")}}))
    assert quiet(run_sweep_spec(moved / "runs" / "a"), moved / "sweeps" / "a").skipped == 3
    assert read_description(moved / "sweeps" / "a")["policy"]["source"] == str(moved / "runs" / "a")
    with pytest.raises(ValueError, match="describes a different sweep"):
        quiet(run_sweep_spec(Path(shutil.copytree(moved / "runs" / "a", tmp_path / "b"))), moved / "sweeps" / "a")


def test_the_training_range_is_in_env_units_for_a_run_with_scaled_actions(tmp_path):
    from icadapt.checkpoint import write_run_config
    from icadapt.policy.config import PolicyConfig

    for scale, delta in ((1.0, 0.5), (5.0, 0.1), (0.1, 5.0)):
        run = tmp_path / f"s{scale}"
        run.mkdir()
        write_run_config(run, {"train_dynamics": "additive:x:U(-0.5,0.5)"}, PolicyConfig(action_scale=scale),
                         {"action_dim": 4, "state_dim": 21, "image_shape": None})
        assert training_delta(PolicySpec(str(run))) == pytest.approx(delta)
        # Commands sent undivided make the policy's units the env's: the range is the training dynamics' own.
        assert training_delta(PolicySpec(str(run), command_units="model")) == pytest.approx(0.5)
