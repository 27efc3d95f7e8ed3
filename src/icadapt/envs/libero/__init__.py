"""LIBERO tasks (``libero/<suite>/<index>``) with dict observations and a scripted expert.

Facts this module rests on (measured): OSC_POSE control at
20 Hz, 7-d actions in [-1, 1] (dims 0..2 move the hand 5 cm per unit, 3..5
turn it 0.5 rad per unit, dim 6 is the gripper, -1 open / +1 closed); each
task ships 50 fixed initial states; objects need about 10 no-op steps to
settle after a state is set. A step costs about 11 ms without cameras and
about 80 ms with one 128x128 camera (CPU rendering), so ``state`` mode builds
no renderer at all.

LIBERO is configured without its interactive first-run prompt: unless
``LIBERO_CONFIG_PATH`` is already set, a config pointing at the installed
package's own bddl files, initial states and assets is written to
``~/.cache/icadapt/libero/`` before ``libero.libero`` is first imported. The
package is imported only when an environment is built.

The code lives in four modules: finding, configuring and importing LIBERO
(`runtime`), the scripted expert (`expert`), the env with the teardown of its
renderers (`env`) and the task (`task`). Every public name is here.
"""

from __future__ import annotations

from icadapt.envs.libero.env import LiberoEnv, LiberoFiles, task_files
from icadapt.envs.libero.expert import EXPERT_RECIPES, LiberoExpert, PickPlaceRecipe
from icadapt.envs.libero.runtime import configure_libero
from icadapt.envs.libero.task import LiberoTask

__all__ = [
    "EXPERT_RECIPES",
    "LiberoEnv",
    "LiberoExpert",
    "LiberoFiles",
    "LiberoTask",
    "PickPlaceRecipe",
    "configure_libero",
    "task_files",
]
