"""The RL section: env-steps/s of the Gymnasium vector environment
(:class:`~torchcbf.envs.PandaObstacleVectorEnv`) with and without the
:class:`~torchcbf.envs.SafetyFilterWrapper`, under random actions.

Needs the ``[rl]`` extra; without it the section says so instead of timing."""

from __future__ import annotations

import os
import statistics
import tempfile
from pathlib import Path

from torchcbf.apps.benchmark.realtime import CACHE_ENV
from torchcbf.apps.benchmark.sizes import BenchmarkSizes

__all__ = ["RL_TARGET_ENV_STEPS_PER_S", "section_rl"]

#: the issue's target for the filtered vector environment at N = 256
RL_TARGET_ENV_STEPS_PER_S = 50_000.0
#: each row is timed this many times, the rows interleaved; the median counts
ROUNDS = 3


def section_rl(sizes: BenchmarkSizes, ctx, log) -> dict:
    """The section (``ctx``: unused; the environments draw their own GP of
    the same size, :func:`~torchcbf.envs.sampled_gp`). With
    ``sizes.exported`` the filtered row is also timed with the wrapper's
    substep exported (``export=True``; its package kept in
    ``$TORCHCBF_EXPORT_CACHE`` when set, else in a temporary directory), and
    the verdict is that row's. Each row is the median of :data:`ROUNDS`
    interleaved runs (all kept in ``<row>_rounds``)."""
    try:
        from torchcbf.envs import measure_vector_throughput
    except ImportError as e:  # gymnasium missing: the [rl] extra
        return {"skipped": f'needs the [rl] extra (pip install -e ".[rl]"): {e}'}
    n = max(sizes.sim_envs)
    steps = max(1, round(sizes.sim_horizon / 1e-3))  # the closed loop's steps
    out = {
        "n_envs": n,
        "vector_steps_timed": steps,
        "what": "PandaObstacleVectorEnv, random actions, one MuJoCo step (1 ms) and "
        "one nominal per env-step; filtered: SafetyFilterWrapper's default filter "
        "(GP-P-HOCBF, bounded epsilon, 400-point GP) at every step; exported: "
        "SafetyFilterWrapper(export=True), the substep as one AOTInductor library",
        "target_env_steps_per_s": RL_TARGET_ENV_STEPS_PER_S,
    }
    rows = [("filtered", dict(filtered=True)), ("unfiltered", dict(filtered=False))]
    with tempfile.TemporaryDirectory() as tmp:
        if sizes.exported:
            cache = Path(os.environ.get(CACHE_ENV) or tmp)
            cache.mkdir(parents=True, exist_ok=True)
            package = cache / f"rl_substep_N{n}.pt2"
            rows.insert(0, ("exported", dict(export=True, package_path=package)))
        rates: dict[str, list[float]] = {name: [] for name, _ in rows}
        for k in range(ROUNDS):  # interleaved: the host's speed drifts
            for name, options in rows:
                log(f"rl: vector env, N = {n}, {name} ({k + 1}/{ROUNDS})")
                rates[name].append(measure_vector_throughput(n, steps, **options))
    for name, values in rates.items():
        out[f"{name}_env_steps_per_s"] = statistics.median(values)
        out[f"{name}_rounds"] = values
    best = out.get("exported_env_steps_per_s", out["filtered_env_steps_per_s"])
    out["met"] = best >= RL_TARGET_ENV_STEPS_PER_S
    return out
