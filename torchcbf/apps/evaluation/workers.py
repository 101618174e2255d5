"""Run the methods over the episodes: here one after another, or side by side
in spawned worker processes (the numbers are the same either way)."""

from __future__ import annotations

import os
import time

import torch

from torchcbf.apps.evaluation.results import method_result
from torchcbf.experiments.config import MethodSpec
from torchcbf.experiments.episodes import EvaluationController, quiet_divergence
from torchcbf.robots import Panda
from torchcbf.sim import MujocoLoop

__all__ = ["evaluate_method", "methods_in_workers"]


def evaluate_method(
    panda: Panda,
    spec: MethodSpec,
    shared: tuple,
    *,
    progress: bool,
    threads: int | None = None,
) -> tuple[dict, float, str]:
    """One method over all episodes: ``(summary, dt, stepper used)``;
    ``shared``: ``(scenario, gps, episodes, fault_episodes, horizon, stepper)``."""
    scenario, gps, eps, faults, horizon, stepper = shared
    t0 = time.perf_counter()
    ctrl = EvaluationController(
        panda, scenario, spec, gps, eps, fault_episodes=faults, fault_time=horizon / 2
    )
    loop = MujocoLoop(
        panda, len(eps), disturbance_scale=eps.scale, stepper=stepper, threads=threads
    )
    with torch.no_grad(), quiet_divergence():
        log = loop.run(ctrl, horizon, q0=eps.q0, progress=progress)
    seconds = time.perf_counter() - t0
    summary = method_result(spec, scenario, panda, log, ctrl, eps, gps, seconds)
    return summary, loop.dt, loop.stepper


_WORKER: dict = {}


def _init_worker(shared: tuple, threads: int) -> None:
    """A worker process: its own robot, the GPs and episodes (``shared``, as
    :func:`evaluate_method`'s), one torch thread; Ctrl-C is the parent's to
    handle (it terminates the workers)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    _WORKER.update(panda=Panda(), args=shared, threads=threads)


def _worker_method(job: tuple[int, MethodSpec]):
    i, spec = job
    out = evaluate_method(
        _WORKER["panda"],
        spec,
        _WORKER["args"],
        progress=False,
        threads=_WORKER["threads"],
    )
    return i, out


def methods_in_workers(specs, workers, shared, progress):
    """Yield ``(index, (summary, dt, stepper))`` per method as worker processes
    finish them (spawned: no state shared with this process)."""
    import multiprocessing

    from tqdm import tqdm

    ctx = multiprocessing.get_context("spawn")
    cpus = os.cpu_count() or 1
    threads = max(1, cpus // workers)
    pool = ctx.Pool(workers, _init_worker, (shared, threads))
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
