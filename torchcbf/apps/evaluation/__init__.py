"""Monte-Carlo safety evaluation of the Franka scenario: many randomised episodes
(``torchcbf evaluate``).

The episodes and their GP groups are the randomised scenario of
:mod:`torchcbf.experiments.randomisation`: ``G`` groups, group ``g`` with its
own disturbance scale ``c_g``, its own data collection at that scale and its own
``η̄_g``; obstacle centre and ``q(0)`` perturbed per episode; ``scale_mode=
"independent"`` the stress test that breaks the RKHS assumption by
construction. Each method runs all episodes as one batch of MuJoCo
environments (:class:`~torchcbf.experiments.episodes.EvaluationController`).
Safety is judged on the end-effector site at every 1 ms step.

What is guaranteed, and when (see also ``docs/guarantees.md``):

- GP-P-HOCBF / GP-rHOCBF keep ``h ≥ 0`` (GP-P-HOCBF: the shrunk set) in
  *continuous time* only if ``‖μ(x) − δ(x)‖ ≤ η̄`` along the whole trajectory.
  That holds with the lemma's ``η(x)`` when (i) every component of ``δ`` lies in
  the RKHS of the kernel with norm ``≤ B_i`` (``B`` here is a data-driven
  *estimate* times a safety factor, not a proof), (ii) the measurement noise is
  bounded by ``σ_v`` (finite-difference errors are not), and (iii) the state
  stays inside the region ``η̄ = max η(x)`` was computed over. A disturbance
  scale other than the training one breaks (i) for the learned ``μ``; the
  ``"independent"`` stress test does exactly that and is reported as such.
- Each QP must be feasible; an infeasible step uses the relaxed solution and
  voids the guarantee for that episode (counted, never hidden).
- The loop is sampled (1 kHz zero-order hold, semi-implicit Euler in MuJoCo):
  discretisation is outside the continuous-time theorem, so a tiny negative
  ``h`` with the bound held is a discretisation effect, not a contradiction.
- ``hocbf`` and the nominal carry no guarantee under the disturbance.

Faults: an environment whose state or nominal input is non-finite is masked out
of the filter (it is never fed NaN rows), given a NaN command so the loop
freezes it, and reported (``diverged``); the others continue.

Modules: :mod:`~torchcbf.apps.evaluation.study` (``run_evaluation``, its
stages), :mod:`~torchcbf.apps.evaluation.specs` (method names to specs),
:mod:`~torchcbf.apps.evaluation.batches` (a method's episodes as batches: the
unit the local and the Ray run share),
:mod:`~torchcbf.apps.evaluation.workers` (one method's run, worker processes),
:mod:`~torchcbf.apps.evaluation.results` (the per-method summary),
:mod:`~torchcbf.apps.evaluation.report` (table and figure).
"""

from torchcbf.apps.evaluation.report import min_h_figure, summary_table
from torchcbf.apps.evaluation.results import GP_CHECK_STRIDE, wilson_interval
from torchcbf.apps.evaluation.specs import method_specs
from torchcbf.apps.evaluation.study import run_evaluation
from torchcbf.experiments.evaluation_methods import DEFAULT_METHODS, EVALUATION_METHODS
from torchcbf.experiments.randomisation import Randomisation

__all__ = [
    "DEFAULT_METHODS",
    "EVALUATION_METHODS",
    "GP_CHECK_STRIDE",
    "Randomisation",
    "method_specs",
    "min_h_figure",
    "run_evaluation",
    "summary_table",
    "wilson_interval",
]
