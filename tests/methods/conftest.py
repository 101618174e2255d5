"""Fixtures of the methods' tests."""

import pytest
from integrators import K1, P_LIM, C, integrator_states


@pytest.fixture
def di(toys):
    """The double integrator, states `(3, 4, 2)` and the closed-form chain:
    ``(system, x, p, v, h, ψ_1, μ)``."""
    sys = toys.Integrator1D(2)
    x = integrator_states(2)
    p, v = x[..., 0], x[..., 1]
    h = C * (p - P_LIM)
    psi1 = C * v + K1 * h
    return sys, x, p, v, h, psi1, toys.stub_mean(x)
