"""The policy: no clamping, masks, causality, the runtime API, and that it really uses its history."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from icadapt.checkpoint import load_policy
from icadapt.data.episodes import Episode, EpisodeWriter
from icadapt.data.windows import WindowDataset
from icadapt.dynamics import parse_dynamics
from icadapt.policy import PRESETS, DiffusionPolicy, Normalizer, PolicyConfig
from icadapt.policy.sampling import X0_CLIP, denoise
from icadapt.training import TrainConfig, fit_normalizer, train

TINY = PolicyConfig(history=2, horizon=4, n_act=2, width=32, layers=2, heads=4, dropout=0.0, obs_encoder="state")


def reach_episodes(n: int, seed: int, T: int = 20, sigma: float = 0.1) -> list[Episode]:
    """A point reaching a goal: state (pos, goal), expert a = clip(0.3 (goal - pos)).

    Executed with injected noise (sigma) and labelled with the clean expert action, so that a
    window's theta shows only in (commanded action, observed displacement), not in
    (commanded action, expert action of the previous observation) (docs/self-delusion.md).
    """
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        pos, goal = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2)
        states, actions, labels = [], [], []
        for _ in range(T):
            label = np.clip(0.3 * (goal - pos), -0.3, 0.3)
            action = label + rng.normal(0, sigma, 2)
            states.append(np.r_[pos, goal])
            actions.append(action)
            labels.append(label)
            pos = pos + action
        out.append(Episode(actions=np.array(actions, np.float32), obs={"state": np.array(states, np.float32)},
                           rewards=np.zeros(T, np.float32), dones=np.eye(T, dtype=np.uint8)[-1],
                           labels=np.array(labels, np.float32)))
    return out


def write(path, episodes):
    with EpisodeWriter(path, task="toy/reach", settings={}) as writer:
        for ep in episodes:
            writer.add(ep)
    return path


def tiny_policy(config: PolicyConfig = TINY, seed: int = 0) -> tuple[DiffusionPolicy, WindowDataset]:
    torch.manual_seed(seed)
    ds = WindowDataset(reach_episodes(8, seed), parse_dynamics("additive:x:U(-0.5,0.5)"), config.history,
                       config.horizon, drop_past_actions=config.drop_past_actions, drop_past_obs=config.drop_past_obs,
                       action_scale=config.action_scale)
    norm = fit_normalizer(ds, np.random.default_rng(seed), 2000)
    return DiffusionPolicy(config, norm, 2, 4).eval(), ds


def test_normalizer_maps_the_fitted_range_to_unit_interval_and_never_clamps():
    actions = torch.tensor([[-1.5, 0.0], [1.5, 2.0], [0.2, 1.0]])
    norm = Normalizer.fit(actions)
    assert torch.allclose(norm.normalize("action", actions).amin(0), torch.tensor([-1.0, -1.0]))
    assert torch.allclose(norm.normalize("action", actions).amax(0), torch.tensor([1.0, 1.0]))
    far = torch.tensor([[4.5, -3.0]])  # three half-ranges beyond the fitted centre
    z = norm.normalize("action", far)
    assert torch.allclose(z, torch.tensor([[3.0, -4.0]]))
    assert torch.allclose(norm.unnormalize("action", z), far)
    const = Normalizer.fit(torch.tensor([[0.3], [0.3]]))  # a constant dim is centred, not blown up
    assert torch.allclose(const.normalize("action", torch.tensor([[1.3]])), torch.tensor([[1.0]]))


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_samplers_reach_a_command_beyond_the_training_range(sampler):
    """An oracle noise predictor for x0 = 3 (normalized) is followed to 3, not capped at 1."""
    policy, _ = tiny_policy(TINY.replace(sampler=sampler))
    far = torch.tensor([[[3.0, -4.0]]]).expand(2, 4, 2)
    assert float(far.abs().max()) < X0_CLIP
    alpha_bar = policy.sampler.alphas_cumprod

    def oracle(x, t):
        a = alpha_bar[t]
        return (x - a.sqrt() * far) / (1 - a).sqrt()

    steps = policy.config.num_train_timesteps if sampler == "ddpm" else policy.config.num_inference_steps
    out = denoise(policy.sampler, oracle, torch.randn(2, 4, 2), steps, torch.Generator().manual_seed(0))
    assert torch.allclose(out, far, atol=1e-3)
    command = policy.normalizer.unnormalize("action", out)
    assert torch.allclose(policy.normalizer.normalize("action", command), far, atol=1e-3)
    fitted_max = policy.normalizer.action_max
    assert bool((command[..., 0] > fitted_max[0] + 1.0).all())  # far outside what was trained on


@torch.no_grad()
def test_masked_history_slots_do_not_reach_the_output_and_real_ones_do():
    policy, ds = tiny_policy()
    batch = ds.windows(np.array([0, 1, 10]), np.zeros((3, 1)))  # steps 0, 1, 10 of episode 0
    inputs = policy.prepare_context(batch)
    noisy = torch.randn(3, 4, 2)
    step = torch.tensor([50, 50, 50])
    base = policy.denoiser(noisy, step, policy.denoiser.encode(inputs))
    poked = {k: v.clone() for k, v in inputs.items()}
    poked["state"][:, 0] += 5.0
    poked["past_actions"][:, 0] += 5.0
    out = policy.denoiser(noisy, step, policy.denoiser.encode(poked))
    assert torch.equal(out[:2], base[:2])  # slot 0 is before the start for steps 0 and 1
    assert float((out[2] - base[2]).abs().max()) > 1e-6  # at step 10 it is real (small: weights are at init)


@torch.no_grad()
def test_causal_action_tokens_do_not_see_later_ones():
    policy, ds = tiny_policy()
    ctx = policy.denoiser.encode(policy.prepare_context(ds.windows(np.array([5]), np.zeros((1, 1)))))
    noisy = torch.randn(1, 4, 2)
    later = noisy.clone()
    later[:, 2:] += 3.0
    step = torch.tensor([10])
    a, b = policy.denoiser(noisy, step, ctx), policy.denoiser(later, step, ctx)
    assert torch.allclose(a[:, :2], b[:, :2], atol=1e-6) and not torch.allclose(a[:, 2:], b[:, 2:])


def test_select_action_keeps_its_own_commands_and_predicts_only_empty_queues(monkeypatch):
    policy, _ = tiny_policy(TINY.replace(action_scale=2.0))
    seen = []
    original = policy.predict_chunk

    def recording(context, generator=None):
        chunk = original(context, generator)
        seen.append(({k: v.clone() for k, v in context.items()}, chunk))
        return chunk

    monkeypatch.setattr(policy, "predict_chunk", recording)
    rng = np.random.default_rng(0)
    gen = torch.Generator().manual_seed(0)
    obs = [{"state": rng.normal(size=(3, 4)).astype(np.float32)} for _ in range(6)]
    returned = [policy.select_action(o, gen) for o in obs[:3]]
    assert all(a.shape == (3, 2) and a.dtype == np.float32 for a in returned)
    assert [c[0]["obs_mask"].shape[0] for c in seen] == [3, 3]  # steps 0 and 2 start chunks (n_act 2)
    ctx, first_chunk = seen[0]
    assert ctx["obs_mask"].tolist() == [[False, False, True]] * 3 and not ctx["past_action_mask"].any()
    np.testing.assert_allclose(returned[0], first_chunk[:, 0].numpy() / 2.0, rtol=1e-6)  # env units = model / s
    np.testing.assert_allclose(returned[1], first_chunk[:, 1].numpy() / 2.0, rtol=1e-6)
    ctx2 = seen[1][0]
    # At step 2 the history holds obs 0..2 and the policy's own commands 0..1, in model units.
    np.testing.assert_allclose(ctx2["state"].numpy(), np.stack([o["state"] for o in obs[:3]], 1))
    np.testing.assert_allclose(ctx2["past_actions"].numpy(), 2.0 * np.stack(returned[:2], 1), rtol=1e-6)
    assert ctx2["past_action_mask"].all() and ctx2["obs_mask"].all()

    policy.reset([1])  # slot 1 starts over: only it predicts at the next step
    policy.select_action(obs[3], gen)
    ctx3 = seen[2][0]
    assert ctx3["obs_mask"].shape[0] == 1
    assert ctx3["obs_mask"].tolist() == [[False, False, True]] and not ctx3["past_action_mask"].any()
    policy.select_action(obs[4], gen)
    assert [c[0]["obs_mask"].shape[0] for c in seen] == [3, 3, 1, 2]  # slots 0 and 2 run out at step 4
    with pytest.raises(ValueError, match="call reset"):
        policy.select_action({"state": np.zeros((5, 4), np.float32)})
    policy.reset()
    assert policy.select_action({"state": np.zeros((5, 4), np.float32)}).shape == (5, 2)


def test_command_units_model_sends_the_scaled_commands_undivided_and_keeps_the_same_history():
    rng = np.random.default_rng(0)
    obs = [{"state": rng.normal(size=(2, 4)).astype(np.float32)} for _ in range(3)]
    runs = {}
    for units in ("env", "model"):
        policy, _ = tiny_policy(TINY.replace(action_scale=5.0))
        policy.set_inference(command_units=units)
        gen = torch.Generator().manual_seed(0)
        runs[units] = [policy.select_action(o, gen) for o in obs]
    # The same seeded chunks: the model's commands are 5x the env-unit ones, step for step.
    for env, model in zip(runs["env"], runs["model"]):
        np.testing.assert_allclose(model, 5.0 * env, rtol=1e-5)
    with pytest.raises(ValueError, match="command_units"):
        TINY.replace(command_units="metres")


@pytest.mark.parametrize("config, starts, left_after_reset", [
    (TINY.replace(history=4, horizon=8, n_act=4, n_act_warmup=1), [0, 1, 2, 3, 4, 8], 0),
    (TINY.replace(history=4, horizon=8, n_act=4, n_act_warmup=3), [0, 3, 6, 10], 2),
    (TINY.replace(history=4, horizon=8, n_act=4), [0, 4, 8], 3),
    (TINY.replace(history=0, horizon=8, n_act=4, n_act_warmup=1), [0, 4, 8], 3),  # no history to wait for
], ids=["warmup-1", "warmup-3", "no-warmup", "reactive"])
def test_a_short_history_replans_after_n_act_warmup_actions_then_after_n_act(monkeypatch, config, starts,
                                                                              left_after_reset):
    policy, _ = tiny_policy(config)
    steps, original = [], policy.predict_chunk
    monkeypatch.setattr(policy, "predict_chunk", lambda ctx, gen=None: (steps.append(t), original(ctx, gen))[1])
    rng = np.random.default_rng(0)
    for t in range(11):
        policy.select_action({"state": rng.normal(size=(2, 4)).astype(np.float32)})
    assert steps == starts
    policy.reset([0])  # a slot that starts over waits for its history again
    policy.select_action({"state": rng.normal(size=(2, 4)).astype(np.float32)})
    assert policy._buffer.queue_left[0].item() == left_after_reset


@pytest.mark.parametrize("config", [TINY.replace(history=0), TINY.replace(drop_past_actions=True),
                                    TINY.replace(drop_past_obs=True)], ids=["reactive", "no-actions", "no-obs"])
def test_reactive_and_ablated_policies_run_the_same_path_and_are_deterministic(config):
    policy, ds = tiny_policy(config)
    loss, info = policy.train()(ds.sample_batch(np.random.default_rng(0), 8))
    assert torch.isfinite(loss) and info["loss"].item() == pytest.approx(loss.item())
    policy.eval()
    obs = [{"state": np.random.default_rng(i).normal(size=(2, 4)).astype(np.float32)} for i in range(5)]
    runs = []
    for _ in range(2):
        policy.reset()
        gen = torch.Generator().manual_seed(7)
        runs.append(np.stack([policy.select_action(o, gen) for o in obs]))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert policy._buffer.actions.shape[1] == config.action_tokens
    assert policy._buffer.obs["state"].shape[1] == config.obs_steps


def test_a_seeded_episode_samples_the_same_noise_whatever_the_other_slots_do():
    policy, _ = tiny_policy()
    same = {"state": np.ones((2, 4), np.float32)}

    def first_actions(seeds, draws_before=0):
        policy.reset()
        torch.randn(draws_before)  # whatever consumed torch's global generator before this episode
        for slot, seed in enumerate(seeds):
            policy.reset([slot])
            policy.seed_episode(slot, seed)
        return policy.select_action(same)

    a, b = first_actions([3, 5]), first_actions([5, 3], draws_before=17)
    np.testing.assert_array_equal(a[0], b[1])
    np.testing.assert_array_equal(a[1], b[0])
    assert not np.array_equal(a[0], a[1])
    policy.reset([0])  # a new episode without a seed draws from the global generator again
    assert 0 not in policy._episode_noise and 1 in policy._episode_noise


def test_presets_build_and_validate():
    norm = Normalizer.fit(torch.randn(10, 4), torch.randn(10, 9))
    for name, preset in PRESETS.items():
        policy = DiffusionPolicy(preset, norm, 4, 9, image_shape=(64, 64, 3))
        assert policy.config.obs_steps == preset.history + 1, name
        assert preset.uses_pixels
    cfg = PRESETS["paper"]
    assert (cfg.layers, cfg.heads, cfg.width, cfg.horizon, cfg.n_act) == (8, 4, 256, 16, 8)
    with pytest.raises(ValueError, match="PolicyConfig.n_act"):
        PolicyConfig(horizon=4, n_act=5)
    with pytest.raises(ValueError, match="PolicyConfig.sampler"):
        PolicyConfig(sampler="euler")


def test_image_policy_trains_and_selects_actions():
    rng = np.random.default_rng(0)
    eps = []
    for _ in range(2):
        T = 6
        eps.append(Episode(actions=rng.uniform(-1, 1, (T, 2)).astype(np.float32),
                           obs={"pixels": rng.integers(0, 256, (T, 20, 20, 3), dtype=np.uint8)},
                           rewards=np.zeros(T, np.float32), dones=np.zeros(T, np.uint8)))
    config = TINY.replace(obs_encoder="conv")
    ds = WindowDataset(eps, parse_dynamics("additive:x:U(-0.5,0.5)"), config.history, config.horizon, ("pixels",))
    policy = DiffusionPolicy(config, fit_normalizer(ds, rng, 100), 2, None, (20, 20, 3))
    loss, _ = policy.train()(ds.sample_batch(rng, 4))
    loss.backward()
    assert torch.isfinite(loss)
    policy.eval()
    a = policy.select_action({"pixels": rng.integers(0, 256, (3, 20, 20, 3), dtype=np.uint8)})
    assert a.shape == (3, 2) and np.isfinite(a).all()


def test_the_observation_token_shows_only_the_state_dims_asked_for():
    from icadapt.policy.encoders import ObsEncoder

    torch.manual_seed(0)
    config = TINY.replace(obs_encoder="conv", pixels_with_state=True, state_dims=(0, 1))
    encoder = ObsEncoder(config, state_dim=4, image_shape=(20, 20, 3)).eval()
    pixels = torch.randint(0, 256, (2, 1, 20, 20, 3), dtype=torch.uint8)
    state = torch.randn(2, 1, 4)
    moved_object = state.clone()
    moved_object[..., 2:] += 5.0  # an entry the token must not show (an object's pose, beside an image)
    moved_robot = state.clone()
    moved_robot[..., 0] += 5.0
    token, _ = encoder({"pixels": pixels, "state": state})
    assert torch.equal(token, encoder({"pixels": pixels, "state": moved_object})[0])
    assert not torch.allclose(token, encoder({"pixels": pixels, "state": moved_robot})[0])
    with pytest.raises(ValueError, match=r"state_dims \(0, 1\) \(set by --obs-state proprio\) index past the state's 1 entries"):
        ObsEncoder(config, state_dim=1, image_shape=(20, 20, 3))
    with pytest.raises(ValueError, match="PolicyConfig.state_dims must be distinct state indices"):
        PolicyConfig(state_dims=(1, 1))


def test_only_the_newest_image_steps_are_encoded_from_their_pixels():
    from icadapt.policy.encoders import ObsEncoder

    torch.manual_seed(0)
    config = TINY.replace(history=3, obs_encoder="conv", pixels_with_state=True, image_steps=1)
    encoder = ObsEncoder(config, state_dim=4, image_shape=(20, 20, 3)).eval()
    pixels = torch.randint(0, 256, (2, 4, 20, 20, 3), dtype=torch.uint8)
    state = torch.randn(2, 4, 4)
    token, _ = encoder({"pixels": pixels, "state": state})
    older = pixels.clone()
    older[:, :3] = 255 - older[:, :3]
    newest = pixels.clone()
    newest[:, 3] = 255 - newest[:, 3]
    assert torch.equal(token, encoder({"pixels": older, "state": state})[0])  # older frames are never read
    changed, _ = encoder({"pixels": newest, "state": state})
    assert torch.equal(changed[:, :3], token[:, :3]) and not torch.allclose(changed[:, 3], token[:, 3])
    moved = state.clone()
    moved[:, 0] += 5.0
    assert not torch.allclose(encoder({"pixels": pixels, "state": moved})[0][:, 0], token[:, 0])  # their state is
    every = ObsEncoder(config.replace(image_steps=0), state_dim=4, image_shape=(20, 20, 3)).eval()
    assert "no_image" not in dict(every.named_parameters())  # a config without image_steps keeps its weights' layout
    with pytest.raises(ValueError, match="PolicyConfig.image_steps must be an int >= 0"):
        PolicyConfig(image_steps=-1)


def square_episodes(n: int, T: int, size: int, rng: np.random.Generator) -> list[Episode]:
    """Frames with one bright 3x3 square somewhere, the state its position: what an image shows of an object."""
    out = []
    for _ in range(n):
        where = rng.integers(0, size - 3, (T, 2))
        pixels = np.zeros((T, size, size, 3), np.uint8)
        for t, (y, x) in enumerate(where):
            pixels[t, y:y + 3, x:x + 3] = 255
        out.append(Episode(actions=rng.uniform(-1, 1, (T, 2)).astype(np.float32),
                           obs={"pixels": pixels, "state": where.astype(np.float32)},
                           rewards=np.zeros(T, np.float32), dones=np.zeros(T, np.uint8)))
    return out


def test_the_image_state_loss_teaches_the_encoder_where_an_object_is():
    rng = np.random.default_rng(0)
    config = TINY.replace(history=1, obs_encoder="conv", pixels_with_state=True, state_dims=(0,), crop_ratio=1.0,
                          image_state_weight=1.0)
    ds = WindowDataset(square_episodes(8, 8, 16, rng), parse_dynamics("none"), config.history, config.horizon,
                       ("state", "pixels"))
    torch.manual_seed(0)
    policy = DiffusionPolicy(config, fit_normalizer(ds, rng, 200), 2, 2, (16, 16, 3)).train()
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)
    batch = ds.sample_batch(rng, 32)
    first = policy(batch)[1]["image_state_loss"].item()
    for _ in range(150):
        loss, parts = policy(ds.sample_batch(rng, 32))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    # The square's position, a state entry the token never shows, is read from the pixels alone.
    assert policy(batch)[1]["image_state_loss"].item() < 0.2 * first
    plain = DiffusionPolicy(config.replace(image_state_weight=0.0), policy.normalizer, 2, 2, (16, 16, 3))
    assert "image_state_loss" not in plain(batch)[1]
    assert not any("image_state" in k for k in plain.state_dict())  # a config without it keeps its weights' layout
    with pytest.raises(ValueError, match="image_state_weight must be 0 unless the policy reads images beside"):
        TINY.replace(image_state_weight=1.0)


@pytest.mark.slow
def test_history_lets_the_policy_read_theta_that_a_reactive_policy_cannot(tmp_path):
    """The paper's claim in miniature: the right x action is a + eps, and eps shows only in history."""
    data = write(tmp_path / "reach.hdf5", reach_episodes(64, seed=0))
    base = PolicyConfig(horizon=4, n_act=2, width=64, layers=2, heads=4, dropout=0.0, cond_layers=1,
                        obs_encoder="state")
    test_set = reach_episodes(32, seed=1)
    errors = {}
    for k in (1, 0):
        cfg = TrainConfig(data=str(data), out=str(tmp_path / f"k{k}"), history=k, history_encoding="actions",
                          compensation="learned", steps=600, batch_size=128,
                          lr=3e-3, warmup_steps=50, checkpoint_every=600, log_every=100, seed=0,
                          normalizer_windows=5000)
        policy = load_policy(train(cfg, base))
        ds = WindowDataset(test_set, parse_dynamics("additive:x:U(-0.5,0.5)"), k, 4)
        batch = ds.sample_batch(np.random.default_rng(5), 512)
        chunk = policy.predict_chunk(batch, torch.Generator().manual_seed(0))
        full = batch["step"] >= 1
        errors[k] = {d: float((chunk[full, 0, d] - batch["actions"][full, 0, d]).abs().mean()) for d in (0, 1)}
    # Both learnt the task itself (y carries no theta) ...
    assert errors[0][1] < 0.08 and errors[1][1] < 0.08, errors
    # ... but only the history model knows eps: a reactive one is off by E|eps| = 0.25 on x.
    assert errors[0][0] > 0.2, errors
    assert errors[1][0] < 0.35 * errors[0][0], errors
