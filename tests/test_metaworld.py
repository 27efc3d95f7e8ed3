"""Meta-World tasks, the dynamics wrapper and the scripted expert, on the real simulator."""

import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from icadapt.dynamics import parse_dynamics
from icadapt.envs import make_task
from icadapt.envs.wrappers import DynamicsWrapper


def run_expert(task, dynamics_spec: str, seeds) -> list[bool]:
    env = DynamicsWrapper(task.make_env(), parse_dynamics(dynamics_spec))
    expert = task.make_expert()
    outcomes = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        info = {"success": False}
        for _ in range(task.max_episode_steps):
            obs, _, terminated, truncated, info = env.step(expert.select_action({k: v[None] for k, v in obs.items()})[0])
            if terminated or truncated:
                break
        outcomes.append(info["success"])
    env.close()
    return outcomes


def test_state_observation_drops_the_stacked_previous_frame():
    env = make_task("metaworld/pick-place-v3").make_env()
    obs, _ = env.reset(seed=0)
    raw = obs["privileged"]
    assert obs["state"].shape == (21,) and obs["state"].dtype == np.float32
    np.testing.assert_allclose(obs["state"], np.concatenate([raw[:18], raw[36:39]]).astype(np.float32))
    assert np.any(raw[36:39] != 0), "the goal must be observable"
    env.close()


def test_reset_seed_gives_fresh_reproducible_variations():
    env = make_task("metaworld/pick-place-v3").make_env()
    first = [env.reset(seed=s)[0]["state"] for s in (0, 1, 2)]
    again = env.reset(seed=1)[0]["state"]
    np.testing.assert_array_equal(first[1], again)
    assert not np.allclose(first[0], first[1]) and not np.allclose(first[1], first[2])
    env.close()


@pytest.mark.parametrize("name", ["metaworld/push-v3", "metaworld/reach-v3"])
def test_other_mt1_tasks_build_and_step(name):
    env = make_task(name).make_env()
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))
    assert obs["state"].shape == (21,) and np.isfinite(reward) and "success" in info
    env.close()


def test_unknown_task_is_refused_with_the_known_names():
    with pytest.raises(ValueError, match="unknown Meta-World task 'no-such-v3'"):
        make_task("metaworld/no-such-v3").make_env()
    with pytest.raises(ValueError, match="unknown simulator 'gazebo'"):
        make_task("gazebo/pick")


def test_wrapper_executes_f_of_commanded_step_by_step():
    spec = "affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)"
    dynamics = parse_dynamics(spec)
    env = DynamicsWrapper(make_task("metaworld/pick-place-v3").make_env(), dynamics)
    _, info = env.reset(seed=3)
    theta = info["theta"]
    np.testing.assert_array_equal(theta, dynamics.sample(np.random.default_rng(3)))
    rng = np.random.default_rng(0)
    sent = []
    inner_step = env.env.step
    env.env.step = lambda a: (sent.append(np.array(a)), inner_step(a))[1]
    for t in range(5):
        commanded = rng.uniform(-1.5, 1.5, size=4)
        _, _, _, _, info = env.step(commanded)
        expected = dynamics.apply(commanded, theta, t)
        assert info["t"] == t
        np.testing.assert_allclose(info["commanded"], commanded)
        np.testing.assert_allclose(info["executed"], expected)
        np.testing.assert_allclose(sent[-1], expected, rtol=1e-6)
        np.testing.assert_array_equal(info["theta"], theta)
    assert np.isinf(env.action_space.high).all(), "commanded actions may leave the env's box"
    env.close()


def test_wrapper_takes_a_given_theta_and_checks_its_shape():
    env = DynamicsWrapper(make_task("metaworld/reach-v3").make_env(), parse_dynamics("additive:x:U(-0.5,0.5)"))
    _, info = env.reset(seed=0, options={"theta": [0.25]})
    np.testing.assert_array_equal(info["theta"], [0.25])
    with pytest.raises(ValueError, match="theta for 'additive:x:U\\(-0.5,0.5\\)' must have shape \\(1,\\)"):
        env.reset(seed=0, options={"theta": [0.1, 0.2]})
    env.close()


def test_pixels_mode_renders_an_upright_frame_plus_proprio():
    task = make_task("metaworld/pick-place-v3", obs_mode="pixels")
    env = task.make_env()
    obs, _ = env.reset(seed=0)
    frame = obs["pixels"]
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8 and frame.std() > 10
    assert obs["proprio"].shape == (4,)
    # Upright from the corner camera: the wooden table top fills the lower half and the red arm hangs from above.
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    wood = (r > g + 15) & (g > b + 10) & (r < 220)
    arm = (r > 120) & (g < 60) & (b < 60)
    assert wood[32:].mean() > 0.2 > wood[:32].mean()
    assert arm[:32].mean() > 2 * arm[32:].mean()
    env.close()


def puck_pixels(camera: str, seeds) -> list[int]:
    """How many pixels of each reset frame show pick-place's puck, read from a segmentation render."""
    import mujoco

    env = make_task("metaworld/pick-place-v3", obs_mode="pixels", camera=camera).make_env()
    counts = []
    for seed in seeds:
        env.reset(seed=seed)
        env._renderer.enable_segmentation_rendering()
        segments = env.render()
        env._renderer.disable_segmentation_rendering()
        model = env.sim.model
        puck = np.flatnonzero(model.geom_bodyid == model.body("obj").id)
        counts.append(int((np.isin(segments[..., 0], puck) & (segments[..., 1] == mujoco.mjtObj.mjOBJ_GEOM)).sum()))
    env.close()
    return counts


def test_the_workspace_camera_shows_the_puck_that_corner_barely_does():
    corner, workspace = puck_pixels("corner", range(4)), puck_pixels("workspace", range(4))
    assert max(corner) <= 8 and min(workspace) >= 10, (corner, workspace)
    frame = make_task("metaworld/pick-place-v3", obs_mode="pixels", camera="workspace").make_env().reset(seed=0)[0]
    r, g, b = (frame["pixels"][..., i].astype(int) for i in range(3))
    wood = (r > g + 15) & (g > b + 10) & (r < 220)
    assert wood[40:].mean() > 0.5 > wood[:16].mean()  # upright: the table top below, the wall above


def test_a_reset_frame_shows_the_goal_its_observation_reports():
    """The reset moves the goal's marker without recomputing world positions: the first frame showed the
    marker where an earlier draw of the reset had put it, away from the goal the state reports."""
    env = make_task("metaworld/pick-place-v3", obs_mode="pixels").make_env()
    for seed in (5, 6):
        obs, _ = env.reset(seed=seed)
        marker = env.sim.data.site_xpos[env.sim.model.site("goal").id]  # what the frame was rendered from
        np.testing.assert_allclose(marker, obs["state"][18:21], atol=1e-6)
    env.close()


def test_task_options_are_read_by_their_types_and_refused_by_name():
    from icadapt.envs import parse_task_options, recorded_settings
    from icadapt.errors import InputError

    assert parse_task_options("metaworld/reach-v3", ["camera=workspace", "image_size=96"]) == {
        "camera": "workspace", "image_size": 96}
    for bad, says in (("obs_mode=pixels", "KEY one of"), ("image_size=big", "image_size must be int"),
                      ("camera", "expected KEY=VALUE")):
        with pytest.raises(InputError, match=says):
            parse_task_options("metaworld/reach-v3", [bad])
    with pytest.raises(InputError, match="camera must be one of corner.*workspace, got 'side'"):
        make_task("metaworld/reach-v3", camera="side")
    with pytest.raises(InputError, match="takes no options"):
        parse_task_options("toy/task", ["camera=corner"])
    # An episode file's settings also hold its noise and seed; only the task's own rebuild it.
    assert recorded_settings("metaworld/reach-v3", {"camera": "corner4", "expert_noise": 0.3, "obs_mode": "pixels",
                                                   "seed": 1}) == {"camera": "corner4"}


def test_a_process_that_renders_can_then_import_the_training_stack():
    """Mesa's LLVM, loaded by the first GL context, crashed a later ``import triton`` (diffusers imports it):
    collecting pixel demonstrations and then training in one process died with SIGSEGV."""
    code = ("from icadapt.envs import make_task; env = make_task('metaworld/pick-place-v3', obs_mode='pixels')"
            ".make_env(); env.reset(seed=0); env.close(); import diffusers; print('imported')")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0 and done.stdout.strip().endswith("imported"), done.stderr[-2000:]


@pytest.mark.slow
def test_expert_solves_pick_place_and_collapses_under_a_bias():
    task = make_task("metaworld/pick-place-v3")
    nominal = run_expert(task, "none", range(20))
    assert sum(nominal) >= 19, f"expert solved only {sum(nominal)}/20 nominal episodes"
    biased = run_expert(task, "additive:x:=0.3", range(10))
    assert sum(biased) <= 1, f"a reactive expert should fail under x bias 0.3, solved {sum(biased)}/10"


def test_the_expert_silences_meta_worlds_gain_warning_and_only_that():
    task = make_task("metaworld/pick-place-v3")
    env, expert = task.make_env(), task.make_expert()
    obs, _ = env.reset(seed=0)
    own = []  # what Meta-World's own policy warns on the same observations (from step 31 on for this seed)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(40):
            expert._policy.get_action(obs["privileged"])
            own += [str(w.message) for w in caught]
            caught.clear()
            action = expert.select_action({k: v[None] for k, v in obs.items()})[0]
            assert caught == []
            obs, *_ = env.step(action)
        assert own and set(own) == {"Constant(s) may be too high. Environments clip response to [-1, 1]"}
        warnings.warn("another warning", UserWarning)  # the filters in force before are back
        assert [str(w.message) for w in caught] == ["another warning"]
    env.close()
