"""The evaluation and the sweep on a Ray cluster (``torchcbf evaluate --ray``,
``torchcbf sweep --ray``); ``pip install -e ".[ray]"``.

The stages are the local run's own functions, executed as Ray tasks
(:mod:`~torchcbf.apps.distributed.tasks`): the GP data collection of the
groups without a cached collection (one task, the very batch the local run
steps), one GP fit per group, then one task per batch of episodes of a
method (:mod:`torchcbf.apps.evaluation.batches`: ``(method, GP group,
chunk)``). Their results travel through the object store; the driver writes
each finished batch (:class:`~torchcbf.apps.distributed.store.BatchStore`) and
``evaluation.json`` after each finished method
(:func:`~torchcbf.apps.distributed.evaluate.run_ray_evaluation`), so an
interrupted run keeps what finished. Per-episode numbers equal the local run's
exactly for the same seed and ``chunk``.

Nothing here imports ray until a cluster is used
(:func:`~torchcbf.apps.distributed.cluster.require_ray`); ``docs/distributed.md``
says how to run on a cluster, what is shipped to the workers and how it scales.
"""

from torchcbf.apps.distributed.cluster import cluster, require_ray
from torchcbf.apps.distributed.evaluate import evaluate_studies, run_ray_evaluation
from torchcbf.apps.distributed.store import BatchStore

__all__ = [
    "BatchStore",
    "cluster",
    "evaluate_studies",
    "require_ray",
    "run_ray_evaluation",
]
