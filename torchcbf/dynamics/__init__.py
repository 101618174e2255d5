"""Rigid-body dynamics in torch."""

from torchcbf.dynamics.rigid_body import RigidBodyDynamics

__all__ = ["RigidBodyDynamics"]
