"""The MT10 study's table and figure, from the reproductions in this directory.

    python docs/results/mt10/table.py

Each ``<task>/`` is ``icadapt reproduce mt10 --task metaworld/<task> --profile cpu`` (its
``reproduce.json`` records the command and commit); ``<task>/sweeps/additive/<policy>/`` holds one
policy's cells on eps = -1, -0.75, ..., +1 (20 episodes each). Prints the README's table (every cell,
success pooled over |eps| <= 0.5 with its Wilson 95% interval, and RED from the sweep's ``red.json``)
with the comment that lets tests/test_doc_numbers.py check it, and writes ``mt10.png``: one panel per
task, each policy's success curve with its intervals. A sweep still running is left out.

Then the learning curves: ``learning-curve/<task>/sweeps/step_<N>/`` is ``icadapt eval`` of checkpoint N
of one 6,000-step run of icadapt's design (``learning-curve/<task>/run/``) on eps = -0.5 .. +0.5; prints
their table and writes ``learning_curve.png`` (`icadapt.plot_learning_curves`, its numbers in
``learning_curve.csv``).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from icadapt.fileio import atomic_path  # noqa: E402
from icadapt.metrics import SuccessRate  # noqa: E402
from icadapt.plots import LearningCurve, plot_learning_curves  # noqa: E402

HERE = Path(__file__).resolve().parent
# The recipe's entries, in the order its sweep evaluates them.
POLICIES = ("A-icadapt", "reactive", "nominal", "expert", "oracle", "explicit")


def cells(sweep: Path) -> list[dict[str, str]]:
    with (sweep / "cells.csv").open() as f:
        return sorted(csv.DictReader(f), key=lambda row: float(row["value"]))


def complete(sweep: Path) -> bool:
    planned = json.loads((sweep / "sweep.json").read_text())["cells"]
    return (sweep / "cells.csv").exists() and len(cells(sweep)) == len(planned)


def red_text(sweep: Path) -> str:
    red = json.loads((sweep / "red.json").read_text()) if (sweep / "red.json").exists() else {}
    if "negative" not in red:  # the adapters wrap a nominal policy, trained under no range to extrapolate from
        return "—"
    return " / ".join(("≥" if side["lower_bound"] else "") + f"{100 * side['red']:.0f}%"
                      for side in (red["negative"], red["positive"]))


def main() -> None:
    tasks = sorted({p.parents[3] for p in HERE.glob("*/sweeps/additive/*/sweep.json")})
    found = [(task, task / "sweeps" / "additive" / name) for task in tasks for name in POLICIES
             if (task / "sweeps" / "additive" / name / "sweep.json").exists()]
    found = [(task, sweep) for task, sweep in found if complete(sweep)]
    if not found:
        raise SystemExit(f"no complete sweep under {HERE}/*/sweeps/additive/")
    values = [float(r["value"]) for r in cells(found[0][1])]
    print("<!-- numbers from .")
    for task, sweep in found:
        print(f"rows: {task.name}: {sweep.name} -> {sweep.relative_to(HERE).as_posix()}")
    print("-->")
    print("| task: policy | " + " | ".join(f"{v:+g}" if v else "0" for v in values)
          + " | \\|eps\\| <= 0.5 | RED neg / pos |")
    print("| --- " * (len(values) + 3) + "|")
    for task, sweep in found:
        rows = cells(sweep)
        if [float(r["value"]) for r in rows] != values:
            raise SystemExit(f"{sweep}: cells {[r['value'] for r in rows]}, the others {values}")
        inside = [r for r in rows if abs(float(r["value"])) <= 0.5 + 1e-9]
        pooled = SuccessRate(sum(int(r["successes"]) for r in inside), sum(int(r["episodes"]) for r in inside))
        texts = [f"{r['successes']}/{r['episodes']}" for r in rows]
        print(f"| {task.name}: {sweep.name} | " + " | ".join(texts) + f" | {pooled.text()} | {red_text(sweep)} |")

    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.6), sharey=True, squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for t, sweep in found:
            if t != task:
                continue
            rows = cells(sweep)
            rates = [SuccessRate(int(r["successes"]), int(r["episodes"])) for r in rows]
            x = [float(r["value"]) for r in rows]
            ax.errorbar(x, [100 * r.rate for r in rates], capsize=2, marker="o", markersize=3, label=sweep.name,
                        yerr=[[100 * (r.rate - r.interval[0]) for r in rates],
                              [100 * (r.interval[1] - r.rate) for r in rates]])
        ax.axvspan(-0.5, 0.5, color="0.92", zorder=0)
        ax.set_title(task.name)
        ax.set_xlabel("x bias eps (training range shaded)")
        ax.set_ylim(-3, 103)
    axes[0][0].set_ylabel("success (%), Wilson 95%")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(HERE / "mt10.png", durable=False) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    learning_curves()


def learning_curves() -> None:
    sweeps = sorted(HERE.glob("learning-curve/*/sweeps/step_*/cells.csv"))
    runs = sorted({p.parents[2] for p in sweeps})
    if not runs:
        return
    values = [float(r["value"]) for r in cells(sweeps[0].parent)]
    print("\n<!-- numbers from learning-curve")
    for p in sweeps:
        key = f"{p.parents[2].name}/{p.parent.name}"
        print(f"rows: {key} -> {p.parents[2].name}/sweeps/{p.parent.name}")
    print("-->")
    print("| task/checkpoint | " + " | ".join(f"{v:+g}" if v else "0" for v in values) + " | \\|eps\\| <= 0.5 |")
    print("| --- " * (len(values) + 2) + "|")
    curves = []
    for run in runs:
        steps, successes, episodes = [], [], []
        for sweep in sorted((run / "sweeps").glob("step_*"), key=lambda p: int(p.name.removeprefix("step_"))):
            if not complete(sweep):
                continue
            rows = cells(sweep)
            if [float(r["value"]) for r in rows] != values:
                raise SystemExit(f"{sweep}: cells {[r['value'] for r in rows]}, the others {values}")
            pooled = SuccessRate(sum(int(r["successes"]) for r in rows), sum(int(r["episodes"]) for r in rows))
            steps.append(int(sweep.name.removeprefix("step_")))
            successes.append(pooled.successes)
            episodes.append(pooled.episodes)
            texts = [f"{r['successes']}/{r['episodes']}" for r in rows]
            print(f"| {run.name}/{sweep.name} | " + " | ".join(texts) + f" | {pooled.text()} |")
        curves.append(LearningCurve(run.name, steps, successes, episodes))
    plot_learning_curves(curves, HERE / "learning_curve.png",
                         title="icadapt's design: success in distribution vs training length",
                         xlabel="training steps (checkpoints of one 6,000-step run)",
                         ylabel="success on |eps| <= 0.5 (%), Wilson 95%")

if __name__ == "__main__":
    main()
