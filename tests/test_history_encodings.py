"""The history encodings that keep a policy from deluding itself (docs/self-delusion.md)."""

import numpy as np
import pytest
import torch

from icadapt.data.episodes import Episode
from icadapt.data.windows import WindowDataset
from icadapt.dynamics import parse_dynamics
from icadapt.errors import StateError
from icadapt.policy import DiffusionPolicy, PolicyConfig
from icadapt.policy.denoiser import FIT_MEMORY
from icadapt.training import calibration_windows, fit_normalizer


def toy_dataset(dynamics: str = "additive:x:U(-0.5,0.5)") -> WindowDataset:
    """Point-mass episodes: the state is the position, each action moves it by 1 cm per unit."""
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(8):
        a = rng.uniform(-1, 1, size=(30, 2)).astype(np.float32)
        pos = np.concatenate([np.zeros((1, 2)), np.cumsum(a, 0)[:-1] * 0.01]).astype(np.float32)
        episodes.append(Episode(actions=a, obs={"state": pos}, rewards=np.zeros(30, np.float32), dones=np.arange(30) == 29))
    return WindowDataset(episodes, parse_dynamics(dynamics), history=3, horizon=2)


def fit(policy: DiffusionPolicy, dataset: WindowDataset, rng: np.random.Generator, steps: int) -> dict:
    """``steps`` Adam steps on batches of 128 windows; the last step's loss parts."""
    optim = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(steps):
        loss, parts = policy(dataset.sample_batch(rng, 128))
        optim.zero_grad()
        loss.backward()
        optim.step()
    return parts


def test_the_estimator_encoding_reads_eps_from_transitions_alone():
    """The estimator sees only (command, state change) pairs; on toy transitions it learns eps."""
    rng = np.random.default_rng(0)
    dataset = toy_dataset()
    cfg = PolicyConfig(history=3, horizon=2, n_act=1, width=32, layers=1, heads=2, obs_encoder="state",
                       history_encoding="estimator", dropout=0.0)
    policy = DiffusionPolicy(cfg, fit_normalizer(dataset, rng, 2000), action_dim=2, state_dim=2)
    parts = fit(policy, dataset, rng, 300)
    batch = dataset.windows(np.arange(5, 240, 8)[:30], np.linspace(-0.5, 0.5, 30)[:, None])
    estimate = policy.eval().estimate_dynamics(batch)
    b_x = estimate[:, 2].numpy()  # [k-1 (2 dims), b (2 dims)]: executed = commanded - eps, so b = -eps
    assert np.corrcoef(b_x, -np.linspace(-0.5, 0.5, 30))[0, 1] > 0.95
    assert float(parts["theta_loss"]) < 0.01

    # Calibrated on windows, the run-time estimate follows theta with slope 1, its bias is bounded at twice
    # the training range, and is exactly nominal on every dimension training never perturbed.
    with torch.no_grad():
        policy.calibrate_estimator(calibration_windows(dataset, rng, 1024))
    check = calibration_windows(dataset, np.random.default_rng(7), 1024)
    estimate = policy.estimate_dynamics(check).numpy()
    truth = check["coefficients"][:, 2].numpy()
    assert np.polyfit(truth, estimate[:, 2], 1)[0] == pytest.approx(1.0, abs=0.1)
    assert policy.estimate_bound[2].item() == pytest.approx(1.0, abs=0.01)
    assert np.all(estimate[:, [0, 1, 3]] == 0.0)
    far = check["past_actions"].clone()
    far[..., 0] += 50.0  # commands nothing in training came near
    assert np.abs(policy.estimate_dynamics({**check, "past_actions": far}).numpy()[:, 2]).max() <= 1.0 + 1e-6


def test_a_gain_estimate_is_bounded_at_the_trained_range_and_a_bias_at_twice_it():
    """A gain read below the trained range divides every command by it (docs/design-notes.md#estimator-bound)."""
    rng = np.random.default_rng(3)
    dataset = toy_dataset("affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)")
    cfg = PolicyConfig(history=3, horizon=2, n_act=1, width=32, layers=1, heads=2, obs_encoder="state",
                       history_encoding="estimator")
    policy = DiffusionPolicy(cfg, fit_normalizer(dataset, rng, 500), action_dim=2, state_dim=2).eval()
    windows = calibration_windows(dataset, rng, 1024)
    with torch.no_grad():
        policy.calibrate_estimator(windows)
        head = policy.denoiser.estimator_head[-1]
        head.bias.copy_(torch.tensor([-50.0, 0.0, 50.0, 0.0]))  # a read-out far below k = 0.5 and above b = 0.5
        estimate = policy.estimate_dynamics(windows).numpy()
    bound = policy.estimate_bound.numpy()  # [k - 1 on x, on y, b on x, on y]
    assert bound[0] == pytest.approx(0.5, abs=0.01)
    assert bound[2] == pytest.approx(1.0, abs=0.01)
    assert bound[1] == bound[3] == 0.0
    np.testing.assert_allclose(estimate[:, 0], -bound[0])
    np.testing.assert_allclose(estimate[:, 2], bound[2])


def test_transition_tokens_show_only_the_chosen_state_entries():
    dataset = toy_dataset()
    rng = np.random.default_rng(2)
    cfg = PolicyConfig(history=3, horizon=2, n_act=1, width=32, layers=1, heads=2, obs_encoder="state",
                       history_encoding="estimator", transition_steps=2, transition_dims=(0,))
    policy = DiffusionPolicy(cfg, fit_normalizer(dataset, rng, 500), action_dim=2, state_dim=2).eval()
    batch = dataset.windows(np.arange(10, 20), np.zeros((10, 1)))
    moved = batch["state"].clone()
    moved[..., 1] += torch.linspace(0, 1, moved.shape[1])  # changes of state entry 1 only
    with torch.no_grad():
        torch.testing.assert_close(policy.estimate_dynamics({**batch, "state": moved}), policy.estimate_dynamics(batch))
    with pytest.raises(ValueError, match="transition_dims"):
        PolicyConfig(history=3, obs_encoder="state", history_encoding="estimator", transition_dims=(0, 0))
    with pytest.raises(ValueError, match="index past"):
        DiffusionPolicy(cfg.replace(transition_dims=(5,)), fit_normalizer(dataset, rng, 500), action_dim=2, state_dim=2)



def test_inverse_compensation_inverts_the_estimated_dynamics():
    dataset = toy_dataset()
    rng = np.random.default_rng(1)
    cfg = PolicyConfig(history=3, horizon=2, n_act=1, width=32, layers=1, heads=2, obs_encoder="state",
                       history_encoding="estimator", compensation="inverse")
    policy = DiffusionPolicy(cfg, fit_normalizer(dataset, rng, 500), action_dim=2, state_dim=2).eval()
    head = policy.denoiser.estimator_head[-1]
    batch = dataset.windows(np.arange(10, 20), np.zeros((10, 1)))
    with torch.no_grad():
        head.weight.zero_()
        head.bias.zero_()
        nominal = policy.predict_chunk(batch, torch.Generator().manual_seed(0))
        head.bias.copy_(torch.tensor([0.5, 0.0, -0.3, 0.0]))  # k_x = 1.5, b_x = -0.3
        compensated = policy.predict_chunk(batch, torch.Generator().manual_seed(0))
    torch.testing.assert_close(compensated[..., 0], (nominal[..., 0] + 0.3) / 1.5)
    torch.testing.assert_close(compensated[..., 1], nominal[..., 1])


def test_history_encodings_are_validated():
    with pytest.raises(ValueError, match="history_encoding"):
        PolicyConfig(history=0, obs_encoder="state", history_encoding="estimator")
    with pytest.raises(ValueError, match="history_encoding"):
        PolicyConfig(history=2, obs_encoder="state", history_encoding="transitions", drop_past_obs=True)
    with pytest.raises(ValueError, match="compensation"):
        PolicyConfig(history=2, obs_encoder="state", compensation="inverse")


def test_ridge_affine_fit_recovers_gain_and_bias_and_falls_back_to_the_prior():
    from icadapt.policy.denoiser import ridge_affine_fit

    gen = torch.Generator().manual_seed(0)
    command = torch.rand((3, 8, 2), generator=gen) * 2 - 1
    k, b = torch.tensor([0.5, 1.4]), torch.tensor([0.3, -0.2])
    valid = torch.ones(3, 8, dtype=torch.bool)
    valid[1, :5] = False  # three transitions still determine two numbers
    fit = ridge_affine_fit(command, k * command + b, valid, torch.full((2,), 1e-6))
    torch.testing.assert_close(fit, torch.cat([k - 1, b]).expand(3, -1), atol=1e-4, rtol=0)
    valid[2] = False
    assert ridge_affine_fit(command, k * command + b, valid, torch.ones(2))[2].abs().max() == 0.0
    # One repeated command cannot tell gain from bias: the ridge splits the residual between them.
    same = torch.full((1, 8, 1), 0.5)
    fit = ridge_affine_fit(same, 0.5 * same, torch.ones(1, 8, dtype=torch.bool), torch.ones(1))
    assert fit[0, 0] < 0 and fit[0, 1] < 0 and float(0.5 * fit[0, 0] + fit[0, 1]) == pytest.approx(-0.25, abs=0.03)


def test_a_fit_memory_of_earlier_transitions_adds_up_to_the_fit_over_all_of_them():
    from icadapt.policy.denoiser import affine_fit_sums, ridge_affine_fit

    gen = torch.Generator().manual_seed(1)
    command = torch.rand((2, 12, 3), generator=gen) * 2 - 1
    executed = 0.6 * command + 0.2 + 0.05 * torch.randn((2, 12, 3), generator=gen)
    valid = torch.ones(2, 12, dtype=torch.bool)
    valid[1, 9] = False
    ridge = torch.tensor([0.1, 1.0, 3.0])
    whole = ridge_affine_fit(command, executed, valid, ridge)
    memory = affine_fit_sums(command[:, :7], executed[:, :7], valid[:, :7])
    torch.testing.assert_close(ridge_affine_fit(command[:, 7:], executed[:, 7:], valid[:, 7:], ridge, memory), whole)
    assert not torch.allclose(ridge_affine_fit(command[:, 7:], executed[:, 7:], valid[:, 7:], ridge), whole)
    # Read as 4 transitions' worth, the 12 (11) weigh against the ridge as if it were 3 (2.75) times stronger.
    counts = valid.sum(1, keepdim=True).float()
    torch.testing.assert_close(ridge_affine_fit(command, executed, valid, ridge, evidence=4.0),
                               ridge_affine_fit(command, executed, valid, ridge * counts / 4.0))
    torch.testing.assert_close(ridge_affine_fit(command, executed, valid, ridge, evidence=12.0), whole)


def _point_mass_rollout(policy: DiffusionPolicy, steps: int, gain: float = 0.5, bias: float = 0.1):
    """``policy`` acting on two point masses whose x executes ``gain * c + bias``: the states it saw
    ``(2, steps, 2)``, its commands ``(2, steps, 2)`` and its ``current_estimate`` after each step."""
    torch.manual_seed(0)
    pos = np.zeros((2, 2), np.float32)
    states, commands, estimates = [], [], []
    for _ in range(steps):
        states.append(pos.copy())
        command = policy.select_action({"state": pos})
        estimates.append(policy.current_estimate())
        commands.append(command)
        executed = command.copy()
        executed[:, 0] = gain * command[:, 0] + bias
        pos = pos + 0.01 * executed
    return np.stack(states, 1), np.stack(commands, 1), np.stack(estimates, 1)


def _window(states: np.ndarray, commands: np.ndarray, t: int, k: int) -> dict[str, torch.Tensor]:
    """The context at step ``t`` with ``k`` past commands: o[t-k..t] and c[t-k..t-1], masked before step 0."""
    n, d = states.shape[0], states.shape[2]
    state, obs_mask = np.zeros((n, k + 1, d), np.float32), np.zeros((n, k + 1), bool)
    past, past_mask = np.zeros((n, k, commands.shape[2]), np.float32), np.zeros((n, k), bool)
    for j in range(k + 1):
        if t - k + j >= 0:
            state[:, j], obs_mask[:, j] = states[:, t - k + j], True
        if j < k and t - k + j >= 0:
            past[:, j], past_mask[:, j] = commands[:, t - k + j], True
    return {"state": torch.as_tensor(state), "obs_mask": torch.as_tensor(obs_mask),
            "past_actions": torch.as_tensor(past), "past_action_mask": torch.as_tensor(past_mask)}


def _least_squares_policy(**changes) -> DiffusionPolicy:
    dataset = toy_dataset("affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)")
    torch.manual_seed(0)
    cfg = PolicyConfig(history=3, horizon=2, n_act=1, width=32, layers=1, heads=2, obs_encoder="state",
                       num_inference_steps=2, history_encoding="estimator", estimator="least-squares",
                       compensation="inverse", **changes)
    return DiffusionPolicy(cfg, fit_normalizer(dataset, np.random.default_rng(0), 500), action_dim=2,
                           state_dim=2).eval()


def test_the_current_estimate_is_the_one_the_policy_acted_on():
    """After select_action at step t, the estimate reads o[t-K..t] with c[t-K..t-1]: the commands
    paired with the state changes they produced, not shifted onto the next ones."""
    policy = _least_squares_policy()
    states, commands, estimates = _point_mass_rollout(policy, 8)
    for t in range(8):
        expected = policy.estimate_dynamics(_window(states, commands, t, 3)).numpy()
        np.testing.assert_allclose(estimates[:, t], expected, atol=1e-6)
    policy.reset([0])
    with pytest.raises(StateError, match="select_action first"):
        policy.current_estimate()


@pytest.mark.parametrize("transition_steps", [1, 2])
def test_an_episode_memory_fits_every_transition_since_the_episode_began(transition_steps):
    steps = 10
    policy = _least_squares_policy(estimator_memory="episode", transition_steps=transition_steps)
    states, commands, estimates = _point_mass_rollout(policy, steps)
    none_older = torch.zeros(2, 5, 2)
    for t in range(steps):
        # The denoiser's context stays K = 3 steps long; the estimator's fit reads all t transitions, as
        # K transitions' worth of evidence (a fit memory, even an empty one, says so).
        expected = policy.estimate_dynamics({**_window(states, commands, t, max(t, 1)), FIT_MEMORY: none_older}).numpy()
        np.testing.assert_allclose(estimates[:, t], expected, atol=1e-5)
    windowed = policy.estimate_dynamics(_window(states, commands, steps - 1, 3)).numpy()
    assert np.abs(estimates[:, -1] - windowed).max() > 1e-3
    # A reset forgets the memory: the same episode again gives the same estimates.
    policy.reset()
    np.testing.assert_allclose(_point_mass_rollout(policy, steps)[2], estimates, atol=1e-6)


def test_only_a_least_squares_estimator_has_an_episode_memory():
    with pytest.raises(ValueError, match="estimator_memory"):
        PolicyConfig(history=2, obs_encoder="state", history_encoding="estimator", estimator_memory="episode")
    with pytest.raises(ValueError, match="estimator_memory"):
        PolicyConfig(history=2, obs_encoder="state", history_encoding="estimator", estimator="least-squares",
                     estimator_memory="all")
    policy = _least_squares_policy()
    policy.set_inference(estimator_memory="episode")
    assert policy.config.estimator_memory == "episode"


def test_the_least_squares_estimator_needs_the_estimator_encoding():
    with pytest.raises(ValueError, match="estimator"):
        PolicyConfig(history=2, obs_encoder="state", estimator="least-squares")
    with pytest.raises(ValueError, match="estimator"):
        PolicyConfig(history=2, obs_encoder="state", history_encoding="estimator", estimator="kalman")



def test_the_least_squares_estimator_tells_gain_from_bias():
    """Trained on toy transitions under k * a + b, the closed-form fit reads k as well as b (on these
    windows the DeepSets estimator, trained alike, reached a correlation of 0.42 with k and 0.88 with b)."""
    rng = np.random.default_rng(0)
    dataset = toy_dataset("affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)")
    torch.manual_seed(0)
    cfg = PolicyConfig(history=3, horizon=2, n_act=1, width=32, layers=1, heads=2, obs_encoder="state", dropout=0.0,
                       history_encoding="estimator", estimator="least-squares", compensation="inverse")
    policy = DiffusionPolicy(cfg, fit_normalizer(dataset, rng, 2000), action_dim=2, state_dim=2)
    fit(policy, dataset, rng, 400)
    theta = np.stack([np.linspace(0.5, 1.5, 40), np.random.default_rng(3).uniform(-0.5, 0.5, 40)], 1)
    estimate = policy.eval().estimate_dynamics(dataset.windows(np.arange(5, 205, 5), theta)).numpy()
    assert np.corrcoef(estimate[:, 0], theta[:, 0])[0, 1] > 0.7  # [k - 1 (2 dims), b (2 dims)]
    assert np.corrcoef(estimate[:, 2], theta[:, 1])[0, 1] > 0.85
    # The read-out is an inverse-dynamics model in its own right: online least squares on it reads both too.
    policy.set_inference(estimator_fit="direct")
    direct = policy.estimate_dynamics(dataset.windows(np.arange(5, 205, 5), theta)).numpy()
    assert np.corrcoef(direct[:, 0], theta[:, 0])[0, 1] > 0.7
    assert np.corrcoef(direct[:, 2], theta[:, 1])[0, 1] > 0.85


def _explicit_fit(command: np.ndarray, executed: np.ndarray, prior: float) -> tuple[float, float]:
    """The (k, b) minimizing sum (e - k c - b)^2 + prior ((k - 1)^2 + b^2), as an augmented least-squares problem."""
    rows = np.concatenate([np.stack([command, np.ones_like(command)], 1), np.sqrt(prior) * np.eye(2)])
    target = np.concatenate([executed, np.sqrt(prior) * np.array([1.0, 0.0])])
    return tuple(np.linalg.lstsq(rows, target, rcond=None)[0])


def test_the_direct_fit_is_online_least_squares_on_the_read_out_over_the_episode():
    """With ``estimator_fit="direct"`` and an episode memory, the estimate after step t is the explicit
    adapter's fit (prior 1 at k = 1, b = 0) of every executed action read since the episode began on its
    command, in action units, each dimension leaving out the steps read at the action bound."""
    from icadapt.policy.policy import ACTION_BOUND, DIRECT_PRIOR

    steps = 10
    policy = _least_squares_policy(estimator_fit="direct", estimator_memory="episode")
    states, commands, estimates = _point_mass_rollout(policy, steps, gain=0.5, bias=0.3)
    for t in range(1, steps):
        inputs = policy.prepare_context(_window(states, commands, t, t))
        command, executed, valid = (x.detach().numpy() for x in policy.denoiser.read_transitions(inputs))
        command = policy.normalizer.unnormalize("action", torch.as_tensor(command)).numpy()
        executed = policy.normalizer.unnormalize("action", torch.as_tensor(executed)).numpy()
        for slot in range(2):
            for dim in range(2):
                keep = valid[slot] & (np.abs(executed[slot, :, dim]) < ACTION_BOUND)
                k, b = _explicit_fit(command[slot, keep, dim], executed[slot, keep, dim], DIRECT_PRIOR)
                np.testing.assert_allclose(estimates[slot, t, [dim, 2 + dim]], [k - 1.0, b], atol=1e-4)


def test_the_direct_fit_leaves_a_step_read_at_the_bound_out_of_that_dimension_only():
    policy = _least_squares_policy(estimator_fit="direct")
    states, commands, _ = _point_mass_rollout(policy, 5)
    inputs = policy.prepare_context(_window(states, commands, 4, 3))
    inside = policy._direct_sums(inputs).detach()
    read = policy.denoiser.read_executed
    at_bound = policy.normalizer.normalize("action", torch.tensor([1.0, 0.0]))[0]

    def clipped_first_x(pairs):
        executed = read(pairs).clone()
        executed[:, 0, 0] = at_bound
        return executed

    policy.denoiser.read_executed = clipped_first_x
    counts = policy._direct_sums(inputs)[:, 0].detach()
    np.testing.assert_array_equal(counts.numpy(), inside[:, 0].numpy() - np.array([[1.0, 0.0], [1.0, 0.0]]))


def test_the_direct_fit_changes_the_inversion_and_not_the_nominal_chunk():
    """The denoiser samples the same nominal chunk whichever fit inverts it: ``k c + b`` agrees."""
    policy = _least_squares_policy()
    states, commands, _ = _point_mass_rollout(policy, 6)
    context = _window(states, commands, 5, 3)
    nominal = []
    for fit in ("learned", "direct"):
        policy.set_inference(estimator_fit=fit)
        estimate = policy.estimate_dynamics(context)
        chunk = policy.predict_chunk(context, torch.Generator().manual_seed(0))
        k, b = 1.0 + estimate[:, None, :2], estimate[:, None, 2:]
        nominal.append(chunk * k.clamp(min=0.2) + b)
    assert (policy.estimate_dynamics(context) - estimate).abs().max() == 0  # direct is the last one set
    np.testing.assert_allclose(nominal[0].numpy(), nominal[1].numpy(), atol=1e-5)


def test_only_a_least_squares_estimator_with_inverse_compensation_has_a_direct_fit():
    with pytest.raises(ValueError, match="estimator_fit"):
        PolicyConfig(history=2, obs_encoder="state", history_encoding="estimator", compensation="inverse",
                     estimator_fit="direct")
    with pytest.raises(ValueError, match="estimator_fit"):
        PolicyConfig(history=2, obs_encoder="state", history_encoding="estimator", estimator="least-squares",
                     estimator_fit="direct")
    with pytest.raises(ValueError, match="estimator_fit"):
        _least_squares_policy(estimator_fit="closed-form")
