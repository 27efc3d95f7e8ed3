"""Write a pretrained directory group's reference_actions.json: the commands each policy gives to the first
states of a demonstration, fed in turn with seeded noise (icadapt.pretrained.recorded_actions).

    python docs/results/record_actions.py docs/results/fig3-pick-place/pretrained --data DEMOS.hdf5 A-icadapt A

tests/test_pretrained.py loads every published policy and checks it still gives these commands.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import h5py
import numpy as np

from icadapt import fileio
from icadapt.pretrained import from_pretrained, recorded_actions

FILE = "reference_actions.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("group", type=Path, help="directory holding the pretrained directories")
    parser.add_argument("names", nargs="+", help="pretrained directories under group")
    parser.add_argument("--data", type=Path, required=True, help="episode file whose demo_0 states are fed")
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    with h5py.File(args.data, "r") as f:
        states = np.asarray(f["data/demo_0/obs/state"][: args.steps], dtype=np.float32)
    actions = {name: recorded_actions(from_pretrained(args.group / name), states, args.seed).tolist()
               for name in args.names}
    about = (f"tests/test_pretrained.py feeds these states (the first {args.steps} of demo_0 of {args.data.name}) to "
             "each published policy in turn through select_action, the chunks' noise from torch.Generator seeded "
             "'seed', and compares the commands with 'actions' (env units, one row per step)")
    record = {"about": about, "seed": args.seed, "states": states.tolist(), "actions": actions}
    fileio.write_json_atomic(args.group / FILE, record)


if __name__ == "__main__":
    main()
