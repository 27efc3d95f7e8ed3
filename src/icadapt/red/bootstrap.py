"""RED from cell counts, with its bootstrap interval over episodes and its grid bracket.

RED's uncertainty
    The interpolated value is one number read off a coarse grid of noisy cells; two
    things bound it, and `red_from_counts` reports both beside it:

    * the **grid bracket**: the two grid cells the crossing lies between (the inner one
      clamped to ``delta``), and the RED at each. Linear interpolation puts the crossing
      somewhere in that bracket; the grid alone cannot say where. A side that never
      falls below the threshold inside the grid has the bracket ``(edge, inf)``.
    * a **bootstrap interval over episodes**: each cell's episodes are resampled with
      replacement (``resamples`` times, from a generator seeded with ``seed``, so the
      interval is the same on every run), RED is recomputed on each resample, and the
      interval is the ``(1 - level) / 2`` and ``(1 + level) / 2`` percentiles, per side
      and for the mean. Episodes are success or failure, so resampling a cell's ``n``
      episodes with replacement draws its successes from Binomial(n, k / n); that is
      how it is computed, from the counts alone. A resample with no in-distribution
      success has no RED; it counts as 0, the least RED there is, so it can only widen
      the interval downwards (`REDBootstrap.undefined` says how many there were). When
      more than ``(1 - level) / 2`` of the resamples run to the grid's edge on a side
      without falling below the threshold, that side's upper end is only a lower bound
      (``open_high``).

    The bootstrap only redraws what was seen: a cell at 0/n stays at 0/n in every
    resample, so far out, where cells are empty, the bracket is the better guide.
    Targets on RED are judged on the bootstrap interval's lower bound
    (`icadapt.claims.judge_target`).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from icadapt.errors import InputError
from icadapt.metrics import wilson_interval
from icadapt.red.curve import (
    Interval,
    REDBootstrap,
    REDResult,
    _in_dist_mask,
    _side_red,
    _validated_curve,
    _walk,
    relative_extrapolation_distance,
)


def _counts(eps: Sequence[float], successes: Sequence[int], episodes: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    if not (len(eps) == len(successes) == len(episodes)):
        raise InputError(f"eps, successes and episodes must have the same length, "
                         f"got {len(eps)}, {len(successes)} and {len(episodes)}")
    k, n = [], []
    for e, s_, n_ in zip(eps, successes, episodes):
        wilson_interval(s_, n_)  # integer counts with 0 <= successes <= episodes
        if n_ == 0:
            raise InputError(f"the cell at eps={float(e):g} has no episodes")
        k.append(int(s_))
        n.append(int(n_))
    return np.asarray(k, dtype=np.int64), np.asarray(n, dtype=np.int64)


BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0


def red_bootstrap(
    eps: Sequence[float],
    successes: Sequence[int],
    episodes: Sequence[int],
    delta: float,
    *,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    level: float = 0.95,
) -> REDBootstrap:
    """Percentile bootstrap intervals of RED over each cell's episodes (module docstring)."""
    k, n = _counts(eps, successes, episodes)
    e, _, d = _validated_curve(eps, k / n, delta)  # also sorts by eps: the counts must follow
    order = np.argsort(np.asarray(eps, dtype=np.float64), kind="stable")
    k, n = k[order], n[order]
    if not (isinstance(resamples, int) and resamples > 0):
        raise InputError(f"resamples must be a positive integer, got {resamples!r}")
    if not 0.0 < level < 1.0:
        raise InputError(f"level must lie in (0, 1), got {level!r}")
    draws = np.random.default_rng(seed).binomial(n, k / n, size=(resamples, n.size)) / n
    inside = _in_dist_mask(e, d)
    if not inside.any():
        raise InputError(f"no grid cell lies in the training range |eps| <= {d}; grid is {e.tolist()}")
    reds = np.zeros((resamples, 2))
    censored = np.zeros((resamples, 2), dtype=bool)
    undefined = 0
    walks = [_walk(e, d, sign) for sign in (-1.0, 1.0)]
    s_ins = draws[:, inside].mean(axis=1)
    for i, (rate, s_in) in enumerate(zip(draws, s_ins.tolist())):
        if s_in <= 0.0:
            undefined += 1  # no RED: counted as 0, not censored
            continue
        for j, sign in enumerate((-1.0, 1.0)):
            side = _side_red(e, rate, d, 0.5 * s_in, sign, walks[j])
            reds[i, j], censored[i, j] = side.red, side.lower_bound
    tail = (1.0 - level) / 2

    def interval(values: np.ndarray, hit_edge: np.ndarray) -> Interval:
        low, high = np.quantile(values, [tail, 1.0 - tail])
        return Interval(float(low), float(high), open_high=bool(hit_edge.mean() > tail))

    return REDBootstrap(
        negative=interval(reds[:, 0], censored[:, 0]),
        positive=interval(reds[:, 1], censored[:, 1]),
        mean=interval(reds.mean(axis=1), censored.any(axis=1)),
        level=level, resamples=resamples, seed=seed, undefined=undefined,
    )


def red_from_counts(
    eps: Sequence[float],
    successes: Sequence[int],
    episodes: Sequence[int],
    delta: float,
    *,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    level: float = 0.95,
) -> REDResult:
    """RED of a swept curve from its cells' counts, with its grid brackets and bootstrap interval.

    What the sweep's ``red.json``, ``icadapt report``, the plots and the claims all report: the
    one place RED and its uncertainty are computed. ValueError when RED is undefined.
    """
    k, n = _counts(eps, successes, episodes)
    point = relative_extrapolation_distance(eps, k / n, delta)
    boot = red_bootstrap(eps, successes, episodes, delta, resamples=resamples, seed=seed, level=level)
    return dataclasses.replace(point, bootstrap=boot)
