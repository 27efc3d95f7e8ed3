"""Experiment recipes: the paper's studies as TOML files shipped in the package, ``icadapt/recipes/``
(see docs/reproduce.md).

A recipe says what to collect (``[collect]``, CollectConfig fields), which policies to train
(``[[policies]]``: a name, TrainConfig fields over the shared ``[train]`` table, and the preset's shape
and sampler fields under ``model``, TrainConfig.model; ``like = "NAME"`` starts from an earlier
policy's fields), which baselines to evaluate beside them
(``[[baselines]]``: the scripted expert, or an adapter around one of the policies, with the adapter's
options as keys of its own, e.g. ``forgetting = 0.9`` for ``explicit``), the sweeps
(``[[sweeps]]``: a grid or named schedules, and the policies each one evaluates), the paper's
numbers and claims to compare with (``[[paper]]``, ``[claims.<id>]``, see `icadapt.claims`), and
its profiles: ``[profiles.<name>]`` overrides the recipe's ``collect``, ``train``, ``eval`` and
``task`` tables to set a budget (smoke, cpu, paper). A profile sets budgets and a policy its
method, so a profile may not set a TrainConfig field that some policy sets.

`icadapt.recipe_parse.load_recipe` parses and checks a file: unknown tables, keys and fields, wrong
types and names that do not resolve are errors that name the file and the key. `Recipe.plan` resolves a recipe
for one task and profile into the configs the stages of ``icadapt reproduce`` run, building (and
so validating) every CollectConfig, TrainConfig, PolicyConfig, task and sweep; nothing in it
starts a simulator.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from icadapt.claims import ClaimBinding
from icadapt.data.collect import CollectConfig
from icadapt.dynamics import with_grid_points
from icadapt.envs import Task, make_task
from icadapt.errors import InputError
from icadapt.papernumbers import PaperNumber
from icadapt.policies import ADAPTERS, EXPERT, PolicySpec, adapter_options
from icadapt.policy.config import PolicyConfig
from icadapt.sweep import SweepSpec
from icadapt.training import TrainConfig, resolve_policy_config

MANIFEST_FILE = "reproduce.json"
DEMOS_FILE = "demos.hdf5"
RUNS_DIR = "runs"
SWEEPS_DIR = "sweeps"

SECTIONS = ("collect", "train", "eval", "task")


class RecipeError(InputError):
    """A recipe that cannot be run; the message names the file and the key."""


@dataclass(frozen=True)
class EvalSettings:
    """The ``eval`` table: how every sweep of the recipe is run."""

    episodes: int = 20
    seed: int = 0
    grid_points: int | None = None  # replaces the n of every grid "lo..hi:n"; None keeps each grid's own
    slots: int = 4

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise InputError(f"eval.episodes must be >= 1, got {self.episodes}")
        if self.grid_points is not None and self.grid_points < 2:
            raise InputError(f"eval.grid_points must be >= 2, got {self.grid_points}")
        if self.slots < 1:
            raise InputError(f"eval.slots must be >= 1, got {self.slots}")


@dataclass(frozen=True)
class PolicyEntry:
    """A policy the recipe trains: TrainConfig overrides and PolicyConfig overrides over the preset."""

    name: str
    train: Mapping[str, Any]
    model: Mapping[str, Any]


@dataclass(frozen=True)
class BaselineEntry:
    """A policy the recipe evaluates without training it: the expert, or an adapter around a policy."""

    name: str
    source: str  # "expert" or the name of one of the recipe's policies
    adapter: str = "none"
    options: Mapping[str, Any] = dataclasses.field(default_factory=dict)  # the adapter's, as the recipe sets them
    command_units: str | None = None  # "model": the source's commands reach the env undivided by its action scale


@dataclass(frozen=True)
class SweepEntry:
    name: str
    grid: str | None
    schedules: tuple[str, ...]
    policies: tuple[str, ...]  # entry names, in the order they are evaluated


@dataclass(frozen=True)
class TrainJob:
    name: str
    config: TrainConfig
    policy: PolicyConfig  # what train() will build: the preset with config.model, the history, ablations and encoder


@dataclass(frozen=True)
class EvalJob:
    sweep: str
    entry: str
    spec: SweepSpec
    out: Path


@dataclass(frozen=True)
class Plan:
    """A recipe resolved for one task and profile: every config the stages run, and where they write."""

    out: Path
    task: Task
    collect: CollectConfig
    trains: tuple[TrainJob, ...]
    evals: tuple[EvalJob, ...]
    eval: EvalSettings

    def seeds(self) -> dict[str, Any]:
        return {"collect": self.collect.seed, "train": {j.name: j.config.seed for j in self.trains},
                "eval": self.eval.seed}

    def describe(self) -> dict[str, Any]:
        """The resolved configs, JSON-able, for reproduce.json."""
        return {
            "collect": {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(self.collect).items()},
            "train": {j.name: j.config.to_dict() for j in self.trains},
            "policies": {j.name: j.policy.to_dict() for j in self.trains},
            "eval": dataclasses.asdict(self.eval),
            "task": {"name": self.task.name, "settings": self.task.settings()},
            "sweeps": [{"sweep": j.sweep, "policy": j.entry, "grid": j.spec.grid, "schedules": list(j.spec.schedules),
                        "source": j.spec.policy.to_dict()} for j in self.evals],
        }


@dataclass(frozen=True)
class Recipe:
    name: str
    source: str  # the file it was read from, for error messages
    contents: Mapping[str, Any]  # the TOML as parsed
    description: str
    sections: Mapping[str, Mapping[str, Any]]
    policies: tuple[PolicyEntry, ...]
    baselines: tuple[BaselineEntry, ...]
    sweeps: tuple[SweepEntry, ...]
    paper: tuple[PaperNumber, ...]
    claims: tuple[ClaimBinding, ...]
    profiles: Mapping[str, Mapping[str, Mapping[str, Any]]]

    @property
    def entries(self) -> tuple[str, ...]:
        """Every evaluable name: the trained policies, then the baselines."""
        return tuple(p.name for p in self.policies) + tuple(b.name for b in self.baselines)

    def runs_of(self, entries: Sequence[str]) -> tuple[str, ...]:
        """The trained policies that ``entries`` evaluate: a policy itself, a baseline its source."""
        unknown = [e for e in entries if e not in self.entries]
        if unknown:
            raise RecipeError(f"{self.source}: no policy or baseline {unknown}; it has {list(self.entries)}")
        sources = {b.name: b.source for b in self.baselines}
        wanted = {sources.get(e, e) for e in entries}
        return tuple(p.name for p in self.policies if p.name in wanted)

    def plan(self, task: str, profile: str, out: str | Path) -> Plan:
        """Every config for ``task`` at ``profile``, writing under ``out`` (module docstring)."""
        if profile not in self.profiles:
            raise RecipeError(f"{self.source}: no profile {profile!r}; it defines {sorted(self.profiles)}")
        where = f"{self.source} (profile {profile!r})"
        over = self.profiles[profile]
        merged = {s: {**self.sections.get(s, {}), **over.get(s, {})} for s in SECTIONS}
        shared_model = {**self.sections.get("train", {}).get("model", {}), **over.get("train", {}).get("model", {})}
        merged["train"].pop("model", None)
        out = Path(out)
        data = out / DEMOS_FILE
        collect = _build(f"{where} [collect]", CollectConfig, task=task, out=data, **merged["collect"])
        # The policies see what the demonstrations recorded, so the evaluation task takes collect's obs_mode.
        task_obj: Task = _build(f"{where} [task]", make_task, task, obs_mode=collect.obs_mode, **merged["task"])
        trains = []
        for p in self.policies:
            at = f"{where} policy {p.name!r}"
            cfg = _build(at, TrainConfig, data=str(data), out=str(out / RUNS_DIR / p.name),
                         model={**shared_model, **p.model}, **{**merged["train"], **p.train})
            resolved = _build(at, resolve_policy_config, cfg, collect.obs_mode == "pixels", None, task_obj.proprio_dims)
            trains.append(TrainJob(p.name, cfg, resolved))
        settings = _build(f"{where} [eval]", EvalSettings, **merged["eval"])
        runs = {j.name: j for j in trains}
        evals = []
        for sweep in self.sweeps:
            grid = sweep.grid
            if grid is not None and settings.grid_points is not None:
                grid = with_grid_points(grid, settings.grid_points)
            for entry in sweep.policies:
                spec = _build(f"{where} sweep {sweep.name!r}", SweepSpec, task=task_obj,
                              policy=self._policy_spec(entry, runs, data), grid=grid, schedules=sweep.schedules,
                              episodes=settings.episodes, seed=settings.seed)
                evals.append(EvalJob(sweep.name, entry, spec, out / SWEEPS_DIR / sweep.name / entry))
        return Plan(out, task_obj, collect, tuple(trains), tuple(evals), settings)

    def _policy_spec(self, entry: str, runs: Mapping[str, TrainJob], demos: Path) -> PolicySpec:
        if entry in runs:
            return PolicySpec.of_run(runs[entry].config.out, runs[entry].policy)
        baseline = next(b for b in self.baselines if b.name == entry)
        source = PolicySpec(EXPERT) if baseline.source == EXPERT else self._policy_spec(baseline.source, runs, demos)
        # An adapter that reads demonstrations (the explicit estimator's inverse-dynamics model) reads the
        # recipe's, whatever it wraps.
        where = f"{self.source} baseline {entry!r}"
        fields = {f.name for f in dataclasses.fields(ADAPTERS[baseline.adapter].options)}
        values = {**baseline.options, **({"data": str(demos)} if "data" in fields else {})}
        options = _build(where, adapter_options, baseline.adapter, values, where)
        return _build(where, dataclasses.replace, source, adapter=baseline.adapter, options=options,
                      command_units=baseline.command_units)


def _build(where: str, factory: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Any:
    """``factory(*args, **kwargs)``, its validation errors prefixed with ``where``."""
    try:
        return factory(*args, **kwargs)
    except (ValueError, TypeError) as err:
        raise RecipeError(f"{where}: {err}") from None
