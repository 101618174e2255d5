"""Barriers, the autograd HOCBF chain, ε functions and the constraint methods."""

from torchcbf.barriers.barrier import Barrier, as_barrier
from torchcbf.barriers.chain import (
    ChainResult,
    ChainShrink,
    check_fast_structure,
    fast_chain_applies,
    hocbf_chain,
)
from torchcbf.barriers.epsilon import (
    BoundedExpEpsilon,
    ConstantEpsilon,
    Epsilon,
    ExpEpsilon,
    MonotoneSigmoidEpsilon,
    as_epsilon,
)
from torchcbf.barriers.methods import (
    GPHOCBF,
    GPPHOCBF,
    GPRHOCBF,
    HOCBF,
    METHOD_NAMES,
    ConstraintMethod,
    ISSfHOCBF,
    method_from_name,
    normalise_rows,
)
from torchcbf.barriers.sphere import (
    JointLimitBarrier,
    SphereBarrier,
    joint_limit_barriers,
)

__all__ = [
    "Barrier",
    "as_barrier",
    "SphereBarrier",
    "JointLimitBarrier",
    "joint_limit_barriers",
    "ChainResult",
    "ChainShrink",
    "hocbf_chain",
    "fast_chain_applies",
    "check_fast_structure",
    "Epsilon",
    "ConstantEpsilon",
    "ExpEpsilon",
    "BoundedExpEpsilon",
    "MonotoneSigmoidEpsilon",
    "as_epsilon",
    "ConstraintMethod",
    "HOCBF",
    "GPHOCBF",
    "GPRHOCBF",
    "ISSfHOCBF",
    "GPPHOCBF",
    "METHOD_NAMES",
    "method_from_name",
    "normalise_rows",
]
