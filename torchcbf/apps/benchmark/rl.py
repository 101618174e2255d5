"""The RL section: env-steps/s of the Gymnasium vector environment
(:class:`~torchcbf.envs.PandaObstacleVectorEnv`) with and without the
:class:`~torchcbf.envs.SafetyFilterWrapper`, under random actions.

Needs the ``[rl]`` extra; without it the section says so instead of timing."""

from __future__ import annotations

from torchcbf.apps.benchmark.sizes import BenchmarkSizes

__all__ = ["RL_TARGET_ENV_STEPS_PER_S", "section_rl"]

#: the issue's target for the filtered vector environment at N = 256
RL_TARGET_ENV_STEPS_PER_S = 50_000.0


def section_rl(sizes: BenchmarkSizes, ctx, log) -> dict:
    """The section (``ctx``: unused; the environments draw their own GP of
    the same size, :func:`~torchcbf.envs.sampled_gp`)."""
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
        "(GP-P-HOCBF, bounded epsilon, 400-point GP) at every step",
        "target_env_steps_per_s": RL_TARGET_ENV_STEPS_PER_S,
    }
    for name, filtered in (("filtered", True), ("unfiltered", False)):
        log(f"rl: vector env, N = {n}, {name}")
        out[f"{name}_env_steps_per_s"] = measure_vector_throughput(
            n, steps, filtered=filtered
        )
    out["met"] = out["filtered_env_steps_per_s"] >= RL_TARGET_ENV_STEPS_PER_S
    return out
