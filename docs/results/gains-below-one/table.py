"""The gains-below-one study's table, from the sweeps here and fig5-pick-place's.

    python docs/results/gains-below-one/table.py

Prints, per gain k, the in-distribution cells (b = -0.5 .. +0.5, 20 episodes each) of icadapt's design
with the least-squares estimator over 32 transitions, and over 32 or 8 with an episode memory
(``-episode``), and fig5's K = 8 policy retrained (``sweeps/``), beside fig5's policies on the same
cells and seeds, with the comment that lets tests/test_doc_numbers.py check it; then the direct fit's
tables (each policy with its learned map and with ``--estimator-fit direct``, beside `explicit`), and
the filtered DAgger round's (each recipe on the demonstrations, on the whole aggregate and on the
aggregate of successful rollouts). A sweep not run is left out.
"""

from __future__ import annotations

import csv
from pathlib import Path

from icadapt.metrics import SuccessRate

HERE = Path(__file__).resolve().parent
FIG5 = Path("..") / "fig5-pick-place" / "sweeps"
POLICIES = (("icadapt-ls-K32-affine", Path("sweeps")), ("icadapt-ls-K32-affine-episode", Path("sweeps")),
            ("icadapt-ls-K8-affine", FIG5), ("icadapt-ls-K8-affine-retrained", Path("sweeps")),
            ("icadapt-ls-K8-affine-episode", Path("sweeps")),
            ("icadapt-K8-affine", FIG5), ("explicit", FIG5), ("nominal", FIG5))
VALUES = (-0.5, -0.25, 0.0, 0.25, 0.5)


def inside(sweep: Path) -> list[dict[str, str]]:
    with (HERE / sweep / "cells.csv").open() as f:
        rows = {float(r["value"]): r for r in csv.DictReader(f)}
    return [rows[v] for v in VALUES]


# The direct fit's tables ("A direct fit on the read-out"): each policy with its learned map, then with the
# fit (``icadapt eval --estimator-fit direct --estimator-memory episode``), and `explicit`.
DIRECT = (("icadapt-ls-K8-cli, learned map", "sweeps", "icadapt-ls-K8-cli"),
          ("icadapt-ls-K8-cli, direct fit", "sweeps", "icadapt-ls-K8-cli-direct"),
          ("icadapt-ls-K8-cli-117, learned map", "sweeps", "icadapt-ls-K8-cli-117"),
          ("icadapt-ls-K8-cli-117, direct fit", "sweeps", "icadapt-ls-K8-cli-117-direct"),
          ("icadapt-ls-K8-cli-dagger, learned map", "sweeps", "icadapt-ls-K8-cli-dagger"),
          ("icadapt-ls-K8-cli-dagger, direct fit", "sweeps", "icadapt-ls-K8-cli-dagger-direct"),
          ("icadapt-ls-K8-affine-dagger, learned map", "sweeps", "icadapt-ls-K8-affine-dagger"),
          ("icadapt-ls-K8-affine-dagger, direct fit", "sweeps", "icadapt-ls-K8-affine-dagger-direct"),
          ("icadapt-ls-K8-affine (fig5), learned map", FIG5, "icadapt-ls-K8-affine"),
          ("icadapt-ls-K8-affine (retrained), direct fit", "sweeps", "icadapt-ls-K8-affine-direct"),
          ("explicit", FIG5, "explicit"))


# "A filtered DAgger round": each recipe trained on the demonstrations, on one DAgger round's aggregate, and on
# the aggregate of its successful rollouts only (``icadapt collect --no-keep-failed``), with either fit; and the
# base recipe on a second round's aggregate.
FILTERED = tuple((f"{run}, {fit}", root if fit == "learned map" else "sweeps",
                  name if fit == "learned map" else f"{name}-direct")
                 for run, root, name in (("icadapt-ls-K8-cli (demonstrations)", "sweeps", "icadapt-ls-K8-cli"),
                                         ("icadapt-ls-K8-cli-dagger (every rollout)", "sweeps", "icadapt-ls-K8-cli-dagger"),
                                         ("icadapt-ls-K8-cli-fdagger (successful rollouts)", "sweeps",
                                          "icadapt-ls-K8-cli-fdagger"),
                                         ("icadapt-ls-K8-cli-dagger2 (a second round, every rollout)", "sweeps",
                                          "icadapt-ls-K8-cli-dagger2"),
                                         ("icadapt-ls-K8-affine (demonstrations)", FIG5, "icadapt-ls-K8-affine"),
                                         ("icadapt-ls-K8-affine-dagger (every rollout)", "sweeps",
                                          "icadapt-ls-K8-affine-dagger"),
                                         ("icadapt-ls-K8-affine-fdagger (successful rollouts)", "sweeps",
                                          "icadapt-ls-K8-affine-fdagger"))
                 for fit in ("learned map", "direct fit")) + (("explicit", FIG5, "explicit"),)


def print_table(k: str, policy_header: str, found: list[tuple[str, Path]]) -> None:
    """One gain's table: the directive naming each row's sweep, then its in-distribution cells and pooled count."""
    print(f"\nk = {k}:\n\n<!-- numbers from .")
    for label, sweep in found:
        print(f"rows: {label} -> {sweep.as_posix()}")
    print("-->")
    print(f"| {policy_header} | " + " | ".join(f"{v:+g}" if v else "0" for v in VALUES) + " | \\|b\\| <= 0.5 |")
    print("| --- " * (len(VALUES) + 2) + "|")
    for label, sweep in found:
        rows = inside(sweep)
        pooled = SuccessRate(sum(int(r["successes"]) for r in rows), sum(int(r["episodes"]) for r in rows))
        print(f"| {label} | " + " | ".join(f"{r['successes']}/{r['episodes']}" for r in rows)
              + f" | {pooled.text()} |")


def existing(found: list[tuple[str, Path]]) -> list[tuple[str, Path]]:
    return [(label, sweep) for label, sweep in found if (HERE / sweep / "cells.csv").exists()]


def main() -> None:
    for k in ("0.5", "1", "1.5"):
        print_table(k, "policy", existing([(name, root / f"affine-k{k}" / name) for name, root in POLICIES]))
    print("\n## A direct fit on the read-out")
    for k in ("0.5", "1", "1.5"):
        print_table(k, f"policy, k = {k}",
                    existing([(label, Path(root) / f"affine-k{k}" / name) for label, root, name in DIRECT]))
    print("\n## A filtered DAgger round")
    for k in ("0.5", "1"):
        print_table(k, f"policy, k = {k}",
                    existing([(label, Path(root) / f"affine-k{k}" / name) for label, root, name in FILTERED]))


if __name__ == "__main__":
    main()
