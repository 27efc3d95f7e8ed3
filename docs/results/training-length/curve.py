"""The training-length study's table and learning-curve plot, from the sweeps in this directory.

    python docs/results/training-length/curve.py

Each ``sweeps/<policy>/step_<N>/`` is ``icadapt eval`` of one checkpoint of a 30,000-step run on the
cells eps = -0.5, -0.25, 0, +0.25, +0.5 (20 episodes each). Prints the README's table (every cell, and
the pooled in-distribution success with its Wilson 95% interval) and writes ``learning_curve.png``
(`icadapt.plot_learning_curves`, its numbers in ``learning_curve.csv``).
"""

from __future__ import annotations

import csv
from pathlib import Path

from icadapt.metrics import SuccessRate
from icadapt.plots import LearningCurve, plot_learning_curves

HERE = Path(__file__).resolve().parent


def cells(sweep: Path) -> list[dict[str, str]]:
    with (sweep / "cells.csv").open() as f:
        return sorted(csv.DictReader(f), key=lambda row: float(row["value"]))


def main() -> None:
    curves: dict[str, list[tuple[int, SuccessRate]]] = {}
    header = None
    for policy in sorted(p for p in (HERE / "sweeps").iterdir() if p.is_dir()):
        done = [p for p in policy.iterdir() if (p / "cells.csv").exists()]
        for sweep in sorted(done, key=lambda p: int(p.name.removeprefix("step_"))):
            rows = cells(sweep)
            values = [float(r["value"]) for r in rows]
            if header is None:
                header = values
                print("| checkpoint | " + " | ".join(f"{v:+g}" if v else "0" for v in values)
                      + " | \\|eps\\| <= 0.5 |")
                print("| --- " * (len(values) + 2) + "|")
            if values != header:
                raise SystemExit(f"{sweep}: cells {values}, the others {header}")
            step = int(sweep.name.removeprefix("step_"))
            pooled = SuccessRate(sum(int(r["successes"]) for r in rows), sum(int(r["episodes"]) for r in rows))
            curves.setdefault(policy.name, []).append((step, pooled))
            texts = [f"{r['successes']}/{r['episodes']}" for r in rows]
            print(f"| {policy.name}/{sweep.name} | " + " | ".join(texts) + f" | {pooled.text()} |")
    # The paper's Fig. 3 in-distribution success for its recipe, as docs/results/fig3-pick-place quotes it.
    plot_learning_curves([LearningCurve(name, [s for s, _ in points], [r.successes for _, r in points],
                                        [r.episodes for _, r in points]) for name, points in curves.items()],
                         HERE / "learning_curve.png", title="pick-place, state: success in distribution vs training length",
                         xlabel="training steps (one 30,000-step run's checkpoints)",
                         ylabel="success on |eps| <= 0.5 (%), Wilson 95%", log_steps=True,
                         references={"paper, Fig. 3 (about 40%)": 0.40})


if __name__ == "__main__":
    main()
