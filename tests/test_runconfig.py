"""`icadapt.runconfig`: a trained policy's config.json, typed, and what readers ask of it."""

from pathlib import Path

import pytest

from icadapt.errors import InputError
from icadapt.policy.config import PolicyConfig
from icadapt.runconfig import RunConfig, Shapes

FILE = Path("/runs/a/config.json")


def config(train=None, **policy):
    return {"train": {"data": "/data/demos.hdf5", "train_dynamics": "additive:x:U(-0.5,0.5)"} if train is None
            else train, "policy": PolicyConfig(**policy).to_dict(),
            "shapes": {"action_dim": 4, "state_dim": 39, "image_shape": None, "obs_keys": ["state"]}}


def test_it_reads_the_policy_shapes_data_and_dynamics_typed():
    run = RunConfig.from_dict(config(), FILE)
    assert run.policy == PolicyConfig() and run.shapes == Shapes(4, 39, None, ("state",))
    assert run.data == Path("/data/demos.hdf5") and run.train_dynamics.spec == "additive:x:U(-0.5,0.5)"


def test_the_training_range_is_in_the_envs_units_unless_commands_reach_it_undivided():
    assert RunConfig.from_dict(config(), FILE).training_delta() == 0.5
    scaled = RunConfig.from_dict(config(action_scale=5.0), FILE)
    assert scaled.training_delta() == pytest.approx(0.1)  # it met eps in its own units, 5x the env's
    assert scaled.training_delta("model") == 0.5
    assert RunConfig.from_dict(config(action_scale=5.0, command_units="model"), FILE).training_delta() == 0.5
    asymmetric = {"data": "d.hdf5", "train_dynamics": "additive:x:U(-0.2,0.5)"}
    assert RunConfig.from_dict(config(asymmetric), FILE).training_delta() is None
    affine = {"train_dynamics": "affine:x:k=U(0.5,1.5),b=0"}
    assert RunConfig.from_dict(config(affine), FILE).training_delta() is None


def test_a_config_without_training_facts_says_which_file_lacks_what():
    bare = RunConfig.from_dict(config({}), FILE)  # a pretrained directory exported without its TrainConfig
    assert bare.data is None and bare.train_dynamics is None and bare.training_delta() is None
    with pytest.raises(InputError, match=r"/runs/a/config.json: records no train.data; pass --data"):
        bare.require("data", "pass --data")


@pytest.mark.parametrize("broken, match", [
    (lambda c: c["shapes"].pop("action_dim"), "'shapes' is not"),
    (lambda c: c["policy"].update(width="wide"), "cannot build the policy"),
    (lambda c: c["policy"].update(depth=3), "unknown PolicyConfig keys"),
    (lambda c: c["train"].update(data=3), "train.data must be a string"),
])
def test_a_broken_config_is_one_error_naming_its_file(broken, match):
    data = config()
    broken(data)
    with pytest.raises(InputError, match=match) as err:
        RunConfig.from_dict(data, FILE)
    assert str(FILE) in str(err.value)
