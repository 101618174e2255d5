"""torchcbf: learning-based safety-critical control in PyTorch (GP-P-HOCBF).

A GP learns the unknown disturbance with a deterministic error bound, HOCBF
chains are built by autograd, and a differentiable QP safety filter turns a
nominal command into a safe one.
"""

from torchcbf import errors, robots, sim
from torchcbf.barriers import (
    GPHOCBF,
    GPPHOCBF,
    GPRHOCBF,
    HOCBF,
    Barrier,
    BoundedExpEpsilon,
    ConstantEpsilon,
    ExpEpsilon,
    ISSfHOCBF,
    JointLimitBarrier,
    SphereBarrier,
    method_from_name,
)
from torchcbf.classk import ClassK, Linear
from torchcbf.export import ExportedFilter
from torchcbf.filter import FilterInfo, SafetyFilter
from torchcbf.gp import (
    DisturbanceDataset,
    DisturbanceGP,
    disturbance_targets,
    estimate_rkhs_bound,
)
from torchcbf.qp import QPSolution, solve_cbf_qp
from torchcbf.systems import ControlAffineSystem

__version__ = "0.1.0"

__all__ = [
    "GPHOCBF",
    "GPPHOCBF",
    "GPRHOCBF",
    "HOCBF",
    "Barrier",
    "BoundedExpEpsilon",
    "ClassK",
    "ConstantEpsilon",
    "ControlAffineSystem",
    "DisturbanceDataset",
    "DisturbanceGP",
    "ExpEpsilon",
    "ExportedFilter",
    "FilterInfo",
    "ISSfHOCBF",
    "JointLimitBarrier",
    "Linear",
    "QPSolution",
    "SafetyFilter",
    "SphereBarrier",
    "__version__",
    "disturbance_targets",
    "errors",
    "estimate_rkhs_bound",
    "method_from_name",
    "robots",
    "sim",
    "solve_cbf_qp",
]
