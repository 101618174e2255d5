"""Env-steps per second of the filtered vector environment (the benchmark's row)."""

from __future__ import annotations

import time

import numpy as np

__all__ = ["measure_vector_throughput"]


def measure_vector_throughput(
    n_envs: int,
    steps: int,
    *,
    frame_skip: int = 1,
    filtered: bool = True,
    export: bool = False,
    package_path=None,
    gp=None,
    warmup: int = 3,
    seed: int = 0,
) -> float:
    """Env-steps/s of :class:`~torchcbf.envs.PandaObstacleVectorEnv` with ``n_envs``
    sub-environments under random actions.

    An env-step is one sub-environment's ``step``: ``frame_skip`` MuJoCo steps
    of 1 ms, each with one nominal and (``filtered``) one
    :class:`~torchcbf.envs.SafetyFilterWrapper` filter call (default
    ``frame_skip=1``: one physics step and one filter call per env-step;
    physics steps/s are env-steps/s times ``frame_skip``). ``export``: the
    wrapper's substep compiled as one library (``SafetyFilterWrapper(export=
    True, package_path=...)``; the export is not timed). ``warmup`` steps
    are run first and not timed. ``gp``: default :func:`~torchcbf.envs.sampled_gp`
    (no simulation needed; the cost per step does not depend on which GP of
    ``M`` points it is).

    Returns:
        ``n_envs · steps / seconds`` over the timed ``steps`` vector steps.

    Example:
        >>> from torchcbf.envs import measure_vector_throughput
        >>> measure_vector_throughput(2, 3, warmup=1) > 0
        True
    """
    from torchcbf.envs.env import PandaObstacleVectorEnv
    from torchcbf.envs.gp import sampled_gp
    from torchcbf.envs.wrapper import SafetyFilterWrapper

    gp = sampled_gp(n_points=400) if gp is None else gp
    envs = PandaObstacleVectorEnv(n_envs, gp=gp, frame_skip=frame_skip)
    if filtered:
        envs = SafetyFilterWrapper(envs, export=export, package_path=package_path)
    envs.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (warmup + steps, n_envs, 7)).astype(np.float32)
    for k in range(warmup):
        envs.step(actions[k])
    start = time.perf_counter()
    for k in range(warmup, warmup + steps):
        envs.step(actions[k])
    return n_envs * steps / (time.perf_counter() - start)
