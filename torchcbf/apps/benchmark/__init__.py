"""``torchcbf benchmark``: timings of the filter pipeline, measured side by side.

Every number comes from one process and one run, so ratios between rows are
meaningful; each timing is the median (and where asked the 99th percentile) of
repeated ``time.perf_counter`` measurements after warm-up, under
``torch.no_grad()`` except where a backward pass is what is measured. States/s
is ``B / median`` of one batched call.

Sections, one module each: (0) :mod:`~torchcbf.apps.benchmark.startup`:
``import torchcbf`` and ``torchcbf --help`` in fresh interpreters, (1)
:mod:`~torchcbf.apps.benchmark.panda`: the Panda GP-P-HOCBF filter step and its
stages, (2) :mod:`~torchcbf.apps.benchmark.qp`: the exact QP backend against
qpth, (3) :mod:`~torchcbf.apps.benchmark.closed_loop`: the closed MuJoCo loop,
(4) :mod:`~torchcbf.apps.benchmark.gp`: the GP fast path against GPyTorch, (5)
:mod:`~torchcbf.apps.benchmark.peer`: the shared 7-DOF peer problem of
``docs/peer_problem.md``. :mod:`~torchcbf.apps.benchmark.run` runs them,
:mod:`~torchcbf.apps.benchmark.table` prints the results.

The JSON holds no absolute path (the repository's files are named relative to
its root), so that it can be committed from any machine.
"""

from torchcbf.apps.benchmark.panda import panda_gp
from torchcbf.apps.benchmark.peer import PEER_RESULTS, Arm7
from torchcbf.apps.benchmark.run import run_benchmark
from torchcbf.apps.benchmark.sizes import BenchmarkSizes
from torchcbf.apps.benchmark.table import format_table

__all__ = [
    "PEER_RESULTS",
    "Arm7",
    "BenchmarkSizes",
    "format_table",
    "panda_gp",
    "run_benchmark",
]
