"""Dynamical systems."""

from torchcbf.systems.control_affine import ControlAffineSystem

__all__ = ["ControlAffineSystem"]
