"""`icadapt collect` end to end on the real Meta-World simulator."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from icadapt.cli import main
from icadapt.data.collect import CollectConfig, collect
from icadapt.data.episodes import read_episodes
from icadapt.provenance import environment, git_commit


def test_collect_writes_successful_episodes_that_read_back(tmp_path):
    out = tmp_path / "pp.hdf5"
    report = collect(CollectConfig(task="metaworld/pick-place-v3", out=out, episodes=3, seed=0, progress=False))
    assert report.kept == 3 and report.dropped == 0
    ef = read_episodes(out)
    assert ef.task == "metaworld/pick-place-v3" and ef.settings["obs_mode"] == "state"
    assert len(ef.episodes) == 3
    for ep in ef.episodes:
        assert ep.actions.shape == (len(ep), 4) and ep.actions.dtype == np.float32
        assert ep.obs["state"].shape == (len(ep), 21)
        assert "privileged" not in ep.obs
        assert ep.dones[-1] and not ep.dones[:-1].any()
        assert ep.labels is None and ep.attrs["success"]
    # Noisy rollouts are machine-bound (icadapt.provenance): the file says where it was collected.
    assert ef.attrs["git_commit"] == git_commit() and ef.attrs["environment"]["cpu"] == environment()["cpu"]
    assert ef.attrs["environment"]["packages"] == environment()["packages"]


def test_collect_is_deterministic_for_a_seed(tmp_path):
    a = collect(CollectConfig(task="metaworld/reach-v3", out=tmp_path / "a.hdf5", episodes=2, seed=5, progress=False))
    b = collect(CollectConfig(task="metaworld/reach-v3", out=tmp_path / "b.hdf5", episodes=2, seed=5, progress=False))
    for x, y in zip(read_episodes(a.path).episodes, read_episodes(b.path).episodes):
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.obs["state"], y.obs["state"])


def test_noisy_collection_stores_clean_labels_beside_executed_actions(tmp_path):
    report = collect(CollectConfig(task="metaworld/pick-place-v3", out=tmp_path / "n.hdf5", episodes=4, noise=0.3, progress=False))
    ef = read_episodes(report.path)
    assert ef.settings["expert_noise"] == 0.3
    ep = ef.episodes[0]
    assert ep.labels is not None and ep.labels.shape == ep.actions.shape
    assert 0.1 < np.std(ep.actions - ep.labels) < 0.4


def test_cli_collect_and_its_errors(tmp_path, capsys):
    out = tmp_path / "r.hdf5"
    assert main(["collect", "--task", "metaworld/reach-v3", "--episodes", "2", "--out", str(out), "--no-progress"]) == 0
    assert "kept 2/2" in capsys.readouterr().out
    assert main(["collect", "--task", "metaworld/nope-v3", "--episodes", "2", "--out", str(tmp_path / "x.hdf5")]) == 2
    assert "unknown Meta-World task 'nope-v3'" in capsys.readouterr().err
    assert main(["collect", "--task", "metaworld/reach-v3", "--episodes", "0", "--out", str(tmp_path / "y.hdf5")]) == 2
    assert "--episodes must be in 1..100000" in capsys.readouterr().err
    assert main(["collect", "--task", "metaworld/reach-v3", "--out", "/proc/nope/z.hdf5"]) == 2
    assert "/proc/nope" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["collect", "--task", "metaworld/reach-v3", "--episodes", "many", "--out", str(out)])
    assert exc.value.code == 2


def test_a_killed_collection_leaves_no_file_under_the_final_name(tmp_path):
    out = tmp_path / "killed.hdf5"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1] / "src")}
    child = subprocess.Popen(
        [sys.executable, "-m", "icadapt.cli", "collect", "--task", "metaworld/pick-place-v3", "--episodes", "500",
         "--out", str(out), "--no-progress"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 60
    while time.time() < deadline and not any(tmp_path.iterdir()):
        time.sleep(0.2)
    time.sleep(1.0)
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert not out.exists()


def test_noop_rule_keeps_gripper_changes_and_drops_pauses():
    from icadapt.data.filtering import remove_noops

    actions = np.array(
        [
            [0, 0, 0, -1],  # motionless first step: dropped
            [0.5, 0, 0, -1],
            [0, 0, 0, -1],  # pause, gripper unchanged: dropped
            [0, 0, 0, 1],  # pause that closes the gripper: kept
            [0, 0, 0, 1],  # pause after it: dropped
            [0, 0, 5e-5, 1],  # below tolerance: dropped
            [0, 0.2, 0, 1],
        ],
        dtype=np.float32,
    )
    np.testing.assert_array_equal(remove_noops(actions, (0, 1, 2), (3,)), [1, 3, 6])
