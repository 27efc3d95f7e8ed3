"""The relative extrapolation distance (RED) of a success curve, and its uncertainty.

Relative extrapolation distance (RED)
    The paper (§5) defines RED as "to what extent the extrapolation can be extended
    beyond the training distribution when out-of-distribution success rates fall to 50 %
    average in-distribution ones". This module makes that exact, for a policy trained on
    ``eps ~ U[-delta, delta]`` and a success curve ``rate(eps)`` measured on a grid:

    1. ``S_in`` is the mean success rate over the grid cells with ``|eps| <= delta``
       (a tolerance of 1e-9 absorbs grid round-off). RED is undefined when ``S_in == 0``.
    2. ``threshold = 0.5 * S_in``.
    3. Each side (negative and positive eps) is walked outward on its own. The walk
       starts at the in-distribution cell furthest out on that side (at ``|eps| = delta``
       when the grid has that point, otherwise the last cell inside it) and visits the
       cells beyond it in order of increasing ``|eps|``.
    4. ``eps50`` is the first ``|eps|`` at which the rate drops strictly below
       ``threshold``, linearly interpolated between that cell and the previous one (whose
       rate is at or above the threshold). A crossing that would lie inside the training
       range is clamped to ``delta``. Later recoveries above the threshold are ignored.
    5. If the rate never drops below the threshold inside the grid, ``eps50`` is the
       grid's edge on that side and the side's RED is only a lower bound
       (``lower_bound=True``).
    6. ``red = (eps50 - delta) / delta`` per side; the reported RED is the mean of the
       two sides.

    Example: ``delta = 0.5`` and ``eps50 = 0.775`` on both sides give RED 0.55 (the
    paper's policy A, 55 %); ``delta = 1`` and ``eps50 = 1.2`` give 0.20 (policy B).

RED's uncertainty
    `red_from_counts` reports, beside the interpolated value, the grid bracket of the crossing and a
    bootstrap interval over episodes (`icadapt.red.bootstrap` says how they are computed).

The package holds the point estimate (`.curve`), its uncertainty (`.bootstrap`) and its text
(`.text`); every public name is here.
"""

from icadapt.red.bootstrap import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, red_bootstrap, red_from_counts
from icadapt.red.curve import (
    Interval,
    REDBootstrap,
    REDResult,
    SideRED,
    in_distribution_mean,
    relative_extrapolation_distance,
)
from icadapt.red.text import format_interval, format_mean, format_red, format_side

__all__ = [
    "BOOTSTRAP_RESAMPLES",
    "BOOTSTRAP_SEED",
    "Interval",
    "REDBootstrap",
    "REDResult",
    "SideRED",
    "format_interval",
    "format_mean",
    "format_red",
    "format_side",
    "in_distribution_mean",
    "red_bootstrap",
    "red_from_counts",
    "relative_extrapolation_distance",
]
