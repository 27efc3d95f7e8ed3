"""The policies a sweep can run, as picklable descriptions any process can rebuild: the scripted expert,
a training run (or one of its checkpoints), a pretrained directory or hub id, and the adapters that wrap
a nominal one (`icadapt.adapters`).

Adding a baseline adapter is one class in `icadapt.adapters` and, here, the function that builds it
around the nominal policy and the frozen dataclass of its options, named in `ADAPTERS`
(docs/architecture.md, "Adding a baseline adapter"). `icadapt eval --adapter NAME --adapter-options
KEY=VALUE ...`, a recipe's baselines and sweeps then take it with its options.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

from icadapt.envs import Policy, Task
from icadapt.errors import InputError, StateError
from icadapt.fields import build, parse_key_values, read_fields
from icadapt.policy.config import COMMAND_UNITS, ESTIMATOR_FITS, ESTIMATOR_MEMORIES

if TYPE_CHECKING:
    import torch

    from icadapt.policy import PolicyConfig

EXPERT = "expert"
# The source of a policy object handed over in Python (`icadapt.anypolicy.sweep_policy`), before its label: a
# sweep's description names it, but only the process that holds the object can run it.
OBJECT = "python:"


@dataclass(frozen=True)
class NoOptions:
    """The options of an adapter that takes none."""


@dataclass(frozen=True)
class ExplicitOptions:
    """The explicit adapter's options. A field whose metadata says ``label`` is named in the policy's label
    when it is not its default."""

    data: str = ""  # the demonstrations its inverse-dynamics model is fitted on; empty: the run's training data
    forgetting: float = field(default=1.0, metadata={"label": True})  # a step's weight per step of age

    def __post_init__(self) -> None:
        if not 0.0 < self.forgetting <= 1.0:
            raise InputError(f"policy forgetting must be in (0, 1], got {self.forgetting}")


def _oracle(spec: PolicySpec, nominal: Policy, task: Task) -> Policy:
    from icadapt.adapters import OracleAdapter

    return OracleAdapter(nominal)


def _explicit(spec: PolicySpec, nominal: Policy, task: Task) -> Policy:
    from icadapt.adapters import ExplicitEstimator, InverseDynamics
    from icadapt.data.episodes import read_episodes

    data = spec.options.data
    if not data:
        from icadapt.pretrained import source_config

        data = source_config(spec.source).require("data", "pass --adapter-data, the demonstrations to fit on")
    return ExplicitEstimator(nominal, InverseDynamics.fit(read_episodes(data).episodes), task.motion_dims,
                             forgetting=spec.options.forgetting)


@dataclass(frozen=True)
class Adapter:
    """A baseline that wraps a nominal policy: ``build(spec, nominal, task)`` (None: the nominal policy
    itself) and the frozen dataclass of its options, which ``spec.options`` holds."""

    build: Callable[[PolicySpec, Policy, Task], Policy] | None
    options: type = NoOptions


# Each adapter by name, for `PolicySpec.build`.
ADAPTERS: dict[str, Adapter] = {
    "none": Adapter(None),
    "oracle": Adapter(_oracle),
    "explicit": Adapter(_explicit, ExplicitOptions),
}


def _adapter(name: str) -> Adapter:
    if name not in ADAPTERS:
        raise InputError(f"policy adapter must be one of {tuple(ADAPTERS)}, got {name!r}")
    return ADAPTERS[name]


def adapter_options(adapter: str, values: Mapping[str, Any], where: str = "adapter options") -> Any:
    """The options of ``adapter`` from a table of field values, each checked to be one of its options' fields
    of the right type (``where`` names the table in errors)."""
    cls = _adapter(adapter).options
    if values and not dataclasses.fields(cls):
        raise InputError(f"{where}: adapter {adapter!r} takes no options, got {sorted(values)}")
    return build(cls, read_fields(cls, values, where), where)


def parse_adapter_options(adapter: str, items: Sequence[str], where: str = "--adapter-options") -> dict[str, Any]:
    """``KEY=VALUE`` texts as a table of ``adapter``'s option values, each read by its field's type."""
    cls = _adapter(adapter).options
    hints = typing.get_type_hints(cls)
    return parse_key_values(items, hints, where, f"adapter {adapter!r}'s options {list(hints)}")


def _changed_options(options: Any) -> list[str]:
    """The options named in a label: those marked ``label`` whose value is not their default."""
    return [f"{f.name} {getattr(options, f.name):g}" if isinstance(getattr(options, f.name), float)
            else f"{f.name} {getattr(options, f.name)}"
            for f in dataclasses.fields(options)
            if f.metadata.get("label") and getattr(options, f.name) != f.default]


@dataclass(frozen=True)
class PolicySpec:
    """A picklable description of a policy, so that any process can rebuild it.

    ``source`` is ``"expert"`` (the task's scripted expert), a training run
    directory (loaded with `icadapt.checkpoint.load_policy`), a pretrained
    directory or a Hugging Face Hub id (`icadapt.pretrained.load_source`). ``noise`` and
    ``seed`` set the expert's Gaussian action noise; they do not apply to a run.
    ``adapter`` wraps the source as a nominal policy (`icadapt.adapters`), with ``options``, an instance of
    its options dataclass (``ADAPTERS[adapter].options``; None: its defaults): ``oracle`` inverts each
    episode's true dynamics, ``explicit`` inverts an online least-squares estimate read through an
    inverse-dynamics model fitted on ``options.data`` (by default the run's training demonstrations) and
    weighs a step ``options.forgetting ** age`` (below 1 for dynamics that drift within an episode). ``n_act``,
    ``n_act_warmup``, ``num_inference_steps`` (DDIM's steps per chunk) and ``command_units`` (``model``
    sends a run with ``action_scale`` s its commands undivided, s x the env's units), ``estimator_memory``
    (``episode``: a least-squares estimator fits every transition since the episode began) and
    ``estimator_fit`` (``direct``: it inverts online least squares on its read-out, not its learned map)
    override the run's (`PolicyConfig`); None keeps what it was trained with.
    Where the policy runs is not part of the spec (the executor says, `build`'s ``device``): a
    sweep's description holds the spec, and a sweep resumed on another device resumes.
    """

    source: str = EXPERT
    noise: float = 0.0
    seed: int = 0
    adapter: str = "none"
    options: Any = None
    n_act: int | None = None
    n_act_warmup: int | None = None
    num_inference_steps: int | None = None
    command_units: str | None = None
    estimator_memory: str | None = None
    estimator_fit: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.source, str) or not self.source:
            raise InputError(f"policy source must be 'expert' or a run directory, got {self.source!r}")
        if self.noise < 0:
            raise InputError(f"policy noise must be >= 0, got {self.noise}")
        if self.noise and not self.is_expert:
            raise InputError(f"policy noise applies to the scripted expert only, not to run {self.source!r}")
        if self.n_act_warmup is not None and (self.is_expert or self.n_act_warmup < 0):
            raise InputError(f"policy n_act_warmup applies to a run and must be >= 0, got {self.n_act_warmup} "
                             f"for {self.source!r}")
        if self.n_act is not None and (self.is_expert or self.n_act < 1):
            raise InputError(f"policy n_act applies to a run and must be >= 1, got {self.n_act} for {self.source!r}")
        if self.num_inference_steps is not None and (self.is_expert or self.num_inference_steps < 1):
            raise InputError(f"policy num_inference_steps applies to a run and must be >= 1, got "
                             f"{self.num_inference_steps} for {self.source!r}")
        if self.command_units is not None and (self.is_expert or self.command_units not in COMMAND_UNITS):
            raise InputError(f"policy command_units applies to a run and must be one of {COMMAND_UNITS}, got "
                             f"{self.command_units!r} for {self.source!r}")
        if self.estimator_memory is not None and (self.is_expert or self.estimator_memory not in ESTIMATOR_MEMORIES):
            raise InputError(f"policy estimator_memory applies to a run and must be one of {ESTIMATOR_MEMORIES}, got "
                             f"{self.estimator_memory!r} for {self.source!r}")
        if self.estimator_fit is not None and (self.is_expert or self.estimator_fit not in ESTIMATOR_FITS):
            raise InputError(f"policy estimator_fit applies to a run and must be one of {ESTIMATOR_FITS}, got "
                             f"{self.estimator_fit!r} for {self.source!r}")
        if self.command_units == "model" and self.adapter != "none":
            raise InputError(f"policy command_units 'model' cannot be combined with adapter {self.adapter!r}: an "
                             "adapter turns env-unit actions into env-unit commands")
        kind = _adapter(self.adapter).options
        if self.options is None:
            object.__setattr__(self, "options", kind())
        elif not isinstance(self.options, kind):
            raise InputError(f"policy adapter {self.adapter!r} takes {kind.__name__} options, got "
                             f"{type(self.options).__name__} {self.options!r}")
        # The options are written beside the spec's own keys (`to_dict`).
        if clash := sorted({f.name for f in dataclasses.fields(kind)} & _OWN_KEYS):
            raise InputError(f"adapter {self.adapter!r}: its options {kind.__name__} may not be named like "
                             f"PolicySpec's own fields {clash}")
        if self.adapter == "explicit" and self.is_expert and not self.options.data:
            raise InputError("the explicit estimator around the scripted expert needs demonstrations (data) "
                             "to fit its inverse-dynamics model")

    @classmethod
    def of_run(cls, run: str, policy: PolicyConfig) -> PolicySpec:
        """Run ``run`` with the inference settings of ``policy`` (what it resolves to) spelled out: a sweep
        records them, and its cells are not reused for the run once it is set to act otherwise
        (`icadapt.training.train_or_reuse` updates a reused run's inference settings)."""
        return cls(source=run, n_act=policy.n_act, n_act_warmup=policy.n_act_warmup)

    @property
    def is_expert(self) -> bool:
        return self.source == EXPERT

    @property
    def is_object(self) -> bool:
        return self.source.startswith(OBJECT)

    @property
    def inference(self) -> dict[str, int | str]:
        """The run's inference settings this spec overrides (`icadapt.checkpoint.load_policy`'s keywords)."""
        overrides = (("n_act", self.n_act), ("n_act_warmup", self.n_act_warmup),
                     ("num_inference_steps", self.num_inference_steps), ("command_units", self.command_units),
                     ("estimator_memory", self.estimator_memory), ("estimator_fit", self.estimator_fit))
        return {k: v for k, v in overrides if v is not None}

    @property
    def label(self) -> str:
        """A short name for tables and plot legends."""
        if self.is_expert:
            base = EXPERT if self.noise == 0 else f"expert (noise {self.noise:g})"
        else:
            from icadapt.checkpoint import run_of

            run, checkpoint = run_of(self.source)
            base = run.name if checkpoint is None else f"{run.name} at step {int(checkpoint.name[5:])}"
            if self.inference:
                base += f" ({', '.join(f'{k} {v}' for k, v in self.inference.items())})"
        if self.adapter == "none":
            return base
        changed = _changed_options(self.options)
        return f"{base} + {self.adapter}" + (f" ({', '.join(changed)})" if changed else "")

    def task_settings(self) -> dict[str, Any]:
        """The task settings the run's data was recorded with, which `icadapt.envs.task_as_recorded` rebuilds
        its task from; none for the expert and for runs that recorded none."""
        if self.is_expert or self.is_object:
            return {}
        from icadapt.pretrained import source_config

        return dict(source_config(self.source).shapes.task_settings)

    def build(self, task: Task, device: str | torch.device = "cpu") -> Policy:
        """The policy, a run's on ``device`` (its observations come as numpy arrays from envs on the CPU,
        and the policy moves them; the expert and the adapters' own arithmetic stay on the CPU)."""
        if self.is_object:
            raise StateError(f"policy {self.source!r} is a Python object that only the process holding it can run "
                             "(icadapt.anypolicy.sweep_policy); it cannot be rebuilt from its description")
        if self.is_expert:
            nominal: Policy = task.make_expert(noise=self.noise, seed=self.seed)
        else:
            from icadapt.pretrained import load_source

            nominal = load_source(self.source, device=device, **self.inference)
        wrap = ADAPTERS[self.adapter].build
        return nominal if wrap is None else wrap(self, nominal, task)

    def to_dict(self) -> dict[str, Any]:
        """The spec as sweep.json and reproduce.json record it: the adapter's options beside the other keys.
        Every spec records ``data`` and ``forgetting``, the explicit adapter's, as every spec did before
        adapters owned their options, so that the sweeps written then match the specs that resume them."""
        spec = {"source": self.source, "noise": self.noise, "seed": self.seed, "adapter": self.adapter,
                "data": "", "n_act": self.n_act, "n_act_warmup": self.n_act_warmup, "forgetting": 1.0}
        spec.update(dataclasses.asdict(self.options))
        # Only where set: the sweeps written before it existed describe themselves as they did, and resume.
        for key in ("num_inference_steps", "command_units", "estimator_memory", "estimator_fit"):
            if getattr(self, key) is not None:
                spec[key] = getattr(self, key)
        return spec

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicySpec:
        adapter = str(data.get("adapter", "none"))
        kind = _adapter(adapter).options
        # An adapter without the explicit one's options ignores the ``data`` and ``forgetting`` its description
        # records: before adapters owned their options, a sweep could set them for any adapter, to no effect.
        names = {f.name for f in dataclasses.fields(kind)}
        options = adapter_options(adapter, {k: v for k, v in data.items() if k in names}, "policy description")
        return cls(source=str(data["source"]), noise=float(data["noise"]), seed=int(data["seed"]), adapter=adapter,
                   options=options, n_act=data.get("n_act"), n_act_warmup=data.get("n_act_warmup"),
                   num_inference_steps=data.get("num_inference_steps"), command_units=data.get("command_units"),
                   estimator_memory=data.get("estimator_memory"), estimator_fit=data.get("estimator_fit"))


_OWN_KEYS = {f.name for f in dataclasses.fields(PolicySpec)} - {"options"}
