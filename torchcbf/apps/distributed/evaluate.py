"""``torchcbf evaluate --ray``: the evaluation's stages as Ray tasks.

The driver (this process) checks the GP collection cache in the output
directory, submits the missing collections (one task), the GP fits (one task
per group) and, once a study's GPs are in, its batches (one task per
``(method, group, chunk)``, retried on a worker's death). Each finished batch
is written at once (``batches/``); a method's summary is merged from its
batches when the last one lands and ``evaluation.json`` is rewritten, as the
local run rewrites it after each method. Several studies (a sweep's cells)
share one pass: their GP stages are deduplicated and all their batches are in
flight together.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import time
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchcbf._validation import ensure_writable_dir
from torchcbf.apps.distributed import tasks
from torchcbf.apps.distributed.cluster import cluster, require_ray
from torchcbf.apps.distributed.store import BatchStore, fingerprint
from torchcbf.apps.evaluation.batches import Batch, merge_batches, plan_batches
from torchcbf.apps.evaluation.study import (
    Study,
    checked_study,
    gp_record,
    initial_result,
    record_method,
)
from torchcbf.experiments import randomisation as rnd
from torchcbf.experiments.records import recorded_run, write_json

__all__ = ["evaluate_studies", "run_ray_evaluation"]


@dataclass
class _Run:
    """One study in flight: where it writes, its result and its batches."""

    study: Study
    out: Path
    result: dict
    start: float
    batches: list[Batch] = field(default_factory=list)
    store: BatchStore | None = None
    done: dict[int, dict] = field(default_factory=dict)
    task_seconds: list[float] = field(default_factory=list)
    result_bytes: list[int] = field(default_factory=list)
    gp_key: str = ""


def _gp_key(study: Study, cache_dir: Path) -> str:
    """Studies with equal keys have the very same GPs (fitted once)."""
    return json.dumps(
        {
            "scenario": dataclasses.asdict(study.scenario),
            "randomisation": dataclasses.asdict(study.randomisation),
            "seed": study.seed,
            "groups": study.gp_seeds,
            "horizon": study.explore_horizon,
            "variations": study.variations,
            "stepper": study.stepper,
            "cache": str(cache_dir),
        },
        sort_keys=True,
        default=str,
    )


def _submit_gps(study: Study, cache_dir: Path, ray):
    """The fits of the study's groups (object refs), and the collections to
    save in the cache once they are in ``(path, key, ref)``.

    The groups without a cached collection are collected in ONE task, the
    very batch :func:`~torchcbf.experiments.randomisation.fit_gps` steps:
    collected one group at a time they would differ in the last bits (see
    :mod:`~torchcbf.apps.evaluation.batches`), and the cache would then hold
    data a local run would not have collected."""
    scales = study.gp_scales().tolist()
    configs = [
        rnd.group_config(study.scenario, c, study.seed + g)
        for g, c in enumerate(scales)
    ]
    paths = [
        rnd.cache_path(
            cfg, study.randomisation, study.variations, study.explore_horizon, cache_dir
        )
        for cfg in configs
    ]
    refs, cached = {}, set()
    for g, (path, key) in enumerate(paths):
        saved = rnd.load_cached(path, key)
        if saved is not None:
            refs[g] = ray.put(saved)
            cached.add(g)
    missing = [g for g in range(len(configs)) if g not in cached]
    to_save = []
    if missing:
        collect = tasks.remote(tasks.collect_task, num_returns=len(missing))
        out = collect.remote(
            [configs[g] for g in missing],
            study.randomisation,
            study.explore_horizon,
            study.variations,
            study.stepper,
            study.seed,
        )
        out = [out] if len(missing) == 1 else list(out)
        for g, ref in zip(missing, out, strict=True):
            refs[g] = ref
            to_save.append((*paths[g], ref))
    fit = tasks.remote(tasks.fit_task)
    fits = [
        fit.remote(cfg, refs[g], g in cached, study.seed)
        for g, cfg in enumerate(configs)
    ]
    return fits, to_save


def _save_collections(to_save, ray) -> None:
    """The fresh collections into the cache, as fit_gps saves them."""
    for path, key, ref in to_save:
        if path is not None and not path.exists():
            x, u, xn, dt = ray.get(ref)
            torch.save({"key": key, "x": x, "u": u, "x_next": xn, "dt": dt}, path)


def _start_batches(run: _Run, models, ray, *, resume, batch_fn, max_retries):
    """The study's GPs are in: record them, draw the episodes and submit the
    batches not already finished; returns ``{ref: batch}``."""
    study, result = run.study, run.result
    result["timings"]["gp_seconds"] = time.perf_counter() - run.start
    result["timings"]["gp_transitions_cached"] = all(m.cached for m in models)
    eps = rnd.draw_episodes(
        study.episodes,
        study.gp_seeds,
        study.scenario,
        study.randomisation,
        seed=study.seed,
    )
    result["gps"].extend(gp_record(m, eps, g) for g, m in enumerate(models))
    gps = [(m.gp, m.eta_bar) for m in models]
    shared = (study.scenario, gps, eps, study.faults, study.horizon, study.stepper)
    result["timings"]["ray"] = {"shared_object_bytes": len(pickle.dumps(shared))}
    shared_ref = ray.put(shared)  # once: every batch task reads the same object
    run.batches = plan_batches(len(study.specs), eps.group, study.chunk)
    specs = [dataclasses.asdict(s) for s in study.specs]
    run.store = BatchStore(
        run.out / "batches",
        fingerprint=fingerprint(result["settings"], result["gps"], specs),
    )
    if resume:
        run.store.load()
    write_json(run.out / "evaluation.json", result)
    task = tasks.remote(tasks.batch_task, max_retries=max_retries)
    pending = {}
    for b in run.batches:
        if not run.store.has(b):
            ref = task.remote(
                study.specs[b.method], shared_ref, b, study.seed, batch_fn
            )
            pending[ref] = b
    for m in range(len(study.specs)):
        _maybe_finish_method(run, m)  # a resumed method may be complete already
    return pending


def _maybe_finish_method(run: _Run, m: int) -> None:
    """All of method ``m``'s batches in: merge them and record the method."""
    n_batches = sum(b.method == m for b in run.batches)
    parts = run.store.parts(m)
    if m in run.done or len(parts) < n_batches:
        return
    spec, study = run.study.specs[m], run.study
    summary, dt, stepper = merge_batches(spec, study.scenario, parts, study.episodes)
    run.done[m] = summary
    record_method(study, run.result, run.done, dt, stepper, run.out, run.start)


def _collect(runs, pending: dict, ray, progress: bool) -> None:
    """Take the batches as they finish (``pending``: ref -> (run, batch)),
    until none is left."""
    from tqdm.auto import tqdm

    total = sum(len(r.batches) for r in runs)
    bar = tqdm(total=total, initial=total - len(pending), disable=not progress)
    bar.set_description("batches")
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                run, batch = pending.pop(ref)
                part = ray.get(ref)
                run.task_seconds.append(part["seconds"])
                run.result_bytes.append(len(pickle.dumps(part)))
                run.store.put(batch, part)  # replaces any earlier try
                _maybe_finish_method(run, batch.method)
                bar.update(1)
    except BaseException:
        for ref in pending:  # Ctrl-C: stop the cluster's work on this run
            ray.cancel(ref, force=True)
        raise
    finally:
        bar.close()


def _task_sizes(run: _Run) -> dict:
    s = sorted(run.task_seconds)
    sizes = {
        "batches": len(run.batches),
        "batches_run": len(s),
        "batch_seconds_sum": sum(s),
        "batch_seconds_max": s[-1] if s else None,
        "batch_seconds_median": s[len(s) // 2] if s else None,
        "batch_result_bytes_mean": (
            sum(run.result_bytes) / len(run.result_bytes) if run.result_bytes else None
        ),
    }
    run.result["timings"]["ray"].update(sizes)
    return sizes


def evaluate_studies(
    studies: Sequence[tuple[Study, Path]],
    *,
    resume: bool = False,
    batch_fn=None,
    max_retries: int = 3,
    progress: bool = False,
) -> list[dict]:
    """Run ``(study, out_dir)`` pairs on the connected Ray cluster; each
    writes its ``evaluation.json``, ``min_h.png`` and ``batches/``. Returns
    the results in order.

    ``resume``: reuse the batches a previous run of the same settings left in
    ``out_dir/batches``. ``batch_fn``: the function a worker runs per batch
    (default :func:`~torchcbf.apps.evaluation.batches.run_batch`; a test
    wraps it to kill a worker). ``max_retries``: retries of a batch whose
    worker died."""
    ray = require_ray()
    runs = []
    for study, out in studies:
        result = initial_result(study)
        result["settings"]["ray"] = {
            "cluster_cpus": ray.cluster_resources().get("CPU"),
            "max_retries": max_retries,
        }
        runs.append(_Run(study, out, result, time.perf_counter()))
    with ExitStack() as stack:
        for run in runs:
            stack.enter_context(
                recorded_run(run.out / "evaluation.json", run.result, run.start)
            )
        gp_refs: dict[str, tuple] = {}
        for run in runs:  # every GP stage submitted before any is waited on
            cache = run.study.cache_dir or run.out
            key = _gp_key(run.study, cache)
            if key not in gp_refs:
                gp_refs[key] = _submit_gps(run.study, cache, ray)
            run.gp_key = key
        pending = {}
        for run in runs:
            fits, to_save = gp_refs[run.gp_key]
            models = ray.get(fits)
            _save_collections(to_save, ray)
            started = _start_batches(
                run,
                models,
                ray,
                resume=resume,
                batch_fn=batch_fn,
                max_retries=max_retries,
            )
            pending.update({ref: (run, b) for ref, b in started.items()})
        _collect(runs, pending, ray, progress)
        for run in runs:
            _task_sizes(run)
    return [r.result for r in runs]


def run_ray_evaluation(
    out_dir: str | Path,
    *,
    address: str | None = None,
    resume: bool = False,
    batch_fn=None,
    max_retries: int = 3,
    num_cpus: int | None = None,
    ship_code: bool = False,
    **evaluation,
) -> dict:
    """:func:`~torchcbf.apps.evaluation.run_evaluation` on Ray: the same
    ``evaluation.json`` (plus ``settings.ray`` and ``timings.ray``, the task
    sizes) and ``min_h.png``, the same per-episode numbers for the same seed
    and ``chunk``.

    Args:
        out_dir: output directory (its GP collection cache is used and filled).
        address: ``"local"``, ``"auto"``, ``"HOST:PORT"`` or ``None`` (this
            process's connection), see
            :func:`~torchcbf.apps.distributed.cluster.cluster`.
        resume, batch_fn, max_retries: see :func:`evaluate_studies`.
        num_cpus, ship_code: see :func:`~torchcbf.apps.distributed.cluster.cluster`.
        **evaluation: the arguments of ``run_evaluation`` (``workers`` is
            recorded but the cluster decides the parallelism).

    Example:
        >>> from torchcbf.apps.distributed import run_ray_evaluation
        >>> r = run_ray_evaluation("out", address="local", episodes=100,
        ...                        chunk=25)  # doctest: +SKIP
    """
    study = checked_study(
        variations=evaluation.pop("collection_variations", rnd.COLLECTION_VARIATIONS),
        **evaluation,
    )
    out = ensure_writable_dir(out_dir, "out_dir")
    with cluster(address, num_cpus=num_cpus, ship_code=ship_code):
        (result,) = evaluate_studies(
            [(study, out)],
            resume=resume,
            batch_fn=batch_fn,
            max_retries=max_retries,
            progress=study.progress,
        )
    return result
