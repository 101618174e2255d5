"""The work a Ray worker does: the local run's stage functions, each made to
run exactly as it does in the local run (one torch thread, the seed set), on
a robot model built once per worker process.

These are plain functions (:func:`remote` turns one into a Ray task): a test
can call them without a cluster, and Ray ships them by reference, so the
workers import them from their ``torchcbf``.
"""

from __future__ import annotations

import torch

from torchcbf.apps.distributed.cluster import require_ray
from torchcbf.apps.evaluation.batches import Batch, run_batch
from torchcbf.experiments import randomisation as rnd
from torchcbf.experiments.config import MethodSpec
from torchcbf.robots import Panda

__all__ = ["batch_task", "collect_task", "fit_task", "remote"]

_PANDA: list[Panda] = []
_REMOTE: dict = {}


def _panda() -> Panda:
    """This worker's robot (built once: loading the model takes a while)."""
    if not _PANDA:
        _PANDA.append(Panda())
    return _PANDA[0]


def _as_in_the_local_run(seed: int) -> None:
    # The CLI runs with one intra-op thread (a reduction split over threads
    # would sum in another order) and seeds torch once at the start.
    torch.set_num_threads(1)
    torch.manual_seed(seed)


def collect_task(configs, randomisation, horizon, variations, stepper, seed):
    """The collections of ``configs`` (groups), stepped in one batch as
    :func:`~torchcbf.experiments.randomisation.fit_gps` steps them: one
    ``(x, u, x_next, dt)`` per group (Ray: ``num_returns=len(configs)``)."""
    _as_in_the_local_run(seed)
    out = rnd.collect_group_transitions(
        configs,
        _panda(),
        randomisation,
        horizon=horizon,
        variations=variations,
        stepper=stepper,
        progress=False,
    )
    return tuple(out) if len(out) > 1 else out[0]


def fit_task(config, transitions, cached: bool, seed: int):
    """One group's :class:`~torchcbf.experiments.randomisation.GPModel`."""
    _as_in_the_local_run(seed)
    # fit_gps's own per-group step (the module keeps it private)
    return rnd.fit_group(config, _panda(), transitions, cached)


def batch_task(spec: MethodSpec, shared: tuple, batch: Batch, seed: int, batch_fn):
    """One batch of one method (:func:`~torchcbf.apps.evaluation.batches.run_batch`,
    or ``batch_fn`` with its signature: a test's wrapper)."""
    _as_in_the_local_run(seed)
    fn = run_batch if batch_fn is None else batch_fn
    return fn(_panda(), spec, shared, batch, threads=1)


def remote(fn, **options):
    """``fn`` as a Ray remote function with ``options`` (made once per
    function and options)."""
    key = (fn, tuple(sorted(options.items())))
    if key not in _REMOTE:
        ray = require_ray()
        _REMOTE[key] = ray.remote(fn).options(**options) if options else ray.remote(fn)
    return _REMOTE[key]
