"""Training loop and checkpoints: it learns, resumes exactly, and refuses what it cannot trust."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from accelerate import Accelerator
from diffusers import DDPMScheduler
from torch import nn

from icadapt.checkpoint import (
    CONFIG_FILE,
    CheckpointError,
    latest_checkpoint,
    load_policy,
    load_training_state,
    read_run,
    read_run_config,
    save_checkpoint,
    write_run_config,
)
from icadapt.data.batches import StepBatches, step_batches
from icadapt.data.episodes import Episode, EpisodeWriter
from icadapt.data.windows import WindowDataset
from icadapt.dynamics import parse_dynamics
from icadapt.ema import EMA
from icadapt.errors import InputError
from icadapt.policy import DiffusionPolicy, PolicyConfig
from icadapt.policy.config import PRESETS
from icadapt.policy.normalizer import Normalizer
from icadapt.provenance import environment, git_commit
from icadapt.training import TrainConfig, fit_normalizer, param_groups, resolve_policy_config, train

train_module = importlib.import_module("icadapt.training")

TINY = PolicyConfig(history=1, horizon=4, n_act=2, width=32, layers=2, heads=4, dropout=0.1, obs_encoder="state")


def episodes(n: int = 2, T: int = 10, seed: int = 0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    return [Episode(actions=rng.uniform(-1, 1, (T, 2)).astype(np.float32),
                    obs={"state": rng.normal(size=(T, 3)).astype(np.float32)},
                    rewards=np.zeros(T, np.float32), dones=np.eye(T, dtype=np.uint8)[-1]) for _ in range(n)]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    """Two toy episodes; only read, so one file serves every test."""
    path = tmp_path_factory.mktemp("data") / "demos.hdf5"
    with EpisodeWriter(path, task="toy", settings={}) as writer:
        for ep in episodes():
            writer.add(ep)
    return path


def config(data: Path, out: Path, **changes) -> TrainConfig:
    # The paper's history encoding: the toy task has no simulator, so no proprioceptive state to name.
    base = dict(data=str(data), out=str(out), steps=20, batch_size=16, lr=1e-3, warmup_steps=2,
                checkpoint_every=10, log_every=5, normalizer_windows=500, history=1, history_encoding="actions",
                compensation="learned")
    return TrainConfig(**(base | changes))


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory) -> Path:
    return train(config(data, tmp_path_factory.mktemp("trained") / "run", steps=10))


@pytest.fixture()
def run(trained, tmp_path) -> Path:
    """A 10-step run of the test's own: a copy of one trained once (a copied run resumes where it lies, as
    test_a_copied_run_resumes_where_it_now_lies checks)."""
    return Path(shutil.copytree(trained, tmp_path / "run"))


def log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_overfits_two_episodes_and_samples_their_chunks(data, tmp_path):
    cfg = config(data, tmp_path / "run", train_dynamics="none", steps=800, batch_size=64, lr=3e-3,
                 warmup_steps=20, checkpoint_every=800, log_every=1, ema_power=0.9)
    run = train(cfg, TINY.replace(dropout=0.0, width=64, cond_layers=1))
    losses = [r["loss"] for r in log(run)]
    assert np.mean(losses[-20:]) < losses[0] / 10, (losses[0], losses[-20:])
    policy = load_policy(run, use_ema=False)  # the EMA still lags this fast a descent
    ds = WindowDataset(episodes(), parse_dynamics("none"), 1, 4)
    batch = ds.windows(np.arange(len(ds)), np.zeros((len(ds), 0)))
    chunk = policy.predict_chunk(batch, torch.Generator().manual_seed(0))
    mask = batch["action_mask"]
    err = (chunk - batch["actions"]).abs()[mask]
    assert float(err.mean()) < 0.1, float(err.mean())  # actions span [-1, 1]


def test_the_estimator_learns_at_its_own_rate_and_every_parameter_is_in_one_group():
    cfg = TINY.replace(history=2, history_encoding="estimator", compensation="inverse")
    policy = DiffusionPolicy(cfg, Normalizer.fit(torch.randn(50, 2), torch.randn(50, 3), torch.randn(50, 3)), 2, 3)
    groups = param_groups(policy, 1e-3, 2e-4, estimator_lr_scale=5.0)
    ids = [id(p) for g in groups for p in g["params"]]
    assert sorted(ids) == sorted(id(p) for p in policy.parameters()) and len(set(ids)) == len(ids)
    estimator = {id(p) for p in policy.denoiser.estimator_parameters()}
    assert estimator and all(set(map(id, g["params"])) <= estimator if g["lr"] == pytest.approx(1e-3)
                             else not set(map(id, g["params"])) & estimator for g in groups)
    assert sorted({round(g["lr"], 12) for g in groups}) == [2e-4, 1e-3]
    assert not DiffusionPolicy(TINY, policy.normalizer, 2, 3).denoiser.estimator_parameters()


def test_save_then_load_gives_identical_predictions(tmp_path):
    eps = episodes()
    ds = WindowDataset(eps, parse_dynamics("additive:x:U(-0.5,0.5)"), 1, 4)
    torch.manual_seed(0)
    policy = DiffusionPolicy(TINY, fit_normalizer(ds, np.random.default_rng(0), 500), 2, 3).eval()
    opt = torch.optim.AdamW(param_groups(policy, 1e-3, 1e-3), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    write_run_config(tmp_path, {"note": "hand-made"}, TINY, {"action_dim": 2, "state_dim": 3, "image_shape": None})
    save_checkpoint(tmp_path, 7, policy, None, opt, sched)
    loaded = load_policy(tmp_path)
    batch = ds.sample_batch(np.random.default_rng(1), 8)
    a = policy.predict_chunk(batch, torch.Generator().manual_seed(3))
    b = loaded.predict_chunk(batch, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    assert torch.equal(loaded.normalizer.action_min, policy.normalizer.action_min)
    ddpm = load_policy(tmp_path, sampler="ddpm")
    assert isinstance(ddpm.sampler, DDPMScheduler) and not ddpm.training
    with pytest.raises(ValueError, match="can change only"):
        load_policy(tmp_path, width=64)


class Crash(Exception):
    """Stands for the process dying."""


class Evil:
    """Not a tensor, number or container: a pickle of it must never be loaded."""


def test_resume_continues_the_same_run_from_its_last_step(data, tmp_path, monkeypatch):
    straight = train(config(data, tmp_path / "a"))
    real_save = train_module.save_checkpoint
    saves = []

    def die_at_the_second_checkpoint(*args, **kwargs):
        saves.append(args[1])
        if len(saves) == 2:
            raise Crash
        real_save(*args, **kwargs)

    monkeypatch.setattr(train_module, "save_checkpoint", die_at_the_second_checkpoint)
    with pytest.raises(Crash):
        train(config(data, tmp_path / "b"))
    monkeypatch.setattr(train_module, "save_checkpoint", real_save)
    assert saves == [10, 20] and latest_checkpoint(tmp_path / "b").name == "step_00000010"
    assert [r["step"] for r in log(tmp_path / "b")] == [5, 10, 15, 20]  # logged, then died unsaved
    resumed = train(config(data, tmp_path / "b", resume=True))
    assert latest_checkpoint(resumed).name == "step_00000020"
    assert [r["step"] for r in log(resumed)] == [5, 10, 15, 20]
    assert log(resumed)[-1]["loss"] == pytest.approx(log(straight)[-1]["loss"], rel=1e-5)
    for use_ema in (True, False):
        a, b = load_policy(straight, use_ema=use_ema), load_policy(resumed, use_ema=use_ema)
        for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
            assert torch.allclose(x, y, atol=1e-6), name
    ema, raw = load_policy(straight), load_policy(straight, use_ema=False)
    assert not torch.equal(ema.denoiser.head.weight, raw.denoiser.head.weight)
    longer = train(config(data, tmp_path / "b", steps=30, resume=True))  # raising steps goes on from 20
    assert [r["step"] for r in log(longer)][-2:] == [25, 30]
    assert read_run_config(longer)["train"]["steps"] == 30


def test_refuses_runs_it_cannot_continue(data, run, tmp_path):
    with pytest.raises(FileExistsError, match="already holds a run"):
        train(config(data, run, steps=10))
    with pytest.raises(CheckpointError, match=r"config.json.*lr: saved 0.001, now 0.01"):
        train(config(data, run, steps=20, lr=1e-2, resume=True))
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        train(config(data, tmp_path / "empty", resume=True))


def test_a_run_killed_before_its_first_checkpoint_starts_over_and_a_torn_log_line_is_dropped(data, run, tmp_path):
    reference = train(config(data, tmp_path / "reference", steps=20))
    with open(run / "log.jsonl", "a") as f:
        f.write('{"step": 12, "lo')  # killed while logging step 12
    with pytest.warns(UserWarning, match=r"log.jsonl, line 3: dropped a torn last line"):
        train(config(data, run, steps=20, resume=True))
    assert [r["step"] for r in log(run)] == [r["step"] for r in log(reference)]
    with pytest.raises(InputError, match=r"--steps 5 is below the step of .*step_00000020 \(20\)"):
        train(config(data, run, steps=5, resume=True))

    fresh = tmp_path / "killed"
    fresh.mkdir()
    (fresh / "config.json").write_text((reference / "config.json").read_text())  # as written before step 1
    (fresh / "checkpoints").mkdir()
    (fresh / "checkpoints" / ".tmp_step_00000010_dead").mkdir()  # a checkpoint the kill interrupted
    with pytest.warns(UserWarning, match="stopped before its first checkpoint; starting it over"):
        train(config(data, fresh, steps=20))
    assert sorted(p.name for p in (fresh / "checkpoints").iterdir()) == ["latest", "step_00000010", "step_00000020"]
    for (name, x), (_, y) in zip(load_policy(fresh).state_dict().items(), load_policy(reference).state_dict().items(),
                                 strict=True):
        assert torch.equal(x, y), name


def test_an_evaluation_may_override_how_a_run_replans_and_says_so(run):
    from icadapt.policies import PolicySpec

    trained = load_policy(run).config.n_act_warmup
    spec = PolicySpec(str(run), n_act_warmup=trained + 1)
    assert spec.build(task=None).config.n_act_warmup == trained + 1
    assert spec.label == f"run (n_act_warmup {trained + 1})" and PolicySpec.from_dict(spec.to_dict()) == spec
    assert PolicySpec(str(run)).build(task=None).config.n_act_warmup == trained
    with pytest.raises(ValueError, match="n_act_warmup applies to a run"):
        PolicySpec("expert", n_act_warmup=2)


def test_an_evaluation_may_sample_a_run_with_fewer_denoising_steps(run):
    from icadapt.policies import PolicySpec

    trained = load_policy(run).config.num_inference_steps
    spec = PolicySpec(str(run), num_inference_steps=trained // 2)
    assert spec.build(task=None).config.num_inference_steps == trained // 2
    assert spec.label == f"run (num_inference_steps {trained // 2})" and PolicySpec.from_dict(spec.to_dict()) == spec
    # A spec that does not set it describes itself as before it existed, so that older sweeps resume.
    assert "num_inference_steps" not in PolicySpec(str(run)).to_dict()
    with pytest.raises(ValueError, match="num_inference_steps applies to a run"):
        PolicySpec("expert", num_inference_steps=5)
    with pytest.raises(ValueError, match="num_inference_steps must be an int in"):
        PolicySpec(str(run), num_inference_steps=10_000).build(task=None)


def test_an_evaluation_may_send_a_scaled_runs_commands_undivided_and_says_so(run):
    from icadapt.policies import PolicySpec

    spec = PolicySpec(str(run), command_units="model")
    assert spec.build(task=None).config.command_units == "model"
    assert spec.label == "run (command_units model)" and PolicySpec.from_dict(spec.to_dict()) == spec
    assert "command_units" not in PolicySpec(str(run)).to_dict()
    with pytest.raises(ValueError, match="command_units applies to a run"):
        PolicySpec("expert", command_units="model")
    with pytest.raises(ValueError, match="cannot be combined with adapter 'oracle'"):
        PolicySpec(str(run), command_units="model", adapter="oracle")


def test_an_evaluation_may_give_a_least_squares_estimator_the_whole_episode(data, tmp_path):
    from icadapt.policies import PolicySpec

    ls = train(config(data, tmp_path / "ls", steps=2, checkpoint_every=2, history=2, history_encoding="estimator",
                      estimator="least-squares", compensation="inverse", transition_state="all",
                      train_dynamics="affine:x:k=U(0.5,1.5),b=U(-0.5,0.5)"))
    spec = PolicySpec(str(ls), estimator_memory="episode")
    assert spec.build(task=None).config.estimator_memory == "episode"
    assert spec.label == "ls (estimator_memory episode)" and PolicySpec.from_dict(spec.to_dict()) == spec
    assert "estimator_memory" not in PolicySpec(str(ls)).to_dict()
    with pytest.raises(ValueError, match="estimator_memory applies to a run"):
        PolicySpec("expert", estimator_memory="episode")
    direct = PolicySpec(str(ls), estimator_memory="episode", estimator_fit="direct")
    assert direct.build(task=None).config.estimator_fit == "direct"
    assert direct.label == "ls (estimator_memory episode, estimator_fit direct)"
    assert PolicySpec.from_dict(direct.to_dict()) == direct and "estimator_fit" not in spec.to_dict()
    with pytest.raises(ValueError, match="estimator_fit applies to a run"):
        PolicySpec("expert", estimator_fit="direct")
    with pytest.raises(ValueError, match="estimator_memory must be 'window' unless the estimator is least-squares"):
        PolicySpec(str(train(config(data, tmp_path / "actions", steps=2, checkpoint_every=2))),
                   estimator_memory="episode").build(task=None)


def test_keep_every_keeps_a_learning_curves_checkpoints_and_eval_reads_any_of_them(data, tmp_path):
    from icadapt.policies import PolicySpec
    from icadapt.pretrained import source_config

    run = train(config(data, tmp_path / "run", steps=8, checkpoint_every=2, keep_every=4))
    kept = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert kept == ["latest", "step_00000004", "step_00000006", "step_00000008"]  # the newest two, and every 4th
    early = run / "checkpoints" / "step_00000004"
    spec = PolicySpec(str(early))
    assert spec.label == "run at step 4" and source_config(early).train == source_config(run).train
    weights = {name: load_policy(p).state_dict() for name, p in (("early", early), ("last", run))}
    assert any(not torch.equal(weights["early"][k], weights["last"][k]) for k in weights["last"])
    assert all(torch.equal(x, y) for x, y in zip(spec.build(task=None).state_dict().values(),
                                                 weights["early"].values(), strict=True))


def test_truncated_weights_are_refused_naming_the_file(run):
    path = latest_checkpoint(run) / "model.safetensors"
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match=f"{path}: corrupted or truncated"):
        load_policy(run)


def test_flipped_byte_is_refused(run):
    path = latest_checkpoint(run) / "ema.safetensors"
    raw = bytearray(path.read_bytes())
    raw[-5] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=f"{path}: corrupted"):
        load_policy(run)


def test_weights_of_another_shape_are_refused(run):
    cfg_path = run / "config.json"
    saved = json.loads(cfg_path.read_text())
    saved["policy"]["width"] = 64
    cfg_path.write_text(json.dumps(saved))
    with pytest.raises(CheckpointError, match=r"model.safetensors: does not match.*shape mismatches"):
        load_policy(run, use_ema=False)


def test_pickled_objects_in_the_training_state_are_never_loaded(run, data):
    ckpt = latest_checkpoint(run)
    path = ckpt / "training_state.pt"
    torch.save({"optimizer": Evil()}, path)
    meta = json.loads((ckpt / "meta.json").read_text())
    meta["sha256"][path.name] = hashlib.sha256(path.read_bytes()).hexdigest()  # a "valid" malicious file
    (ckpt / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=f"{path}: cannot restore"):
        train(config(data, run, steps=20, resume=True))


def test_run_directory_records_both_configs_and_bf16_runs(data, tmp_path):
    run = train(config(data, tmp_path / "bf16", steps=3, bf16=True, checkpoint_every=3, log_every=1))
    saved = read_run_config(run)
    assert saved["train"]["bf16"] is True and saved["policy"]["width"] == 128  # the cpu preset
    assert saved["shapes"] == {"action_dim": 2, "state_dim": 3, "image_shape": None, "obs_keys": ["state"],
                               "task_settings": {}}  # the toy task has no simulator
    assert all(np.isfinite(r["loss"]) and r["samples_per_s"] > 0 for r in log(run))
    assert load_policy(run).config.obs_encoder == "state"  # "auto" without pixels


def test_every_train_flag_has_help_and_bad_values_are_named():
    for f in dataclasses.fields(TrainConfig):
        assert f.metadata.get("help"), f.name
    with pytest.raises(ValueError, match="TrainConfig.preset must be one of"):
        TrainConfig(data="x", preset="huge")
    with pytest.raises(ValueError, match="dynamics spec 'additive:q:U"):
        TrainConfig(data="x", train_dynamics="additive:q:U(-1,1)")
    with pytest.raises(ValueError, match="TrainConfig.data"):
        TrainConfig()


def test_defaults_are_icadapts_design_and_the_papers_recipe_is_exact():
    design = resolve_policy_config(TrainConfig(data="x"), has_pixels=False, proprio_dims=(0, 1, 2, 3))
    assert (design.history, design.history_encoding, design.compensation) == (8, "estimator", "inverse")
    assert (design.transition_steps, design.transition_dims) == (2, (0, 1, 2, 3))
    assert (design.n_act, design.n_act_warmup) == (2, 2)
    paper = resolve_policy_config(TrainConfig(data="x", history=1, history_encoding="actions",
                                              compensation="learned"), has_pixels=False)
    # The paper executes every chunk's n_act actions, from the first step on.
    assert (paper.history, paper.history_encoding, paper.n_act_warmup, paper.n_act) == (1, "actions", 0, 8)
    with pytest.raises(ValueError, match="TrainConfig.n_act_warmup"):
        TrainConfig(data="x", n_act_warmup=-1)
    with pytest.raises(ValueError, match="TrainConfig.n_act"):
        TrainConfig(data="x", n_act=0)


def test_an_image_policy_sees_the_robots_own_state_beside_the_pixels_unless_told_all():
    proprio = (0, 1, 2, 3)
    beside = TrainConfig(data="x", model={"pixels_with_state": True})
    assert resolve_policy_config(beside, has_pixels=True, proprio_dims=proprio).state_dims == proprio
    everything = dataclasses.replace(beside, obs_state="all")
    assert resolve_policy_config(everything, has_pixels=True, proprio_dims=proprio).state_dims == ()
    # State policies see all of it; the robot's own entries alone only when asked.
    assert resolve_policy_config(TrainConfig(data="x"), has_pixels=False, proprio_dims=proprio).state_dims == ()
    asked = TrainConfig(data="x", obs_state="proprio")
    assert resolve_policy_config(asked, has_pixels=False, proprio_dims=proprio).state_dims == proprio
    # Pixels alone: no state to choose entries of.
    alone = TrainConfig(data="x", history=1, history_encoding="actions", compensation="learned")
    assert resolve_policy_config(alone, has_pixels=True).state_dims == ()
    # Without the data's task no entry is known to be the robot's: every flag that needs them is named at once.
    with pytest.raises(ValueError, match=r"TrainConfig obs_state='auto' reads the robot's own state.*--obs-state all$"):
        resolve_policy_config(dataclasses.replace(alone, model={"pixels_with_state": True}), has_pixels=True)
    with pytest.raises(ValueError, match=r"transition_state='proprio', obs_state='auto' reads.*"
                                         r"pass --transition-state all and --obs-state all"):
        resolve_policy_config(beside, has_pixels=True)
    # An image policy trained before obs_state existed saw all of the state: resuming it says which flag keeps that.
    from icadapt.resume import config_differences

    now = resolve_policy_config(beside, has_pixels=True, proprio_dims=proprio)
    saved = json.loads(json.dumps({"train": beside.to_dict(), "policy": now.to_dict()}))
    del saved["train"]["obs_state"], saved["policy"]["state_dims"]
    assert config_differences(saved, beside, now) == [
        "policy.state_dims (set by obs_state): saved [], now [0, 1, 2, 3]"]
    assert config_differences(saved, everything, resolve_policy_config(everything, has_pixels=True,
                                                                        proprio_dims=proprio)) == []
    with pytest.raises(ValueError, match="TrainConfig.obs_state must be 'auto', 'all' or 'proprio'"):
        TrainConfig(data="x", obs_state="robot")


def test_each_policy_field_has_one_owner_model_sets_the_shape_and_n_act_applies_to_any_history():
    from icadapt.config import MODEL_HELP, MODEL_RESERVED

    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    policy_fields = {f.name for f in dataclasses.fields(PolicyConfig)}
    assert set(MODEL_HELP) | set(MODEL_RESERVED) == policy_fields and not set(MODEL_HELP) & set(MODEL_RESERVED)
    assert {k for k, why in MODEL_RESERVED.items() if "TrainConfig field" in why} <= train_fields
    assert not set(MODEL_HELP) & train_fields  # no field is spelled in both
    wide = resolve_policy_config(TrainConfig(data="x", history=0, n_act=4, model={"width": 64, "sampler": "ddpm"}),
                                 has_pixels=False)
    assert (wide.width, wide.sampler, wide.n_act, wide.layers) == (64, "ddpm", 4, PRESETS["cpu"].layers)
    assert resolve_policy_config(TrainConfig(data="x", history=0), has_pixels=False).n_act == PRESETS["cpu"].n_act
    with pytest.raises(ValueError, match=r"TrainConfig.model: 'n_act' is set by the TrainConfig field of the same name"):
        TrainConfig(data="x", model={"n_act": 4})
    with pytest.raises(ValueError, match=r"TrainConfig.model: 'command_units' is an evaluation setting"):
        TrainConfig(data="x", model={"command_units": "model"})
    with pytest.raises(ValueError, match=r"TrainConfig.model.width: expected int, got str 'wide'"):
        TrainConfig(data="x", model={"width": "wide"})
    with pytest.raises(ValueError, match=r"TrainConfig.model over the 'cpu' preset: PolicyConfig.width must be a "
                                         r"positive multiple of heads=3"):
        resolve_policy_config(TrainConfig(data="x", model={"heads": 3}), has_pixels=False)


def test_a_run_written_before_a_field_existed_compares_at_its_default(data, tmp_path):
    from icadapt.resume import config_differences

    cfg = config(data, tmp_path / "run", history=4, history_encoding="estimator", compensation="inverse",
                 transition_state="all")
    policy_cfg = resolve_policy_config(cfg, has_pixels=False)
    saved = json.loads(json.dumps({"train": cfg.to_dict(), "policy": policy_cfg.to_dict()}))
    del saved["train"]["estimator_lr_scale"]
    assert config_differences(saved, cfg, policy_cfg) == []
    # Before train.model, a recipe's shape came from a base config, and n_act was saved as 2 for any history:
    # the resolved policy is what is compared.
    del saved["train"]["model"]
    saved["train"]["n_act"] = 2
    assert config_differences(saved, dataclasses.replace(cfg, model={"width": policy_cfg.width}), policy_cfg) == []
    assert config_differences(saved, dataclasses.replace(cfg, estimator_lr_scale=3.0), policy_cfg) == [
        "train.estimator_lr_scale: saved 1.0, now 3.0"]
    # Inference settings do not change what is trained.
    del saved["policy"]["n_act_warmup"]
    saved["policy"]["n_act"] = 8
    assert config_differences(saved, cfg, policy_cfg) == []


def test_a_finished_run_is_reused_under_new_inference_settings(data, tmp_path):
    from icadapt.training import train_or_reuse

    cfg = config(data, tmp_path / "run", history=4, history_encoding="estimator", compensation="inverse",
                 transition_state="all", steps=4, checkpoint_every=4, n_act=8)
    assert train_or_reuse(cfg, resolve_policy_config(cfg, has_pixels=False)) == "trained"
    faster = dataclasses.replace(cfg, n_act=4)
    assert train_or_reuse(faster, resolve_policy_config(faster, has_pixels=False)) == "reused, now with n_act 8 -> 4"
    assert load_policy(cfg.out).config.n_act == 4 and read_run_config(cfg.out)["train"]["n_act"] == 4
    assert train_or_reuse(faster, resolve_policy_config(faster, has_pixels=False)) == "reused"


def test_pixel_episodes_train_the_presets_image_encoder(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "pixels.hdf5"
    with EpisodeWriter(path, task="toy", settings={}) as writer:
        for _ in range(2):
            writer.add(Episode(actions=rng.uniform(-1, 1, (8, 2)).astype(np.float32),
                               obs={"pixels": rng.integers(0, 256, (8, 24, 24, 3), dtype=np.uint8),
                                    "state": rng.normal(size=(8, 3)).astype(np.float32)},
                               rewards=np.zeros(8, np.float32), dones=np.zeros(8, np.uint8)))
    run = train(config(path, tmp_path / "run", steps=2, batch_size=4, checkpoint_every=2, log_every=1))
    policy = load_policy(run)
    assert policy.config.obs_encoder == "conv" and read_run_config(run)["shapes"]["obs_keys"] == ["pixels"]
    action = policy.select_action({"pixels": rng.integers(0, 256, (2, 24, 24, 3), dtype=np.uint8)})
    assert action.shape == (2, 2) and np.isfinite(action).all()


def test_a_run_keeps_the_machine_it_started_on_and_warns_when_resumed_on_another(data, run):
    saved = read_run_config(run)
    assert saved["environment"] == environment() and saved["git_commit"] == git_commit()
    (run / CONFIG_FILE).write_text(json.dumps({**saved, "environment": {**saved["environment"], "cpu": "another CPU"}}))
    with pytest.warns(UserWarning, match=r"resuming a run started elsewhere \(machine: another CPU;"):
        train(config(data, run, steps=20, resume=True))
    assert read_run_config(run)["environment"]["cpu"] == "another CPU"  # its first session's, still


def test_a_copied_run_resumes_where_it_now_lies(data, run, tmp_path):
    shutil.copytree(run, tmp_path / "b")
    moved = train(config(data, tmp_path / "b", steps=20, resume=True))
    assert latest_checkpoint(moved).name == "step_00000020"
    assert latest_checkpoint(run).name == "step_00000010"  # the original is untouched
    with pytest.raises(CheckpointError, match="different config"):
        train(config(data, tmp_path / "b", steps=30, resume=True, lr=5e-4))


def test_a_run_moved_with_its_demonstrations_resumes_there_and_names_them_relative_to_itself(data, tmp_path):
    first = tmp_path / "first"
    (first / "runs").mkdir(parents=True)
    shutil.copy(data, first / "demos.hdf5")
    train(config(first / "demos.hdf5", first / "runs" / "a", steps=10))
    stored = json.loads((first / "runs" / "a" / CONFIG_FILE).read_text())
    assert stored["format_version"] == 2 and stored["train"]["data"] == "../../demos.hdf5" and stored["train"]["out"] == "."
    moved = Path(shutil.move(first, tmp_path / "moved"))
    assert read_run(moved / "runs" / "a").data == moved / "demos.hdf5"
    train(config(moved / "demos.hdf5", moved / "runs" / "a", steps=20, resume=True))
    assert latest_checkpoint(moved / "runs" / "a").name == "step_00000020"
    with pytest.raises(CheckpointError, match="train.data: saved"):  # the same file name elsewhere is other data
        train(config(data, moved / "runs" / "a", steps=30, resume=True))


def test_a_run_written_before_paths_were_stored_relative_loads_and_resumes(data, run):
    saved = json.loads((run / CONFIG_FILE).read_text())
    (run / CONFIG_FILE).write_text(json.dumps({**saved, "format_version": 1,
                                               "train": {**saved["train"], "data": str(data), "out": str(run)}}))
    assert read_run(run).data == data and load_policy(run).config.history == 1
    train(config(data, run, steps=20, resume=True))  # and rewrites the file in today's format
    assert latest_checkpoint(run).name == "step_00000020" and read_run_config(run)["format_version"] == 2
    assert read_run(run).data == data


def test_the_ema_lives_on_its_models_device_a_restored_state_included():
    # The meta device stands for a GPU: a checkpoint's EMA tensors are read on the CPU, and must not stay there.
    with torch.device("meta"):
        model = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4))
    from_checkpoint = {k: torch.zeros(v.shape, dtype=v.dtype) for k, v in model.state_dict().items()}
    for ema in (EMA(model, 0.75, 0.999), EMA(model, 0.75, 0.999, state=from_checkpoint, updates=3)):
        assert {v.device.type for v in ema.state.values()} == {"meta"}
        ema.update(model)
        assert {v.device.type for v in ema.state.values()} == {"meta"}
        assert ema.state["0.weight"].dtype == torch.float32 and ema.state["1.num_batches_tracked"].dtype == torch.long


class Built(Exception):
    """Stops a training once its EMA is built."""


def test_train_builds_the_ema_where_prepare_put_the_model(data, run, tmp_path, monkeypatch):
    # On a GPU accelerator.prepare moves the model off the CPU; an EMA built before it would copy every weight
    # back to the CPU at every step. Here prepare moves the model to the meta device, standing for CUDA.
    real_prepare = Accelerator.prepare

    def prepare_elsewhere(self, *args, **kwargs):
        prepared = real_prepare(self, *args, **kwargs)
        prepared[0].to("meta")
        return prepared

    seen = []

    class Spy(EMA):
        def __init__(self, model, *args, **kwargs):
            super().__init__(model, *args, **kwargs)
            seen.append(({p.device.type for p in model.parameters()}, {v.device.type for v in self.state.values()}))
            raise Built

    monkeypatch.setattr(Accelerator, "prepare", prepare_elsewhere)
    monkeypatch.setattr(train_module, "EMA", Spy)
    for cfg in (config(data, tmp_path / "fresh"), config(data, run, resume=True)):  # resumed: a checkpoint's EMA
        with pytest.raises(Built):
            train(cfg)
    assert seen == [({"meta"}, {"meta"})] * 2


def pixel_data(path: Path, n: int = 2, T: int = 8, size: int = 24) -> Path:
    rng = np.random.default_rng(0)
    with EpisodeWriter(path, task="toy", settings={}) as writer:
        for _ in range(n):
            writer.add(Episode(actions=rng.uniform(-1, 1, (T, 2)).astype(np.float32),
                               obs={"pixels": rng.integers(0, 256, (T, size, size, 3), dtype=np.uint8),
                                    "state": rng.normal(size=(T, 3)).astype(np.float32)},
                               rewards=np.zeros(T, np.float32), dones=np.zeros(T, np.uint8)))
    return path


@pytest.mark.parametrize("workers", [1, 2])
def test_loader_workers_draw_the_batches_the_training_loop_draws(tmp_path, workers):
    from icadapt.data.episodes import read_episodes

    ds = WindowDataset(read_episodes(pixel_data(tmp_path / "p.hdf5")), parse_dynamics("additive:x:U(-0.5,0.5)"), 2, 4,
                       obs_keys=("state", "pixels"))
    source = StepBatches(ds, seed=3, process=1, batch_size=8)
    steps = range(5, 12)
    in_loop = list(step_batches(source, steps))
    ahead = list(step_batches(source, steps, num_workers=workers))
    for step, (seed_a, a), (seed_b, b) in zip(steps, in_loop, ahead, strict=True):
        rng = np.random.default_rng([3, 1, step])  # what train() has always drawn at this step: noise seed first
        assert seed_a == seed_b == int(rng.integers(2**62))
        reference = ds.sample_batch(rng, 8)
        assert sorted(a) == sorted(b) == sorted(reference)
        for key in reference:
            assert torch.equal(a[key], reference[key]) and torch.equal(b[key], reference[key]), (step, key)
    assert not torch.equal(in_loop[0][1]["pixels"], in_loop[1][1]["pixels"])  # each step its own windows


def checkpoint_digests(run: Path) -> dict[str, str]:
    ckpt = latest_checkpoint(run)
    return {name: hashlib.sha256((ckpt / name).read_bytes()).hexdigest()
            for name in ("model.safetensors", "ema.safetensors")}


def test_a_run_with_loader_workers_trains_the_same_weights_and_resumes_to_them(tmp_path, monkeypatch):
    data = pixel_data(tmp_path / "pixels.hdf5")
    small = dict(steps=6, batch_size=4, checkpoint_every=3, log_every=3)
    straight = train(config(data, tmp_path / "a", **small))
    ahead = train(config(data, tmp_path / "b", num_workers=2, **small))
    assert checkpoint_digests(ahead) == checkpoint_digests(straight)  # bit for bit, dropout included
    assert [r["loss"] for r in log(ahead)] == [r["loss"] for r in log(straight)]

    real_save = train_module.save_checkpoint

    def die_at_the_second_checkpoint(*args, **kwargs):
        if args[1] == 6:
            raise Crash
        real_save(*args, **kwargs)

    monkeypatch.setattr(train_module, "save_checkpoint", die_at_the_second_checkpoint)
    with pytest.raises(Crash):
        train(config(data, tmp_path / "c", num_workers=2, **small))
    monkeypatch.setattr(train_module, "save_checkpoint", real_save)
    assert latest_checkpoint(tmp_path / "c").name == "step_00000003"
    resumed = train(config(data, tmp_path / "c", num_workers=1, resume=True, **small))  # workers may change
    assert checkpoint_digests(resumed) == checkpoint_digests(straight)
    with pytest.raises(ValueError, match="TrainConfig.num_workers must be >= 0"):
        config(data, tmp_path / "d", num_workers=-1)


def test_a_checkpoint_written_where_cuda_was_used_restores_its_generator(tmp_path, monkeypatch):
    # No GPU here: CUDA's generator is faked. On a GPU, dropout and the image augmentation draw from it, so a
    # resumed run that did not get it back would not take the draws the uninterrupted run takes.
    policy = DiffusionPolicy(TINY, Normalizer.fit(torch.randn(50, 2), torch.randn(50, 3)), 2, 3)
    opt = torch.optim.AdamW(param_groups(policy, 1e-3, 1e-3), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    policy(WindowDataset(episodes(), parse_dynamics("none"), 1, 4).sample_batch(np.random.default_rng(0), 4))[0].backward()
    opt.step()
    write_run_config(tmp_path, {"note": "hand-made"}, TINY, {"action_dim": 2, "state_dim": 3, "image_shape": None})
    cuda_state = torch.arange(16, dtype=torch.uint8)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_rng_state", lambda device="cuda": cuda_state.clone())
    restored = []
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda state, device="cuda": restored.append(state))
    ckpt = save_checkpoint(tmp_path, 1, policy, None, opt, sched)
    saved = torch.load(ckpt / "training_state.pt", weights_only=True)
    assert torch.equal(saved["cuda_rng"], cuda_state)
    assert all(t.device.type == "cpu" for s in saved["optimizer"]["state"].values() for t in s.values())
    load_training_state(ckpt, policy, opt, sched)
    assert len(restored) == 1 and torch.equal(restored[0], cuda_state)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # resumed where there is no CUDA: ignored
    load_training_state(ckpt, policy, opt, sched)
    assert len(restored) == 1
