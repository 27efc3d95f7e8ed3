"""Reading a recipe: the shipped files (``icadapt/recipes/``), `load_recipe` and the checks of
`parse_recipe`, which turn a TOML table into a `icadapt.recipe.Recipe` or a `RecipeError` that names the
file and the key (the format: `icadapt.recipe`'s docstring and docs/reproduce.md)."""

from __future__ import annotations

import dataclasses
import re
import tomllib
from collections.abc import Callable, Mapping
from importlib.resources import files
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

from icadapt.claims import ClaimBinding
from icadapt.config import MODEL_RESERVED
from icadapt.data.collect import CollectConfig
from icadapt.fields import read_fields
from icadapt.papernumbers import PaperNumber
from icadapt.policies import ADAPTERS, EXPERT
from icadapt.policy.config import COMMAND_UNITS, PolicyConfig
from icadapt.recipe import (
    DEMOS_FILE,
    RUNS_DIR,
    SECTIONS,
    BaselineEntry,
    EvalSettings,
    PolicyEntry,
    Recipe,
    RecipeError,
    SweepEntry,
)
from icadapt.training import TrainConfig

# Package data, read through importlib.resources: an installed icadapt finds them wherever it is installed.
RECIPE_DIR: Traversable = files("icadapt") / "recipes"
_TOP_KEYS = ("description", *SECTIONS, "policies", "baselines", "sweeps", "paper", "claims", "profiles")
# Entry and sweep names become directory names.
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
# Fields icadapt reproduce sets itself, with where their value comes from.
_SET_BY_REPRODUCE: dict[type, dict[str, str]] = {
    CollectConfig: {"task": "--task", "out": f"DIR/{DEMOS_FILE}", "overwrite": "a finished file is reused",
                    "progress": "--progress"},
    TrainConfig: {"data": f"DIR/{DEMOS_FILE}", "out": f"DIR/{RUNS_DIR}/NAME", "resume": "reruns resume by themselves"},
}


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
    return parse_recipe(data, name=Path(path.name).stem, source=str(path))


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
    name = _name(data.get("name"), f"{where}.name")
    where = f"{where} ({name!r})"
    adapter = _string(data.get("adapter", "none"), f"{where}.adapter")
    if adapter not in ADAPTERS:
        raise RecipeError(f"{where}.adapter: expected one of {list(ADAPTERS)}, got {adapter!r}")
    options = ADAPTERS[adapter].options
    own = ("name", "source", "adapter", "command_units")
    # Its options are keys of the baseline's table; demonstrations are the recipe's own.
    _keys(data, own + tuple(f.name for f in dataclasses.fields(options)), where)
    values = read_fields(options, {k: v for k, v in data.items() if k not in own}, where, RecipeError,
                         reserved={"data": f"is set by icadapt reproduce (DIR/{DEMOS_FILE})"})
    source = _string(data.get("source"), f"{where}.source")
    if source != EXPERT and source not in policies:
        raise RecipeError(f"{where}.source: {source!r} is neither 'expert' nor one of the policies {sorted(policies)}")
    units = data.get("command_units")
    if units is not None and (source == EXPERT or units not in COMMAND_UNITS):
        raise RecipeError(f"{where}.command_units: expected one of {list(COMMAND_UNITS)} for one of the recipe's "
                          f"policies, got {units!r} for {source!r}")
    return BaselineEntry(name, source, adapter, values, units)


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


def parse_recipe(data: Mapping[str, Any], *, name: str, source: str) -> Recipe:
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
