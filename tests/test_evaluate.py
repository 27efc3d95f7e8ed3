"""The rollout engine on real Meta-World: outcomes, determinism over slots/workers, faults, traces, videos."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from icadapt.data.collect import expert_episodes
from icadapt.dynamics import parse_dynamics
from icadapt.envs import ScriptedExpert, Task, make_task
from icadapt.envs.metaworld import MetaWorldTask
from icadapt.evaluate import evaluate, record_videos
from icadapt.policies import PolicySpec
from icadapt.records import EpisodeResult, episode_jobs
from icadapt.rollout import rollout
from icadapt.sweep import LocalExecutor, SweepSpec, run_sweep

PICK = "metaworld/pick-place-v3"


class _FaultyEnv(gym.Wrapper):
    """Faults at step ``fault_step`` of the episode reset with ``fault_seed``."""

    def __init__(self, env: gym.Env, fault: str, fault_seed: int, fault_step: int) -> None:
        super().__init__(env)
        self.fault, self.fault_seed, self.fault_step = fault, fault_seed, fault_step
        self._seed: int | None = None
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._seed, self._t = seed, 0
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        if self._seed == self.fault_seed and self._t == self.fault_step:
            if self.fault == "raise":
                raise RuntimeError("simulated simulator fault")
            if self.fault == "nan":
                obs = {**obs, "state": np.full_like(obs["state"], np.nan)}
            if self.fault == "exit":
                os._exit(3)
        return obs, reward, terminated, truncated, info


@dataclass(frozen=True)
class FaultyTask(MetaWorldTask):
    """Meta-World pick-place whose env faults once (module level, so spawned workers can unpickle it)."""

    fault: str = "raise"
    fault_seed: int = 1
    fault_step: int = 5

    def make_env(self) -> gym.Env:
        return _FaultyEnv(super().make_env(), self.fault, self.fault_seed, self.fault_step)


class RecordingPolicy:
    """The scripted expert, recording how the engine calls it."""

    def __init__(self, expert: Any, nan_at_call: int | None = None) -> None:
        self.expert = expert
        self.batch_sizes: list[int] = []
        self.slot_resets: list[int] = []
        self.nan_at_call = nan_at_call

    def reset(self, indices=None) -> None:
        if indices is not None:
            self.slot_resets.extend(indices)
        self.expert.reset(indices)

    def select_action(self, obs):
        self.batch_sizes.append(len(obs["state"]))
        actions = self.expert.select_action(obs)
        if self.nan_at_call is not None and len(self.batch_sizes) == self.nan_at_call:
            actions = actions.copy()
            actions[0, 0] = np.nan
        return actions


def successes(results: list[EpisodeResult]) -> int:
    return sum(r.success for r in results)


def test_expert_succeeds_without_perturbation_and_fails_at_plus_half():
    task = make_task(PICK)
    nominal = evaluate(task, PolicySpec(), parse_dynamics("additive:x:=0"), 3, workers=0, slots=3)
    assert successes(nominal) == 3
    assert all(r.error is None and r.steps < 100 for r in nominal)
    shifted = evaluate(task, PolicySpec(), parse_dynamics("additive:x:=0.5"), 3, workers=0, slots=3)
    assert successes(shifted) <= 1
    assert all(r.theta == (0.5,) for r in shifted)


def test_episode_k_is_the_same_whatever_the_slots_and_workers():
    task = make_task(PICK)
    dynamics = parse_dynamics("additive:x:U(-0.2,0.2)")
    serial = evaluate(task, PolicySpec(), dynamics, 6, base_seed=100, workers=0, slots=1)
    parallel = evaluate(task, PolicySpec(), dynamics, 6, base_seed=100, workers=2, slots=4)
    assert [r.outcome() for r in serial] == [r.outcome() for r in parallel]
    for k, r in enumerate(serial):
        assert r.index == k and r.seed == 100 + k
        np.testing.assert_array_equal(r.theta, dynamics.sample(np.random.default_rng(100 + k)))
    assert 0 < successes(serial) < 6, "the check is only informative if outcomes differ between episodes"


def test_policy_gets_one_batch_per_step_with_a_row_per_slot_and_a_reset_per_episode():
    task = make_task(PICK)
    policy = RecordingPolicy(task.make_expert())
    results = rollout(task, policy, episode_jobs(parse_dynamics("none"), 5), slots=2, workers=0)
    assert set(policy.batch_sizes) == {2}
    assert len(policy.slot_resets) == 5 and set(policy.slot_resets) == {0, 1}
    assert successes(results) == 5


def test_an_env_that_raises_fails_that_episode_with_its_reason_and_the_run_goes_on():
    task = FaultyTask(PICK, fault="raise", fault_seed=1, fault_step=5)
    results = evaluate(task, PolicySpec(), parse_dynamics("none"), 3, workers=0, slots=2)
    bad = results[1]
    assert not bad.success and bad.steps == 4
    assert bad.error is not None and "RuntimeError: simulated simulator fault" in bad.error and "step 4" in bad.error
    assert all(r.success and r.error is None for r in (results[0], results[2]))


class StepRecorder:
    """A `Recorder` that keeps what it is shown."""

    def __init__(self) -> None:
        self.resets: list[tuple[int, int]] = []
        self.steps: dict[int, list[tuple[np.ndarray, float, dict | None]]] = {}

    def on_reset(self, slot, job, reply) -> None:
        self.resets.append((slot, job.index))
        self.steps[job.index] = []

    def on_step(self, slot, job, action, reply) -> None:
        self.steps[job.index].append((action, reply.reward, reply.info))


def test_a_recorder_sees_every_reset_and_step_with_the_info_asked_for_and_max_steps_ends_an_episode():
    task = make_task(PICK)
    recorder = StepRecorder()
    results = rollout(task, task.make_expert(), episode_jobs(parse_dynamics("none"), 3), slots=2, workers=1,
                      recorder=recorder, info_keys=("success",), max_steps=7)
    assert sorted(job for _, job in recorder.resets) == [0, 1, 2] and [r.steps for r in results] == [7, 7, 7]
    for r in results:
        steps = recorder.steps[r.index]
        assert len(steps) == 7 and all(set(info) == {"success"} and isinstance(reward, float)
                                       for _, reward, info in steps)


def test_expert_episodes_record_every_step_and_one_that_faults_is_a_failure_naming_its_error():
    task = FaultyTask(PICK, fault="raise", fault_seed=1, fault_step=5)
    (good, ok), (bad, failed), _ = expert_episodes(task, task.make_expert(noise=0.1, seed=0), [0, 1, 2])
    assert ok.success and len(good) == ok.steps and good.labels is not None and good.attrs["seed"] == 0
    assert not failed.success and "simulated simulator fault" in failed.error and len(bad) == 5


def test_a_non_finite_observation_fails_that_episode():
    task = FaultyTask(PICK, fault="nan", fault_seed=0, fault_step=3)
    results = evaluate(task, PolicySpec(), parse_dynamics("none"), 2, workers=0, slots=1)
    assert results[0].error == "non-finite observation 'state' at step 2"
    assert not results[0].success and results[1].success and results[1].error is None


def test_a_non_finite_commanded_action_fails_that_episode():
    task = make_task(PICK)
    policy = RecordingPolicy(task.make_expert(), nan_at_call=3)
    results = rollout(task, policy, episode_jobs(parse_dynamics("none"), 2), slots=1, workers=0)
    assert results[0].error == "non-finite commanded action at step 2" and not results[0].success
    assert results[1].success


@pytest.mark.slow
def test_a_worker_process_that_dies_fails_its_episode_and_is_replaced():
    task = FaultyTask(PICK, fault="exit", fault_seed=0, fault_step=5)
    results = evaluate(task, PolicySpec(), parse_dynamics("none"), 3, workers=1, slots=1)
    assert results[0].error == "worker process died (exit code 3)" and not results[0].success
    assert all(r.success and r.error is None for r in results[1:])


@pytest.mark.slow
def test_a_dying_worker_takes_only_its_faulty_episode_and_its_healthy_ones_rerun_the_same():
    task = FaultyTask(PICK, fault="exit", fault_seed=0, fault_step=5)
    dynamics = parse_dynamics("additive:x:U(-0.2,0.2)")
    # One worker holds both slots, so episode 1 is running beside episode 0 when episode 0 kills it.
    results = evaluate(task, PolicySpec(), dynamics, 4, workers=1, slots=2)
    healthy = evaluate(make_task(PICK), PolicySpec(), dynamics, 4, workers=0, slots=1)
    assert results[0].error == "worker process died (exit code 3)" and not results[0].success
    assert [r.outcome() for r in results[1:]] == [r.outcome() for r in healthy[1:]]
    assert all(r.error is None for r in results[1:])


def test_faulty_episodes_do_not_stop_a_sweep(tmp_path):
    task = FaultyTask(PICK, fault="raise", fault_seed=1, fault_step=5)
    spec = SweepSpec(task=task, schedules=("none", "additive:x:=0.02"), episodes=3)
    result = run_sweep(spec, tmp_path, executor=LocalExecutor(workers=0, slots=3), progress=False, print_results=False)
    for cell in result.cells:
        assert cell.success.successes == 2 and cell.errors == 1
        assert "simulated simulator fault" in cell.records[1].error
    assert (tmp_path / "schedules.png").exists()


@pytest.mark.parametrize("spec", ["additive:x:=0.2", "sinusoid:x:0.3,20"])
def test_traces_record_commanded_and_executed_actions_under_the_dynamics(spec):
    task = make_task(PICK, max_episode_steps=30)
    dynamics = parse_dynamics(spec)
    (result,) = evaluate(task, PolicySpec(), dynamics, 1, workers=0, slots=1, traces=True)
    trace = result.trace
    assert trace is not None and trace.commanded.shape == (result.steps, 4) == trace.executed.shape
    np.testing.assert_array_equal(trace.t, np.arange(result.steps))
    theta = np.asarray(result.theta)
    np.testing.assert_allclose(trace.executed, dynamics.apply(trace.commanded, theta, trace.t))
    k, b = dynamics.coefficients(theta, trace.t)
    np.testing.assert_allclose(trace.executed[:, 0], k[:, 0] * trace.commanded[:, 0] + b[:, 0])
    np.testing.assert_array_equal(trace.executed[:, 1:], trace.commanded[:, 1:])
    offset = trace.executed[:, 0] - trace.commanded[:, 0]
    if dynamics.constant:
        np.testing.assert_allclose(offset, -0.2)
    else:
        assert np.ptp(offset) > 0.1, "a sinusoid's offset must vary over the episode"
    again = EpisodeResult.from_dict(result.to_dict())
    np.testing.assert_array_equal(again.trace.executed, trace.executed)


def test_record_videos_writes_one_playable_mp4_per_episode(tmp_path, monkeypatch):
    import imageio.v2 as imageio

    task = make_task(PICK, max_episode_steps=20)
    errors = []
    # The worker picks its GL backend from MUJOCO_GL when it starts: try this machine's, then software GL.
    for backend in dict.fromkeys([os.environ.get("MUJOCO_GL", "egl"), "osmesa"]):
        monkeypatch.setenv("MUJOCO_GL", backend)
        try:
            paths = record_videos(task, PolicySpec(), parse_dynamics("none"), 1, tmp_path)
            break
        except RuntimeError as err:
            errors.append(f"{backend}: {err}")
    else:
        pytest.skip(f"no GL backend renders here: {errors}")
    assert [p.name for p in paths] == ["none_ep0.mp4"]
    frames = imageio.mimread(paths[0])
    assert len(frames) == 21 and frames[0].shape == (64, 64, 3)


def test_a_learned_policy_repeats_its_episodes_when_rerun(tmp_path):
    """The policy's sampling noise is seeded from each episode's seed: the same jobs on the same slots repeat exactly."""
    from icadapt.policy import DiffusionPolicy, PolicyConfig
    from icadapt.policy.normalizer import Normalizer

    task = make_task("metaworld/reach-v3", max_episode_steps=12)
    cfg = PolicyConfig(history=1, horizon=4, n_act=2, width=32, layers=1, heads=2, obs_encoder="state")
    normalizer = Normalizer(-torch.ones(4), torch.ones(4), -torch.ones(21), torch.ones(21))
    policy = DiffusionPolicy(cfg, normalizer, action_dim=4, state_dim=21).eval()
    runs = [evaluate(task, policy, parse_dynamics("additive:x:=0.2"), 2, workers=0, slots=2, traces=True)
            for _ in range(2)]
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a.trace.commanded, b.trace.commanded)


def test_a_learned_policys_episode_does_not_depend_on_the_episodes_before_it(tmp_path):
    """Episode noise is seeded per episode: a cell played after other cells, as in a wider grid or a resumed
    sweep, repeats the cell played alone (one slot, so even the batched arithmetic is the same)."""
    from icadapt.policy import DiffusionPolicy, PolicyConfig
    from icadapt.policy.normalizer import Normalizer

    task = make_task("metaworld/reach-v3", max_episode_steps=12)
    cfg = PolicyConfig(history=1, horizon=4, n_act=2, width=32, layers=1, heads=2, obs_encoder="state")
    normalizer = Normalizer(-torch.ones(4), torch.ones(4), -torch.ones(21), torch.ones(21))
    policy = DiffusionPolicy(cfg, normalizer, action_dim=4, state_dim=21).eval()
    cell = parse_dynamics("additive:x:=0.2")
    alone = rollout(task, policy, episode_jobs(cell, 2), slots=1, workers=0, traces=True)
    jobs = episode_jobs(parse_dynamics("additive:x:=-0.3"), 3) + episode_jobs(cell, 2, cell=1)
    after = rollout(task, policy, jobs, slots=1, workers=0, traces=True)[3:]
    for a, b in zip(alone, after):
        np.testing.assert_array_equal(a.trace.commanded, b.trace.commanded)


# --- a new simulator -------------------------------------------------------------------------------


class _PointEnv(gym.Env):
    """A point on a plane that moves by a tenth of its action per step; success within 0.05 of (0.5, 0.5)."""

    observation_space = gym.spaces.Dict({"state": gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)})
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-0.5, 0.0, 2)
        return {"state": self.pos.copy()}, {}

    def step(self, action):
        self.pos = self.pos + 0.1 * np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        success = bool(np.linalg.norm(self.pos - 0.5) < 0.05)
        return {"state": self.pos.copy()}, float(success), success, False, {"success": success}


class _PointExpert(ScriptedExpert):
    def clean_action(self, obs):
        return np.clip(5.0 * (0.5 - obs["state"]), -1.0, 1.0)


@dataclass(frozen=True)
class _PointTask(Task):
    max_episode_steps: int = 60
    action_dim = 2
    motion_dims = (0, 1)
    proprio_dims = (0, 1)
    gripper_dims = ()

    def make_env(self):
        return _PointEnv()

    def make_expert(self, noise=0.0, seed=0):
        return _PointExpert(noise, seed)


def test_a_new_simulator_is_one_task_class_and_one_registration(monkeypatch):
    from icadapt import envs

    monkeypatch.setitem(envs._FAMILIES, "point", _PointTask)
    task = envs.make_task("point/reach")
    assert "point" in envs.task_families() and task.settings() == {"obs_mode": "state", "max_episode_steps": 60}
    spec = PolicySpec("expert")
    # The engine, the dynamics wrapper and the expert: it reaches the goal unperturbed, and a bias of one
    # action unit against x (executed = commanded - eps) keeps the reactive expert from ever arriving.
    assert all(r.success for r in evaluate(task, spec, parse_dynamics("none"), 3, workers=0, slots=2))
    assert not any(r.success for r in evaluate(task, spec, parse_dynamics("additive:x:=1"), 3, workers=0, slots=2))


def test_a_pixel_run_is_swept_and_probed_in_the_view_its_data_was_recorded_in(tmp_path):
    """Collected from the ``workspace`` camera at 16 px, trained, swept with no task options: the sweep
    renders what the policy learned from, and says so in sweep.json; --task-options still overrides it.
    `icadapt probe` does the same, and its teacher-forced windows carry the frames."""
    from icadapt.config import CollectConfig, EvalConfig, ProbeConfig, TrainConfig
    from icadapt.data.collect import collect
    from icadapt.policy import PolicyConfig
    from icadapt.pretrained import save_pretrained, source_config
    from icadapt.probe import run_probe
    from icadapt.sweep import run_eval
    from icadapt.training import train

    data = tmp_path / "demos.hdf5"
    collect(CollectConfig(task=PICK, out=data, episodes=2, obs_mode="pixels", progress=False,
                          task_options=("camera=workspace", "image_size=16")))
    tiny = PolicyConfig(history=1, horizon=4, n_act=2, width=32, layers=1, heads=2, obs_encoder="conv")
    run = train(TrainConfig(data=str(data), out=str(tmp_path / "run"), steps=2, batch_size=4, warmup_steps=1,
                            checkpoint_every=2, log_every=1, normalizer_windows=50, history=1,
                            history_encoding="actions", compensation="learned", progress=False), base_policy=tiny)
    recorded = {"camera": "workspace", "image_size": 16, "max_episode_steps": 200}
    assert source_config(str(run)).shapes.task_settings == recorded
    pretrained = save_pretrained(run, tmp_path / "pretrained")
    assert source_config(str(pretrained)).shapes.task_settings == recorded
    assert "camera workspace, image_size 16, max_episode_steps 200" in (pretrained / "README.md").read_text()

    def sweep(out: str, *options: str) -> dict:
        result = run_eval(EvalConfig(policy=str(run), task=PICK, out=tmp_path / out, schedules=("none",),
                                     episodes=1, obs_mode="pixels", workers=0, progress=False, task_options=options))
        return result.spec.task.settings()

    short = "max_episode_steps=4"  # each option given replaces its own recorded setting only
    assert sweep("as-recorded", short) == {**recorded, "obs_mode": "pixels", "max_episode_steps": 4}
    assert sweep("corner", short, "camera=corner") == {**recorded, "obs_mode": "pixels", "max_episode_steps": 4,
                                                       "camera": "corner"}

    run_probe(ProbeConfig(run=run, task=PICK, out=tmp_path / "probe", grid="additive:x:-0.5..0.5:2", episodes=1,
                          windows=4, steps=3, obs_mode="pixels", device="cpu"))
    probed = json.loads((tmp_path / "probe" / "probe.json").read_text())["task_settings"]
    assert probed == {**recorded, "obs_mode": "pixels"}
