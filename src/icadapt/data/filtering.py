"""OpenVLA's no-op rule for demonstrations, shared by the collector and the LIBERO importer."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from icadapt.errors import InputError


def remove_noops(
    actions: np.ndarray, motion_dims: Sequence[int], gripper_dims: Sequence[int], tol: float = 1e-4
) -> np.ndarray:
    """Indices of the steps to keep.

    A step is a no-op when the norm of its motion part is below ``tol`` **and**
    its gripper command equals that of the previous *kept* step (so a pause
    that opens or closes the gripper is kept). The first step is compared with
    no previous step and is kept unless it is motionless.
    """
    actions = np.asarray(actions)
    if actions.ndim != 2:
        raise InputError(f"actions must have shape (T, A), got {actions.shape}")
    motion = np.linalg.norm(actions[:, list(motion_dims)], axis=1)
    gripper = actions[:, list(gripper_dims)]
    keep: list[int] = []
    for t in range(len(actions)):
        if motion[t] < tol and (not keep or np.array_equal(gripper[t], gripper[keep[-1]])):
            continue
        keep.append(t)
    return np.asarray(keep, dtype=np.int64)
