"""Section 4: the GP fast path (mean, mean and variance) against GPyTorch."""

from __future__ import annotations

from functools import partial

import gpytorch

from torchcbf.apps.benchmark.panda import panda_states
from torchcbf.apps.benchmark.sizes import BenchmarkSizes
from torchcbf.apps.benchmark.timing import adaptive, stats

__all__ = ["section_gp"]


def section_gp(sizes: BenchmarkSizes, ctx, gen, log) -> dict:
    panda, gp = ctx["panda"], ctx["gp"]

    def gpytorch_mean(x):
        with gpytorch.settings.skip_posterior_variances(True):
            return gp.posterior_gpytorch(x)[0]

    def rate(fn, x, n: int) -> dict:
        return stats(adaptive(partial(fn, x), sizes), batch=n)

    out = {}
    for n in sizes.gp_queries:
        log(f"gp: {n} query points")
        x = panda_states(panda, n, gen)
        res = {
            "mean": {
                "torchcbf": rate(gp.mean, x, n),
                "gpytorch": rate(gpytorch_mean, x, n),
            },
            "mean_variance": {
                "torchcbf": rate(gp.posterior, x, n),
                "gpytorch": rate(gp.posterior_gpytorch, x, n),
            },
        }
        for what in ("mean", "mean_variance"):
            r = res[what]
            r["gpytorch_over_torchcbf"] = (
                r["gpytorch"]["median_ms"] / r["torchcbf"]["median_ms"]
            )
        out[str(n)] = res
    return {
        "M": gp.M,
        "input_dim": gp.input_dim,
        "output_dim": gp.output_dim,
        "torchcbf": "DisturbanceGP.mean / .posterior (one shared Cholesky)",
        "gpytorch": "DisturbanceGP.posterior_gpytorch (exact Cholesky; mean-only "
        "with skip_posterior_variances)",
        "queries": out,
    }
