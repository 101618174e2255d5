"""Dynamical systems and the capabilities they may declare."""

from torchcbf.systems.control_affine import ControlAffineSystem
from torchcbf.systems.double_integrator import DoubleIntegrator
from torchcbf.systems.protocols import SecondOrderSystem, SharedPassSystem, shared_terms

__all__ = [
    "ControlAffineSystem",
    "DoubleIntegrator",
    "SecondOrderSystem",
    "SharedPassSystem",
    "shared_terms",
]
