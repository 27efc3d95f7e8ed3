"""Training windows: theta per window, masks at the edges, ablations, labels, action scale."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from icadapt.data.episodes import Episode, EpisodeWriter, read_episodes
from icadapt.data.windows import WindowDataset
from icadapt.dynamics import parse_dynamics

A, D = 3, 5


def make_episodes(lengths=(7, 12, 4), labels=False, pixels=False, seed=0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    out = []
    for T in lengths:
        obs = {"state": rng.normal(size=(T, D)).astype(np.float32)}
        if pixels:
            obs["pixels"] = rng.integers(0, 256, size=(T, 6, 6, 3), dtype=np.uint8)
        out.append(Episode(
            actions=rng.uniform(-1, 1, size=(T, A)).astype(np.float32),
            obs=obs,
            rewards=np.zeros(T, np.float32),
            dones=np.eye(T, dtype=np.uint8)[-1],
            labels=rng.uniform(-1, 1, size=(T, A)).astype(np.float32) if labels else None,
        ))
    return out


def expected_window(ep: Episode, t: int, theta: np.ndarray, dyn, K: int, H: int, s: float = 1.0):
    """Reference built step by step: history from ``actions``, targets from ``labels`` (if any)."""
    T = len(ep)
    target_src = ep.labels if ep.labels is not None else ep.actions
    past = np.zeros((K, A))
    past_mask = np.zeros(K, bool)
    for j, i in enumerate(range(t - K, t)):
        if i >= 0:
            past[j] = dyn.command_for(s * ep.actions[i].astype(np.float64), theta, i)
            past_mask[j] = True
    target = np.zeros((H, A))
    target_mask = np.zeros(H, bool)
    for j, i in enumerate(range(t, t + H)):
        i_src = min(i, T - 1)
        target[j] = dyn.command_for(s * target_src[i_src].astype(np.float64), theta, i_src)
        target_mask[j] = i < T
    return past, past_mask, target, target_mask


@pytest.mark.parametrize("spec", ["additive:x:U(-0.5,0.5)", "affine:x+z:k=U(0.5,1.5),b=U(-0.5,0.5)",
                                  "sinusoid:y:0.3,5"])
@pytest.mark.parametrize("labels", [False, True])
def test_history_and_targets_are_command_for_of_the_expert_under_one_theta(spec, labels):
    dyn = parse_dynamics(spec)
    eps = make_episodes(labels=labels)
    K, H = 3, 5
    ds = WindowDataset(eps, dyn, K, H)
    batch = ds.sample_batch(np.random.default_rng(1), 200)
    assert batch["theta"].shape == (200, dyn.param_dim)
    assert len(np.unique(batch["theta"][:, -1].numpy())) > 150  # a fresh theta per window
    for b in range(200):
        ep = eps[int(batch["episode"][b])]
        t = int(batch["step"][b])
        theta = batch["theta"][b].double().numpy()
        past, past_mask, target, target_mask = expected_window(ep, t, theta, dyn, K, H)
        np.testing.assert_allclose(batch["past_actions"][b].numpy(), past, atol=1e-5)
        np.testing.assert_array_equal(batch["past_action_mask"][b].numpy(), past_mask)
        np.testing.assert_array_equal(batch["action_mask"][b].numpy(), target_mask)
        np.testing.assert_allclose(batch["actions"][b][target_mask].numpy(), target[target_mask], atol=1e-5)
        obs_t = np.arange(t - K, t + 1)
        valid = obs_t >= 0
        np.testing.assert_array_equal(batch["obs_mask"][b].numpy(), valid)
        np.testing.assert_array_equal(batch["state"][b][valid].numpy(), ep.obs["state"][obs_t[valid]])


def test_labels_are_targets_and_executed_actions_are_history():
    dyn = parse_dynamics("additive:x:=0.25")
    ep = make_episodes(lengths=(10,), labels=True)[0]
    ds = WindowDataset([ep], dyn, history=2, horizon=3)
    w = ds.windows(np.array([5]), dyn.sample(np.random.default_rng(0), size=1))
    shift = np.array([0.25, 0, 0])
    np.testing.assert_allclose(w["past_actions"][0].numpy(), ep.actions[3:5] + shift, atol=1e-6)
    np.testing.assert_allclose(w["actions"][0].numpy(), ep.labels[5:8] + shift, atol=1e-6)


def test_history_before_the_episode_is_masked_and_zero_not_edge_copied():
    dyn = parse_dynamics("additive:x:=0.5")
    ep = make_episodes(lengths=(6,))[0]
    ds = WindowDataset([ep], dyn, history=3, horizon=4)
    w = ds.windows(np.array([0, 1, 4]), dyn.sample(np.random.default_rng(0), size=3))
    np.testing.assert_array_equal(w["obs_mask"].numpy(),
                                  [[0, 0, 0, 1], [0, 0, 1, 1], [1, 1, 1, 1]])
    np.testing.assert_array_equal(w["past_action_mask"].numpy(), [[0, 0, 0], [0, 0, 1], [1, 1, 1]])
    assert torch.all(w["past_actions"][0] == 0) and torch.all(w["state"][0, :3] == 0)
    np.testing.assert_allclose(w["past_actions"][1, 2].numpy(), ep.actions[0] + [0.5, 0, 0], atol=1e-6)
    # Steps 4, 5 exist; 6, 7 are past the end: kept out of the loss.
    np.testing.assert_array_equal(w["action_mask"][2].numpy(), [1, 1, 0, 0])
    assert w["action_mask"][0].all()


def test_reactive_history_has_no_action_tokens():
    ds = WindowDataset(make_episodes(), parse_dynamics("additive:x:U(-0.5,0.5)"), history=0, horizon=4)
    w = ds.sample_batch(np.random.default_rng(0), 16)
    assert w["past_actions"].shape == (16, 0, A) and w["past_action_mask"].shape == (16, 0)
    assert w["state"].shape == (16, 1, D) and w["obs_mask"].all()
    assert ds.obs_steps == 1 and ds.action_tokens == 0


def test_ablations_remove_exactly_what_they_name():
    eps = make_episodes(pixels=True)
    dyn = parse_dynamics("additive:x:U(-0.5,0.5)")
    keys = ("state", "pixels")
    full = WindowDataset(eps, dyn, 2, 4, keys)
    no_act = WindowDataset(eps, dyn, 2, 4, keys, drop_past_actions=True)
    no_obs = WindowDataset(eps, dyn, 2, 4, keys, drop_past_obs=True)
    index = np.arange(len(full))
    theta = dyn.sample(np.random.default_rng(3), size=len(index))
    f, a, o = (ds.windows(index, theta) for ds in (full, no_act, no_obs))
    assert a["past_actions"].shape[1] == 0 and o["past_actions"].shape[1] == 2
    assert a["state"].shape[1] == 3 and o["state"].shape[1] == 1 and o["pixels"].shape[1] == 1
    for k in ("state", "pixels", "obs_mask"):
        assert torch.equal(a[k], f[k])
        assert torch.equal(o[k], f[k][:, -1:])
    for k in ("past_actions", "past_action_mask"):
        assert torch.equal(o[k], f[k])
    for k in ("actions", "action_mask", "theta"):
        assert torch.equal(a[k], f[k]) and torch.equal(o[k], f[k])


def test_action_scale_multiplies_demo_actions_before_the_dynamics():
    ep = make_episodes(lengths=(8,))[0]
    dyn = parse_dynamics("additive:x:=0.5")
    theta = dyn.sample(np.random.default_rng(0), size=1)
    w = WindowDataset([ep], dyn, 1, 3, action_scale=5.0).windows(np.array([2]), theta)
    shift = np.array([0.5, 0, 0])  # the dynamics act in model units, after scaling
    np.testing.assert_allclose(w["actions"][0].numpy(), 5.0 * ep.actions[2:5] + shift, atol=1e-5)
    np.testing.assert_allclose(w["past_actions"][0].numpy(), 5.0 * ep.actions[1:2] + shift, atol=1e-5)
    np.testing.assert_array_equal(w["state"][0].numpy(), ep.obs["state"][1:3])  # observations unscaled


def test_no_dynamics_leaves_actions_as_demonstrated():
    eps = make_episodes()
    ds = WindowDataset(eps, parse_dynamics("none"), 1, 2)
    w = ds.windows(np.array([3]), np.zeros((1, 0)))
    np.testing.assert_allclose(w["actions"][0].numpy(), eps[0].actions[3:5])
    assert w["theta"].shape == (1, 0)


def test_reads_an_episode_file_and_gathers_pixels(tmp_path):
    eps = make_episodes(pixels=True)
    path = tmp_path / "demos.hdf5"
    with EpisodeWriter(path, task="toy", settings={}) as writer:
        for ep in eps:
            writer.add(ep)
    ds = WindowDataset(read_episodes(path), parse_dynamics("none"), 1, 2, obs_keys=("pixels",))
    assert len(ds) == sum(len(e) for e in eps)
    w = ds.windows(np.array([len(eps[0]) + 3]), np.zeros((1, 0)))  # episode 1, step 3
    assert w["pixels"].dtype == torch.uint8 and w["pixels"].shape == (1, 2, 6, 6, 3)
    np.testing.assert_array_equal(w["pixels"][0].numpy(), eps[1].obs["pixels"][2:4])
    assert "state" not in w


def test_bad_input_is_refused_with_a_clear_message():
    eps = make_episodes()
    with pytest.raises(KeyError, match="no observation 'pixels'"):
        WindowDataset(eps, parse_dynamics("none"), 1, 2, obs_keys=("pixels",))
    with pytest.raises(ValueError, match=r"acts on dims \(4,\)"):
        WindowDataset(eps, parse_dynamics("additive:4:U(-1,1)"), 1, 2)
    with pytest.raises(ValueError, match=r"acts on dims \(2, -1\)"):
        WindowDataset(eps, parse_dynamics(f"additive:{A - 1}+gripper:U(-1,1)"), 1, 2)
    with pytest.raises(ValueError, match="no episodes"):
        WindowDataset([], parse_dynamics("none"), 1, 2)


def test_a_gripper_dynamics_is_read_on_the_last_action_dimension():
    ds = WindowDataset(make_episodes(), parse_dynamics("affine:gripper:k=U(0.5,1.5),b=U(-0.5,0.5)"), 1, 2)
    theta = ds.dynamics.sample(np.random.default_rng(0), 2)
    coefficients = ds.coefficients(theta, np.zeros(2, dtype=np.int64))
    k, b = coefficients[:, :A], coefficients[:, A:]
    np.testing.assert_allclose(k[:, :-1], 1.0) and np.testing.assert_allclose(b[:, :-1], 0.0)
    np.testing.assert_allclose(k[:, -1], theta[:, 0], rtol=1e-6)
    np.testing.assert_allclose(b[:, -1], theta[:, 1], rtol=1e-6)
