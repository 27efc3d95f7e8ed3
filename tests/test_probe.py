"""The self-delusion diagnostic must tell a copycat from a model that reads the dynamics."""

import numpy as np
import pytest

from icadapt.data.collect import CollectConfig, collect
from icadapt.data.episodes import read_episodes
from icadapt.data.windows import WindowDataset
from icadapt.dynamics import parse_dynamics
from icadapt.envs import make_task
from icadapt.probe import (
    DELUSION_GAP,
    ProbeReport,
    Readout,
    closed_loop,
    linear_probe,
    plot_probe,
    readout_stats,
    teacher_forced,
)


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
    forced = teacher_forced(copycat, dataset, windows_per_step=16, max_steps=12)
    assert forced.estimator is None
    tf = forced.implied
    loop = closed_loop(task, copycat, task.make_expert(), "additive:x:-0.5..0.5:3", episodes=2, max_steps=12)
    assert loop.estimator is None and loop.embedding is None, "the copycat has no estimator and no embedding"
    cl = loop.implied
    probe = ProbeReport(tf, cl)
    assert tf.r2_within(10) > 0.5, "teacher-forced, copying the last command reads eps"
    assert cl.r2_within(10) < 0.1, "in closed loop the copycat's implied eps ignores the true one"
    assert probe.gap > DELUSION_GAP and probe.self_deluded
    assert "SELF-DELUDED" in probe.summary()


def test_linear_probe_scores_out_of_sample():
    """Eps mixed into many correlated features (as in a network's embedding) is read back out of sample,
    from the step it enters on; features without it are not."""
    rng = np.random.default_rng(0)
    episodes, steps, width = 40, 6, 300
    eps = np.tile(rng.uniform(-0.5, 0.5, episodes), steps)
    step = np.repeat(np.arange(steps), episodes)
    fit = np.tile(np.arange(episodes) % 2 == 0, steps)
    latent = rng.normal(size=(len(eps), 8))
    mixing = rng.normal(size=(8, width))
    blind = latent @ mixing + 0.1 * rng.normal(size=(len(eps), width))
    latent[:, 0] = np.where(step >= 2, eps / eps.std(), 0.0)  # before step 2 the embedding holds the prior
    readable = latent @ mixing + 0.1 * rng.normal(size=(len(eps), width))
    probe = linear_probe(readable, eps, step, fit, steps)
    assert min(probe.r2[2:]) > 0.8 and max(probe.r2[:2]) < 0.3
    assert max(linear_probe(blind, eps, step, fit, steps).r2) < 0.3


def test_probe_plot_draws_every_read_out(tmp_path):
    steps = (1, 2, 3)
    readout = Readout(steps, (1.0,) * 3, (0.0,) * 3, (0.2, 0.5, 0.9), (8,) * 3)
    report = ProbeReport(readout, readout, estimator=readout, embedding=readout, estimator_teacher_forced=readout)
    assert report.acted_on == (readout, readout)
    png = plot_probe(report, tmp_path / "probe.png")
    assert png.exists() and png.stat().st_size > 0
