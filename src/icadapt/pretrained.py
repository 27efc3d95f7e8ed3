"""Policies that can be shared: a trained policy in the Hugging Face model-repository layout.

`save_pretrained` writes one directory that a hub repository can hold as it is::

    config.json                          format, format_version, icadapt_version; the PolicyConfig (inference
                                         settings included), shapes, which weights and from which checkpoint,
                                         the TrainConfig, and the training run's provenance
    model.safetensors                    the weights eval uses (the EMA's, where the run kept one) and, under
      or model-0000k-of-0000n.safetensors  ``normalizer.``, the fitted ranges; sharded by huggingface_hub's
      + model.safetensors.index.json     standard splitter past ``max_shard_size``, every tensor bit-exact fp32
    README.md                            the model card (`icadapt.modelcard`): YAML front matter, the training
                                         config, the results of the sweeps given (cells with Wilson intervals),
                                         the provenance

`from_pretrained` reads such a directory, or a hub id (``owner/name[@revision]``, fetched with
huggingface_hub's ``snapshot_download``), into the policy `icadapt.checkpoint.load_policy` returns.
`open_source` (and its shortcuts `load_source` and `source_config`) is what ``--policy`` goes through:
a training run directory, a pretrained directory or a hub id. docs/pretrained.md has the layout and where it departs from lerobot's.
"""

from __future__ import annotations

import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from icadapt import __version__, fileio
from icadapt.config import MAX_SHARD_SIZE, WEIGHTS, ExportPretrainedConfig
from icadapt.errors import InputError, MissingError, StateError
from icadapt.modelcard import model_card, read_sweep
from icadapt.runconfig import RunConfig

if TYPE_CHECKING:
    import torch

    from icadapt.policy.policy import DiffusionPolicy

FORMAT = "icadapt-pretrained"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"
CARD_FILE = "README.md"
NORMALIZER_PREFIX = "normalizer."
REQUIRED_KEYS = frozenset({"format", "format_version", "icadapt_version", "policy", "shapes", "weights"})
CONFIG_KEYS = REQUIRED_KEYS | {"step", "checkpoint_sha256", "train", "git_commit", "environment", "exported"}
# owner/name, optionally @revision; an absolute path, ./x or a/b/c is never taken for one.
_HUB_ID = re.compile(r"(?P<repo>[A-Za-z0-9][\w.-]*/[\w.-]+)(?:@(?P<revision>[\w./-]+))?")
_SHARD = re.compile(r"model-\d{5}-of-\d{5}\.safetensors")


def run_export(cfg: ExportPretrainedConfig) -> Path:
    return save_pretrained(cfg.run, cfg.out, sweeps=cfg.sweep, notes=cfg.note, use_ema=cfg.weights == "ema",
                           max_shard_size=int(cfg.max_shard_mb * 1e6), overwrite=cfg.overwrite)


# --- writing -------------------------------------------------------------------------------


def save_pretrained(source: str | Path | DiffusionPolicy, out: str | Path, *, sweeps: Sequence[str | Path] = (),
                    notes: Sequence[str] = (), use_ema: bool = True, max_shard_size: int = MAX_SHARD_SIZE,
                    overwrite: bool = False) -> Path:
    """Write ``source`` (a training run directory, or a policy in memory) as a pretrained directory ``out``.

    A run gives its newest checkpoint's EMA weights (``use_ema``, as `load_policy` does), its training
    config and provenance; a policy in memory gives the weights it holds and this process's provenance.
    ``sweeps`` are sweep directories of this policy, whose cells the model card lists. The directory is
    written whole beside ``out`` and renamed onto it; ``overwrite`` replaces only a pretrained directory.
    """
    from huggingface_hub import save_torch_state_dict

    from icadapt.policy.policy import DiffusionPolicy
    from icadapt.provenance import git_commit, record

    out = Path(out)
    if isinstance(source, DiffusionPolicy):
        policy, meta, task_settings = source, {"weights": "model", "train": {}, **record()}, {}
    else:
        policy, meta, task_settings = _from_run(Path(source), use_ema)
    results = [read_sweep(Path(s)) for s in sweeps]
    fileio.check_directory_out(out, overwrite, is_pretrained,
                               f"a pretrained icadapt directory ({CONFIG_FILE} with format {FORMAT!r})")

    tensors = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    clash = [k for k in tensors if k.startswith(NORMALIZER_PREFIX)]
    if clash:
        raise StateError(f"the policy's own weights {clash[:3]} start with {NORMALIZER_PREFIX!r}, the normalizer's "
                         "prefix in model.safetensors")
    tensors.update({NORMALIZER_PREFIX + k: v for k, v in policy.normalizer.state_tensors().items()})
    config = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "icadapt_version": __version__,
        "policy": policy.config.to_dict(),
        "shapes": {"action_dim": policy.action_dim, "state_dim": policy.state_dim,
                   "image_shape": None if policy.image_shape is None else list(policy.image_shape),
                   "obs_keys": policy.config.obs_keys,
                   "task_settings": task_settings},
        **meta,
        "exported": {"icadapt_version": __version__, "git_commit": git_commit()},
    }
    target = Path(os.path.abspath(out))  # messages name ``out`` as given; the renames need its real parent
    tmp = fileio.temporary_path(target)
    tmp.mkdir()
    try:
        save_torch_state_dict(tensors, tmp, max_shard_size=max_shard_size, metadata={"format": "pt"})
        fileio.write_json_atomic(tmp / CONFIG_FILE, config, durable=False)
        card = model_card(config, results, notes, sum(p.numel() for p in policy.parameters()), target)
        fileio.write_text_atomic(tmp / CARD_FILE, card, durable=False)
        for path in tmp.iterdir():
            # safetensors writes its files owner-only; they get the mode this process gives a new file.
            os.chmod(path, (tmp / CONFIG_FILE).stat().st_mode)
            fileio.fsync_path(path)
        fileio.replace_directory(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _from_run(run_dir: Path, use_ema: bool) -> tuple[DiffusionPolicy, dict[str, Any], dict[str, Any]]:
    """The run's policy, what the pretrained config records of the run, and its data's task settings."""
    from icadapt.checkpoint import latest_checkpoint, load_policy, read_run_config, verify_checkpoint

    if not run_dir.is_dir():
        raise MissingError(f"{run_dir}: no such run directory")
    run = read_run_config(run_dir)
    ckpt = latest_checkpoint(run_dir)
    if ckpt is None:
        raise StateError(f"{run_dir / 'checkpoints'}: no checkpoint yet; train the run before exporting it")
    digests = verify_checkpoint(ckpt)
    weights = "ema" if use_ema and (ckpt / "ema.safetensors").exists() else "model"
    policy = load_policy(run_dir, use_ema=use_ema)
    return policy, {"weights": weights, "step": digests["step"],
                    "checkpoint_sha256": {k: digests["sha256"][k] for k in (f"{weights}.safetensors",
                                                                            "normalizer.safetensors")},
                    "train": run["train"], "git_commit": run.get("git_commit"),
                    "environment": run.get("environment")}, dict(run["shapes"].get("task_settings") or {})


# --- reading -------------------------------------------------------------------------------


def is_pretrained(path: str | Path) -> bool:
    """Whether ``path`` is a directory whose config.json says it is a pretrained icadapt policy."""
    config = Path(path) / CONFIG_FILE
    if not config.is_file():
        return False
    try:
        return fileio.read_json(config).get("format") == FORMAT
    except InputError:
        return False


def resolve(source: str | Path) -> Path:
    """The local directory of ``source``: itself, or a hub id's snapshot (fetched, or from the cache)."""
    path = Path(source)
    if path.is_dir():
        return path
    text = str(source)
    match = _HUB_ID.fullmatch(text)
    if path.exists() or match is None:
        raise MissingError(f"policy {text!r}: no such directory (a training run directory, a pretrained directory "
                           "or a Hugging Face Hub id owner/name[@revision])")
    from huggingface_hub import snapshot_download

    try:
        return Path(snapshot_download(match["repo"], revision=match["revision"], library_name="icadapt",
                                      library_version=__version__,
                                      allow_patterns=[CONFIG_FILE, CARD_FILE, "*.safetensors", INDEX_FILE]))
    except (OSError, ValueError) as err:  # huggingface_hub's HTTP, offline and validation errors are among them
        reason = " ".join(str(err).split()) or type(err).__name__
        raise MissingError(f"policy {text!r}: no such directory here, and fetching it as a Hugging Face Hub id "
                           f"failed ({type(err).__name__}: {reason}); without a network, pass a local pretrained "
                           "directory") from None


def read_config(path: str | Path) -> dict[str, Any]:
    """config.json of the pretrained directory ``path``, checked: its format, version and keys."""
    file = Path(path) / CONFIG_FILE
    config = fileio.read_json(file, "a pretrained icadapt policy's config")
    if config.get("format") != FORMAT:
        raise InputError(f"{file}: format {config.get('format')!r}, expected {FORMAT!r}; is {path} a pretrained "
                         "icadapt directory (icadapt export-pretrained)?")
    if config.get("format_version") != FORMAT_VERSION:
        raise InputError(f"{file}: format_version {config.get('format_version')!r}, this icadapt "
                         f"({__version__}) reads {FORMAT_VERSION}")
    unknown = sorted(set(config) - CONFIG_KEYS)
    if unknown:
        raise InputError(f"{file}: unknown keys {unknown}; format_version {FORMAT_VERSION} has {sorted(CONFIG_KEYS)}")
    missing = sorted(REQUIRED_KEYS - set(config))
    if missing:
        raise InputError(f"{file}: lacks {missing}")
    for key in ("policy", "shapes"):
        if not isinstance(config[key], dict):
            raise InputError(f"{file}: {key!r} must be a JSON object, got {type(config[key]).__name__}")
    if config["weights"] not in WEIGHTS:
        raise InputError(f"{file}: 'weights' must be one of {WEIGHTS}, got {config['weights']!r}")
    train = config.setdefault("train", {})
    if not isinstance(train, dict):
        raise InputError(f"{file}: 'train' must be a JSON object, got {type(train).__name__}")
    return config


def read_weights(path: str | Path) -> dict[str, torch.Tensor]:
    """Every tensor of the pretrained directory ``path``: model.safetensors, or the shards its index lists."""
    from icadapt.checkpoint import CheckpointError, read_tensors

    path = Path(path)
    single, index_file = path / WEIGHTS_FILE, path / INDEX_FILE
    if single.exists() and index_file.exists():
        raise InputError(f"{path}: holds both {WEIGHTS_FILE} and {INDEX_FILE}; which weights are meant is ambiguous")
    try:
        if not index_file.exists():
            if not single.exists():
                raise MissingError(f"{single}: missing (and no {INDEX_FILE} naming shards)")
            return read_tensors(single)
        index = fileio.read_json(index_file, "a safetensors index (weight_map: tensor -> shard)")
        weight_map = index.get("weight_map")
        if not isinstance(weight_map, dict) or not weight_map:
            raise InputError(f"{index_file}: 'weight_map' must map each tensor name to its shard")
        tensors: dict[str, torch.Tensor] = {}
        for shard in sorted(set(weight_map.values()), key=str):
            # Shard names are plain file names: an index must not lead out of the directory.
            if not isinstance(shard, str) or not _SHARD.fullmatch(shard):
                raise InputError(f"{index_file}: names shard {shard!r}, not a file model-0000k-of-0000n.safetensors")
            file = path / shard
            if not file.is_file():
                raise MissingError(f"{file}: missing; {index_file} lists it")
            part = read_tensors(file)
            listed = {k for k, v in weight_map.items() if v == shard}
            if set(part) != listed:
                raise InputError(f"{file}: holds {sorted(set(part) - listed)[:5]} that {index_file} does not list "
                                 f"there, and lacks {sorted(listed - set(part))[:5]} that it does")
            tensors.update(part)
        return tensors
    except CheckpointError as err:
        raise InputError(str(err)) from None


def from_pretrained(source: str | Path, device: str | torch.device = "cpu", **inference: Any) -> DiffusionPolicy:
    """The pretrained policy at ``source`` (a directory, or a hub id ``owner/name[@revision]``) in eval mode, as
    `icadapt.checkpoint.load_policy` returns a run's; ``inference`` overrides its inference settings."""
    path = resolve(source)
    return _load_pretrained(path, _pretrained_config(path), device, inference)


def _pretrained_config(path: Path) -> RunConfig:
    return RunConfig.from_dict(read_config(path), path / CONFIG_FILE)


def _load_pretrained(path: Path, config: RunConfig, device: str | torch.device,
                     inference: dict[str, Any]) -> DiffusionPolicy:
    from icadapt.policy.normalizer import Normalizer

    tensors = read_weights(path)
    weights = {k: v for k, v in tensors.items() if not k.startswith(NORMALIZER_PREFIX)}
    stats = {k[len(NORMALIZER_PREFIX):]: v for k, v in tensors.items() if k.startswith(NORMALIZER_PREFIX)}
    where = path / (INDEX_FILE if (path / INDEX_FILE).exists() else WEIGHTS_FILE)
    normalizer = Normalizer.from_tensors(stats, source=f"{where} (tensors {NORMALIZER_PREFIX}*)")
    policy = config.build_policy(normalizer)
    expected = policy.state_dict()
    missing, unknown = sorted(set(expected) - set(weights)), sorted(set(weights) - set(expected))
    wrong = [f"{k}: file {tuple(weights[k].shape)}, model {tuple(v.shape)}"
             for k, v in expected.items() if k in weights and weights[k].shape != v.shape]
    if missing or unknown or wrong:
        raise InputError(f"{where}: does not match the policy {path / CONFIG_FILE} describes (missing {missing[:5]}, "
                         f"unknown {unknown[:5]}, shape mismatches {wrong[:5]})")
    policy.load_state_dict(weights)
    if inference:
        policy.set_inference(**inference)
    return policy.to(device).eval()


def recorded_actions(policy: DiffusionPolicy, states: np.ndarray, seed: int) -> np.ndarray:
    """The commands ``policy`` gives one env slot fed ``states`` (T, state_dim) in turn, every chunk's noise from
    one torch generator seeded ``seed``; the history it builds is its own commands, as in a rollout. A
    fingerprint of weights and code: the published policies' are kept beside them (docs/results/*/pretrained/
    reference_actions.json) for a download or another machine to be checked against."""
    import torch

    policy.reset()
    generator = torch.Generator().manual_seed(seed)
    return np.stack([policy.select_action({"state": s[None]}, generator=generator)[0] for s in states])


# --- what --policy goes through ------------------------------------------------------------


@dataclass(frozen=True)
class PolicySource:
    """What ``--policy`` names, resolved and read once: its local directory, its config (typed) and whether it is
    a pretrained directory (or else a training run or one of its checkpoints)."""

    path: Path
    config: RunConfig
    pretrained: bool

    def load(self, device: str | torch.device = "cpu", **inference: Any) -> DiffusionPolicy:
        """The policy, in eval mode on ``device``; ``inference`` overrides its inference settings."""
        if self.pretrained:
            return _load_pretrained(self.path, self.config, device, inference)
        from icadapt.checkpoint import load_policy

        return load_policy(self.path, device=device, run=self.config, **inference)


def open_source(source: str | Path) -> PolicySource:
    """The policy at ``source``: a training run directory or one of its checkpoints, a pretrained directory or a
    hub id."""
    from icadapt.checkpoint import read_run, run_of

    path = resolve(source)
    if is_pretrained(path):
        return PolicySource(path, _pretrained_config(path), True)
    return PolicySource(path, read_run(run_of(path)[0]), False)


def load_source(source: str | Path, device: str | torch.device = "cpu", **inference: Any) -> DiffusionPolicy:
    """The policy at ``source`` (see `open_source`), in eval mode on ``device``."""
    return open_source(source).load(device, **inference)


def source_config(source: str | Path) -> RunConfig:
    """The config of the policy at ``source`` (see `open_source`): what ``--policy`` is asked of besides its
    weights."""
    return open_source(source).config
