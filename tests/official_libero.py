"""Stand-ins for LIBERO's official demonstration files, for the importer's tests and the README's example."""

import json

import h5py
import numpy as np


def write_official_file(path, env, demos):
    """Demos in the layout of LIBERO's create_dataset.py: data/demo_i/{actions, states, obs/...}.

    ``env`` supplies the task's ``instruction`` and ``bddl_file``; each demo is ``(actions, states)``,
    with ``states[0]`` the simulator state before settling, as LIBERO records it.
    """
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        problem = {"problem_name": "libero_living_room_tabletop_manipulation", "language_instruction": env.instruction}
        data.attrs["env_name"] = "Libero_Living_Room_Tabletop_Manipulation"
        data.attrs["problem_info"] = json.dumps(problem)
        data.attrs["bddl_file_name"] = env.bddl_file
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Living_Room_Tabletop_Manipulation"})
        data.attrs["num_demos"] = len(demos)
        data.attrs["total"] = sum(len(a) for a, _ in demos)
        for i, (actions, states) in enumerate(demos):
            demo = data.create_group(f"demo_{i}")
            steps = len(actions)
            demo.create_dataset("actions", data=actions.astype(np.float64))
            demo.create_dataset("states", data=states)
            demo.create_dataset("robot_states", data=np.zeros((steps, 9)))
            demo.create_dataset("rewards", data=np.eye(1, steps, steps - 1, dtype=np.uint8)[0])
            demo.create_dataset("dones", data=np.eye(1, steps, steps - 1, dtype=np.uint8)[0])
            obs = demo.create_group("obs")
            for key in ("agentview_rgb", "eye_in_hand_rgb"):
                obs.create_dataset(key, data=np.zeros((steps, 128, 128, 3), dtype=np.uint8))
            low_dim = {"gripper_states": 2, "joint_states": 7, "ee_pos": 3, "ee_ori": 3, "ee_states": 6}
            for key, dim in low_dim.items():
                obs.create_dataset(key, data=np.zeros((steps, dim)))
            demo.attrs["num_samples"] = steps
            demo.attrs["init_state"] = states[0]
