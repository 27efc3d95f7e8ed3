"""LIBERO tasks, the scripted expert and the demo importer, on the real simulator (libero_90 #60)."""

import subprocess
import sys

import h5py
import numpy as np
import pytest
from official_libero import write_official_file

from icadapt.envs import make_task
from icadapt.envs.libero import LiberoTask, configure_libero

configure_libero()  # before libero.libero is imported: the original package would prompt for paths
pytest.importorskip("libero.libero")

from icadapt.data.episodes import read_episodes  # noqa: E402
from icadapt.data.filtering import remove_noops  # noqa: E402
from icadapt.data.libero_import import import_libero  # noqa: E402

TASK = "libero/libero_90/60"


@pytest.fixture(scope="module")
def state_env():
    env = make_task(TASK).make_env()
    yield env
    env.close()


def rollout(env, expert, seed):
    """One expert episode: (observations before each action, actions, info after reset, success)."""
    obs, first = env.reset(seed=seed)
    expert.reset()
    observed, actions = [], []
    info = first
    for _ in range(env.max_episode_steps):
        action = expert.select_action({k: v[None] for k, v in obs.items()})[0]
        observed.append(obs)
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return observed, np.asarray(actions), first, info["success"]


def table_minus_wall(frame):
    """Red-minus-blue in the bottom quarter (the brown table) minus the same in the top quarter (robot, wall)."""
    rb = frame[..., 0].astype(float) - frame[..., 2].astype(float)
    quarter = frame.shape[0] // 4
    return rb[-quarter:].mean() - rb[:quarter].mean()


def test_task_names_settings_and_registry():
    task = make_task(TASK, max_episode_steps=400, image_size=64)
    assert isinstance(task, LiberoTask) and (task.suite, task.index) == ("libero_90", 60)
    assert make_task(task.name, **task.settings()) == task
    assert task.motion_dims == (0, 1, 2, 3, 4, 5) and task.gripper_dims == (6,)
    for bad in ("libero/libero_90", "libero/libero_90/x", "libero//3"):
        with pytest.raises(ValueError, match="libero/<suite>/<index>"):
            make_task(bad)
    with pytest.raises(ValueError, match="no scripted expert for task 'libero/libero_90/3'"):
        make_task("libero/libero_90/3").make_expert()
    with pytest.raises(ValueError, match="unknown LIBERO suite 'no_suite'"):
        make_task("libero/no_suite/0").make_env()
    with pytest.raises(ValueError, match="has tasks 0..89, got 90"):
        make_task("libero/libero_90/90").make_env()


def test_state_mode_observations_and_determinism(state_env):
    env = state_env
    assert "pick up the black bowl on the left" in env.instruction
    obs, info = env.reset(seed=3)
    assert set(obs) == {"state", "privileged"} and info["init_state_index"] == 3
    assert obs["state"].shape == (8 + 7 * 5,) and obs["state"].dtype == np.float32
    priv = obs["privileged"]
    np.testing.assert_allclose(priv[: len(obs["state"])], obs["state"], rtol=1e-6)
    bowl = 8 + 7 * env.object_names.index("akita_black_bowl_1")
    np.testing.assert_allclose(priv[-6:-3], priv[bowl : bowl + 3])  # the object to pick
    assert 0.4 < priv[-1] < 0.55  # the tray's contain region, above the table
    np.testing.assert_array_equal(env.reset(seed=53)[0]["state"], obs["state"])  # seed k uses initial state k mod 50

    rng = np.random.default_rng(0)
    moves = np.concatenate([rng.uniform(-1, 1, (15, 6)), np.sign(rng.uniform(-1, 1, (15, 1)))], axis=1)

    def trajectory(seed):
        env.reset(seed=seed)
        return np.stack([env.step(a)[4]["sim_state"] for a in moves])

    first = trajectory(3)
    trajectory(5)  # ends with another gripper command, which a soft reset would otherwise carry over
    np.testing.assert_array_equal(trajectory(3), first)
    _, reward, terminated, truncated, info = env.step(np.zeros(7))
    assert reward == 0.0 and not terminated and not truncated and info["success"] is False


@pytest.mark.slow
def test_expert_solves_ten_initial_states(state_env):
    expert = make_task(TASK).make_expert()
    outcomes = [rollout(state_env, expert, seed) for seed in range(10)]
    assert all(success for *_, success in outcomes)
    assert all(len(actions) < 150 for _, actions, *_ in outcomes)


def test_expert_keeps_one_phase_per_env_slot(state_env):
    single = make_task(TASK).make_expert()
    observed, actions = [], []
    obs, _ = state_env.reset(seed=0)
    single.reset()
    for _ in range(40):
        observed.append(obs["privileged"])
        actions.append(single.select_action({"privileged": obs["privileged"][None]})[0])
        obs, *_ = state_env.step(actions[-1])
    actions = np.asarray(actions)
    closing = int(np.argmax(actions[:, 6] > 0))
    assert closing > 0, "the expert should have closed the gripper within 40 steps"

    batched = make_task(TASK).make_expert()
    for t in range(closing + 1):
        both = batched.select_action({"privileged": np.stack([observed[t], observed[0]])})
        np.testing.assert_array_equal(both[0], actions[t])
        np.testing.assert_array_equal(both[1], actions[0])  # a slot that never moves stays approaching
    batched.reset([0])
    both = batched.select_action({"privileged": np.stack([observed[closing], observed[0]])})
    assert both[0, 6] == -1.0, "a reset slot starts over with an open gripper"
    np.testing.assert_array_equal(both[1], actions[0])
    with pytest.raises(ValueError, match="phases for 2 env slots but got a batch of 3"):
        batched.select_action({"privileged": np.stack([observed[0]] * 3)})


def test_the_expert_labelling_another_actor_reads_the_grasp_from_the_state(state_env):
    """DAgger: where the actor carries the bowl, the labeller's own phase machine never grasped it."""
    observed, actions, *_ = rollout(state_env, make_task(TASK).make_expert(), seed=0)
    bowl_z = np.array([obs["privileged"][-6:-3][2] for obs in observed])
    carried = int(np.argmax(bowl_z > bowl_z[0] + 0.04))
    assert carried > 0 and actions[carried, 6] > 0 and actions[carried, 2] > 0, "the expert lifts the bowl it holds"
    seen = [observed[0]["privileged"], observed[carried]["privileged"]]

    def labels(expert):
        expert.reset()
        return [expert.clean_action({"privileged": p[None]})[0] for p in seen]

    plain = make_task(TASK).make_expert()
    follower = plain.for_actor()
    assert follower.follow_state and not plain.follow_state
    assert labels(plain)[1][6] < 0, "a machine that never grasped labels the carried bowl 'open'"
    held = labels(follower)[1]
    assert held[6] > 0 and held[2] > 0, "the follower labels it 'hold and lift'"
    np.testing.assert_array_equal(labels(follower)[0], labels(plain)[0])  # before any grasp the two agree

    start, carried_bowl = seen
    for by, grasped in (([0.02, 0.0, -0.01], True), ([0.1, 0.0, 0.0], False)):  # another grasp on the rim; none
        moved = carried_bowl.copy()
        moved[:3] += by
        seen = [start, moved]
        assert (labels(follower)[1][6] > 0) == grasped, f"hand moved by {by} from the script's grasp"


@pytest.mark.slow
def test_pixels_mode_renders_upright_frames(state_env):
    import mujoco

    env = make_task(TASK, obs_mode="pixels", wrist_camera=True).make_env()
    try:
        obs, _ = env.reset(seed=0)
        frame = obs["pixels"]
        assert frame.shape == (128, 128, 3) and frame.dtype == np.uint8
        assert obs["wrist_pixels"].shape == (128, 128, 3) and not np.array_equal(obs["wrist_pixels"], frame)
        np.testing.assert_array_equal(obs["proprio"], obs["state"][:8])
        # Upright: the brown table fills the bottom of the agentview frame, the robot and the wall its top.
        assert table_minus_wall(frame) > 20
        # robosuite samples observations a few physics substeps before a step ends; render() shows its end.
        assert np.abs(env.render().astype(int) - frame).mean() < 0.5
        state_env.reset(seed=0)
        assert np.abs(state_env.render().astype(int) - frame).mean() < 0.5  # state mode renders on demand
        # Not mirrored either: an independent renderer that returns rows top-first agrees with the frame,
        # and agrees less with it turned by 180 degrees (what lerobot and OpenVLA feed their policies).
        model, data = env._sim.model._model, env._sim.data._data
        option = mujoco.MjvOption()
        option.geomgroup[0] = 0
        with mujoco.Renderer(model, 128, 128) as renderer:
            renderer.update_scene(data, camera="agentview", scene_option=option)
            reference = renderer.render().astype(float).mean(axis=2)
        gray = frame.astype(float).mean(axis=2)
        same = np.corrcoef(gray.ravel(), reference.ravel())[0, 1]
        turned = np.corrcoef(gray[::-1, ::-1].ravel(), reference.ravel())[0, 1]
        assert same > 0.9 and same > turned + 0.2, (same, turned)

        # Cameras pause while the scene settles after a reset; the frames must not show it.
        def frames():
            obs, _ = env.reset(seed=2)
            steps = [env.step(np.r_[0.5, -0.5, 0.2, 0, 0, 0, -1])[0] for _ in range(3)]
            return [o[key] for o in (obs, *steps) for key in ("pixels", "wrist_pixels")]

        paused = frames()
        env._enable_cameras = lambda enabled: None  # every settle step renders, as plain robosuite would
        for fast, plain in zip(paused, frames()):
            np.testing.assert_array_equal(fast, plain)
    finally:
        env.close()


def with_noops(actions, states, positions):
    """Insert motionless steps that keep the previous gripper command (the first one: open)."""
    for p in sorted(positions, reverse=True):
        noop = np.zeros(7)
        noop[6] = actions[p - 1, 6] if p > 0 else -1.0
        actions = np.insert(actions, p, noop, axis=0)
        states = np.insert(states, p, states[p], axis=0)
    return actions, states


@pytest.mark.slow
def test_import_replays_official_demos_without_noops(state_env, tmp_path):
    env = state_env
    task = make_task(TASK)
    seed = 1
    _, actions, first, success = rollout(env, task.make_expert(), seed)
    assert success
    # LIBERO's states[0] is the state before settling; a replay uses no later row.
    states = np.concatenate([env.init_states[seed][None], np.repeat(first["sim_state"][None], len(actions) - 1, 0)])
    stopped = (actions[:5], np.repeat(env.init_states[0][None], 5, 0))  # stops far from the tray: must fail
    solved = with_noops(actions, states, positions=(0, 30, 31))
    src = tmp_path / "LIVING_ROOM_SCENE4_demo.hdf5"
    write_official_file(src, env, [stopped, solved])

    out = tmp_path / "imported.hdf5"
    report = import_libero(src, out, TASK, image_size=64, wrist_camera=False, progress=False)
    assert (report.demos, report.kept, report.failed, report.noops_removed) == (2, 1, ("demo_0",), 3)
    assert len(remove_noops(actions, task.motion_dims, task.gripper_dims)) == len(actions), "the expert makes no no-ops"

    imported = read_episodes(out)
    assert imported.task == TASK and imported.settings["obs_mode"] == "pixels" and imported.settings["image_size"] == 64
    (episode,) = imported.episodes
    # What the replay must be: the source's kept actions, open loop from the same initial state.
    obs, info = env.reset(seed=seed)
    expected_states, expected_obs, kept = [info["sim_state"]], [obs["state"]], []
    for t in remove_noops(solved[0], task.motion_dims, task.gripper_dims):
        kept.append(solved[0][t])
        obs, _, success, _, info = env.step(solved[0][t])
        if success:
            break
        expected_states.append(info["sim_state"])
        expected_obs.append(obs["state"])
    np.testing.assert_array_equal(episode.actions, np.asarray(kept, dtype=np.float32))
    np.testing.assert_array_equal(episode.actions, actions.astype(np.float32))  # the injected no-ops are gone
    np.testing.assert_array_equal(episode.obs["state"], np.stack(expected_obs))
    np.testing.assert_array_equal(episode.states, np.stack(expected_states))
    assert episode.attrs["source_demo"] == "demo_1" and episode.attrs["init_state_index"] == seed
    assert episode.attrs["noops_removed"] == 3 and episode.attrs["steps_after_success"] == 0
    np.testing.assert_array_equal(episode.attrs["init_state"], env.init_states[seed])
    assert episode.dones[-1] and episode.rewards[-1] == 1.0
    pixels = episode.obs["pixels"]
    assert set(episode.obs) == {"state", "pixels", "proprio"}
    assert pixels.shape == (len(episode), 64, 64, 3) and pixels.dtype == np.uint8
    assert table_minus_wall(pixels[0]) > 20  # re-rendered upright, not the source's blank frames

    with h5py.File(src, "a") as f:
        f["data"].attrs["bddl_file_name"] = "libero_90/KITCHEN_SCENE1_open_the_bottom_drawer_of_the_cabinet.bddl"
    with pytest.raises(ValueError, match="demos are of 'KITCHEN_SCENE1"):
        import_libero(src, tmp_path / "other.hdf5", TASK, obs_mode="state", progress=False)
    with pytest.raises(FileExistsError, match="imported.hdf5 exists"):
        import_libero(src, out, TASK, progress=False)


def test_loading_libero_prints_no_robosuite_macro_advice():
    """robosuite's "No private macro file found!" (three lines on every import) is not for icadapt's users;
    its defaults stay in force."""
    code = ("from icadapt.envs.libero.runtime import _libero_modules; _libero_modules(); import robosuite.macros as m; "
            "print(m.SIMULATION_TIMESTEP)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert "macro" not in done.stderr and "macro" not in done.stdout
    assert float(done.stdout.strip().splitlines()[-1]) == 0.002
