"""Differentiable CBF-QP solvers: an exact dual solver and a checked qpth backend."""

from torchcbf.qp.solve import BACKENDS, QPSolution, solve_cbf_qp

__all__ = ["BACKENDS", "QPSolution", "solve_cbf_qp"]
