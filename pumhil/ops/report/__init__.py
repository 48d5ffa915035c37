"""Figures and a markdown summary of a run folder, or of ``pumhil compare``'s simulations.

``pumhil report RUN_DIR`` (also at the end of every ``pumhil run`` unless ``--no-report``)
writes into ``RUN_DIR`` (or ``--out``):

============== ==========================================================================
position.png   reference and measured position per axis vs time (paper Figs. 6/7, 9, 12/13);
               right column: the last two periods of a periodic reference, enlarged
error.png      tracking error per axis vs time, µm, the evaluation window of eq (33) shaded
xy.png         the XY path, reference vs measured, equal aspect (Figs. 8, 14), and the same
               path with the error magnified; only when both axes move
timing.png     histograms of the cycle lateness and the host time (log counts)
estimates.png  the controller's adaptive estimates over time (``tel_theta_*``; SMC-ESO: the
               observer's lumped disturbance ``tel_a_hat_*``) with their initial values
summary.md     eq (33) in the paper's layout (µe, Me per axis, Ae), the paper's numbers where
               the experiment has them, the stop reason, timing and bus figures, the figures
============== ==========================================================================

``pumhil compare --figures DIR`` writes the same kinds of figures per experiment, every
controller overlaid (``DIR/<experiment>-position.png`` ...), and ``DIR/summary.md`` with the
tables ``ours / paper (ratio)``. compare() returns metrics only, so the figures re-simulate
each experiment (deterministic: the same seed gives the same run and the same numbers).

The modules: ``rundata`` (a run folder read back; :class:`Series`, what the figures draw),
``figures`` (one function per kind of figure), ``summary`` (a run's summary.md), ``folder``
(:func:`report_run` and the command), ``comparison`` (compare's figures and summary.md).
"""

from __future__ import annotations

from pumhil.controllers import registry
from pumhil.controllers.telemetry import estimate_label
from pumhil.ops.report.comparison import compare_figures, compare_summary_md
from pumhil.ops.report.figures import (
    figure_error,
    figure_estimates,
    figure_position,
    figure_timing,
    figure_xy,
    moves_both_axes,
)
from pumhil.ops.report.folder import main, report_run
from pumhil.ops.report.rundata import RunData, Series, initial_estimates, load_run, run_series, sim_series
from pumhil.ops.report.summary import metrics_table, run_summary_md

__all__ = ["Series", "RunData", "load_run", "run_series", "sim_series", "initial_estimates",
           "report_run", "compare_figures", "figure_position", "figure_error", "figure_xy",
           "figure_timing", "figure_estimates", "moves_both_axes", "metrics_table", "run_summary_md",
           "compare_summary_md", "estimate_label", "LABEL", "COLOURS", "main"]

#: Display names and colours of the built-ins (any controller's: ``registry.label``/``colour``).
LABEL = {n: registry.label(n) for n in registry.builtin_names()}
COLOURS = {n: registry.colour(n) for n in registry.builtin_names()}
