"""The training-length study's table and learning-curve plot, from the sweeps in this directory.

    python docs/results/training-length/curve.py

Each ``sweeps/<policy>/step_<N>/`` is ``icadapt eval`` of one checkpoint of a 30,000-step run on the
cells eps = -0.5, -0.25, 0, +0.25, +0.5 (20 episodes each). Prints the README's table (every cell, and
the pooled in-distribution success with its Wilson 95% interval) and writes ``learning_curve.png``.
"""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from icadapt.fileio import atomic_path  # noqa: E402
from icadapt.metrics import SuccessRate  # noqa: E402

HERE = Path(__file__).resolve().parent


def cells(sweep: Path) -> list[dict[str, str]]:
    with (sweep / "cells.csv").open() as f:
        return sorted(csv.DictReader(f), key=lambda row: float(row["value"]))


def main() -> None:
    curves: dict[str, list[tuple[int, SuccessRate]]] = {}
    header = None
    for policy in sorted(p for p in (HERE / "sweeps").iterdir() if p.is_dir()):
        for sweep in sorted(p for p in policy.iterdir() if (p / "cells.csv").exists()):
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
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, points in curves.items():
        steps = [s for s, _ in points]
        rates = [100 * r.rate for _, r in points]
        low = [100 * (r.rate - r.interval[0]) for _, r in points]
        high = [100 * (r.interval[1] - r.rate) for _, r in points]
        ax.errorbar(steps, rates, yerr=[low, high], marker="o", capsize=3, label=name)
    # The paper's Fig. 3 in-distribution success for its recipe, as docs/results/fig3-pick-place quotes it.
    ax.axhline(40, color="gray", linestyle="--", label="paper, Fig. 3 (about 40%)")
    ax.set_xlabel("training steps (one 30,000-step run's checkpoints)")
    ax.set_ylabel("success on |eps| <= 0.5 (%), Wilson 95%")
    ax.set_ylim(0, 100)
    ax.set_xscale("log")
    steps = sorted({s for points in curves.values() for s, _ in points})
    ax.set_xticks(steps, [f"{s // 1000}k" for s in steps])
    ax.minorticks_off()
    ax.set_title("pick-place, state: success in distribution vs training length")
    ax.legend()
    fig.tight_layout()
    with atomic_path(HERE / "learning_curve.png", durable=False) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


if __name__ == "__main__":
    main()
