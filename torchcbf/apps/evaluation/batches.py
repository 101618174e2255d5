"""The evaluation's unit of work: one method over one batch of episodes.

A method's episodes run as one batch of MuJoCo environments by default (the
whole evaluation's episodes); with ``chunk`` they are split per GP group into
consecutive batches of at most ``chunk`` episodes, each keyed by ``(method,
group, chunk index)``. The local run and the Ray run execute the very same
batches (:func:`plan_batches`, :func:`run_batch`) and merge them the same way
(:func:`merge_batches`), so their per-episode numbers are equal exactly.

Why the partition is part of the experiment (like the seed), not a detail of
the executor: torch's vectorised CPU kernels treat a batch's trailing
``B mod 16`` rows (and rows moved by a stopped environment) through another
code path, so the same episode in another batch differs in the last bits
(measured: ``M(q)`` by 9e-16), and the closed loop carries that on. Results
are bit-reproducible for the same seed *and* partition, on any executor.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import torch

from torchcbf.apps.evaluation.results import episode_measures, method_summary
from torchcbf.errors import ConfigurationError
from torchcbf.experiments.config import MethodSpec
from torchcbf.experiments.episodes import (
    Episodes,
    EvaluationController,
    quiet_divergence,
)
from torchcbf.robots import Panda
from torchcbf.sim import MujocoLoop

__all__ = ["Batch", "merge_batches", "plan_batches", "run_batch"]


@dataclass(frozen=True)
class Batch:
    """Episodes ``start .. stop - 1`` of method ``method`` (an index into the
    study's methods), run as one batch.

    ``group`` is the GP group the batch lies in (``None``: all episodes, every
    group) and ``chunk`` its index within the group; ``key`` identifies the
    batch's result, so that a retried or resumed batch replaces its earlier
    result rather than adding to it.

    Example:
        >>> import torch
        >>> from torchcbf.apps.evaluation.batches import plan_batches
        >>> group = torch.tensor([0, 0, 0, 1, 1])
        >>> [b.key for b in plan_batches(1, group, None)]
        [(0, None, 0)]
        >>> [(b.key, b.start, b.stop) for b in plan_batches(1, group, 2)]
        [((0, 0, 0), 0, 2), ((0, 0, 1), 2, 3), ((0, 1, 0), 3, 5)]
    """

    method: int
    group: int | None
    chunk: int
    start: int
    stop: int

    @property
    def key(self) -> tuple[int, int | None, int]:
        return (self.method, self.group, self.chunk)

    @property
    def name(self) -> str:
        """A file-name-safe form of the key."""
        g = "all" if self.group is None else f"g{self.group}"
        return f"m{self.method}-{g}-c{self.chunk}"


def _group_ranges(group: torch.Tensor) -> list[tuple[int, int, int]]:
    """``(g, start, stop)`` of each GP group (groups are contiguous)."""
    out = []
    values = group.tolist()
    start = 0
    for i in range(1, len(values) + 1):
        if i == len(values) or values[i] != values[start]:
            out.append((values[start], start, i))
            start = i
    if len({g for g, _, _ in out}) != len(out):
        raise ConfigurationError("expected each GP group's episodes contiguous")
    return out


def plan_batches(n_methods: int, group: torch.Tensor, chunk: int | None) -> list[Batch]:
    """Every method's batches: one over all episodes (``chunk=None``), or per
    GP group consecutive batches of at most ``chunk`` episodes."""
    if chunk is not None and (isinstance(chunk, bool) or int(chunk) < 1):
        raise ConfigurationError(f"expected `chunk` >= 1 or None, got {chunk!r}")
    n = int(group.shape[0])
    out = []
    for m in range(n_methods):
        if chunk is None:
            out.append(Batch(m, None, 0, 0, n))
            continue
        for g, a, b in _group_ranges(group):
            for c in range(math.ceil((b - a) / chunk)):
                out.append(Batch(m, g, c, a + c * chunk, min(b, a + (c + 1) * chunk)))
    return out


def _sub_episodes(eps: Episodes, start: int, stop: int) -> Episodes:
    if start == 0 and stop == len(eps):
        return eps
    return Episodes(
        eps.center[start:stop],
        eps.scale[start:stop],
        eps.q0[start:stop],
        eps.group[start:stop],
        eps.gp_scale[start:stop],
    )


def run_batch(
    panda: Panda,
    spec: MethodSpec,
    shared: tuple,
    batch: Batch,
    *,
    progress: bool = False,
    threads: int | None = None,
) -> dict:
    """One method over one batch of episodes: the batch's
    :func:`~torchcbf.apps.evaluation.results.episode_measures` (faults with
    the evaluation's episode indices) and its timings, all JSON-able.

    ``shared``: ``(scenario, gps, episodes, fault_episodes, horizon, stepper)``
    of the whole evaluation."""
    scenario, gps, eps, faults, horizon, stepper = shared
    a, b = batch.start, batch.stop
    sub = _sub_episodes(eps, a, b)
    t0 = time.perf_counter()
    ctrl = EvaluationController(
        panda,
        scenario,
        spec,
        gps,
        sub,
        fault_episodes=[i - a for i in faults if a <= i < b],
        fault_time=horizon / 2,
    )
    loop = MujocoLoop(
        panda, len(sub), disturbance_scale=sub.scale, stepper=stepper, threads=threads
    )
    with torch.no_grad(), quiet_divergence():
        log = loop.run(ctrl, horizon, q0=sub.q0, progress=progress)
    seconds = time.perf_counter() - t0
    measures = episode_measures(scenario, panda, log, ctrl, sub, gps)
    for f in measures["faults"]:
        f["episode"] += a
    return {
        "key": list(batch.key),
        "start": a,
        "stop": b,
        "measures": measures,
        "dt": loop.dt,
        "stepper": loop.stepper,
        "seconds": seconds,
        "filter_seconds": ctrl.filter_seconds,
        "steps": ctrl.step,
    }


def _check_cover(parts: Sequence[dict], n_episodes: int) -> None:
    """Each episode in exactly one part (none lost, none counted twice)."""
    at = 0
    for p in parts:
        if p["start"] != at:
            raise ConfigurationError(
                f"batches do not cover the episodes once: episode {at} expected, "
                f"a batch starts at {p['start']}"
            )
        at = p["stop"]
    if at != n_episodes:
        raise ConfigurationError(
            f"batches cover episodes 0..{at - 1}, expected 0..{n_episodes - 1}"
        )


def merge_batches(
    spec: MethodSpec, scenario, parts: Iterable[dict], n_episodes: int
) -> tuple[dict, float, str]:
    """One method's summary from its batches' :func:`run_batch` results:
    ``(summary, dt, stepper)``, as one run over all episodes would give.

    ``seconds`` is the batches' summed run time, ``filter_ms_per_step`` their
    summed filter time per control step.

    Raises:
        ConfigurationError: the batches do not cover every episode exactly once.
    """
    parts = sorted(parts, key=lambda p: p["start"])
    _check_cover(parts, n_episodes)
    measures = {
        k: [v for p in parts for v in p["measures"][k]] for k in parts[0]["measures"]
    }
    steps = max(p["steps"] for p in parts)
    filter_ms = 1e3 * sum(p["filter_seconds"] for p in parts) / max(steps, 1)
    seconds = sum(p["seconds"] for p in parts)
    summary = method_summary(spec, scenario, measures, seconds, filter_ms)
    steppers = sorted({p["stepper"] for p in parts})
    return summary, parts[0]["dt"], "+".join(steppers)
