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
from icadapt.data.collect import CollectConfig, collect, expert_episodes
from icadapt.data.episodes import read_episodes
from icadapt.errors import InputError, StateError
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


def test_dagger_collection_stores_what_the_simulator_executed_and_the_experts_labels(tmp_path):
    from icadapt.config import TrainConfig
    from icadapt.dynamics import parse_dynamics
    from icadapt.envs import make_task
    from icadapt.policies import PolicySpec
    from icadapt.policy import PolicyConfig
    from icadapt.records import EpisodeJob
    from icadapt.rollout import rollout
    from icadapt.training import train

    short = ("max_episode_steps=60",)
    demos = collect(CollectConfig(task="metaworld/reach-v3", out=tmp_path / "demos.hdf5", episodes=2, seed=0,
                                  task_options=short, progress=False)).path
    tiny = PolicyConfig(history=2, horizon=4, n_act=2, width=32, layers=1, heads=2)
    run = train(TrainConfig(data=str(demos), out=str(tmp_path / "run"), steps=2, batch_size=4, warmup_steps=1,
                            checkpoint_every=2, log_every=1, normalizer_windows=50, history=2, progress=False),
                base_policy=tiny)
    spec = "additive:x:U(-0.5,0.5)"
    report = collect(CollectConfig(task="metaworld/reach-v3", out=tmp_path / "dagger.hdf5", episodes=2, seed=7,
                                   task_options=short, policy=str(run), dynamics=spec, include=demos,
                                   progress=False))
    # An untrained run fails, and its episodes are kept all the same: they hold the states DAgger is for.
    assert report.kept == 2 and report.succeeded == 0 and report.included == 2
    assert "kept 2/2 policy episodes (0 successful)" in str(report) and "after 2 included episodes" in str(report)
    ef, base = read_episodes(report.path), read_episodes(demos)
    assert ef.settings["policy"] == str(run) and ef.settings["dynamics"] == spec
    assert ef.settings["included"] == {"path": str(demos), "episodes": 2}
    assert len(ef.episodes) == 4
    for copied, original in zip(ef.episodes[:2], base.episodes):
        np.testing.assert_array_equal(copied.actions, original.actions)
        np.testing.assert_array_equal(copied.obs["state"], original.obs["state"])
    rolled = ef.episodes[2:]
    assert all(len(ep) == 60 and ep.labels is not None and not ep.attrs["success"] for ep in rolled)
    # A filtered round keeps only the run's successes: here there are none, which is an error, not a file
    # holding the included demonstrations alone.
    with pytest.raises(StateError, match="the policy of metaworld/reach-v3 succeeded in none of 2 episodes"):
        collect(CollectConfig(task="metaworld/reach-v3", out=tmp_path / "filtered.hdf5", episodes=2, seed=7,
                              task_options=short, policy=str(run), dynamics=spec, include=demos,
                              keep_failed=False, progress=False))
    assert not (tmp_path / "filtered.hdf5").exists()

    # The actions are what the simulator executed: the run's commands under each episode's theta, clipped
    # to the box. The same run on the same seeds and dynamics, traced, gives them.
    task = make_task("metaworld/reach-v3", max_episode_steps=60)
    jobs = [EpisodeJob(index=k, seed=7 + k, dynamics=parse_dynamics(spec)) for k in range(2)]
    traced = rollout(task, PolicySpec(source=str(run)).build(task), jobs, slots=1, workers=0, traces=True)
    for ep, result in zip(rolled, traced):
        np.testing.assert_allclose(ep.actions, np.clip(result.trace.executed, -1, 1).astype(np.float32), atol=1e-6)
        assert np.abs(result.trace.executed - result.trace.commanded).max() > 0.01  # the bias acted
    # The labels are the expert's actions at the states the run reached: at the reset state, the first one
    # is the expert's own first action on that seed.
    for ep, seed in zip(rolled, (7, 8)):
        (expert_ep, _), = expert_episodes(task, task.make_expert(), [seed])
        np.testing.assert_array_equal(ep.labels[0], expert_ep.actions[0])
        np.testing.assert_array_equal(ep.obs["state"][0], expert_ep.obs["state"][0])
        assert not np.allclose(ep.labels, ep.actions)


def test_dagger_labels_with_the_experts_labeller_for_another_actor():
    """`ScriptedExpert.for_actor` labels DAgger's steps (LIBERO's follows the grasp from the state); the actor acts."""
    from icadapt.envs import make_task
    from icadapt.envs.metaworld import MetaWorldExpert

    task = make_task("metaworld/reach-v3", max_episode_steps=5)
    labellers = []

    class Labelled(MetaWorldExpert):
        def for_actor(self):
            labellers.append(MetaWorldExpert(task.env_name))
            return labellers[-1]

    actor = task.make_expert()
    ((episode, result),) = expert_episodes(task, Labelled(task.env_name), [0], actor=actor)
    assert len(labellers) == 1 and len(episode) == 5 and not result.error
    np.testing.assert_allclose(episode.labels, episode.actions, atol=1e-6)  # both are the stateless reach expert


def test_dagger_collection_refuses_noise_and_a_file_of_another_task(tmp_path):
    with pytest.raises(InputError, match="--noise applies to the scripted expert"):
        CollectConfig(task="metaworld/reach-v3", out=tmp_path / "x.hdf5", policy="runs/a", noise=0.1)
    with pytest.raises(InputError, match="dynamics spec 'additive:q:1'"):
        CollectConfig(task="metaworld/reach-v3", out=tmp_path / "x.hdf5", dynamics="additive:q:1")
    other = collect(CollectConfig(task="metaworld/reach-v3", out=tmp_path / "reach.hdf5", episodes=1,
                                  task_options=("max_episode_steps=60",), progress=False)).path
    with pytest.raises(InputError, match=r"--include .*reach.hdf5: its episodes are of task 'metaworld/reach-v3'"):
        collect(CollectConfig(task="metaworld/push-v3", out=tmp_path / "push.hdf5", episodes=1, include=other,
                              progress=False))
    with pytest.raises(InputError, match="recorded with other task settings"):
        collect(CollectConfig(task="metaworld/reach-v3", out=tmp_path / "long.hdf5", episodes=1, include=other,
                              progress=False))
    assert not (tmp_path / "push.hdf5").exists() and not (tmp_path / "long.hdf5").exists()
