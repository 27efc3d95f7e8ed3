"""``icadapt reproduce RECIPE --task TASK --profile PROFILE --out DIR``: one of the paper's studies, end to end.

A recipe (``icadapt/recipes/<name>.toml``, `icadapt.recipe`) resolved for the task and profile runs in stages,
each cached in DIR so that a rerun, or a run after an interruption, picks up where it stopped:

1. collect   ``DIR/demos.hdf5``           skipped when present: the episode writer renames a complete
                                          file into place, so a file under that name is whole;
2. train     ``DIR/runs/NAME``            reused when its last checkpoint is the final step (and its
                                          config is the recipe's), else resumed from that checkpoint;
3. evaluate  ``DIR/sweeps/SWEEP/NAME``    `run_sweep` skips the cells already in ``cells.jsonl``;
4. report    ``DIR/report.md``            `icadapt.report.write_report`, rewritten every time.

``DIR/reproduce.json`` records the recipe (the TOML as parsed), profile, task, the resolved configs,
seeds, the command and commit of every invocation, and each stage's wall time summed over the
invocations that ran it; it is rewritten atomically after every stage. A DIR that holds another
recipe, profile or task, or a recipe that resolves to other configs, or that is not a reproduce
directory at all, is refused; an edit of the recipe that changes no config resumes. A directory
copied or moved elsewhere resumes too: its run configs and sweep files record the paths within it
relative to themselves.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

from icadapt import __version__
from icadapt.config import CollectConfig, ReproduceConfig, TrainConfig
from icadapt.data.collect import collect
from icadapt.device import resolve_device
from icadapt.errors import InputError
from icadapt.executors import LocalExecutor
from icadapt.fields import json_defaults
from icadapt.fileio import LOCK_FILE, DirectoryLock, read_json, write_json_atomic
from icadapt.policy.config import PolicyConfig
from icadapt.provenance import environment, git_commit
from icadapt.recipe import MANIFEST_FILE, Plan, Recipe
from icadapt.recipe_parse import load_recipe
from icadapt.report import ReportConfig, write_report
from icadapt.resume import INFERENCE_TRAIN_FIELDS, RESUMABLE_CHANGES
from icadapt.sweep import run_sweep
from icadapt.training import train_or_reuse

PLACEHOLDER = "DIR"  # where a manifest's resolved plan writes: the reproduction's directory, wherever it is now


def _identity(recipe: Recipe, cfg: ReproduceConfig) -> dict[str, Any]:
    """What a reproduce directory holds: the recipe (the TOML as parsed), profile and task."""
    # A JSON round trip, so that it compares equal to what reproduce.json reads back.
    contents = json.loads(json.dumps(recipe.contents))
    return {"recipe": {"name": recipe.name, "contents": contents}, "profile": cfg.profile, "task": cfg.task}


def resolved_plan(recipe: Recipe, task: str, profile: str) -> dict[str, Any]:
    """The recipe's configs for ``task`` and ``profile`` as ``reproduce.json`` records them, JSON-able; paths
    under a placeholder, so that a copy of the directory resolves as the original did."""
    return json.loads(json.dumps(recipe.plan(task, profile, PLACEHOLDER).describe()))


def _recorded(resolved: dict[str, Any]) -> dict[str, Any]:
    """A manifest's resolved plan with its paths under the placeholder; manifests written before it was
    recorded that way name the directory they were written in, the parent of the demonstrations."""
    root = str(Path(resolved["collect"]["out"]).parent)
    if root == PLACEHOLDER:
        return resolved
    text = json.dumps(resolved).replace(json.dumps(root + "/")[:-1], json.dumps(PLACEHOLDER + "/")[:-1])
    return json.loads(text.replace(json.dumps(root), json.dumps(PLACEHOLDER)))


def _compared(resolved: dict[str, Any]) -> dict[str, Any]:
    """A resolved plan as it is compared. Each config has the fields added to icadapt since it was recorded
    at their defaults (a new field's default does what the code did before it). A training's config goes
    without the settings the train stage lets differ (`icadapt.resume`: how verbosely a run goes on, how the
    trained policy acts; not the step count, which only grows on resume) and without ``model``, which is
    compared as the policy it resolves to, where the manifest recorded that."""
    free = set(RESUMABLE_CHANGES + INFERENCE_TRAIN_FIELDS + ("model",)) - {"steps"}
    train_defaults, policy_defaults = json_defaults(TrainConfig), json_defaults(PolicyConfig)
    train = {name: {k: v for k, v in {**train_defaults, **cfg}.items() if k not in free}
             for name, cfg in resolved["train"].items()}
    policies = {name: {**policy_defaults, **cfg} for name, cfg in resolved.get("policies", {}).items()}
    collect = {**json_defaults(CollectConfig), **resolved["collect"]}
    return {**resolved, "collect": collect, "train": train, "policies": policies}


def _within(now: dict[str, Any], there: dict[str, Any]) -> dict[str, Any]:
    """``now``'s resolved plan without the trainings and sweeps ``there`` lacks: a policy or a sweep added to
    a recipe extends its reproduction (each stage still checks its own config before it reuses anything), and
    a manifest written before the resolved policies were recorded is compared without them."""
    have = {(s["sweep"], s["policy"]) for s in there["sweeps"]}
    return {**now, "train": {k: v for k, v in now["train"].items() if k in there["train"]},
            "policies": {k: v for k, v in now["policies"].items() if k in there["policies"]},
            "sweeps": [s for s in now["sweeps"] if (s["sweep"], s["policy"]) in have]}


def _first_difference(there: Any, now: Any, key: str = "") -> str | None:
    if isinstance(there, dict) and isinstance(now, dict):
        for k in sorted(set(there) | set(now), key=str):
            found = _first_difference(there.get(k), now.get(k), f"{key}.{k}" if key else str(k))
            if found:
                return found
        return None
    if isinstance(there, list) and isinstance(now, list) and len(there) == len(now):
        return next((d for i, (a, b) in enumerate(zip(there, now)) if (d := _first_difference(a, b, f"{key}[{i}]"))),
                    None)
    if isinstance(there, list) and isinstance(now, list):  # an entry gone: name it, not both whole lists
        gone = next((i for i, a in enumerate(there) if a not in now), None)
        if gone is not None:
            return f"{key}[{gone}]: {there[gone]!r} there, not now"
    return None if there == now else f"{key}: {there!r} there, {now!r} now"


def plan_difference(manifest: dict[str, Any], resolved: dict[str, Any]) -> str | None:
    """The first config in which a reproduction's manifest (its recorded plan) differs from ``resolved``
    (`resolved_plan` now), as text; None where a rerun would run what the reproduction ran."""
    there = _compared(_recorded(manifest["resolved"]))
    return _first_difference(there, _within(_compared(resolved), there))


def _prepare(out: Path, identity: dict[str, Any], resolved: dict[str, Any], fresh: bool) -> dict[str, Any] | None:
    """Check (or clear, with ``fresh``) the output directory; returns the manifest it already holds.

    The configs recorded there (its resolved plan) must be those the recipe resolves to now, for its task
    and profile; the recipe's text may differ (a comment, a claim, a policy spelled with ``like``, a policy
    or a sweep added, a default of icadapt's pinned where it changed), so such an edit resumes the run
    instead of refusing it.
    """
    path = out / MANIFEST_FILE
    entries = [p for p in out.iterdir() if p.name != LOCK_FILE] if out.exists() else []
    if not entries:
        return None
    if not path.exists():
        raise InputError(f"{out} is not empty and holds no {MANIFEST_FILE}, so it is not an icadapt reproduce "
                         "directory; choose another --out")
    if fresh:
        for entry in entries:  # all but the lock this process holds
            if entry.is_dir():
                shutil.rmtree(entry)
            else:
                entry.unlink()
        return None
    have = read_json(path, "a reproduction's manifest (pass --fresh to start over)")
    for key, kind in (("recipe", dict), ("resolved", dict), ("stages", dict), ("invocations", list)):
        if not isinstance(have.get(key), kind):
            raise InputError(f"{path}: key {key!r} must be a JSON {kind.__name__}, got {have.get(key)!r}; "
                             "pass --fresh to start over")
    recorded, want = have["recipe"], identity["recipe"]
    differ = [f"{k} {have.get(k)!r} there, {identity[k]!r} now"
              for k in ("profile", "task") if have.get(k) != identity[k]]
    if recorded.get("name") != want["name"]:
        differ.insert(0, f"recipe {recorded.get('name')!r} there, {want['name']!r} now")
    elif not differ:
        try:
            change = plan_difference(have, resolved)
        except (AttributeError, KeyError, TypeError) as err:
            raise InputError(f"{path}: its resolved plan is not one icadapt wrote ({type(err).__name__}: {err}); "
                             "pass --fresh to start over, or choose another --out") from None
        if change:
            differ.append(f"recipe {want['name']!r} resolves to other configs than that run's ({change})")
    if differ:
        raise InputError(f"{path} describes another reproduction ({'; '.join(differ)}); "
                         "pass --fresh to start over, or choose another --out")
    return have


class _Manifest:
    """``DIR/reproduce.json``, rewritten atomically after every stage."""

    def __init__(self, out: Path, data: dict[str, Any]) -> None:
        self.path = out / MANIFEST_FILE
        self.data = data
        self.save()

    @classmethod
    def open(cls, out: Path, identity: dict[str, Any], have: dict[str, Any] | None, resolved: dict[str, Any],
             plan: Plan, cfg: ReproduceConfig) -> _Manifest:
        now = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        # A resumed run records the recipe as it reads now, whose claims the report judges.
        data = {**have, **identity} if have else {**identity, "created": now, "stages": {}, "invocations": []}
        commit = git_commit()
        data.update(command=cfg.command, out=str(out), git_commit=commit, icadapt=__version__, seeds=plan.seeds(),
                    resolved=resolved)
        data["invocations"].append({"started": now, "command": cfg.command, "git_commit": commit,
                                    "environment": environment()})
        out.mkdir(parents=True, exist_ok=True)
        return cls(out, data)

    def save(self) -> None:
        write_json_atomic(self.path, self.data)

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the stage into ``stages[name]`` (seconds summed over invocations; done once it finishes)."""
        entry = self.data["stages"].setdefault(name, {"seconds": 0.0, "done": False})
        entry["done"] = False  # until it finishes this time: a rerun may fail where an earlier run did not
        start = time.perf_counter()
        try:
            yield
            entry["done"] = True
        finally:
            entry["seconds"] += time.perf_counter() - start
            self.save()


def _say(message: str) -> None:
    print(f"[reproduce] {message}", flush=True)


def run_reproduce(cfg: ReproduceConfig) -> Path:
    """Run (or resume) the recipe's stages into ``cfg.out``; returns the report's path."""
    recipe = load_recipe(cfg.recipe)
    out = Path(cfg.out)
    plan = recipe.plan(cfg.task, cfg.profile, out)  # validates everything before anything runs
    runs = recipe.runs_of(cfg.only) if cfg.only else None
    with DirectoryLock(out, "reproduction"):
        return _run_stages(cfg, recipe, out, plan, runs)


def _run_stages(cfg: ReproduceConfig, recipe: Recipe, out: Path, plan: Plan, runs: tuple[str, ...] | None) -> Path:
    """The stages, all of them or (``runs``, from ``--only``) those the chosen entries need; the manifest
    records the whole plan either way, so that a later full run extends it."""
    identity = _identity(recipe, cfg)
    resolved = resolved_plan(recipe, cfg.task, cfg.profile)  # the plan's configs, its paths under the placeholder
    have = _prepare(out, identity, resolved, cfg.fresh)
    manifest = _Manifest.open(out, identity, have, resolved, plan, cfg)
    trains, evals = plan.trains, plan.evals
    if runs is not None:
        trains = tuple(j for j in plan.trains if j.name in runs)
        evals = tuple(j for j in plan.evals if j.entry in cfg.only)
    _say(f"{recipe.name} on {cfg.task}, profile {cfg.profile}: {len(trains)} policies to train, "
         f"{len(evals)} sweeps to run, into {out}")

    with manifest.stage("collect"):
        if plan.collect.out.exists():
            _say(f"collect: reusing {plan.collect.out}")
        else:
            _say(f"collect: {collect(replace(plan.collect, progress=cfg.progress))}")
    for job in trains:
        with manifest.stage(f"train/{job.name}"):
            _say(f"train {job.name}: {train_or_reuse(replace(job.config, progress=cfg.progress), job.policy)} ({job.config.steps} steps) -> {job.config.out}")
    executor = LocalExecutor(workers=cfg.workers, slots=plan.eval.slots, device=str(resolve_device(cfg.device)),
                             lanes=cfg.lanes)
    for job in evals:
        with manifest.stage(f"eval/{job.sweep}/{job.entry}"):
            result = run_sweep(job.spec, job.out, executor=executor, progress=cfg.progress, print_results=False)
            ran = len(result.cells) - result.skipped
            _say(f"eval {job.sweep}/{job.entry}: {ran} cells run, {result.skipped} reused -> {job.out}")
    with manifest.stage("report"):
        return write_report(ReportConfig(dir=out))
