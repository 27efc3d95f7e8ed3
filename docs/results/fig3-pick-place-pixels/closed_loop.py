"""Watch a pick-place policy in closed loop at eps = 0: per episode, success, the closest the hand came to
the puck, how high the puck was lifted and how far it ended from the goal, and, for an image policy with an
image-state head, every 10 steps how far its read of the puck is from the puck (x, y, z, in cm).

    python closed_loop.py RUN IMAGE_SIZE [EPISODES] > closed_loop.txt    # IMAGE_SIZE 0: a state policy

Episodes use env seeds 0, 1, ..., as sweeps do, with seeded sampling: the same run prints the same lines.
"""

import sys

import numpy as np
import torch

from icadapt.checkpoint import load_policy
from icadapt.envs import make_task

HAND, PUCK, GOAL = slice(0, 3), slice(4, 7), slice(18, 21)  # in Meta-World's 21-entry state


def puck_read(policy, obs: dict[str, np.ndarray]) -> np.ndarray | None:
    """Where the image-state head puts the puck in this frame, or None for a policy without one."""
    if policy.denoiser.obs_encoder.image_state is None:
        return None
    with torch.no_grad():
        state = policy.normalizer.normalize("state", torch.as_tensor(obs["state"])[None, None])
        _, read = policy.denoiser.obs_encoder({"pixels": torch.as_tensor(obs["pixels"])[None, None], "state": state})
        return policy.normalizer.unnormalize("state", read[:, -1])[0].numpy()[PUCK]


def main(run: str, size: int, episodes: int) -> None:
    settings = {"obs_mode": "pixels", "camera": "workspace", "image_size": size} if size else {}
    env = make_task("metaworld/pick-place-v3", **settings).make_env()
    policy = load_policy(run)
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        policy.reset()
        policy.seed_episode(0, seed)
        closest, lifted = np.inf, 0.0
        for t in range(env.max_episode_steps):
            if size and t % 10 == 0 and (read := puck_read(policy, obs)) is not None:
                print(f"  step {t}: puck read off by {np.round(100 * np.abs(read - obs['state'][PUCK]), 1)} cm")
            action = policy.select_action({k: v[None] for k, v in obs.items() if k != "privileged"})[0]
            obs, _, terminated, truncated, info = env.step(action)
            state = obs["state"]
            closest = min(closest, float(np.linalg.norm(state[HAND] - state[PUCK])))
            lifted = max(lifted, float(state[PUCK][2] - 0.02))
            if terminated or truncated:
                break
        print(f"seed {seed}: success {info['success']} in {t + 1} steps; hand came within {100 * closest:.1f} cm "
              f"of the puck, lifted it {100 * lifted:.1f} cm, left it "
              f"{100 * np.linalg.norm(state[PUCK] - state[GOAL]):.1f} cm from the goal")
    env.close()


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]) if len(sys.argv) > 3 else 5)
