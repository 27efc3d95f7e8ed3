"""What a trained policy's ``config.json`` says, typed: the one reader for everything that uses a policy's source.

A training run directory (`icadapt.checkpoint`) and a pretrained directory (`icadapt.pretrained`) both
describe their policy with the same parts: the resolved `PolicyConfig`, the data's shapes, the
`TrainConfig` the run was trained with (a pretrained directory's copy of it), and the commit and machine
it was trained on. `RunConfig` holds them checked, and answers what evaluation, probes and baselines ask
of a run: its policy (`build_policy`), its demonstrations (`data`), the dynamics it was trained under
(`train_dynamics`) and their half-width in the simulator's units (`training_delta`).

The training side (`icadapt.training`, `icadapt.resume`) reads and rewrites the file as it is
(`icadapt.checkpoint.read_run_config`), since it compares and updates it field by field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

from icadapt.dynamics import Additive, Dynamics, parse_dynamics
from icadapt.errors import IcadaptError, InputError
from icadapt.policy.config import PolicyConfig

if TYPE_CHECKING:  # torch, imported only where a policy is built: the CLI's --help stays fast
    from icadapt.policy.normalizer import Normalizer
    from icadapt.policy.policy import DiffusionPolicy


@dataclass(frozen=True)
class Shapes:
    """The data's shapes a policy was built for: its action and state sizes, its image's (H, W, C), the
    observation keys it reads, and the task settings its data was recorded with (``task_settings``: the
    camera and image size that made its images, for one), which evaluation uses unless told otherwise.
    Runs trained before icadapt recorded them have none, and were recorded at the task's defaults."""

    action_dim: int
    state_dim: int | None = None
    image_shape: tuple[int, ...] | None = None
    obs_keys: tuple[str, ...] = ()
    task_settings: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str) -> Shapes:
        try:
            image = data.get("image_shape")
            state = data.get("state_dim")
            settings = data.get("task_settings") or {}
            if not isinstance(settings, Mapping):
                raise TypeError(f"task_settings must be a JSON object, got {settings!r}")
            return cls(int(data["action_dim"]), None if state is None else int(state),
                       None if image is None else tuple(int(x) for x in image),
                       tuple(str(k) for k in data.get("obs_keys", ())), dict(settings))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{source}: 'shapes' is not a policy's data shapes ({exc!r})") from None


@dataclass(frozen=True)
class RunConfig:
    """A trained policy's config: ``file`` it was read from, ``policy`` and ``shapes`` that build it,
    ``train`` (the TrainConfig's fields as written; empty where a pretrained directory kept none), and
    its provenance."""

    file: Path
    policy: PolicyConfig
    shapes: Shapes
    train: Mapping[str, Any] = field(default_factory=dict)
    git_commit: str | None = None
    environment: Mapping[str, Any] | None = None

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], file: Path) -> RunConfig:
        """``data`` (a config.json whose format the caller has checked) as a RunConfig; a policy or shapes
        that do not build is an `InputError` naming ``file``."""
        source = str(file)
        train = data.get("train") or {}
        for key in ("train_dynamics", "data"):
            if not isinstance(train.get(key, ""), str):
                raise InputError(f"{source}: train.{key} must be a string, got {train[key]!r}")
        try:
            policy = PolicyConfig.from_dict(data["policy"], source=source)
        except (ValueError, TypeError) as exc:
            raise InputError(f"{source}: cannot build the policy it describes ({exc})") from None
        return cls(Path(file), policy, Shapes.from_dict(data["shapes"], source=source), dict(train),
                   data.get("git_commit"), data.get("environment"))

    @property
    def data(self) -> Path | None:
        """The demonstrations the run was trained on, as its config names them (None: not recorded)."""
        return Path(self.train["data"]) if self.train.get("data") else None

    @property
    def train_dynamics(self) -> Dynamics | None:
        """The dynamics family theta was drawn from in training (None: not recorded)."""
        spec = self.train.get("train_dynamics")
        return parse_dynamics(spec) if spec else None

    def training_delta(self, command_units: str | None = None) -> float | None:
        """The half-width delta of training dynamics ``additive:<dims>:U(-delta,delta)``, if the run has
        them, in the env's units, where sweeps perturb: a run with ``action_scale`` s met eps in its own
        units, s x the env's, so its range in the env's is U(-delta / s, delta / s), unless its commands
        reach the env undivided (``command_units`` ``model``, this run's own unless given), which makes
        its units the env's."""
        dynamics = self.train_dynamics
        if not (isinstance(dynamics, Additive) and dynamics.low == -dynamics.high):
            return None
        units = command_units or self.policy.command_units
        return dynamics.high / (self.policy.action_scale if units == "env" else 1.0)

    def require(self, key: str, hint: str) -> Any:
        """``train[key]``, or an `InputError` that names the file and says what to pass instead (``hint``)."""
        if not self.train.get(key):
            raise InputError(f"{self.file}: records no train.{key}; {hint}")
        return self.train[key]

    def build_policy(self, normalizer: Normalizer) -> DiffusionPolicy:
        """A fresh policy of the shape this config describes (weights to be loaded)."""
        from icadapt.policy.policy import DiffusionPolicy

        try:
            return DiffusionPolicy(self.policy, normalizer, self.shapes.action_dim, self.shapes.state_dim,
                                   self.shapes.image_shape)
        except (IcadaptError, ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{self.file}: cannot build the policy it describes ({exc})") from None
