"""The oracle and explicit-estimator baselines, on the real Meta-World simulator."""

from dataclasses import dataclass, field

import numpy as np
import pytest

from icadapt.adapters import ExplicitEstimator, InverseDynamics, OracleAdapter
from icadapt.data.collect import CollectConfig, collect
from icadapt.data.episodes import Episode, read_episodes
from icadapt.dynamics import parse_dynamics
from icadapt.envs import make_task
from icadapt.evaluate import evaluate
from icadapt.policies import ExplicitOptions, NoOptions, PolicySpec

TASK = "metaworld/pick-place-v3"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("adapters") / "dart.hdf5"
    collect(CollectConfig(task=TASK, out=out, episodes=6, noise=0.3, seed=100, drop_noops=False, progress=False))
    return out


def _lagged_episode(rng, n=80):
    """A point that moves by 1 cm per action unit one step after the command, plus a constant feature."""
    actions = rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)
    pos, previous, states = np.zeros(2), np.zeros(2), []
    for a in actions:
        states.append(np.concatenate([pos, [1.0]]))
        pos, previous = pos + 0.01 * previous, a
    obs = {"state": np.asarray(states, dtype=np.float32)}
    return Episode(obs=obs, actions=actions, rewards=np.zeros(n, np.float32), dones=np.eye(1, n, n - 1, dtype=bool)[0])


def test_inverse_dynamics_reads_a_lagged_action_from_two_state_changes():
    rng = np.random.default_rng(0)
    episodes = [_lagged_episode(rng) for _ in range(4)]
    one, two = InverseDynamics.fit(episodes, steps=1), InverseDynamics.fit(episodes, steps=2)
    assert min(two.r2) > 0.99 and max(one.r2) < 0.1
    ep = episodes[0]
    windows = np.stack([ep.obs["state"][t:t + 3] for t in range(len(ep) - 2)]).astype(np.float64)
    np.testing.assert_allclose(two.executed(windows), ep.actions[: len(windows)], atol=0.02)


def test_inverse_dynamics_is_calibrated_not_shrunk(demos):
    """E[â | a] = a on the fitting data: the slope of the read-out on the truth is 1."""
    episodes = read_episodes(demos).episodes
    model = InverseDynamics.fit(episodes)
    pred, true = [], []
    for ep in episodes:
        s = ep.obs["state"].astype(np.float64)
        pred.append(model.executed(np.stack([s[t:t + 3] for t in range(len(ep) - 2)])))
        true.append(ep.actions[: len(ep) - 2])
    pred, true = np.concatenate(pred)[:, 0], np.concatenate(true)[:, 0]
    slope = np.cov(pred, true)[0, 1] / true.var(ddof=1)
    assert slope == pytest.approx(1.0, abs=0.02)
    assert model.r2[0] > 0.5  # x is read far better than chance from two state changes


def test_explicit_estimator_recovers_the_bias_and_rescues_the_expert(demos):
    task = make_task(TASK)
    model = InverseDynamics.fit(read_episodes(demos).episodes)
    bias = parse_dynamics("additive:x:=0.4")
    bare = evaluate(task, task.make_expert(), bias, 3, workers=0, slots=3)
    estimator = ExplicitEstimator(task.make_expert(), model, task.motion_dims)
    adapted = evaluate(task, estimator, bias, 3, workers=0, slots=3)
    assert sum(r.success for r in bare) == 0
    assert sum(r.success for r in adapted) == 3
    # executed = commanded - 0.4 is k = 1, b = -0.4 on x; the other motion dims stay nominal.
    estimate = estimator.current_estimate()
    assert np.all(np.abs(estimate[:, 4] + 0.4) < 0.15)
    assert np.all(np.abs(estimate[:, 5:7]) < 0.15)


def test_forgetting_lets_the_estimate_follow_a_step_change(demos):
    task = make_task(TASK)
    model = InverseDynamics.fit(read_episodes(demos).episodes)
    step = parse_dynamics("step:x:0.0,0.4@15")  # b goes from 0 to -0.4 at step 15
    error = {}
    for forgetting in (1.0, 0.97):
        estimator = ExplicitEstimator(task.make_expert(), model, task.motion_dims, forgetting=forgetting)
        evaluate(task, estimator, step, 3, workers=0, slots=3)
        error[forgetting] = np.abs(estimator.current_estimate()[:, 4] + 0.4).mean()
    assert error[0.97] < 0.15 < error[1.0]  # without forgetting the 15 unbiased steps hold the estimate back


def test_oracle_inverts_the_true_dynamics_through_the_engine():
    task = make_task(TASK)
    results = evaluate(task, PolicySpec("expert", adapter="oracle"), parse_dynamics("additive:x:=-0.8"), 2,
                       workers=0, slots=2)
    assert all(r.success for r in results)
    with pytest.raises(RuntimeError, match="set_dynamics"):
        OracleAdapter(task.make_expert()).select_action(
            {k: v[None] for k, v in task.make_env().reset(seed=0)[0].items()})


class _Seeded:
    """A nominal policy that records the episode seeds it is given."""

    def __init__(self) -> None:
        self.seeds: dict[int, int] = {}

    def reset(self, indices=None) -> None: ...

    def select_action(self, obs): ...

    def seed_episode(self, slot: int, seed: int) -> None:
        self.seeds[slot] = seed


def test_adapters_pass_episode_seeds_on_to_the_policy_they_wrap():
    model = InverseDynamics.fit([_lagged_episode(np.random.default_rng(0))])
    for make in (OracleAdapter, lambda nominal: ExplicitEstimator(nominal, model, [0, 1])):
        nominal = _Seeded()
        make(nominal).seed_episode(1, 7)
        assert nominal.seeds == {1: 7}
    OracleAdapter(make_task(TASK).make_expert()).seed_episode(0, 7)  # a nominal policy that does not sample


def test_policy_spec_carries_the_adapter():
    spec = PolicySpec("runs/nominal", adapter="explicit", options=ExplicitOptions(data="demos.hdf5"))
    assert PolicySpec.from_dict(spec.to_dict()) == spec
    assert spec.label == "nominal + explicit"
    old = {"source": "runs/a", "noise": 0.0, "seed": 0}  # a sweep.json written before adapters existed
    assert PolicySpec.from_dict(old).adapter == "none"
    with pytest.raises(ValueError, match="adapter must be one of"):
        PolicySpec("runs/a", adapter="kalman")
    with pytest.raises(ValueError, match="needs demonstrations"):
        PolicySpec("expert", adapter="explicit")
    drifting = PolicySpec("runs/nominal", adapter="explicit", options=ExplicitOptions(forgetting=0.9))
    assert PolicySpec.from_dict(drifting.to_dict()) == drifting and PolicySpec.from_dict(old).options == NoOptions()
    assert drifting.label == "nominal + explicit (forgetting 0.9)"
    assert PolicySpec("runs/a", n_act=4, n_act_warmup=2).label == "a (n_act 4, n_act_warmup 2)"
    with pytest.raises(ValueError, match="n_act applies to a run"):
        PolicySpec("expert", n_act=4)
    with pytest.raises(ValueError, match=r"forgetting must be in \(0, 1\]"):
        PolicySpec("runs/a", adapter="explicit", options=ExplicitOptions(forgetting=0.0))
    with pytest.raises(ValueError, match="adapter 'oracle' takes NoOptions options, got ExplicitOptions"):
        PolicySpec("runs/a", adapter="oracle", options=ExplicitOptions())
    # Every description records the explicit adapter's options, as before adapters owned theirs, so that
    # the sweeps written then resume; another adapter's description written then may set them, to no effect.
    assert PolicySpec("runs/a").to_dict() == {"source": "runs/a", "noise": 0.0, "seed": 0, "adapter": "none",
                                              "data": "", "n_act": None, "n_act_warmup": None, "forgetting": 1.0}
    assert PolicySpec.from_dict({**old, "adapter": "oracle", "data": "demos.hdf5"}) == PolicySpec("runs/a", adapter="oracle")


@dataclass(frozen=True)
class _ShiftOptions:
    shift: float = field(default=0.5, metadata={"label": True})


class _Shift:
    """A toy adapter: adds a known constant to the nominal policy's x command."""

    def __init__(self, nominal, shift: float) -> None:
        self.nominal, self.shift = nominal, shift

    def reset(self, indices=None) -> None:
        self.nominal.reset(indices)

    def select_action(self, obs):
        commands = np.array(self.nominal.select_action(obs), dtype=np.float32)
        commands[:, 0] += self.shift
        return commands


def test_a_new_baseline_adapter_is_one_class_and_one_registry_entry(monkeypatch, tmp_path):
    from icadapt import policies
    from icadapt.config import EvalConfig
    from icadapt.sweep import run_eval

    monkeypatch.setitem(policies.ADAPTERS, "shift", policies.Adapter(
        lambda spec, nominal, task: _Shift(nominal, spec.options.shift), _ShiftOptions))
    task = make_task(TASK)
    shifted = evaluate(task, PolicySpec("expert", adapter="shift"), parse_dynamics("additive:x:=0.5"), 2,
                       workers=0, slots=2)
    nominal = evaluate(task, PolicySpec("expert"), parse_dynamics("additive:x:=0"), 2, workers=0, slots=2)
    # It compensates the +0.5 bias exactly, so the expert plays its unperturbed episodes, step for step.
    assert all(r.success for r in nominal)
    assert [(r.success, r.steps) for r in shifted] == [(r.success, r.steps) for r in nominal]
    assert PolicySpec("expert", adapter="shift").label == "expert + shift"
    # Its options come from the command line (and a recipe's baseline table) with no code of their own.
    swept = run_eval(EvalConfig(policy="expert", task=TASK, out=tmp_path / "sweep", adapter="shift",
                                adapter_options=("shift=0.25",), schedules=("additive:x:=0.25",), episodes=2,
                                workers=0, slots=2, progress=False))
    assert swept.spec.policy.options == _ShiftOptions(0.25) and swept.cells[0].success.successes == 2
    assert swept.spec.policy.label == "expert + shift (shift 0.25)"
    assert PolicySpec.from_dict(swept.spec.policy.to_dict()) == swept.spec.policy
    with pytest.raises(ValueError, match=r"--adapter-options: shift must be float, got 'far'"):
        run_eval(EvalConfig(policy="expert", task=TASK, out=tmp_path / "bad", adapter="shift",
                            adapter_options=("shift=far",), schedules=("additive:x:=0.25",), progress=False))
    # Written beside the spec's own keys, an option may not be named like one of them.
    monkeypatch.setitem(policies.ADAPTERS, "shift", policies.Adapter(None, dataclass(frozen=True)(
        type("SeedOptions", (), {"__annotations__": {"seed": int}, "seed": 0}))))
    with pytest.raises(ValueError, match=r"may not be named like PolicySpec's own fields \['seed'\]"):
        PolicySpec("expert", adapter="shift")
    monkeypatch.delitem(policies.ADAPTERS, "shift")
    with pytest.raises(ValueError, match="policy adapter must be one of"):
        PolicySpec("expert", adapter="shift")
