"""The scripted pick-and-place expert: `PickPlaceRecipe`, `EXPERT_RECIPES` and `LiberoExpert`."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from icadapt.envs.base import ScriptedExpert
from icadapt.errors import InputError


@dataclass(frozen=True)
class PickPlaceRecipe:
    """A privileged pick-by-the-rim and place-in-a-region script (lengths in metres, world frame).

    The fingers close along world y, so the hand grasps the rim at ``rim``
    beside the object's origin on the side it starts from; ``grasp_height``
    is 2 cm below the rim top (0.052 m above the origin for LIBERO's bowls).
    """

    obj: str
    site: str
    rim: float = 0.047
    grasp_height: float = 0.032
    approach_height: float = 0.08
    lift_z: float = 0.68
    place_z: float = 0.49  # object origin height at release: about 3 cm above the tray floor
    gain: float = 0.05  # position error that saturates the action
    tol: float = 0.006
    close_steps: int = 12  # the fingers take about 9 steps to close on the rim
    lost: float = 0.03  # object this far from where the grasp held it: grasp again
    lift_margin: float = 0.02  # object this far above where it rested, by the hand: held (`LiberoExpert.for_actor`)
    grip_slack: float = 0.06  # how far from this script's grasp another actor's may hold the object

    def __post_init__(self) -> None:
        for key in ("rim", "gain", "tol", "lost", "lift_margin", "grip_slack"):
            if getattr(self, key) <= 0:
                raise InputError(f"PickPlaceRecipe for {self.obj!r}: {key} must be positive, got {getattr(self, key)}")
        if self.close_steps < 1:
            raise InputError(f"PickPlaceRecipe for {self.obj!r}: close_steps must be >= 1, got {self.close_steps}")


EXPERT_RECIPES: dict[tuple[str, int], PickPlaceRecipe] = {
    # LIVING_ROOM_SCENE4_pick_up_the_black_bowl_on_the_left_and_put_it_in_the_tray
    ("libero_90", 60): PickPlaceRecipe(obj="akita_black_bowl_1", site="wooden_tray_1_contain_region"),
}

APPROACH, DESCEND, CLOSE, LIFT, CARRY, LOWER, RELEASE = range(7)


class LiberoExpert(ScriptedExpert):
    """A phase machine per env slot: approach the rim, descend, close, lift, carry, lower, release.

    It reads ``obs["privileged"]``: the state vector followed by the object's
    position and the place site's position. Position actions are
    ``clip(error / gain)``; orientation actions are zero (held).

    With ``follow_state`` (`for_actor`) each step first reads a grasp from the
    state: where another actor drives the arm, a machine advanced by reaching its
    own targets would still be approaching while the actor carries the object,
    and label "open the gripper" there. The actor's grasp, wherever on the rim
    it holds, is then the one carried and placed.
    """

    def __init__(self, recipe: PickPlaceRecipe, noise: float = 0.0, seed: int = 0, follow_state: bool = False) -> None:
        super().__init__(noise, seed)
        self.recipe = recipe
        self.follow_state = follow_state
        self._phase: np.ndarray | None = None
        self._side = np.zeros(0)
        self._hold = np.zeros((0, 3))
        self._count = np.zeros(0, dtype=np.int64)
        self._rest = np.zeros(0)
        self._grip = np.zeros((0, 3))  # the actor's grasp (hand minus object) once followed; NaN before

    def for_actor(self) -> LiberoExpert:
        twin = copy.copy(self)
        twin.follow_state = True
        twin.reset()
        return twin

    def reset(self, indices: Sequence[int] | None = None) -> None:
        if indices is None:
            self._phase = None
            return
        if self._phase is None:
            return
        idx = np.asarray(indices, dtype=np.int64)
        self._phase[idx] = APPROACH
        self._side[idx] = np.nan
        self._count[idx] = 0
        self._grip[idx] = np.nan

    def _ensure_slots(self, n: int) -> None:
        if self._phase is None:
            self._phase = np.full(n, APPROACH, dtype=np.int64)
            self._side = np.full(n, np.nan)
            self._hold = np.zeros((n, 3))
            self._count = np.zeros(n, dtype=np.int64)
            self._rest = np.zeros(n)
            self._grip = np.full((n, 3), np.nan)
        elif len(self._phase) != n:
            raise InputError(
                f"expert holds phases for {len(self._phase)} env slots but got a batch of {n}; call reset()"
            )

    def clean_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        priv = np.asarray(obs["privileged"], dtype=np.float64)
        if priv.ndim != 2:
            raise InputError(f"obs['privileged'] must be a batch (N, P), got shape {priv.shape}")
        self._ensure_slots(len(priv))
        return np.stack([self._slot_action(i, p) for i, p in enumerate(priv)]).astype(np.float32)

    def _slot_action(self, i: int, priv: np.ndarray) -> np.ndarray:
        r = self.recipe
        eef, obj, site = priv[0:3], priv[-6:-3], priv[-3:]
        if np.isnan(self._side[i]):
            self._side[i] = 1.0 if eef[1] >= obj[1] else -1.0
            self._rest[i] = obj[2]
        if self.follow_state:
            self._follow_grasp(i, eef, obj)
        offset = np.array([0.0, self._side[i] * r.rim, r.grasp_height])  # hand minus object while held
        grasp = obj + offset
        if not np.isnan(self._grip[i, 0]):
            offset = self._grip[i]
        phase = self._phase[i]
        if phase in (LIFT, CARRY, LOWER) and np.linalg.norm(eef - obj - offset) > r.lost:
            phase, self._grip[i] = APPROACH, np.nan
        if phase == APPROACH:
            gripper, target = -1.0, grasp + np.array([0.0, 0.0, r.approach_height])
            if np.linalg.norm(target - eef) < 2 * r.tol:
                phase = DESCEND
        if phase == DESCEND:
            gripper, target = -1.0, grasp
            # Height matters most; along the rim or across it, a centimetre still closes on the wall.
            if abs(target[2] - eef[2]) < r.tol and np.linalg.norm((target - eef)[:2]) < 2.5 * r.tol:
                phase, self._hold[i], self._count[i] = CLOSE, eef, 0
        if phase == CLOSE:
            gripper, target = 1.0, self._hold[i]
            self._count[i] += 1
            if self._count[i] >= r.close_steps:
                phase = LIFT
        if phase == LIFT:
            gripper, target = 1.0, np.array([self._hold[i][0], self._hold[i][1], r.lift_z])
            if abs(r.lift_z - eef[2]) < 2 * r.tol:
                phase = CARRY
        if phase == CARRY:
            gripper, target = 1.0, np.array([site[0] + offset[0], site[1] + offset[1], r.lift_z])
            if np.linalg.norm((target - eef)[:2]) < r.tol:
                phase = LOWER
        if phase == LOWER:
            gripper, target = 1.0, np.array([site[0] + offset[0], site[1] + offset[1], eef[2] + r.place_z - obj[2]])
            if obj[2] - r.place_z < r.tol:
                phase = RELEASE
        if phase == RELEASE:
            gripper, target = -1.0, eef
        self._phase[i] = phase
        action = np.zeros(7)
        action[:3] = np.clip((target - eef) / r.gain, -1.0, 1.0)
        action[6] = gripper
        return action

    def _follow_grasp(self, i: int, eef: np.ndarray, obj: np.ndarray) -> None:
        """Go on from the lift, with the actor's grasp, where the hand holds the object up before this machine grasped
        it: the object is lifted and the hand within ``grip_slack`` of this script's grasp on either side."""
        r = self.recipe
        if self._phase[i] not in (APPROACH, DESCEND, CLOSE) or obj[2] < self._rest[i] + r.lift_margin:
            return
        for side in (self._side[i], -self._side[i]):
            if np.linalg.norm(eef - obj - np.array([0.0, side * r.rim, r.grasp_height])) <= r.grip_slack:
                self._side[i], self._hold[i], self._phase[i], self._grip[i] = side, eef, LIFT, eef - obj
                return
