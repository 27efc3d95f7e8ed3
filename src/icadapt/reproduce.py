"""``icadapt reproduce RECIPE --task TASK --profile PROFILE --out DIR``: one of the paper's studies, end to end.

A recipe (``configs/<name>.toml``, `icadapt.recipe`) resolved for the task and profile runs in stages,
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
recipe, profile or task, or that is not a reproduce directory at all, is refused.
"""

from __future__ import annotations

import contextlib
import json
import shlex
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from icadapt import __version__
from icadapt.checkpoint import CONFIG_FILE, latest_checkpoint, read_run_config, write_json_atomic
from icadapt.data.collect import collect
from icadapt.recipe import MANIFEST_FILE, Plan, Recipe, TrainJob, load_recipe
from icadapt.report import ReportConfig, write_report
from icadapt.sweep import LocalExecutor, git_commit, run_sweep
from icadapt.train import train_or_reuse


@dataclass(frozen=True)
class ReproduceConfig:
    """``icadapt reproduce``: a recipe of configs/ (or a TOML file) for one task at one profile."""

    recipe: str = field(metadata={"help": "recipe name in configs/ (fig3, fig4, fig5, fig6, timevarying) "
                                          "or a TOML file", "positional": True})
    task: str = field(metadata={"help": "task name, e.g. metaworld/pick-place-v3 or libero/libero_90/60"})
    out: Path = field(metadata={"help": "output directory; rerunning into it resumes where it stopped"})
    profile: str = field(default="cpu", metadata={"help": "budget defined in the recipe: smoke, cpu or paper"})
    workers: int = field(default=2, metadata={"help": "env worker processes per sweep (0 steps envs in this process)"})
    progress: bool = field(default=True, metadata={"help": "show progress bars"})
    fresh: bool = field(default=False, metadata={"help": "delete the output directory (only ever a reproduce "
                                                 "directory) and start over"})

    def __post_init__(self) -> None:
        if self.workers < 0:
            raise ValueError(f"--workers must be >= 0, got {self.workers}")

    @property
    def command(self) -> str:
        return shlex.join(["icadapt", "reproduce", self.recipe, "--task", self.task, "--profile", self.profile,
                           "--out", str(self.out)])


def _identity(recipe: Recipe, cfg: ReproduceConfig) -> dict[str, Any]:
    """What a reproduce directory holds; a rerun into it must match all of it."""
    # A JSON round trip, so that it compares equal to what reproduce.json reads back.
    contents = json.loads(json.dumps(recipe.contents))
    return {"recipe": {"name": recipe.name, "contents": contents}, "profile": cfg.profile, "task": cfg.task}


def _prepare(out: Path, identity: dict[str, Any], fresh: bool) -> dict[str, Any] | None:
    """Check (or clear, with ``fresh``) the output directory; returns the manifest it already holds."""
    path = out / MANIFEST_FILE
    if not out.exists() or not any(out.iterdir()):
        return None
    if not path.exists():
        raise ValueError(f"{out} is not empty and holds no {MANIFEST_FILE}, so it is not an icadapt reproduce "
                         "directory; choose another --out")
    if fresh:
        shutil.rmtree(out)
        return None
    try:
        have = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err}); pass --fresh to start over") from None
    recipe, want = have.get("recipe", {}), identity["recipe"]
    differ = [f"{k} {have.get(k)!r} there, {identity[k]!r} now"
              for k in ("profile", "task") if have.get(k) != identity[k]]
    if recipe.get("name") != want["name"]:
        differ.insert(0, f"recipe {recipe.get('name')!r} there, {want['name']!r} now")
    elif recipe.get("contents") != want["contents"]:
        differ.insert(0, f"recipe {want['name']!r} has changed since that run")
    if differ:
        raise ValueError(f"{path} describes another reproduction ({'; '.join(differ)}); "
                         "pass --fresh to start over, or choose another --out")
    return have


class _Manifest:
    """``DIR/reproduce.json``, rewritten atomically after every stage."""

    def __init__(self, out: Path, data: dict[str, Any]) -> None:
        self.path = out / MANIFEST_FILE
        self.data = data
        self.save()

    @classmethod
    def open(cls, out: Path, identity: dict[str, Any], have: dict[str, Any] | None, plan: Plan,
             cfg: ReproduceConfig) -> _Manifest:
        now = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        data = have or {**identity, "created": now, "stages": {}, "invocations": []}
        commit = git_commit()
        data.update(command=cfg.command, git_commit=commit, icadapt=__version__, seeds=plan.seeds(),
                    resolved=plan.describe())
        data["invocations"].append({"started": now, "command": cfg.command, "git_commit": commit})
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
    identity = _identity(recipe, cfg)
    manifest = _Manifest.open(out, identity, _prepare(out, identity, cfg.fresh), plan, cfg)
    _say(f"{recipe.name} on {cfg.task}, profile {cfg.profile}: {len(plan.trains)} policies to train, "
         f"{len(plan.evals)} sweeps to run, into {out}")

    with manifest.stage("collect"):
        if plan.collect.out.exists():
            _say(f"collect: reusing {plan.collect.out}")
        else:
            _say(f"collect: {collect(replace(plan.collect, progress=cfg.progress))}")
    for job in plan.trains:
        with manifest.stage(f"train/{job.name}"):
            _say(f"train {job.name}: {train_or_reuse(job.config, job.policy, job.base)} ({job.config.steps} steps) -> {job.config.out}")
    executor = LocalExecutor(workers=cfg.workers, slots=plan.eval.slots)
    for job in plan.evals:
        with manifest.stage(f"eval/{job.sweep}/{job.entry}"):
            result = run_sweep(job.spec, job.out, executor=executor, progress=cfg.progress, print_results=False)
            ran = len(result.cells) - result.skipped
            _say(f"eval {job.sweep}/{job.entry}: {ran} cells run, {result.skipped} reused -> {job.out}")
    with manifest.stage("report"):
        return write_report(ReportConfig(dir=out))
