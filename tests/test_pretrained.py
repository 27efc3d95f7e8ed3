"""Pretrained directories (icadapt.pretrained): a real run saved in the Hugging Face layout reads back as the
policy load_policy gives, sharded or not; --policy takes one; the published demo policies act as recorded."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from icadapt.checkpoint import load_policy
from icadapt.cli import main
from icadapt.data.collect import CollectConfig, collect
from icadapt.errors import ExistsError, InputError, MissingError, StateError
from icadapt.pretrained import (
    CONFIG_FILE,
    INDEX_FILE,
    WEIGHTS_FILE,
    from_pretrained,
    load_source,
    read_config,
    recorded_actions,
    save_pretrained,
    source_config,
)
from icadapt.training import TrainConfig, train

TASK = "metaworld/pick-place-v3"
RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
# Every published pretrained directory, as (group, name): a group's reference_actions.json records them all.
PUBLISHED = sorted((p.parent.relative_to(RESULTS).as_posix(), name)
                   for p in RESULTS.glob("*/pretrained/reference_actions.json")
                   for name in json.loads(p.read_text())["actions"])


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A real 4-step run of icadapt's default design (K = 8, estimator) on 2 pick-place demonstrations.

    It replans every 8 actions, not every 2: the sweeps below run its episodes to the step limit, on a
    quarter of the chunks."""
    root = tmp_path_factory.mktemp("pretrained")
    data = root / "demos.hdf5"
    collect(CollectConfig(task=TASK, out=data, episodes=2, progress=False))
    return Path(train(TrainConfig(data=str(data), out=str(root / "run"), preset="cpu", obs_encoder="state", steps=4,
                                  batch_size=4, checkpoint_every=4, log_every=2, normalizer_windows=64, n_act=8,
                                  progress=False)))


def _states(n: int = 6) -> np.ndarray:
    return np.random.default_rng(0).uniform(-1, 1, (n, 21)).astype(np.float32)


def test_a_run_saved_pretrained_reads_back_as_load_policys_policy(run, tmp_path):
    out = save_pretrained(run, tmp_path / "pt", max_shard_size=10**8)  # one file: the cpu preset is 5.8 MB
    assert sorted(p.name for p in out.iterdir()) == ["README.md", CONFIG_FILE, WEIGHTS_FILE]
    ours, theirs = from_pretrained(out), load_policy(run)
    a, b = ours.state_dict(), theirs.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert ours.normalizer.state_tensors().keys() == theirs.normalizer.state_tensors().keys()
    assert all(torch.equal(v, theirs.normalizer.state_tensors()[k]) for k, v in ours.normalizer.state_tensors().items())
    assert ours.config == theirs.config and not ours.training
    np.testing.assert_array_equal(recorded_actions(ours, _states(), 3), recorded_actions(theirs, _states(), 3))
    config = read_config(out)
    assert config["weights"] == "ema" and config["step"] == 4 and config["train"]["steps"] == 4
    assert config["git_commit"] == json.loads((run / CONFIG_FILE).read_text())["git_commit"]
    card = (out / "README.md").read_text()
    assert card.startswith("---\nlibrary_name: icadapt\nlicense: mit\ntags:\n- robotics\n- diffusion-policy\n")
    assert "`train_dynamics` | `additive:x:U(-0.5,0.5)`" in card and "## Provenance" in card
    assert from_pretrained(out, n_act=4).config.n_act == 4  # inference settings override as load_policy's do
    ours_cfg, theirs_cfg = source_config(out), source_config(run)
    assert all(getattr(ours_cfg, part) == getattr(theirs_cfg, part) for part in ("train", "policy", "shapes"))
    in_memory = from_pretrained(save_pretrained(theirs, tmp_path / "from-memory"))  # a policy, not a run
    assert all(torch.equal(v, b[k]) for k, v in in_memory.state_dict().items())
    assert read_config(tmp_path / "from-memory")["weights"] == "model"


def test_a_sharded_save_reads_back_bit_exact(run, tmp_path):
    by_default = save_pretrained(run, tmp_path / "default")
    assert (by_default / INDEX_FILE).exists() and all(p.stat().st_size < 5 * 2**20 for p in by_default.iterdir())
    out = save_pretrained(run, tmp_path / "pt", max_shard_size=300_000)
    shards = sorted(p.name for p in out.glob("model-*.safetensors"))
    assert len(shards) > 2 and not (out / WEIGHTS_FILE).exists()
    assert set(json.loads((out / INDEX_FILE).read_text())["weight_map"].values()) == set(shards)
    assert all(p.stat().st_size < 400_000 for p in out.glob("model-*.safetensors"))
    a, b = from_pretrained(out).state_dict(), load_policy(run).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in b)
    assert load_source(out).config == load_policy(run).config


def test_eval_takes_a_pretrained_directory_and_scores_what_the_run_scores(run, tmp_path):
    out = save_pretrained(run, tmp_path / "pt")
    sweeps = {}
    for name, policy in (("run", run), ("pt", out)):
        argv = ["eval", "--policy", str(policy), "--task", TASK, "--sweep", "additive:x:-0.2..0.2:2",
                "--episodes", "1", "--workers", "0", "--out", str(tmp_path / f"sweep-{name}"), "--no-progress"]
        assert main(argv) == 0
        lines = (tmp_path / f"sweep-{name}" / "cells.jsonl").read_text().splitlines()
        sweeps[name] = [json.loads(line) for line in lines]
    def episodes(cells: list[dict]) -> list[list[dict]]:
        return [[{k: r[k] for k in ("seed", "success", "steps")} for r in cell["records"]] for cell in cells]

    assert episodes(sweeps["run"]) == episodes(sweeps["pt"])
    # The card lists the sweep's cells with their Wilson intervals and the command that reruns them.
    assert main(["export-pretrained", str(run), "--out", str(tmp_path / "carded"), "--sweep",
                 str(tmp_path / "sweep-pt"), "--note", "A smoke run."]) == 0
    card = (tmp_path / "carded" / "README.md").read_text()
    successes = sweeps["pt"][0]["successes"]
    assert f"| -0.20 | {successes}/1, {100 * successes}% [" in card
    assert "<!-- numbers from ../sweep-pt\ntranspose" in card
    assert "--sweep 'additive:x:-0.2..0.2:2' --episodes 1 --seed 0" in card and "A smoke run." in card
    assert "### `../sweep-pt`" in card  # named as a reader beside the card finds it, not by this machine's path
    # A side whose success stays above half to the grid's edge has only a lower bound on its RED: the card says so.
    red = {"delta": 0.5, "mean": 0.2, "lower_bound": True, "negative": {"red": 0.0, "lower_bound": True},
           "positive": {"red": 0.4, "lower_bound": False}}
    (tmp_path / "sweep-pt" / "red.json").write_text(json.dumps(red))
    assert main(["export-pretrained", str(run), "--out", str(tmp_path / "carded"), "--sweep",
                 str(tmp_path / "sweep-pt"), "--overwrite"]) == 0
    assert ("half-width 0.5): mean ≥20%, ≥0% on the negative side, 40% on the positive (≥: the grid ends"
            in (tmp_path / "carded" / "README.md").read_text())


def test_a_hub_id_without_a_network_is_a_clear_error(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(MissingError, match="icadapt-tests/no-such-policy.*Hugging Face Hub id failed"):
        from_pretrained("icadapt-tests/no-such-policy")
    with pytest.raises(MissingError, match="no such directory"):
        from_pretrained("/no/such/directory")


def test_bad_pretrained_directories_are_refused_naming_the_file_or_key(run, tmp_path):
    out = save_pretrained(run, tmp_path / "pt", max_shard_size=300_000)
    config_file, index_file = out / CONFIG_FILE, out / INDEX_FILE
    good = json.loads(config_file.read_text())
    for change, names in (({"format_version": 2}, "format_version 2"), ({"colour": "red"}, "colour"),
                          ({"format": "lerobot"}, "format 'lerobot'"), ({"weights": "best"}, "'weights'")):
        config_file.write_text(json.dumps({**good, **change}))
        with pytest.raises(InputError, match=names):
            from_pretrained(out)
    config_file.write_text(json.dumps({k: v for k, v in good.items() if k != "shapes"}))
    with pytest.raises(InputError, match="lacks \\['shapes'\\]"):
        from_pretrained(out)
    config_file.write_text(json.dumps({**good, "policy": {**good["policy"], "width": 64}}))
    with pytest.raises(InputError, match="shape mismatches"):
        from_pretrained(out)
    config_file.write_text(json.dumps(good))
    index = json.loads(index_file.read_text())
    index_file.write_text(json.dumps({**index, "weight_map": {**index["weight_map"], "extra": "../model.safetensors"}}))
    with pytest.raises(InputError, match="names shard '../model.safetensors'"):
        from_pretrained(out)
    index_file.write_text(json.dumps(index))
    shard = sorted(out.glob("model-*.safetensors"))[1]
    shard.unlink()
    with pytest.raises(MissingError, match=shard.name):
        from_pretrained(out)
    with pytest.raises(ExistsError, match="--overwrite"):
        save_pretrained(run, out)
    with pytest.raises(ExistsError, match="not a pretrained icadapt directory"):
        save_pretrained(run, run, overwrite=True)
    save_pretrained(run, out, overwrite=True)  # replaces the damaged one whole
    assert from_pretrained(out).config == load_policy(run).config
    empty = tmp_path / "no-checkpoint"
    empty.mkdir()
    (empty / CONFIG_FILE).write_text((run / CONFIG_FILE).read_text())
    with pytest.raises(StateError, match="checkpoints: no checkpoint yet"):
        save_pretrained(empty, tmp_path / "pt2")
    assert not (tmp_path / "pt2").exists()


def test_every_headline_policy_is_published():
    """The demo's pair and the policies fig3's claims rest on, each with its recorded actions."""
    assert PUBLISHED == [("demo/pretrained", "in-context"), ("demo/pretrained", "reactive"),
                         ("fig3-libero-60-epyc/pretrained", "A-icadapt"),
                         ("fig3-pick-place/pretrained", "A"), ("fig3-pick-place/pretrained", "A-icadapt")]


@pytest.mark.parametrize(("group", "name"), PUBLISHED)
def test_a_published_policy_gives_its_recorded_actions(group, name):
    """docs/results/GROUP/NAME, as published, acts as it did when exported (GROUP/reference_actions.json:
    demonstration states fed in turn, the chunks' noise seeded). Exact on the kernels that wrote it; the tolerance
    leaves room for another machine's last bits."""
    reference = json.loads((RESULTS / group / "reference_actions.json").read_text())
    policy = from_pretrained(RESULTS / group / name)
    expected = np.asarray(reference["actions"][name], dtype=np.float32)
    actions = recorded_actions(policy, np.asarray(reference["states"], dtype=np.float32), reference["seed"])
    np.testing.assert_allclose(actions, expected, rtol=0, atol=1e-4)
