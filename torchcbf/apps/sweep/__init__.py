"""``torchcbf sweep``: a grid over filter parameters and scenario settings,
each cell an evaluation (:func:`~torchcbf.apps.evaluation.run_evaluation`, or
on Ray :func:`~torchcbf.apps.distributed.evaluate_studies`, all cells' batches
in flight together), one table (``sweep.json``, ``sweep.md``) and one figure
(``sweep.png``) at the end.

Modules: :mod:`~torchcbf.apps.sweep.grid` (the ``--grid`` syntax and what a
cell changes), :mod:`~torchcbf.apps.sweep.run` (``run_sweep``),
:mod:`~torchcbf.apps.sweep.report` (table and figure).
"""

from torchcbf.apps.sweep.grid import Cell, parse_grid
from torchcbf.apps.sweep.report import sweep_figure, sweep_markdown
from torchcbf.apps.sweep.run import run_sweep

__all__ = ["Cell", "parse_grid", "run_sweep", "sweep_figure", "sweep_markdown"]
