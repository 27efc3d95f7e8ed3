"""Experiment recipes: the paper's studies as TOML files shipped in the package, ``icadapt/recipes/``
(see docs/reproduce.md).

A recipe says what to collect (``[collect]``, CollectConfig fields), which policies to train
(``[[policies]]``: a name, TrainConfig fields over the shared ``[train]`` table, and the preset's shape
and sampler fields under ``model``, TrainConfig.model; ``like = "NAME"`` starts from an earlier
policy's fields), which baselines to evaluate beside them
(``[[baselines]]``: the scripted expert, or an adapter around one of the policies), the sweeps
(``[[sweeps]]``: a grid or named schedules, and the policies each one evaluates), the paper's
numbers and claims to compare with (``[[paper]]``, ``[claims.<id>]``, see `icadapt.claims`), and
its profiles: ``[profiles.<name>]`` overrides the recipe's ``collect``, ``train``, ``eval`` and
``task`` tables to set a budget (smoke, cpu, paper). A profile sets budgets and a policy its
method, so a profile may not set a TrainConfig field that some policy sets.

`load_recipe` parses and checks a file: unknown tables, keys and fields, wrong types and names
that do not resolve are errors that name the file and the key. `Recipe.plan` resolves a recipe
for one task and profile into the configs the stages of ``icadapt reproduce`` run, building (and
so validating) every CollectConfig, TrainConfig, PolicyConfig, task and sweep; nothing in it
starts a simulator.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib.resources import files
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

from icadapt.claims import ClaimBinding, PaperNumber
from icadapt.config import MODEL_RESERVED
from icadapt.data.collect import CollectConfig
from icadapt.dynamics import with_grid_points
from icadapt.envs import Task, make_task
from icadapt.errors import InputError
from icadapt.fields import read_fields, typed
from icadapt.policies import ADAPTERS, EXPERT, PolicySpec
from icadapt.policy.config import COMMAND_UNITS, PolicyConfig
from icadapt.sweep import SweepSpec
from icadapt.training import TrainConfig, resolve_policy_config

# Package data, read through importlib.resources: an installed icadapt finds them wherever it is installed.
RECIPE_DIR: Traversable = files("icadapt") / "recipes"
MANIFEST_FILE = "reproduce.json"
DEMOS_FILE = "demos.hdf5"
RUNS_DIR = "runs"
SWEEPS_DIR = "sweeps"

SECTIONS = ("collect", "train", "eval", "task")
_TOP_KEYS = ("description", *SECTIONS, "policies", "baselines", "sweeps", "paper", "claims", "profiles")
# Entry and sweep names become directory names.
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
# Fields icadapt reproduce sets itself, with where their value comes from.
_SET_BY_REPRODUCE: dict[type, dict[str, str]] = {
    CollectConfig: {"task": "--task", "out": f"DIR/{DEMOS_FILE}", "overwrite": "a finished file is reused",
                    "progress": "--progress"},
    TrainConfig: {"data": f"DIR/{DEMOS_FILE}", "out": f"DIR/{RUNS_DIR}/NAME", "resume": "reruns resume by themselves"},
}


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
    forgetting: float = 1.0  # the explicit estimator's, per step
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

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, name: str, source: str) -> Recipe:
        return _parse(data, name, source)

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
        # The explicit estimator fits its inverse-dynamics model on the recipe's demonstrations, whatever it wraps.
        data = str(demos) if baseline.adapter == "explicit" else ""
        return _build(f"{self.source} baseline {entry!r}", dataclasses.replace, source, adapter=baseline.adapter,
                      data=data, forgetting=baseline.forgetting, command_units=baseline.command_units)


def _build(where: str, factory: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Any:
    """``factory(*args, **kwargs)``, its validation errors prefixed with ``where``."""
    try:
        return factory(*args, **kwargs)
    except (ValueError, TypeError) as err:
        raise RecipeError(f"{where}: {err}") from None


def available_recipes() -> list[str]:
    """The names of the recipes icadapt ships (``fig3``, ...)."""
    return sorted(Path(p.name).stem for p in RECIPE_DIR.iterdir() if p.name.endswith(".toml"))


def find_recipe(recipe: str | Path) -> Path | Traversable:
    """A recipe file: ``recipe`` itself when it is a file, else the shipped ``icadapt/recipes/<recipe>.toml``."""
    path = Path(recipe)
    if path.is_file():
        return path
    named = RECIPE_DIR / f"{recipe}.toml"
    if _NAME.fullmatch(str(recipe)) and named.is_file():
        return named
    raise RecipeError(f"no recipe {str(recipe)!r}: expected a TOML file or one of {available_recipes()} "
                      f"(the files in {RECIPE_DIR})")


def load_recipe(recipe: str | Path) -> Recipe:
    """Parse and check a recipe given by name (``fig3``) or path; `RecipeError` naming file and key otherwise."""
    path = find_recipe(recipe)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise RecipeError(f"{path}: not valid TOML ({err})") from None
    return Recipe.from_dict(data, name=Path(path.name).stem, source=str(path))


# --- parsing ---------------------------------------------------------------------------------


def _table(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise RecipeError(f"{where}: expected a table, got {type(value).__name__} {value!r}")
    return value


def _tables(value: Any, where: str) -> list[dict[str, Any]]:
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise RecipeError(f"{where}: expected an array of tables ([[...]] entries), got {value!r}")
    return value


def _string(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise RecipeError(f"{where}: expected a non-empty string, got {value!r}")
    return value


def _name(value: Any, where: str) -> str:
    name = _string(value, where)
    if _NAME.fullmatch(name) is None:
        raise RecipeError(f"{where}: {name!r} is not a valid name "
                          "(letters, digits, '.', '_', '-'; it names a directory)")
    return name


def _keys(table: Mapping[str, Any], allowed: tuple[str, ...], where: str) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise RecipeError(f"{where}: unknown keys {unknown}; expected some of {list(allowed)}")


def _fields(cls: type, table: Any, where: str) -> dict[str, Any]:
    """A table of ``cls`` field overrides, each checked to be a field of ``cls`` of the right type."""
    reserved = {key: f"is set by icadapt reproduce ({source}), not by a recipe"
                for key, source in _SET_BY_REPRODUCE.get(cls, {}).items()}
    return read_fields(cls, table, where, RecipeError, reserved)


def _train_fields(table: Any, where: str) -> dict[str, Any]:
    """TrainConfig overrides; ``model``, a table of the preset's shape and sampler fields, checked as those."""
    table = _table(table, where)
    checked = _fields(TrainConfig, {k: v for k, v in table.items() if k != "model"}, where)
    if "model" in table:
        checked["model"] = _model_fields(table["model"], f"{where}.model")
    return checked


def _model_fields(table: Any, where: str) -> dict[str, Any]:
    return read_fields(PolicyConfig, table, where, RecipeError, MODEL_RESERVED)


def _task_fields(table: Any, where: str) -> dict[str, Any]:
    # Task settings depend on the simulator (make_task checks them in plan); obs_mode comes from collect.
    table = _table(table, where)
    for key in ("name", "obs_mode"):
        if key in table:
            raise RecipeError(f"{where}: {key!r} is not a task setting here "
                              f"({'--task' if key == 'name' else 'collect.obs_mode'} sets it)")
    return dict(table)


_SECTION_PARSERS: dict[str, Callable[[Any, str], dict[str, Any]]] = {
    "collect": lambda t, w: _fields(CollectConfig, t, w),
    "train": _train_fields,
    "eval": lambda t, w: _fields(EvalSettings, t, w),
    "task": _task_fields,
}


def _sections(data: Mapping[str, Any], where: str) -> dict[str, dict[str, Any]]:
    return {s: _SECTION_PARSERS[s](data[s], f"{where} [{s}]") for s in SECTIONS if s in data}


def _policy(data: dict[str, Any], where: str, earlier: Mapping[str, PolicyEntry]) -> PolicyEntry:
    name = _name(data.get("name"), f"{where}.name")
    where = f"{where} ({name!r})"
    rest = {k: v for k, v in data.items() if k not in ("name", "like", "model")}
    train, model = _fields(TrainConfig, rest, where), _model_fields(data.get("model", {}), f"{where}.model")
    if "like" not in data:
        return PolicyEntry(name, train, model)
    # A variant of an earlier policy: its fields, with this entry's own over them.
    like = _string(data["like"], f"{where}.like")
    if like not in earlier:
        raise RecipeError(f"{where}.like: {like!r} is not a policy defined above it; expected one of {list(earlier)}")
    return PolicyEntry(name, {**earlier[like].train, **train}, {**earlier[like].model, **model})


def _baseline(data: dict[str, Any], where: str, policies: set[str]) -> BaselineEntry:
    _keys(data, ("name", "source", "adapter", "forgetting", "command_units"), where)
    name = _name(data.get("name"), f"{where}.name")
    where = f"{where} ({name!r})"
    source = _string(data.get("source"), f"{where}.source")
    if source != EXPERT and source not in policies:
        raise RecipeError(f"{where}.source: {source!r} is neither 'expert' nor one of the policies {sorted(policies)}")
    adapter = _string(data.get("adapter", "none"), f"{where}.adapter")
    if adapter not in ADAPTERS:
        raise RecipeError(f"{where}.adapter: expected one of {list(ADAPTERS)}, got {adapter!r}")
    forgetting = typed(data.get("forgetting", 1.0), float, f"{where}.forgetting", RecipeError)
    units = data.get("command_units")
    if units is not None and (source == EXPERT or units not in COMMAND_UNITS):
        raise RecipeError(f"{where}.command_units: expected one of {list(COMMAND_UNITS)} for one of the recipe's "
                          f"policies, got {units!r} for {source!r}")
    return BaselineEntry(name, source, adapter, float(forgetting), units)


def _sweep(data: dict[str, Any], where: str, entries: tuple[str, ...]) -> SweepEntry:
    _keys(data, ("name", "grid", "schedules", "policies"), where)
    name = _name(data.get("name"), f"{where}.name")
    where = f"{where} ({name!r})"
    grid = _string(data["grid"], f"{where}.grid") if "grid" in data else None
    schedules = data.get("schedules", [])
    if not isinstance(schedules, list) or not all(isinstance(s, str) for s in schedules):
        raise RecipeError(f"{where}.schedules: expected a list of dynamics specs, got {schedules!r}")
    if (grid is None) == (not schedules):
        raise RecipeError(f"{where}: expected exactly one of grid (e.g. 'additive:x:-1.0..1.0:9') and schedules")
    chosen = data.get("policies", list(entries))
    if not isinstance(chosen, list) or not chosen or not all(isinstance(p, str) for p in chosen):
        raise RecipeError(f"{where}.policies: expected a non-empty list of policy or baseline names, got {chosen!r}")
    unknown = [p for p in chosen if p not in entries]
    if unknown or len(set(chosen)) != len(chosen):
        raise RecipeError(f"{where}.policies: {unknown or chosen} — expected distinct names among {list(entries)}")
    return SweepEntry(name, grid, tuple(schedules), tuple(chosen))


def _unique(names: list[str], where: str) -> None:
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise RecipeError(f"{where}: names {repeated} are used more than once")


def _parse(data: Mapping[str, Any], name: str, source: str) -> Recipe:
    _keys(data, _TOP_KEYS, source)
    for required in ("description", "policies", "sweeps"):
        if required not in data:
            raise RecipeError(f"{source}: missing {required!r}")
    description = _string(data["description"], f"{source}: description")
    sections = _sections(data, source)
    parsed: list[PolicyEntry] = []
    for i, p in enumerate(_tables(data["policies"], f"{source} [[policies]]")):
        parsed.append(_policy(p, f"{source} [[policies]] entry {i + 1}", {e.name: e for e in parsed}))
    policies = tuple(parsed)
    names = {p.name for p in policies}
    baselines = tuple(_baseline(b, f"{source} [[baselines]] entry {i + 1}", names)
                      for i, b in enumerate(_tables(data.get("baselines", []), f"{source} [[baselines]]")))
    entries = tuple(p.name for p in policies) + tuple(b.name for b in baselines)
    _unique(list(entries), f"{source} [[policies]] and [[baselines]]")
    sweeps = tuple(_sweep(s, f"{source} [[sweeps]] entry {i + 1}", entries)
                   for i, s in enumerate(_tables(data["sweeps"], f"{source} [[sweeps]]")))
    _unique([s.name for s in sweeps], f"{source} [[sweeps]]")

    used = {p for s in sweeps for p in s.policies} | {b.source for b in baselines}
    idle = [p.name for p in policies if p.name not in used]
    if idle:
        raise RecipeError(f"{source}: policies {idle} are trained but no sweep evaluates them "
                          "and no baseline wraps them")

    members = {s.name: s for s in sweeps}

    def check_refs(refs: list[tuple[str, str]], grids: set[str], where: str) -> None:
        for sweep, entry in refs:
            if sweep not in members:
                raise RecipeError(f"{where}: no sweep {sweep!r}; the sweeps are {list(members)}")
            if entry not in members[sweep].policies:
                raise RecipeError(f"{where}: sweep {sweep!r} does not evaluate {entry!r} "
                                  f"(it evaluates {list(members[sweep].policies)})")
        for sweep in grids:
            if members[sweep].grid is None:
                raise RecipeError(f"{where}: sweep {sweep!r} must be a grid sweep (it has schedules)")

    try:  # icadapt.claims parses its own tables; its ValueErrors already name the key
        paper = tuple(PaperNumber.parse(p, f"{source} [[paper]] entry {i + 1}")
                      for i, p in enumerate(_tables(data.get("paper", []), f"{source} [[paper]]")))
        claims = tuple(ClaimBinding.parse(cid, params, f"{source} [claims.{cid}]")
                       for cid, params in _table(data.get("claims", {}), f"{source} [claims]").items())
    except ValueError as err:
        raise RecipeError(str(err)) from None
    for i, number in enumerate(paper):
        where = f"{source} [[paper]] entry {i + 1}"
        check_refs([(number.sweep, number.policy)], {number.sweep} if number.metric != "cell" else set(), where)
    for claim in claims:
        check_refs(claim.params.references(), claim.params.grids(), f"{source} [claims.{claim.id}]")

    profiles = {}
    for pname, table in _table(data.get("profiles", {}), f"{source} [profiles]").items():
        where = f"{source} [profiles.{_name(pname, f'{source} [profiles]')}]"
        table = _table(table, where)
        _keys(table, SECTIONS, where)
        profiles[pname] = _sections(table, where)
        over = profiles[pname].get("train", {})
        clash = [(p.name, k) for p in policies for k in p.train if k in over]
        clash += [(p.name, f"model.{k}") for p in policies for k in p.model if k in over.get("model", {})]
        if clash:
            raise RecipeError(f"{where}.train sets {sorted({k for _, k in clash})}, which policies "
                              f"{sorted({n for n, _ in clash})} set themselves; "
                              "a profile sets budgets, a policy its method")
    return Recipe(name, source, data, description, sections, policies, baselines, sweeps, paper, claims, profiles)
