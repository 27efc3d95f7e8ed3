"""Paper-style figures with the plotted numbers beside them.

``plot_success_curves`` draws success rate against a constant perturbation eps (the
paper's Fig. 3, and Fig. 4 when several curves overlay): 95 % Wilson bands, solid lines
inside each curve's training range and bold dashed lines outside it, the training range
shaded, and each curve's relative extrapolation distance (see ``icadapt.red``)
written on the axes with its 50 %-of-in-distribution level dotted, each crossing's
bootstrap 95 % interval drawn along that level, and the legend giving RED with its
interval and grid bracket (the RED the sweep recorded, `icadapt.results.load_red`, or else
`icadapt.red.red_from_counts` on the curve's counts). ``plot_schedule_bars`` draws success
under time-varying dynamics schedules as grouped bars with Wilson error bars, and
``plot_learning_curves`` success against training step, one line per run, to show the
budget a task needs.

Every figure is written as ``<stem>.png`` plus ``<stem>.csv`` holding its numbers, each
through a temporary file renamed into place, so a reader never sees half a file.
Figures are rendered with matplotlib's Agg canvas directly (no pyplot), which leaves the
process-wide backend and rcParams untouched.
"""

from icadapt.plots.bars import plot_schedule_bars
from icadapt.plots.curves import Curve, plot_success_curves, shared_delta
from icadapt.plots.learning import LearningCurve, plot_learning_curves

__all__ = ["Curve", "LearningCurve", "plot_learning_curves", "plot_schedule_bars", "plot_success_curves", "shared_delta"]
