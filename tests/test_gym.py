"""icadapt's tasks through gymnasium, and any policy swept as `icadapt eval` sweeps, on real Meta-World."""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import icadapt.gym
from icadapt.anypolicy import sweep_policy
from icadapt.dynamics import parse_dynamics
from icadapt.envs import make_task
from icadapt.errors import InputError, StateError
from icadapt.policies import PolicySpec
from icadapt.records import episode_jobs
from icadapt.report import ReportConfig, write_report
from icadapt.results import CELLS_FILE, RED_FILE, SWEEP_FILE
from icadapt.rollout import rollout
from icadapt.sweep import CURVE_FILE, EvalConfig, run_eval

PICK_PLACE = "icadapt/metaworld-pick-place-v3"
GRID = "additive:x:-0.3..0.3:3"
README = Path(__file__).resolve().parents[1] / "README.md"

pytestmark = pytest.mark.slow


class Scripted:
    """A hand-written single-env policy: Meta-World's scripted pick-place policy, clipped and cast as the
    task's expert does (a float64 command would execute a float32 rounding apart, and episodes drift)."""

    def __init__(self) -> None:
        from metaworld.policies import SawyerPickPlaceV3Policy

        self.policy = SawyerPickPlaceV3Policy()
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        assert obs["state"].shape == (21,), "a single-env policy gets one observation, not a batch"
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
            return np.clip(self.policy.get_action(obs["privileged"]), -1.0, 1.0).astype(np.float32)


def outcomes(cells) -> list[tuple]:
    return [(c.cell, c.value, [r.outcome() for r in c.records]) for c in cells]


@pytest.fixture(scope="module")
def expert_eval(tmp_path_factory):
    """`icadapt eval` of the scripted expert over GRID, 2 episodes a cell."""
    out = tmp_path_factory.mktemp("expert")
    return run_eval(EvalConfig(policy="expert", task="metaworld/pick-place-v3", out=out, sweep=GRID, episodes=2,
                               workers=0, progress=False, delta=0.1))


def test_every_metaworld_task_is_registered_by_its_installed_name():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert sorted(icadapt.gym.METAWORLD_TASKS) == sorted(ALL_V3_ENVIRONMENTS)
    for name in ALL_V3_ENVIRONMENTS:
        ident = f"icadapt/metaworld-{name}"
        assert ident in gym.registry and icadapt.gym.task_name(ident) == f"metaworld/{name}"
    assert all(ident in gym.registry for ident in icadapt.gym.env_ids())
    assert gym.spec(PICK_PLACE).max_episode_steps == make_task("metaworld/pick-place-v3").max_episode_steps


def test_registering_imports_no_simulator():
    code = ("import sys, icadapt.gym; "
            "print(sorted(m for m in ('metaworld', 'mujoco', 'libero', 'robosuite', 'torch') if m in sys.modules))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert loaded.strip() == "[]"


def test_libero_ids_cover_its_suites():
    pytest.importorskip("libero")
    from icadapt.envs.libero import LiberoTask, task_files

    for suite, count in icadapt.gym.LIBERO_SUITES.items():
        assert f"icadapt/libero-{suite}-{count - 1}" in gym.registry
        assert f"icadapt/libero-{suite}-{count}" not in gym.registry
        with pytest.raises(InputError, match="has tasks"):  # the benchmark's suite ends where the ids do
            task_files(LiberoTask(f"libero/{suite}/{count}"))
        task_files(LiberoTask(f"libero/{suite}/{count - 1}"))
    assert icadapt.gym.task_name("icadapt/libero-libero_90-60") == "libero/libero_90/60"


def test_the_env_executes_what_a_sweep_executes():
    """The expert's commands from a sweep's rollout, replayed through gymnasium.make, execute the same
    actions to the last bit and end the episode at the same step, with success."""
    task = make_task("metaworld/pick-place-v3")
    dynamics = parse_dynamics("additive:x:=0.1")
    (swept,) = rollout(task, task.make_expert(), episode_jobs(dynamics, 1, base_seed=5), slots=1, workers=0,
                       traces=True)
    assert swept.success and swept.trace is not None
    env = gym.make(PICK_PLACE, dynamics=dynamics.spec)
    plain = gym.make(PICK_PLACE)
    try:
        obs, info = env.reset(seed=5)
        plain_obs, _ = plain.reset(seed=5)
        np.testing.assert_array_equal(obs["state"], plain_obs["state"])  # the same episode
        assert tuple(info["theta"]) == swept.theta
        for t, commanded in enumerate(swept.trace.commanded):
            obs, _, terminated, truncated, info = env.step(commanded.astype(np.float32))
            plain_obs, _, _, _, plain_info = plain.step(commanded.astype(np.float32))
            np.testing.assert_array_equal(info["executed"], swept.trace.executed[t])
            np.testing.assert_allclose(info["executed"] - plain_info["executed"], [-0.1, 0, 0, 0], atol=1e-12)
            assert (terminated or truncated) == (t == swept.steps - 1)
        assert terminated and info["success"]
        assert not np.allclose(obs["state"][:3], plain_obs["state"][:3], atol=1e-3)  # the hand went elsewhere
    finally:
        env.close()
        plain.close()


def test_render_modes_and_pixels_and_the_env_checker():
    env = gym.make(PICK_PLACE, dynamics="additive:x:=0.3", render_mode="rgb_array", obs_mode="pixels", image_size=32)
    try:
        obs, _ = env.reset(seed=0)
        assert env.render_mode == "rgb_array"
        frame = env.render()
        assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8 and frame.std() > 0
        assert obs["pixels"].shape == (32, 32, 3)
    finally:
        env.close()
    # Passes with warnings only: the commanded-action box is unbounded on purpose (a compensating command
    # may leave [-1, 1]), the state's bounds are infinite, and no render fps is declared.
    env = gym.make(PICK_PLACE, dynamics="additive:x:U(-0.5,0.5)", render_mode="rgb_array")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            check_env(env)
    finally:
        env.close()


def test_the_module_can_be_named_in_the_id():
    env = gym.make("icadapt.gym:icadapt/metaworld-reach-v3", dynamics="additive:y:=-0.2")
    try:
        env.reset(seed=1)
        _, _, _, _, info = env.step(np.zeros(4, dtype=np.float32))
        np.testing.assert_allclose(info["executed"], [0, 0.2, 0, 0])
    finally:
        env.close()


@pytest.mark.parametrize("kwargs, message", [
    ({"dynamics": "additive:x:0.3"}, "additive"),
    ({"dynamics": 0.3}, "dynamics must be a spec"),
    ({"dynamics": "additive:rz:=0.3"}, r"action dims \(5,\)"),
    ({"render_mode": "human"}, "render_mode must be one of"),
    ({"obs_mode": "depth"}, "obs_mode must be one of"),
    ({"colour": "red"}, r"unknown settings \['colour'\]"),
])
def test_bad_kwargs_are_refused_with_icadapt_errors(kwargs, message):
    with pytest.raises(InputError, match=message):
        gym.make(PICK_PLACE, **kwargs)


def test_a_hand_written_policy_sweeps_as_icadapt_eval_sweeps_the_expert(expert_eval, tmp_path):
    policy = Scripted()
    out = tmp_path / "sweeps" / "scripted"
    result = sweep_policy(policy, PICK_PLACE, GRID, episodes=2, delta=0.1, out=out)
    assert outcomes(result.cells) == outcomes(expert_eval.cells)  # same seeds, thetas, successes, steps
    assert [c.success.successes for c in result.cells] == [0, 2, 0]
    assert result.cells[1].success.interval == pytest.approx((0.342, 1.0), abs=1e-3)
    assert policy.resets == 1 + 6  # once before the run, then before each episode
    assert result.red is not None and result.red.mean == pytest.approx(expert_eval.red.mean)
    for name in (SWEEP_FILE, CELLS_FILE, RED_FILE, CURVE_FILE):
        assert (out / name).is_file()
    assert (out / CELLS_FILE).read_text().count("\n") == 3
    report = write_report(ReportConfig(dir=tmp_path / "sweeps")).read_text()
    # Its row, RED included: the policy is no run directory, so the report takes delta from red.json.
    assert "| scripted | 0/2 (0%) [0, 66] | 2/2 (100%) [34, 100] | 0/2 (0%) [0, 66] | 50% [50%, 50%] |" in report

    again = sweep_policy(Scripted(), "metaworld/pick-place-v3", GRID, episodes=2, delta=0.1, out=out)
    assert again.skipped == 3 and outcomes(again.cells) == outcomes(result.cells)
    with pytest.raises(InputError, match="describes a different sweep"):
        sweep_policy(Scripted(), PICK_PLACE, GRID, episodes=2, label="other", out=out)


def test_a_batched_policy_runs_over_the_worker_pool(expert_eval, tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where out=None's temporary directory goes
    task = make_task("metaworld/pick-place-v3")
    result = sweep_policy(task.make_expert(), task, GRID, episodes=2, batched=True, slots=2, workers=1)
    assert outcomes(result.cells) == outcomes(expert_eval.cells)
    assert result.red is None and result.out_dir.parent == tmp_path and result.plot.is_file()


class Broken:
    """Returns an action one entry short."""

    def reset(self) -> None:
        pass

    def select_action(self, obs):
        return np.zeros(3)


class NoActions:
    def reset(self) -> None:
        pass


def test_bad_policies_and_arguments_are_refused(tmp_path):
    with pytest.raises(InputError, match="has no select_action"):
        sweep_policy(NoActions(), PICK_PLACE, GRID)
    with pytest.raises(InputError, match="one env at a time"):
        sweep_policy(Scripted(), PICK_PLACE, GRID, slots=2)
    with pytest.raises(InputError, match="without '/'"):
        sweep_policy(Scripted(), PICK_PLACE, GRID, label="a/b")
    with pytest.raises(InputError, match="differs from the task's own"):
        sweep_policy(Scripted(), make_task("metaworld/pick-place-v3"), GRID, obs_mode="pixels")
    with pytest.raises(InputError, match="not an icadapt env id"):
        sweep_policy(Scripted(), "icadapt/metaworld-nothing-v3", GRID)
    with pytest.raises(InputError, match=re.escape("shape (3,); the task's actions have shape (4,)")):
        sweep_policy(Broken(), PICK_PLACE, GRID, episodes=1, out=tmp_path / "broken")
    with pytest.raises(StateError, match="Python object"):
        PolicySpec("python:Scripted").build(make_task("metaworld/pick-place-v3"))


def test_the_readme_example_runs_as_written(tmp_path, monkeypatch, capsys):
    text = README.read_text()
    marker = text.index("<!-- test: gym-example -->")
    block = re.search(r"```python\n(.*?)```", text[marker:], re.DOTALL)
    assert block is not None and text[marker:].index("```python") < 40
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
        exec(compile(block.group(1), "README.md:gym-example", "exec"), {"__name__": "readme"})
    printed = capsys.readouterr().out
    assert "[-0.3  0.   0.   0. ]" in printed and "(2/2)" in printed
    assert (tmp_path / "results" / "scripted" / CURVE_FILE).is_file()
