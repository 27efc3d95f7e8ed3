"""The self-delusion diagnostic must tell a copycat from a model that reads the dynamics."""

import numpy as np
import pytest

from icadapt.data.collect import CollectConfig, collect
from icadapt.data.episodes import read_episodes
from icadapt.data.windows import WindowDataset
from icadapt.dynamics import parse_dynamics
from icadapt.envs import make_task
from icadapt.probe import DELUSION_GAP, ProbeReport, closed_loop, readout_stats, teacher_forced


def test_readout_statistics_on_known_lines():
    true = np.array([-0.5, -0.25, 0.0, 0.25, 0.5])
    assert readout_stats(true, true) == pytest.approx((1.0, 0.0, 1.0))
    slope, bias, r2 = readout_stats(true, 0.5 * true + 0.1)
    assert slope == pytest.approx(0.5) and bias == pytest.approx(0.1)
    assert r2 == pytest.approx(1 - np.sum((0.5 * true + 0.1 - true) ** 2) / np.sum(true**2))
    assert readout_stats(true, np.zeros(5))[2] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="two distinct true values"):
        readout_stats(np.ones(3), np.ones(3))


class CopyLastAction:
    """A policy built to copy its last commanded action: the shortcut in its purest form.

    On demonstration windows its last action is the expert's previous action plus eps, so it
    "reads" eps almost perfectly; in closed loop its last action is its own, and eps never enters.
    """

    def __init__(self, expert, horizon: int = 4):
        self.expert, self.horizon, self.last = expert, horizon, None

    def reset(self, indices=None):
        self.last = None

    def select_action(self, obs):
        if self.last is None:
            self.last = self.expert.clean_action(obs)
        return self.last

    def predict_chunk(self, context):
        return context["past_actions"][:, -1:].repeat(1, self.horizon, 1)


def test_a_copycat_is_flagged_as_self_deluded(tmp_path):
    task = make_task("metaworld/pick-place-v3")
    report = collect(CollectConfig(task=task.name, out=tmp_path / "d.hdf5", episodes=4, progress=False, drop_noops=False))
    dataset = WindowDataset(read_episodes(report.path), parse_dynamics("additive:x:U(-0.5,0.5)"), history=1, horizon=4)
    copycat = CopyLastAction(task.make_expert())
    tf = teacher_forced(copycat, dataset, windows_per_step=16, max_steps=12)
    cl, estimator = closed_loop(task, copycat, task.make_expert(), "additive:x:-0.5..0.5:3", episodes=2, max_steps=12)
    assert estimator is None, "a policy without an explicit estimator has no internal read-out"
    probe = ProbeReport(tf, cl)
    assert tf.r2_within(10) > 0.5, "teacher-forced, copying the last command reads eps"
    assert cl.r2_within(10) < 0.1, "in closed loop the copycat's implied eps ignores the true one"
    assert probe.gap > DELUSION_GAP and probe.self_deluded
    assert "SELF-DELUDED" in probe.summary()
