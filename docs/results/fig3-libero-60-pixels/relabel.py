"""How the scripted expert labels a DAgger file's policy episodes where the policy carries the bowl.

Replays each policy episode's stored states through two labellers, the expert as it labelled them
(its own phase machine) and `LiberoExpert.for_actor` (which reads the grasp from the state), and
counts the steps where the bowl is lifted by the hand (more than 3 cm above where it rested, within
10 cm of the hand) that each labels "open the gripper", and the share of the stored labels (the
demonstrations' and the policy episodes') that close the gripper. The file stores the state vector, not the
place site's position, so another task object's position stands in for it: the phases before the
carry, where the two labellers part, do not read it (`--check` episodes verify the replay against
the stored labels). Usage: python relabel.py DAGGER.hdf5 --demos N --out relabel.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from icadapt.data.episodes import read_episodes
from icadapt.envs.libero.expert import EXPERT_RECIPES, LiberoExpert
from icadapt.fileio import write_json_atomic

RECIPE = EXPERT_RECIPES[("libero_90", 60)]
BOWL = slice(8, 11)  # the first task object's position in LIBERO's state vector: the bowl of task #60
STAND_IN_SITE = slice(15, 18)  # the second object's position


def labels(expert: LiberoExpert, states: np.ndarray) -> np.ndarray:
    expert.reset()
    privileged = np.concatenate([states, states[:, BOWL], states[:, STAND_IN_SITE]], axis=1).astype(np.float64)
    return np.stack([expert.clean_action({"privileged": p[None]})[0] for p in privileged])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file")
    parser.add_argument("--demos", type=int, required=True, help="how many leading episodes are demonstrations")
    parser.add_argument("--check", type=int, default=10,
                        help="policy episodes whose stored labels the replay must match")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    read = read_episodes(args.file, obs_keys=["state"]).episodes  # the frames are not needed
    targets = [ep.labels if ep.labels is not None else ep.actions for ep in read]  # as training reads them
    demo_labels = np.concatenate(targets[: args.demos])
    episodes = [(ep.obs["state"], target) for ep, target in zip(read[args.demos:], targets[args.demos:])]
    for states, stored in episodes[: args.check]:
        if not np.allclose(labels(LiberoExpert(RECIPE), states), stored, atol=1e-4):
            raise SystemExit(f"{args.file}: the replayed labels differ from the stored ones")
    counts = {"own phase machine": [0, 0], "for_actor": [0, 0]}
    lifting = 0
    labellers = (("own phase machine", LiberoExpert(RECIPE)), ("for_actor", LiberoExpert(RECIPE).for_actor()))
    for states, _ in episodes:
        bowl = states[:, BOWL]
        lifted = (bowl[:, 2] - bowl[0, 2] > 0.03) & (np.linalg.norm(states[:, :3] - bowl, axis=1) < 0.1)
        lifting += int(lifted.any())
        for name, expert in labellers:
            opened = labels(expert, states)[:, 6] < 0
            counts[name][0] += int((lifted & opened).sum())
            counts[name][1] += int(lifted.sum())
    stored = np.concatenate([labels_ for _, labels_ in episodes])
    result = {"file": Path(args.file).name, "policy_episodes": len(episodes), "checked_episodes": args.check,
              "policy_episodes_that_lift_the_bowl": lifting,
              "stored_labels_closing_the_gripper": {"demonstrations": float((demo_labels[:, 6] > 0).mean()),
                                                    "policy_episodes": float((stored[:, 6] > 0).mean())},
              "lifted_steps_labelled_open": {k: {"open": a, "lifted": b} for k, (a, b) in counts.items()}}
    write_json_atomic(args.out, result)
    print(json.dumps(result["lifted_steps_labelled_open"]))


if __name__ == "__main__":
    main()
