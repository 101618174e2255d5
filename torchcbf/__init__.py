"""torchcbf: learning-based safety-critical control in PyTorch (GP-P-HOCBF).

A GP learns the unknown disturbance with a deterministic error bound, HOCBF
chains are built by autograd, and a differentiable QP safety filter turns a
nominal command into a safe one.

The public names below are imported on first use (PEP 562): ``import torchcbf``
itself imports neither torch nor anything else heavy, so the command line prints
its help at once, and a program pays only for what it touches (the eager
filter never imports ``torch._dynamo`` or pytorch-kinematics; compiling,
exporting and the Panda's kinematic chain import them when they run).

Example:
    >>> import torchcbf as tc
    >>> tc.SafetyFilter.__name__
    'SafetyFilter'
    >>> tc.__version__
    '0.1.0'
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# Public name -> the module that defines it.
_NAMES: dict[str, str] = {
    "GPHOCBF": "torchcbf.methods",
    "GPPHOCBF": "torchcbf.methods",
    "GPRHOCBF": "torchcbf.methods",
    "HOCBF": "torchcbf.methods",
    "Barrier": "torchcbf.barriers",
    "BoundedExpEpsilon": "torchcbf.barriers",
    "ConstantEpsilon": "torchcbf.barriers",
    "ExpEpsilon": "torchcbf.barriers",
    "MonotoneSigmoidEpsilon": "torchcbf.barriers",
    "ISSfHOCBF": "torchcbf.methods",
    "JointLimitBarrier": "torchcbf.barriers",
    "SphereBarrier": "torchcbf.barriers",
    "method_from_name": "torchcbf.methods",
    "ClassK": "torchcbf.classk",
    "ConstraintMethod": "torchcbf.methods",
    "Controller": "torchcbf.controller",
    "ConstraintRows": "torchcbf.rows",
    "Linear": "torchcbf.classk",
    "ExportedFilter": "torchcbf.fastpath",
    "FilterInfo": "torchcbf.info",
    "SafetyFilter": "torchcbf.filter",
    "DisturbanceDataset": "torchcbf.gp",
    "DisturbanceGP": "torchcbf.gp",
    "disturbance_targets": "torchcbf.gp",
    "estimate_rkhs_bound": "torchcbf.gp",
    "QPSolution": "torchcbf.qp",
    "solve_cbf_qp": "torchcbf.qp",
    "ControlAffineSystem": "torchcbf.systems",
}

# Subpackages reachable as attributes (``tc.robots.Panda``, ``tc.barriers.Epsilon``)
# without importing them first, as when this file imported them eagerly.
_SUBMODULES = frozenset(
    {
        "barriers",
        "classk",
        "controller",
        "dynamics",
        "envs",
        "errors",
        "experiments",
        "fastpath",
        "filter",
        "gp",
        "info",
        "methods",
        "qp",
        "robots",
        "rows",
        "sim",
        "systems",
    }
)

__all__ = sorted([*_NAMES, "__version__", "errors", "robots", "sim"])


def __getattr__(name: str):
    """Import a public name or subpackage the first time it is asked for."""
    if name in _NAMES:
        value = getattr(importlib.import_module(_NAMES[name]), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__) | _SUBMODULES)
