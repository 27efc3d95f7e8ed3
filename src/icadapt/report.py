"""``icadapt report DIR``: one markdown report over the sweeps (and probes) found in DIR.

Every subdirectory holding a ``sweep.json`` (written by ``icadapt eval``) is one
policy; a ``probe/probe.json`` inside it (written by ``icadapt probe``) adds its
self-delusion read-out. The report has the overlaid success curves, one table
with every cell's success, episode count and Wilson 95% interval, a learning curve
where several checkpoints of one run were swept, RED where a
training range is known (a table per grid: each side's interpolated value, its
bootstrap 95% interval over episodes and the grid bracket it lies in, and the
in-distribution success it is relative to),
the probe's R² values, and each sweep's commit.

RED and the training range it is measured against are what the sweep recorded in its
``red.json`` (`icadapt.results.load_red`), whether or not the run is on this machine (a
published directory keeps no checkpoints); a sweep without one gets its range from its
run, for the in-distribution column, and no RED.

A reproduction directory (``icadapt reproduce``: DIR holds a ``reproduce.json``)
gets the recipe's report instead: its description, command and wall time, one
section per sweep (``DIR/sweeps/SWEEP/<policy>``), the paper's numbers beside
ours and the paper's claims, each judged on the sweeps (`icadapt.claims`).
Nothing in either is typed by hand: rerun the command to refresh it.
"""

from __future__ import annotations

import csv
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from icadapt.claims import INCONCLUSIVE, CellCounts, Evaluated, Results
from icadapt.config import ReportConfig
from icadapt.errors import InputError
from icadapt.fileio import read_json, write_text_atomic
from icadapt.metrics import SuccessRate
from icadapt.plots import Curve, LearningCurve, plot_learning_curves, plot_schedule_bars, plot_success_curves
from icadapt.policies import PolicySpec
from icadapt.probe import Readout
from icadapt.provenance import machine
from icadapt.recipe import MANIFEST_FILE, SWEEPS_DIR, Recipe
from icadapt.recipe_parse import parse_recipe
from icadapt.red import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, REDResult, format_interval, format_mean, format_side
from icadapt.results import load_red, read_description
from icadapt.sweep import sweep_cells, training_delta


@dataclass(frozen=True)
class _Sweep:
    name: str
    description: dict[str, Any]
    rows: list[dict[str, str]]
    probe: dict[str, Any] | None
    delta: float | None
    red: REDResult | None  # as recorded in red.json: None there means undefined
    has_red: bool


# A sweep of one checkpoint of a run (`icadapt.checkpoint.run_of`), read from its recorded path alone: a
# published directory keeps no runs.
_CHECKPOINT = re.compile(r"(?P<run>.+)/checkpoints/step_(?P<step>[0-9]+)/?")
# What the tables read of each cells.csv row: a file without them was not written by `icadapt eval`.
_ROW_NUMBERS = ("successes", "episodes", "ci_low", "ci_high", "wall_time")


def _bad_columns(row: dict[str, str]) -> list[str]:
    bad = [key for key in ("cell", "value") if row.get(key) is None]
    for key in _ROW_NUMBERS:
        try:
            (int if key in ("successes", "episodes") else float)(row.get(key))  # type: ignore[arg-type]
        except (TypeError, ValueError):
            bad.append(key)
    return bad


def _load(sub: Path) -> _Sweep:
    description = read_description(sub)
    for key, kind in (("policy", dict), ("cells", list), ("schedules", list)):
        if not isinstance(description.get(key), kind):
            raise InputError(f"{sub / 'sweep.json'}: key {key!r} must be a JSON {kind.__name__}, "
                             f"got {description.get(key)!r}")
    with open(sub / "cells.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for number, row in enumerate(rows, start=2):
        if bad := _bad_columns(row):
            raise InputError(f"{sub / 'cells.csv'}, line {number}: columns {bad} are missing or not numbers; a cell "
                             f"written by icadapt eval has {['cell', 'value', *_ROW_NUMBERS]}")
    probe_file = sub / "probe" / "probe.json"
    probe = read_json(probe_file, "a probe's read-out (written by icadapt probe)") if probe_file.exists() else None
    try:
        policy = PolicySpec.from_dict(description["policy"])
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"{sub / 'sweep.json'}: key 'policy' is not a policy description ({err!r})") from None
    recorded = None
    if description.get("grid"):
        recorded = load_red(sub, [float(r["value"]) for r in rows], [int(r["successes"]) for r in rows],
                            [int(r["episodes"]) for r in rows])
    if recorded is not None:
        return _Sweep(sub.name, description, rows, probe, recorded.delta, recorded.red, True)
    delta = training_delta(policy) if not policy.is_expert and Path(policy.source).exists() else None
    return _Sweep(sub.name, description, rows, probe, delta, None, False)


def _discover(root: Path) -> list[_Sweep]:
    # A sweep interrupted before its first cell has a sweep.json but no cells.csv yet.
    return [_load(p.parent) for p in sorted(root.glob("*/sweep.json")) if (p.parent / "cells.csv").exists()]


def _complete(s: _Sweep) -> bool:
    return len(s.rows) == len(s.description["cells"])


def _cell(row: dict[str, str]) -> str:
    return SuccessRate(int(row["successes"]), int(row["episodes"])).text()


def _curve_plot(sweeps: Sequence[_Sweep], png: Path, title: str, root: Path,
                xlabel: str = "perturbation eps") -> list[str]:
    grids = [s for s in sweeps if s.description.get("grid")]
    if not grids:
        return []
    # Only a finished sweep has recorded RED; the others are drawn without a training range.
    curves = [Curve(s.name, tuple(float(r["value"]) for r in s.rows), tuple(int(r["successes"]) for r in s.rows),
                    tuple(int(r["episodes"]) for r in s.rows), s.delta if s.has_red else None, s.red)
              for s in grids]
    plot = plot_success_curves(curves, png, title=title, xlabel=xlabel)
    return [f"![success curves]({plot.relative_to(root).as_posix()})", ""]


def _pooled(s: _Sweep) -> SuccessRate:
    """Success pooled over the cells RED's in-distribution mean averages (equal episodes per cell: the same),
    or over every cell where the training range is not known."""
    inside = [x for x in s.rows if s.delta is None or abs(float(x["value"])) <= s.delta + 1e-9]
    return SuccessRate(sum(int(x["successes"]) for x in inside), sum(int(x["episodes"]) for x in inside))


def _in_distribution(s: _Sweep) -> str:
    pooled = _pooled(s)
    return pooled.text() if pooled.episodes else "no cell"


def _learning_curves(sweeps: Sequence[_Sweep], png: Path, root: Path) -> list[str]:
    """Success against training step for each run of which two or more checkpoints were swept on the same
    grid (``--policy RUN/checkpoints/step_<N>``, `icadapt train --keep-every`): how much training a task needs."""
    runs: dict[str, list[tuple[int, _Sweep]]] = {}
    for s in sweeps:
        match = _CHECKPOINT.fullmatch(str(s.description["policy"]["source"]))
        if match and s.description.get("grid") and _complete(s):
            runs.setdefault(match["run"], []).append((int(match["step"]), s))
    curves, rows = [], []
    for run, points in sorted(runs.items()):
        points.sort(key=lambda p: p[0])
        if len(points) < 2 or len({tuple(s.description["cells"]) for _, s in points}) > 1:
            continue
        pooled = [_pooled(s) for _, s in points]
        label = Path(run).name if sum(Path(r).name == Path(run).name for r in runs) == 1 else run
        curves.append(LearningCurve(label, [step for step, _ in points], [p.successes for p in pooled],
                                    [p.episodes for p in pooled]))
        where = "\\|eps\\| <= its training range" if points[0][1].delta is not None else "every cell"
        rows += [f"| {label} | {step} | {s.name} | {p.text()} ({where}) |" for (step, s), p in zip(points, pooled)]
    if not curves:
        return []
    plot = plot_learning_curves(curves, png, title="success against training step",
                                xlabel="training step (checkpoint swept)", ylabel="success rate (%), Wilson 95%")
    return ["## Learning curve", "", "Each run's checkpoints swept on the same grid; success pooled over the cells "
            "inside the run's training range where it is known, over every cell otherwise.", "",
            f"![learning curve]({plot.relative_to(root).as_posix()})", "",
            "| run | step | sweep | success |", "| --- | --- | --- | --- |", *rows, ""]


def _red_table(reds: dict[str, REDResult | None], sweeps: Sequence[_Sweep], level: str) -> list[str]:
    if not reds:
        return []
    how = (f"Each side's RED is the interpolated value [bootstrap 95% interval over episodes: each cell's episodes "
           f"resampled {BOOTSTRAP_RESAMPLES} times, seed {BOOTSTRAP_SEED}], then its grid bracket: the RED at the "
           "two grid cells the crossing lies between. ≥ marks a lower bound: the curve stays above half its "
           "in-distribution success to the grid's edge. A target on RED is met when the interval's lower "
           "bound reaches it (`icadapt.red`).")
    lines = [f"{level}# RED (relative extrapolation distance)", "", how, "",
             "| policy | in distribution | negative side | positive side | mean of both sides |",
             "| --- | --- | --- | --- | --- |"]
    for s in sweeps:
        if s.name not in reds:
            continue
        r = reds[s.name]
        if r is None or r.bootstrap is None:
            lines.append(f"| {s.name} | {_in_distribution(s)} | undefined | undefined | undefined |")
            continue
        lines.append(f"| {s.name} | {_in_distribution(s)} | {format_side(r.negative, r.bootstrap.negative)} | "
                     f"{format_side(r.positive, r.bootstrap.positive)} | {format_mean(r)} |")
    return lines + [""]


def _tables(sweeps: Sequence[_Sweep], level: str = "##") -> list[str]:
    lines: list[str] = []
    for kind in ("grid", "schedules"):
        group = [s for s in sweeps if bool(s.description.get("grid")) == (kind == "grid")]
        if not group:
            continue
        # Every cell some sweep has run, in plan order: sweeps still running may each lack different cells.
        values = {r["cell"]: r["value"] for s in group for r in s.rows}
        cells = [c for c in dict.fromkeys(c for s in group for c in s.description["cells"]) if c in values]
        header = "eps = " + ", ".join(f"{float(values[c]):+g}" for c in cells) if kind == "grid" else ""
        reds = {s.name: s.red for s in group if kind == "grid" and s.has_red}
        red_column = "RED, mean of both sides [bootstrap 95%]" if kind == "grid" else "RED (neg / pos; in-distribution mean)"
        lines += [f"{level} {'Fixed dynamics' if kind == 'grid' else 'Schedules'}" + (f" ({header})" if header else ""), "",
                  "| policy | " + " | ".join(cells) + f" | {red_column} |",
                  "| --- |" + " --- |" * (len(cells) + 1)]
        for s in group:
            by_cell = {r["cell"]: r for r in s.rows}
            red = ""
            if not _complete(s):
                red = f"partial: {len(s.rows)} of {len(s.description['cells'])} cells"
            elif s.name in reds:
                r = reds[s.name]
                red = "n/a" if r is None else format_interval(r.mean, r.lower_bound, r.bootstrap and r.bootstrap.mean)
            elif kind == "grid" and s.delta is not None:
                red = "not recorded (no red.json)"
            lines.append(f"| {s.name} | " + " | ".join(_cell(by_cell[c]) if c in by_cell else "—" for c in cells)
                         + f" | {red} |")
        lines.append("")
        lines += _red_table(reds, group, level)
    return lines


def _probes(sweeps: Sequence[_Sweep]) -> list[str]:
    probed = [s for s in sweeps if s.probe is not None]
    if not probed:
        return []

    def r2(p: dict[str, Any], key: str) -> str:
        return "—" if not p.get(key) else f"{Readout(**p[key]).r2_within(p['horizon']):.2f}"

    def first_reaching(p: dict[str, Any], key: str, level: float = 0.8) -> str:
        if not p.get(key):
            return "—"
        readout = Readout(**p[key])
        return next((str(step) for step, value in zip(readout.steps, readout.r2) if value >= level), "never")

    lines = ["## Self-delusion probe (eps read-out R², mean over steps 1-10)", "",
             "The gap and verdict are taken on the read-out the policy acts on: its estimator's own when it has "
             "one, else the one its commands imply (`icadapt.probe`).", "",
             "| policy | implied, teacher-forced | implied, closed loop | estimator's own, teacher-forced | "
             "estimator's own, closed loop | closed loop first >= 0.8 at step | linear probe of the context, "
             "closed loop | gap | verdict |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for s in probed:
        p = s.probe
        verdict = "self-deluded" if p["self_deluded"] else "consistent"
        acted = "estimator" if p.get("estimator") and p.get("estimator_teacher_forced") else "closed_loop"
        lines.append(f"| {s.name} | {r2(p, 'teacher_forced')} | {r2(p, 'closed_loop')} | "
                     f"{r2(p, 'estimator_teacher_forced')} | {r2(p, 'estimator')} | {first_reaching(p, acted)} | "
                     f"{r2(p, 'embedding')} | {p['gap']:.2f} | {verdict} |")
    return lines + [""]


def _provenance(sweeps: Sequence[tuple[str, _Sweep]]) -> list[str]:
    lines = ["## Provenance", "", "Same code and seeds give the same episodes only on the same kernels "
             "(`icadapt.provenance`).", "",
             "| policy | task | episodes per cell | commit | machine |", "| --- | --- | --- | --- | --- |"]
    for name, s in sweeps:
        d = s.description
        lines.append(f"| {name} | {d['task']['name']} | {d['episodes']} | {d.get('git_commit') or 'unknown'} | "
                     f"{machine(d.get('environment'))} |")
    return lines


def _blocks(blocks: Sequence[str]) -> list[str]:
    return [line for block in blocks for line in (block, "")]


def _write(out: Path, lines: list[str]) -> Path:
    write_text_atomic(out, "\n".join(lines) + "\n", durable=False)  # regenerated from the sweeps
    return out


def write_report(cfg: ReportConfig) -> Path:
    root = Path(cfg.dir)
    if (root / MANIFEST_FILE).exists():
        if cfg.out is not None or cfg.preamble or cfg.sections:
            raise InputError(f"{root}: a reproduction's report has its own layout; it takes no out, preamble or sections")
        return _write(root / "report.md", _reproduction(root, cfg.title))
    sweeps = _discover(root)
    if not sweeps:
        raise InputError(f"{root}: no subdirectory holds a sweep.json (written by icadapt eval)")
    out = Path(cfg.out) if cfg.out is not None else root / "report.md"
    lines = [f"# {cfg.title or root.name}", "", *_blocks(cfg.preamble),
             f"Generated by `icadapt report {root}` from the sweeps below; success is k/n (rate) "
             "[Wilson 95% interval], episode k of every cell uses seed k.", ""]
    lines += _curve_plot(sweeps, out.parent / "success_curves.png", cfg.title or root.name, out.parent)
    lines += _tables(sweeps) + _learning_curves(sweeps, out.parent / "learning_curve.png", out.parent)
    lines += _probes(sweeps) + _blocks(cfg.sections) + _provenance([(s.name, s) for s in sweeps])
    return _write(out, lines)


# --- a reproduction ------------------------------------------------------------------------


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.1f} min" if seconds < 7200 else f"{seconds / 3600:.1f} h"


def _wall_time(stages: dict[str, dict[str, Any]]) -> str:
    if not stages:  # its stages were run one by one, outside `icadapt reproduce`, which times them
        return "not recorded (no stage ran through `icadapt reproduce`)"
    kinds = {"collect": 0.0, "train": 0.0, "eval": 0.0, "report": 0.0}
    for name, entry in stages.items():
        kinds[name.split("/", 1)[0]] += entry["seconds"]
    parts = ", ".join(f"{kind} {_duration(s)}" for kind, s in kinds.items() if s >= 0.5)
    return f"{_duration(sum(kinds.values()))} ({parts})"


def _evaluated(s: _Sweep) -> Evaluated:
    """A sweep's cells for the claims, and the ones still to run: each judgement decides whether it needs them."""
    cells = tuple(CellCounts(r["cell"], float(r["value"]) if r["value"] else None, int(r["successes"]),
                             int(r["episodes"])) for r in s.rows)
    done = {c.label for c in cells}
    planned = sweep_cells(s.description["grid"], s.description["schedules"])
    return Evaluated(cells, s.delta, tuple((c.label, c.value) for c in planned if c.label not in done), s.red)


def _reproduction(root: Path, title: str) -> list[str]:
    manifest = read_json(root / MANIFEST_FILE, "a reproduction's manifest (written by icadapt reproduce)")
    recipe = parse_recipe(manifest["recipe"]["contents"], name=manifest["recipe"]["name"],
                              source=f"{root / MANIFEST_FILE} (recipe)")
    profile, task = manifest["profile"], manifest["task"]
    discovered = {sweep.name: {s.name: s for s in _discover(root / SWEEPS_DIR / sweep.name)}
                  if (root / SWEEPS_DIR / sweep.name).is_dir() else {} for sweep in recipe.sweeps}
    cell_time = sum(float(r["wall_time"]) for found in discovered.values() for s in found.values() for r in s.rows)
    lines = [f"# {title or f'{recipe.name} on {task}, profile {profile}'}", "", recipe.description.strip(), "",
             f"Command: `{manifest['command']}`. Wall time {_wall_time(manifest['stages'])}, summed over "
             f"{len(manifest['invocations'])} invocation(s); the sweeps' cells record {_duration(cell_time)} of "
             "evaluation (each cell's wall time, summed: the same work, wherever it ran). Success is k/n (rate) "
             "[Wilson 95% interval]; episode k of every cell uses seed k. Generated by `icadapt report`; rerun it "
             "to refresh.", ""]
    if profile == "smoke":
        lines += ["Profile `smoke` checks the code path on a budget of seconds: its numbers mean nothing.", ""]

    results: dict[str, dict[str, Evaluated]] = {}
    everything: list[tuple[str, _Sweep]] = []
    for sweep in recipe.sweeps:
        group_dir = root / SWEEPS_DIR / sweep.name
        group = [discovered[sweep.name][p] for p in sweep.policies if p in discovered[sweep.name]]
        # The grid as run: a profile may have changed its number of points.
        grid = group[0].description["grid"] if group else sweep.grid
        lines += [f"## Sweep `{sweep.name}`: `{grid or ', '.join(sweep.schedules)}`", ""]
        if not group:
            lines += ["Not evaluated yet.", ""]
            continue
        results[sweep.name] = {s.name: _evaluated(s) for s in group}
        if grid:
            lines += _curve_plot(group, group_dir / "success_curves.png", f"{task}: {sweep.name}", root,
                                 xlabel=f"grid value of {grid}")
        elif done := {n: e for n, e in results[sweep.name].items() if e.complete}:  # bars need every schedule
            labels = [c.label for c in next(iter(done.values())).cells]
            counts = {n: [(c.successes, c.episodes) for c in e.cells] for n, e in done.items()}
            bars = plot_schedule_bars(labels, counts, group_dir / "schedules.png", title=f"{task}: {sweep.name}")
            lines += [f"![schedules]({bars.relative_to(root).as_posix()})", ""]
        lines += _tables(group, level="###")
        everything += [(f"{sweep.name}/{s.name}", s) for s in group]
    lines += _paper_numbers(recipe, results) + _claims(recipe, results)
    return lines + _provenance(everything)


def _escape(text: str) -> str:
    """Text for a markdown table cell, where a bare '|' (as in |eps|) would end the cell."""
    return text.replace("|", "\\|")


def _paper_numbers(recipe: Recipe, results: Results) -> list[str]:
    if not recipe.paper:
        return []
    lines = ["## The paper's numbers beside ours", "",
             "The paper's runs are LIBERO with images; ours are the task and profile above.", "",
             "| what | paper | ours [95% range] | paper in our range | the paper says |",
             "| --- | --- | --- | --- | --- |"]
    for number in recipe.paper:
        ours, inside = number.measure(results)
        lines.append(f"| {_escape(number.what)} (`{number.policy}` on `{number.sweep}`) | {100 * number.value:.1f}% "
                     f"| {ours} | {inside} | \"{_escape(number.quote)}\" |")
    return lines + [""]


def _claims(recipe: Recipe, results: Results) -> list[str]:
    if not recipe.claims:
        return []
    lines = ["## The paper's claims", "",
             "Judged on 95% Wilson intervals of success pooled over the cells each claim names: reproduced when "
             "they separate the claimed way, not reproduced when they rule out a 10-point effect, inconclusive "
             "otherwise (`icadapt.claims`).", "",
             "| claim | verdict | our evidence | the paper |", "| --- | --- | --- | --- |"]
    for binding in recipe.claims:
        verdict = binding.judge(results)
        mark = verdict.outcome if verdict.outcome == INCONCLUSIVE else f"**{verdict.outcome}**"
        lines.append(f"| {_escape(binding.claim.statement)} | {mark} | {_escape(verdict.evidence)} "
                     f"| {_escape(binding.claim.paper)} |")
    return lines + [""]
