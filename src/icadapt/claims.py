"""The paper's qualitative claims, judged on the sweeps of a reproduction.

A recipe (``icadapt.recipe``) binds the claims it can test, ``[claims.<id>]``, and the paper's
numbers it can put beside its own, ``[[paper]]`` (`icadapt.papernumbers`), to its sweeps and
policies. This module holds each claim's statement, what the paper shows for it, the rule that
judges it on cell counts, and the cell counts and pooled rates both read.

Every judgement compares 95% Wilson intervals of success pooled over the cells a claim names
(pooling cells of equal episode counts gives the interval of their mean success). For
"a succeeds more often than b":

* **reproduced** when the intervals separate in the claimed direction, ``lo(a) > hi(b)``;
* **not reproduced** when the largest advantage both intervals allow, ``hi(a) - lo(b)``, is
  below `MIN_EFFECT`: the data rule out a gap of the size the paper reports (20 to 40 points);
* **inconclusive** otherwise, which is where small budgets, and every smoke run, land.

A claim that something does *not* help swaps the first two outcomes. A claim made of several
comparisons is reproduced when all of them are, not reproduced when any of them is not.

RED's interval is the bootstrap interval over episodes that the sweep recorded with RED
(`icadapt.results.write_red`: each cell's episodes resampled, seeded, so the same interval on
every run); `red_range` returns it. Two REDs are told apart when their intervals separate, as
success rates are, and a target on RED (``RED >= 55%``) is met only when the interval's lower
bound reaches it (`judge_target`), not when the interpolated value does.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from icadapt.errors import InputError
from icadapt.fields import typed
from icadapt.metrics import SuccessRate
from icadapt.red import REDResult

MIN_EFFECT = 0.10
"""The smallest success-rate difference a claim counts as a difference (10 points)."""

REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE = "reproduced", "not reproduced", "inconclusive"
MET, NOT_MET = "met", "not met"
_TOL = 1e-9  # grid values are built from float steps; |eps| = 0.5 must count as 0.5


@dataclass(frozen=True)
class CellCounts:
    """One finished sweep cell: its label (dynamics spec), grid value (None for a schedule) and counts."""

    label: str
    value: float | None
    successes: int
    episodes: int


@dataclass(frozen=True)
class Evaluated:
    """One policy's cells in one sweep, and the half-width of its additive training range, if it has one.

    ``missing`` names the sweep's cells not run yet, as (label, grid value): a judgement that needs
    one of them abstains, one whose cells are all present is made on a partial sweep too. ``red`` is
    the RED the finished sweep recorded against ``delta`` (`icadapt.results.load_red`), None where it
    recorded none or RED is undefined.
    """

    cells: tuple[CellCounts, ...]
    delta: float | None = None
    missing: tuple[tuple[str, float | None], ...] = ()
    red: REDResult | None = None

    def __post_init__(self) -> None:
        if self.red is not None and (self.red.delta != self.delta or self.missing or self.red.bootstrap is None):
            raise InputError(f"Evaluated.red must be the finished sweep's RED, with its bootstrap interval, against "
                             f"its delta {self.delta!r}; got one against {self.red.delta!r}"
                             + (f" with {len(self.missing)} cells missing" if self.missing else ""))

    @property
    def complete(self) -> bool:
        return not self.missing


Results = Mapping[str, Mapping[str, Evaluated]]
"""Sweep name -> policy (recipe entry) name -> its cells."""


@dataclass(frozen=True)
class Verdict:
    outcome: str
    evidence: str


def pooled(cells: Iterable[CellCounts]) -> SuccessRate:
    cells = list(cells)
    return SuccessRate(sum(c.successes for c in cells), sum(c.episodes for c in cells))


def beats(a: SuccessRate, b: SuccessRate) -> str:
    """The outcome of the claim "a succeeds more often than b" (module docstring)."""
    (a_lo, a_hi), (b_lo, b_hi) = a.interval, b.interval
    if a_lo > b_hi:
        return REPRODUCED
    if a_hi - b_lo < MIN_EFFECT:
        return NOT_REPRODUCED
    return INCONCLUSIVE


def does_not_beat(a: SuccessRate, b: SuccessRate) -> str:
    """The outcome of the claim "a does not succeed more often than b"."""
    return {REPRODUCED: NOT_REPRODUCED, NOT_REPRODUCED: REPRODUCED}.get(beats(a, b), INCONCLUSIVE)


def all_of(outcomes: Iterable[str]) -> str:
    outcomes = list(outcomes)
    if NOT_REPRODUCED in outcomes:
        return NOT_REPRODUCED
    return REPRODUCED if outcomes and all(o == REPRODUCED for o in outcomes) else INCONCLUSIVE


def in_distribution(value: float | None, delta: float) -> bool:
    return value is not None and abs(value) <= delta + _TOL


def red_range(result: Evaluated) -> tuple[float, float, float] | None:
    """RED (mean of both sides) and its bootstrap 95% interval over episodes; None when the sweep recorded
    none (RED undefined: no in-distribution success, or no training range, or the sweep is not finished).

    The upper end is ``inf`` when the grid ends before the resampled curves fall to the threshold often
    enough to bound it (`icadapt.red.Interval.open_high`): RED is then only known from below.
    """
    if result.red is None:
        return None
    assert result.red.bootstrap is not None
    mean = result.red.bootstrap.mean
    return result.red.mean, mean.low, math.inf if mean.open_high else mean.high


def judge_target(low: float, high: float, target: float) -> str:
    """Whether an interval ``[low, high]`` meets the target ``>= target``: met when its lower bound
    reaches it, not met when its upper bound falls short, inconclusive when it straddles it."""
    if low >= target:
        return MET
    if high < target:
        return NOT_MET
    return INCONCLUSIVE


def percent(x: float) -> str:
    return "∞" if math.isinf(x) else f"{100 * x:.0f}%"


# --- claim parameters ------------------------------------------------------------------------


@dataclass(frozen=True)
class Beats:
    """``policy`` succeeds more often than each of ``worse`` on the cells of grid ``sweep`` with
    ``abs_eps[0] <= |eps| <= abs_eps[1]``."""

    sweep: str
    policy: str
    worse: tuple[str, ...]
    abs_eps: tuple[float, float]

    def __post_init__(self) -> None:
        lo, hi = self.abs_eps
        if not 0 <= lo <= hi:
            raise InputError(f"abs_eps must be [lo, hi] with 0 <= lo <= hi, got {list(self.abs_eps)}")
        if not self.worse or self.policy in self.worse:
            raise InputError(f"worse must name at least one policy other than {self.policy!r}, got {list(self.worse)}")

    def references(self) -> list[tuple[str, str]]:
        return [(self.sweep, p) for p in (self.policy, *self.worse)]

    def grids(self) -> set[str]:
        return {self.sweep}


@dataclass(frozen=True)
class NarrowVsWide:
    """Policies trained on a narrow and a wide additive range, both swept over grid ``sweep``."""

    sweep: str
    narrow: str
    wide: str

    def references(self) -> list[tuple[str, str]]:
        return [(self.sweep, self.narrow), (self.sweep, self.wide)]

    def grids(self) -> set[str]:
        return {self.sweep}


@dataclass(frozen=True)
class HistoryLength:
    """A short- and a long-history policy, pooled over every cell of ``sweeps``."""

    sweeps: tuple[str, ...]
    short: str
    long: str

    def __post_init__(self) -> None:
        if not self.sweeps:
            raise InputError("sweeps must name at least one sweep")

    def references(self) -> list[tuple[str, str]]:
        return [(s, p) for s in self.sweeps for p in (self.short, self.long)]


@dataclass(frozen=True)
class HistoryByDynamics:
    """The same history lengths under single-variable (``single``) and two-variable (``two``) dynamics."""

    single: HistoryLength
    two: HistoryLength

    def references(self) -> list[tuple[str, str]]:
        return self.single.references() + self.two.references()

    def grids(self) -> set[str]:
        return set()


# --- the judges ------------------------------------------------------------------------------


def _every_cell(value: float | None) -> bool:
    return True


def _missing(results: Results, refs: Iterable[tuple[str, str]],
             needed: Callable[[float | None], bool] = _every_cell) -> Verdict | None:
    """Inconclusive while a referenced policy, or one of the cells (by grid value) the judgement pools, is
    not evaluated."""
    refs = list(refs)
    absent = [f"{p} on {s}" for s, p in refs if p not in results.get(s, {})]
    if absent:
        return Verdict(INCONCLUSIVE, f"not evaluated (yet): {', '.join(absent)}")
    short = [f"{p} on {s} ({n} cell{'s' * (n > 1)})" for s, p in refs
             if (n := sum(needed(value) for _, value in results[s][p].missing))]
    return Verdict(INCONCLUSIVE, f"cells it needs not evaluated (yet): {', '.join(short)}") if short else None


def _judge_beats(p: Beats, results: Results) -> Verdict:
    lo, hi = p.abs_eps

    def needed(value: float | None) -> bool:
        return value is not None and lo - _TOL <= abs(value) <= hi + _TOL

    if (verdict := _missing(results, p.references(), needed)) is not None:
        return verdict
    where = f"{lo:g} ≤ |eps| ≤ {hi:g}"

    def rate(name: str) -> SuccessRate:
        return pooled(c for c in results[p.sweep][name].cells if needed(c.value))

    best = rate(p.policy)
    if best.episodes == 0:
        return Verdict(INCONCLUSIVE, f"sweep {p.sweep!r} has no cell with {where}")
    others = {name: rate(name) for name in p.worse}
    outcome = all_of(beats(best, other) for other in others.values())
    evidence = f"on {where}: {p.policy} {best.text()}; " + "; ".join(f"{n} {r.text()}" for n, r in others.items())
    return Verdict(outcome, evidence)


def _judge_range(p: NarrowVsWide, results: Results) -> Verdict:
    if (verdict := _missing(results, p.references())) is not None:
        return verdict
    ranges = {}
    for name in (p.narrow, p.wide):
        result = results[p.sweep][name]
        if result.delta is None:
            return Verdict(INCONCLUSIVE, f"{name} has no additive training range U(-delta, delta), so no RED")
        ranges[name] = red_range(result)
        if ranges[name] is None:
            return Verdict(INCONCLUSIVE, f"RED of {name} is undefined (no in-distribution success) or was not "
                                         "recorded (no red.json)")
    (_, n_lo, n_hi), (_, w_lo, w_hi) = ranges[p.narrow], ranges[p.wide]
    if w_hi < n_lo:
        outcome = REPRODUCED
    elif w_lo > n_hi:
        outcome = NOT_REPRODUCED
    else:
        outcome = INCONCLUSIVE
    evidence = "; ".join(
        f"RED {name} (delta {results[p.sweep][name].delta:g}) {percent(pt)} [{percent(lo)}, {percent(hi)}]"
        for name, (pt, lo, hi) in ranges.items()) + " (bootstrap 95% intervals over episodes)"
    return Verdict(outcome, evidence)


def _judge_history(p: HistoryByDynamics, results: Results) -> Verdict:
    if (verdict := _missing(results, p.references())) is not None:
        return verdict

    def rates(h: HistoryLength) -> tuple[SuccessRate, SuccessRate]:
        return tuple(pooled(c for s in h.sweeps for c in results[s][name].cells) for name in (h.short, h.long))

    (s_short, s_long), (t_short, t_long) = rates(p.single), rates(p.two)
    outcome = all_of([does_not_beat(s_long, s_short), beats(t_long, t_short)])
    evidence = (f"single-variable ({', '.join(p.single.sweeps)}): {p.single.long} {s_long.text()} vs "
                f"{p.single.short} {s_short.text()}; two-variable ({', '.join(p.two.sweeps)}): "
                f"{p.two.long} {t_long.text()} vs {p.two.short} {t_short.text()}")
    return Verdict(outcome, evidence)


@dataclass(frozen=True)
class Claim:
    statement: str
    paper: str  # what the paper shows, quoted from its §5
    params: type
    judge: Callable[[Any, Results], Verdict]


CLAIMS: dict[str, Claim] = {
    "history-needs-obs-and-actions": Claim(
        "History of both observations and actions is needed: without either, the policy does not adapt.",
        "\"policies fail to generalize if they are not given access to the history of past actions or "
        "observations\" (§5.2, Fig. 4)",
        Beats, _judge_beats),
    "randomization-needed": Claim(
        "Randomization in training is needed: trained without perturbations, the policy does not adapt.",
        "\"when trained without any dynamic variations, the policy performs well only near zero perturbation "
        "and fails to generalize beyond a narrow (-0.15, 0.1) range\" (§5.2, Fig. 4)",
        Beats, _judge_beats),
    "wider-range-no-further": Claim(
        "A wider training range does not extrapolate further: its relative extrapolation distance is smaller.",
        "\"policy A achieves a relative extrapolation distance of 55%, while policy B achieves 20%\" (§5.1, Fig. 3)",
        NarrowVsWide, _judge_range),
    "longer-history-two-variable": Claim(
        "Longer history helps only for two-variable dynamics: not for a + eps, but for k * a + b.",
        "\"extending the history context did not yield better results\" (additive) and \"a longer history "
        "context leads to better in-context adaptation\" (k x a + b) (§5.3, Fig. 5)",
        HistoryByDynamics, _judge_history),
    "action-scale-mismatch": Claim(
        "A mismatched action scale breaks learning: actions scaled 0.1x or 5x against the perturbation fail.",
        "\"when the action magnitudes were either significantly smaller (0.1x) or larger (5x) than the "
        "perturbation range, the policies failed to learn almost entirely\" (§5.4, Fig. 6)",
        Beats, _judge_beats),
    # The same claim under fig6's other reading, where the scaled commands reach the simulator as they are.
    "action-scale-mismatch-undivided": Claim(
        "A mismatched action scale breaks learning, when the scaled commands reach the simulator undivided.",
        "\"when the action magnitudes were either significantly smaller (0.1x) or larger (5x) than the "
        "perturbation range, the policies failed to learn almost entirely\" (§5.4, Fig. 6)",
        Beats, _judge_beats),
}


@dataclass(frozen=True)
class ClaimBinding:
    """A claim of `CLAIMS` bound to a recipe's sweeps and policies."""

    id: str
    params: Any

    @classmethod
    def parse(cls, claim_id: str, data: Any, where: str) -> ClaimBinding:
        if claim_id not in CLAIMS:
            raise InputError(f"{where}: unknown claim {claim_id!r}; known claims: {sorted(CLAIMS)}")
        return cls(claim_id, typed(data, CLAIMS[claim_id].params, where))

    @property
    def claim(self) -> Claim:
        return CLAIMS[self.id]

    def judge(self, results: Results) -> Verdict:
        return self.claim.judge(self.params, results)
