"""The methods the Monte-Carlo evaluation can run, by the names ``--methods`` takes.

A module of its own, free of torch, so that the command line can list and check
the names without importing the evaluation (which takes seconds).
"""

from __future__ import annotations

from torchcbf.experiments.config import MethodSpec

__all__ = ["DEFAULT_METHODS", "EVALUATION_METHODS"]

EVALUATION_METHODS: dict[str, MethodSpec] = {
    "nominal": MethodSpec("nominal", "nominal"),
    "hocbf": MethodSpec("hocbf", "hocbf"),
    "gp-hocbf": MethodSpec("gp-hocbf", "gp-hocbf"),
    "gp-rhocbf": MethodSpec("gp-rhocbf", "gp-rhocbf"),
    "issf-hocbf": MethodSpec("issf-hocbf", "issf-hocbf"),
    "gp-p-hocbf-lam0": MethodSpec(
        "gp-p-hocbf-lam0", "gp-p-hocbf", lam=0.0, shrink_order=1
    ),
    "gp-p-hocbf-bounded": MethodSpec(
        "gp-p-hocbf-bounded",
        "gp-p-hocbf",
        lam=100.0,
        shrink_order=1,
        epsilon="bounded-exp",
        eps_min=0.1,
    ),
    # ε(ψ) and gains learned by `torchcbf tune`; needs --params DIR/tuned.pt
    "gp-p-hocbf-tuned": MethodSpec("gp-p-hocbf-tuned", "gp-p-hocbf", shrink_order=1),
}
DEFAULT_METHODS = ("hocbf", "gp-p-hocbf-lam0", "gp-p-hocbf-bounded", "gp-rhocbf")
