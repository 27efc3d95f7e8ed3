"""Meta-World MT1 tasks (``metaworld/<env-name>``) with dict observations and scripted experts.

Facts this module rests on (measured): actions are 4-d in
[-1, 1] (xyz at 1 cm per unit, then the gripper); the raw observation is 39-d:
[0:18] the current frame, [18:36] the previous frame, [36:39] the goal. The
previous frame is dropped from ``state``: it would leak history into a policy
that is meant to be reactive.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from icadapt.envs.base import ScriptedExpert, Task, before_gl_context
from icadapt.errors import InputError

STATE_SLICES = (slice(0, 18), slice(36, 39))
PROPRIO = slice(0, 4)  # hand xyz and gripper opening

# The model's own cameras, and icadapt's ``workspace`` view. Meta-World's cameras sit a metre or more from
# the table, where pick-place's puck is one or two pixels wide at 64 px (measured on ``corner``) and a
# pixel policy cannot find it; ``workspace`` is a free camera that looks at the middle of the objects'
# and goals' ranges from the front left, close enough that the puck spans three or four pixels while the
# hand stays in view at the highest goal.
MODEL_CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
WORKSPACE_VIEW = {"lookat": (0.0, 0.75, 0.15), "distance": 1.0, "azimuth": 150.0, "elevation": -30.0}
CAMERAS = (*MODEL_CAMERAS, "workspace")


def _env_classes() -> dict[str, type]:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return ALL_V3_ENVIRONMENTS


class MetaWorldEnv(gym.Env):
    """One Meta-World MT1 task, goal observable, with a fresh seeded variation per reset.

    MT1's own wrappers cycle through 50 fixed variations; here the object and
    goal positions are drawn from the env's rng, which ``reset(seed=k)`` seeds,
    so episode k is the same for every policy. The episode terminates on
    success (``info["success"]``) and is truncated at ``max_episode_steps``.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, env_name: str, obs_mode: str, max_episode_steps: int, camera: str, image_size: int) -> None:
        classes = _env_classes()
        if env_name not in classes:
            raise InputError(f"unknown Meta-World task {env_name!r}; known: {', '.join(sorted(classes))}")
        sim = classes[env_name]()
        # What metaworld's goal-observable constructor does, minus its global-rng juggling.
        sim._partially_observable = False
        sim._set_task_called = True
        sim._freeze_rand_vec = False
        sim.seeded_rand_vec = True
        del sim.sawyer_observation_space
        sim.max_path_length = max_episode_steps + 1  # our TimeLimit, not the sim's, ends episodes
        self.sim = sim
        self.env_name = env_name
        self.obs_mode = obs_mode
        self.max_episode_steps = max_episode_steps
        self.camera = camera
        self.image_size = image_size
        self._renderer = None
        self._view = None  # the free camera of the ``workspace`` view, built with the renderer
        self._steps = 0
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        spaces: dict[str, gym.Space] = {
            "state": gym.spaces.Box(-np.inf, np.inf, shape=(21,), dtype=np.float32),
            "privileged": gym.spaces.Box(-np.inf, np.inf, shape=(39,), dtype=np.float64),
        }
        if obs_mode == "pixels":
            spaces["pixels"] = gym.spaces.Box(0, 255, shape=(image_size, image_size, 3), dtype=np.uint8)
            spaces["proprio"] = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
        self.observation_space = gym.spaces.Dict(spaces)

    def _observe(self, raw: np.ndarray) -> dict[str, np.ndarray]:
        obs = {
            "state": np.concatenate([raw[s] for s in STATE_SLICES]).astype(np.float32),
            "privileged": raw.astype(np.float64),
        }
        if self.obs_mode == "pixels":
            obs["pixels"] = self.render()
            obs["proprio"] = raw[PROPRIO].astype(np.float32)
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.sim.seed(seed)
        raw, _ = self.sim.reset()
        self._steps = 0
        if self.obs_mode == "pixels":
            import mujoco

            # The reset moves the goal's marker without recomputing world positions, so the first frame
            # would show it where it stood before the reset placed it.
            mujoco.mj_forward(self.sim.model, self.sim.data)
        return self._observe(raw), {"success": False}

    def step(self, action):
        raw, reward, _, _, info = self.sim.step(np.asarray(action, dtype=np.float32))
        self._steps += 1
        success = bool(info.get("success", 0.0))
        truncated = self._steps >= self.max_episode_steps and not success
        info = {"success": success}
        return self._observe(raw), float(reward), success, truncated, info

    def render(self) -> np.ndarray:
        """An upright ``image_size`` square RGB frame from ``camera``.

        Meta-World's cameras render upside down (checked by eye on ``corner``),
        so their frames are flipped vertically; the free ``workspace`` view renders upright.
        """
        import mujoco

        if self._renderer is None:
            before_gl_context()
            model = self.sim.model
            model.vis.quality.offsamples = 0  # no multisampling: ~6 ms a frame on CPU instead of ~40
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.image_size)
            model.vis.global_.offheight = max(model.vis.global_.offheight, self.image_size)
            self._renderer = mujoco.Renderer(model, self.image_size, self.image_size)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            if self.camera == "workspace":
                self._view = mujoco.MjvCamera()
                self._view.type = mujoco.mjtCamera.mjCAMERA_FREE
                self._view.lookat[:] = WORKSPACE_VIEW["lookat"]
                for name in ("distance", "azimuth", "elevation"):
                    setattr(self._view, name, WORKSPACE_VIEW[name])
        if self._view is None:
            self._renderer.update_scene(self.sim.data, camera=self.camera)
            return np.ascontiguousarray(self._renderer.render()[::-1])
        self._renderer.update_scene(self.sim.data, camera=self._view)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.sim.close()


class MetaWorldExpert(ScriptedExpert):
    """Meta-World's scripted policy for the task, batched over env slots."""

    def __init__(self, env_name: str, noise: float = 0.0, seed: int = 0) -> None:
        super().__init__(noise, seed)
        from metaworld.policies import ENV_POLICY_MAP

        if env_name not in ENV_POLICY_MAP:
            raise InputError(f"Meta-World task {env_name!r} has no scripted policy")
        self._policy = ENV_POLICY_MAP[env_name]()

    def clean_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        raw = np.asarray(obs["privileged"])
        with warnings.catch_warnings():
            # Its proportional gains exceed the action box far from a target, and it warns so on every call;
            # the action is clipped to [-1, 1] here, as the environment would, so there is nothing to act on.
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)
            return np.stack([np.clip(self._policy.get_action(r), -1.0, 1.0) for r in raw])


@dataclass(frozen=True)
class MetaWorldTask(Task):
    """``metaworld/<env-name>``, e.g. ``metaworld/pick-place-v3``.

    The default step limit, 200, is over three times the expert's 54–63 steps on
    pick-place, so a policy that adapts late still has room, while a lost one
    does not burn Meta-World's own 500.
    """

    max_episode_steps: int = 200
    camera: str = "corner"
    image_size: int = 64

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.image_size < 8:
            raise InputError(f"task {self.name!r}: image_size must be >= 8, got {self.image_size}")
        if self.camera not in CAMERAS:
            raise InputError(f"task {self.name!r}: camera must be one of {', '.join(CAMERAS)}, got {self.camera!r}")
        classes = _env_classes()  # imports Meta-World here, not at import: listing tasks stays cheap
        if self.env_name not in classes:
            raise InputError(f"unknown Meta-World task {self.env_name!r}; known: {', '.join(sorted(classes))}")

    @property
    def env_name(self) -> str:
        return self.name.split("/", 1)[1]

    @property
    def action_dim(self) -> int:
        return 4

    @property
    def motion_dims(self) -> tuple[int, ...]:
        return (0, 1, 2)

    @property
    def proprio_dims(self) -> tuple[int, ...]:
        return tuple(range(PROPRIO.stop))

    @property
    def gripper_dims(self) -> tuple[int, ...]:
        return (3,)

    def make_env(self) -> gym.Env:
        return MetaWorldEnv(self.env_name, self.obs_mode, self.max_episode_steps, self.camera, self.image_size)

    def make_expert(self, noise: float = 0.0, seed: int = 0) -> MetaWorldExpert:
        return MetaWorldExpert(self.env_name, noise, seed)

    def settings(self) -> dict[str, Any]:
        return {**super().settings(), "camera": self.camera, "image_size": self.image_size}
