"""Run the methods over the episodes: here one after another, or side by side
in spawned worker processes (the numbers are the same either way)."""

from __future__ import annotations

import os

import torch

from torchcbf.apps.evaluation.batches import merge_batches, plan_batches, run_batch
from torchcbf.experiments.config import MethodSpec
from torchcbf.robots import Panda

__all__ = ["evaluate_method", "methods_in_workers"]


def evaluate_method(
    panda: Panda,
    spec: MethodSpec,
    shared: tuple,
    *,
    progress: bool,
    threads: int | None = None,
    chunk: int | None = None,
) -> tuple[dict, float, str]:
    """One method over all episodes: ``(summary, dt, stepper used)``;
    ``shared``: ``(scenario, gps, episodes, fault_episodes, horizon, stepper)``.

    The method's batches (:func:`~torchcbf.apps.evaluation.batches.plan_batches`
    with ``chunk``; one over all episodes by default) run one after another."""
    scenario, eps = shared[0], shared[2]
    # method index 0: the batches of this one method
    batches = plan_batches(1, eps.group, chunk)
    parts = [
        run_batch(panda, spec, shared, b, progress=progress, threads=threads)
        for b in batches
    ]
    return merge_batches(spec, scenario, parts, len(eps))


_WORKER: dict = {}


def _init_worker(shared: tuple, threads: int, chunk: int | None) -> None:
    """A worker process: its own robot, the GPs and episodes (``shared``, as
    :func:`evaluate_method`'s), one torch thread; Ctrl-C is the parent's to
    handle (it terminates the workers)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    _WORKER.update(panda=Panda(), args=shared, threads=threads, chunk=chunk)


def _worker_method(job: tuple[int, MethodSpec]):
    i, spec = job
    out = evaluate_method(
        _WORKER["panda"],
        spec,
        _WORKER["args"],
        progress=False,
        threads=_WORKER["threads"],
        chunk=_WORKER["chunk"],
    )
    return i, out


def methods_in_workers(specs, workers, shared, progress, chunk=None):
    """Yield ``(index, (summary, dt, stepper))`` per method as worker processes
    finish them (spawned: no state shared with this process)."""
    import multiprocessing

    from tqdm import tqdm

    ctx = multiprocessing.get_context("spawn")
    cpus = os.cpu_count() or 1
    threads = max(1, cpus // workers)
    pool = ctx.Pool(workers, _init_worker, (shared, threads, chunk))
    bar = tqdm(total=len(specs), disable=not progress, desc="methods")
    try:
        it = pool.imap_unordered(_worker_method, list(enumerate(specs)))
        for _ in specs:
            # a short timeout, so that Ctrl-C reaches this process promptly
            while True:
                try:
                    item = it.next(timeout=0.5)
                    break
                except multiprocessing.TimeoutError:
                    continue
            bar.update(1)
            yield item
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        bar.close()
        pool.join()
