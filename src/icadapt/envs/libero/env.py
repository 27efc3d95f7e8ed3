"""One LIBERO task as a gymnasium env (`LiberoEnv`), the benchmark's files for it (`task_files`), and the
teardown of its renderers."""

from __future__ import annotations

import atexit
import contextlib
import io
import weakref
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from icadapt.envs.base import before_gl_context
from icadapt.envs.libero.expert import EXPERT_RECIPES
from icadapt.envs.libero.runtime import _libero_modules
from icadapt.errors import InputError

if TYPE_CHECKING:
    from icadapt.envs.libero.task import LiberoTask

SETTLE_STEPS = 10
SETTLE_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)
AGENTVIEW = "agentview"
EYE_IN_HAND = "robot0_eye_in_hand"
PROPRIO_DIM = 8  # eef position 3, eef axis-angle 3, gripper finger positions 2


# ---------------------------------------------------------------------------
# renderer teardown
#
# robosuite registers eglTerminate with atexit when it makes its first GL
# context, and frees contexts in __del__; at interpreter exit the display is
# already gone and every live context prints an EGLError. Freeing our contexts
# in close(), or from a hook registered after robosuite's (atexit runs hooks in
# reverse order), avoids that.

_LIVE_ENVS: weakref.WeakSet[LiberoEnv] = weakref.WeakSet()
_EXIT_HOOK = False


def _track_renderer(env: LiberoEnv) -> None:
    global _EXIT_HOOK
    _LIVE_ENVS.add(env)
    if not _EXIT_HOOK:
        atexit.register(_free_all_renderers)
        _EXIT_HOOK = True


def _free_all_renderers() -> None:
    for env in list(_LIVE_ENVS):
        env._free_renderer()


# ---------------------------------------------------------------------------
# the environment


@dataclass(frozen=True)
class LiberoFiles:
    """What the benchmark says about one task."""

    problem: str  # LIBERO's task name, e.g. LIVING_ROOM_SCENE4_pick_up_the_black_bowl_on_the_left_and_..
    instruction: str
    bddl_file: str
    init_states: np.ndarray  # (50, S) flattened simulator states


def task_files(task: LiberoTask) -> LiberoFiles:
    """Look the task up in its benchmark suite (cheap: no simulator is built)."""
    benchmark, _, _ = _libero_modules()
    suites = benchmark.get_benchmark_dict()
    if task.suite not in suites:
        raise InputError(f"task {task.name!r}: unknown LIBERO suite {task.suite!r}; known: {', '.join(sorted(suites))}")
    with contextlib.redirect_stdout(io.StringIO()):  # libero prints the task order it uses
        bench = suites[task.suite]()
    if not 0 <= task.index < bench.n_tasks:
        raise InputError(f"task {task.name!r}: suite {task.suite} has tasks 0..{bench.n_tasks - 1}, got {task.index}")
    return LiberoFiles(
        problem=bench.get_task(task.index).name,
        instruction=bench.get_task(task.index).language,
        bddl_file=bench.get_task_bddl_file_path(task.index),
        init_states=np.asarray(bench.get_task_init_states(task.index), dtype=np.float64),
    )


class LiberoEnv(gym.Env):
    """One LIBERO task as a gymnasium env with dict observations.

    ``reset(seed=k)`` starts from the benchmark's initial state ``k mod 50``
    (without a seed, one drawn from the env's rng), then runs 10 settle steps
    ``[0, 0, 0, 0, 0, 0, -1]``. The episode terminates on ``check_success()``
    and is truncated after ``max_episode_steps``.

    Observations:

    - ``state`` (float32): eef position (3), eef orientation as axis-angle (3,
      as lerobot and OpenVLA), gripper finger positions (2), then position (3)
      and quaternion (4, xyzw, as robosuite reports it) of every task object.
    - ``privileged`` (float64): ``state``, then, for tasks with a scripted
      expert, the position of the object to pick and of the place site.
    - ``pixels`` mode only: ``pixels`` (agentview), optionally
      ``wrist_pixels`` (eye-in-hand), both ``image_size`` square uint8 and
      upright, and ``proprio`` (the first 8 entries of ``state``).

    ``info`` holds ``success``, ``sim_state`` (the flattened MuJoCo state the
    observation was made in; LIBERO's ``states``) and, after a reset,
    ``init_state_index`` (-1 for `reset_to_state`).
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, task: LiberoTask) -> None:
        files = task_files(task)
        _, ControlEnv, OffScreenRenderEnv = _libero_modules()
        from robosuite.utils.transform_utils import quat2axisangle

        self._quat2axisangle = quat2axisangle
        self.task = task
        self.problem = files.problem
        self.instruction = files.instruction
        self.bddl_file = files.bddl_file
        self.init_states = files.init_states
        self.recipe = EXPERT_RECIPES.get((task.suite, task.index))
        # Soft resets (~10 ms instead of 2-4 s); our own step limit ends episodes, not robosuite's horizon.
        common = dict(bddl_file_name=self.bddl_file, hard_reset=False, ignore_done=True)
        self._cameras: list[str] = []
        if task.obs_mode == "pixels":
            self._cameras = [AGENTVIEW] + ([EYE_IN_HAND] if task.wrist_camera else [])
            before_gl_context()
            self._env = OffScreenRenderEnv(
                camera_names=self._cameras, camera_heights=task.image_size, camera_widths=task.image_size, **common
            )
            _track_renderer(self)
        else:
            # No GL context at all: state mode runs where no renderer works, and ~3 s faster to build.
            self._env = ControlEnv(use_camera_obs=False, has_offscreen_renderer=False, **common)
        self._sim = self._env.sim
        self._robot = self._env.env.robots[0]
        self.object_names = list(self._env.env.objects_dict)
        self._site_id = None if self.recipe is None else self._sim.model.site_name2id(self.recipe.site)
        self._steps = 0
        self.max_episode_steps = task.max_episode_steps
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(7,), dtype=np.float32)
        state_dim = PROPRIO_DIM + 7 * len(self.object_names)
        priv_dim = state_dim + (0 if self.recipe is None else 6)
        spaces: dict[str, gym.Space] = {
            "state": gym.spaces.Box(-np.inf, np.inf, shape=(state_dim,), dtype=np.float32),
            "privileged": gym.spaces.Box(-np.inf, np.inf, shape=(priv_dim,), dtype=np.float64),
        }
        if task.obs_mode == "pixels":
            image = gym.spaces.Box(0, 255, shape=(task.image_size, task.image_size, 3), dtype=np.uint8)
            spaces["pixels"] = image
            if task.wrist_camera:
                spaces["wrist_pixels"] = image
            spaces["proprio"] = gym.spaces.Box(-np.inf, np.inf, shape=(PROPRIO_DIM,), dtype=np.float32)
        self.observation_space = gym.spaces.Dict(spaces)

    @property
    def state_dim(self) -> int:
        """Length of a flattened simulator state (LIBERO's ``states`` rows)."""
        return int(self._env.get_sim_state().shape[0])

    @staticmethod
    def _upright(image: np.ndarray) -> np.ndarray:
        # OpenGL reads rows bottom-up, so robosuite's frames are upside down. Flipping the rows alone gives
        # the camera's true view (it matches mujoco.Renderer's frame, and the bowl "on the left" is on the
        # left); the 180-degree turn lerobot and OpenVLA apply also mirrors the scene left to right.
        return np.ascontiguousarray(image[::-1])

    def _observe(self, raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        # quat2axisangle clips its argument in place, hence the copy.
        axis_angle = self._quat2axisangle(np.array(raw["robot0_eef_quat"]))
        parts = [raw["robot0_eef_pos"], axis_angle, raw["robot0_gripper_qpos"]]
        for name in self.object_names:
            parts += [raw[f"{name}_pos"], raw[f"{name}_quat"]]
        state = np.concatenate(parts).astype(np.float64)
        privileged = state
        if self.recipe is not None:
            privileged = np.concatenate([state, raw[f"{self.recipe.obj}_pos"], self._sim.data.site_xpos[self._site_id]])
        obs = {"state": state.astype(np.float32), "privileged": privileged.astype(np.float64)}
        if self.task.obs_mode == "pixels":
            obs["pixels"] = self._upright(raw[f"{AGENTVIEW}_image"])
            if self.task.wrist_camera:
                obs["wrist_pixels"] = self._upright(raw[f"{EYE_IN_HAND}_image"])
            obs["proprio"] = state[:PROPRIO_DIM].astype(np.float32)
        return obs

    def _info(self, success: bool) -> dict[str, Any]:
        return {"success": success, "sim_state": self._env.get_sim_state().astype(np.float64)}

    def _start_from(self, state: np.ndarray) -> dict[str, np.ndarray]:
        # LIBERO's reset samples placements from numpy's global rng (that is what env.seed sets);
        # seed it for determinism and restore it so that callers' global rng is untouched.
        saved = np.random.get_state()
        try:
            self._env.seed(0)
            self._env.reset()
        finally:
            np.random.set_state(saved)
        # A soft reset keeps the gripper's ramped command from the last episode (a hard reset rebuilds it);
        # clearing it makes episode k identical whatever ran before it.
        self._robot.gripper.current_action = np.zeros(self._robot.gripper.dof)
        self._make_current()
        # Cameras off while settling, but for the last step: 10 frames nobody sees cost about a second on CPU.
        self._enable_cameras(False)
        raw = self._env.set_init_state(state)
        for step in range(SETTLE_STEPS):
            if step == SETTLE_STEPS - 1:
                self._enable_cameras(True)
            raw, _, _, _ = self._env.step(SETTLE_ACTION)
        self._steps = 0
        return self._observe(raw)

    def _enable_cameras(self, enabled: bool) -> None:
        observables = self._env.env._observables
        # robosuite samples each observable once per control period, at a phase kept by its own timer;
        # a re-enabled camera copies the timer of the proprioceptive observables, so that its frames are
        # taken at the same physics substep as the state they come with, exactly as if it had never paused.
        clock = observables["robot0_eef_pos"]
        for name in self._cameras:
            camera = observables[f"{name}_image"]
            camera.set_enabled(enabled)
            if enabled:
                camera._time_since_last_sample = clock._time_since_last_sample
                camera._sampled = clock._sampled

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        n = len(self.init_states)
        index = seed % n if seed is not None else int(self.np_random.integers(n))
        obs = self._start_from(self.init_states[index])
        return obs, {**self._info(False), "init_state_index": index}

    def reset_to_state(self, state: np.ndarray) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode from a flattened simulator state (a demo's ``states[0]``), then settle."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self.state_dim,):
            raise InputError(f"{self.task.name}: a simulator state has shape ({self.state_dim},), got {state.shape}")
        obs = self._start_from(state)
        return obs, {**self._info(False), "init_state_index": -1}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (7,):
            raise InputError(f"{self.task.name}: actions have shape (7,), got {action.shape}")
        self._make_current()
        raw, reward, success, _ = self._env.step(action)
        self._steps += 1
        success = bool(success)
        truncated = self._steps >= self.max_episode_steps and not success
        return self._observe(raw), float(reward), success, truncated, self._info(success)

    def render(self) -> np.ndarray:
        """An upright ``image_size`` square agentview frame (state mode builds its renderer on first use)."""
        if self._sim._render_context_offscreen is None:
            from robosuite.utils.binding_utils import MjRenderContextOffscreen

            before_gl_context()
            context = MjRenderContextOffscreen(self._sim, device_id=-1)
            context.vopt.geomgroup[0] = 0  # collision geoms hidden, as robosuite does
            _track_renderer(self)
        self._make_current()
        size = self.task.image_size
        return self._upright(self._sim.render(camera_name=AGENTVIEW, width=size, height=size))

    def _make_current(self) -> None:
        # robosuite makes a GL context current only when it creates it, then renders into whichever is
        # current: with two envs (or any other renderer) in one process, frames would come out garbled.
        context = self._sim._render_context_offscreen
        if context is not None:
            context.gl_ctx.make_current()

    def _free_renderer(self) -> None:
        sim = getattr(self, "_sim", None)
        context = None if sim is None else sim._render_context_offscreen
        if context is not None:
            context.con.free()
            context.gl_ctx.free()
            sim._render_context_offscreen = None

    def close(self) -> None:
        if getattr(self, "_env", None) is None:
            return
        self._free_renderer()
        self._env.close()
        self._env = None
        _LIVE_ENVS.discard(self)
