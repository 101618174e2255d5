"""Barriers, the HOCBF chain and the ε functions (the constraint methods built on
them are in :mod:`torchcbf.methods`)."""

from torchcbf.barriers.barrier import Barrier, as_barrier
from torchcbf.barriers.cell import CellBarrier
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
from torchcbf.barriers.joint_limits import JointLimitBarrier, joint_limit_barriers
from torchcbf.barriers.sphere import SphereBarrier

__all__ = [
    "Barrier",
    "as_barrier",
    "SphereBarrier",
    "CellBarrier",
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
]
