"""The autograd chain on the Panda sphere barrier against central differences."""

from __future__ import annotations

import pytest
import torch

import torchcbf.barriers as tb
import torchcbf.methods as tm
from torchcbf import robots
from torchcbf.classk import Linear

CENTER, RADIUS, K1 = (0.295, 0.038, 0.458), 0.02, 5.0
# Fourth-order central differences, nested twice (ψ_1 and then its derivative):
# truncation ~τ⁴ and rounding ~1e-16/τ² meet near 1e-10 at τ = 1e-3 (the
# second-order stencil at its best step, 1e-4, stays near 2e-8).
N_STATES, TAU = 100, 1e-3
# The README's Panda chain agreement (1e-8 relative) with a margin; measured 3e-10.
FD_TOL = 2e-8


@pytest.fixture(scope="module")
def panda():
    return robots.Panda()


@pytest.fixture(scope="module")
def states(panda, toys):
    return toys.random_panda_states(panda, N_STATES, seed=7)


def _d(fn, x, d):
    """Fourth-order central difference of ``fn`` at ``x`` along ``d``."""
    return (
        -fn(x + 2 * TAU * d)
        + 8 * fn(x + TAU * d)
        - 8 * fn(x - TAU * d)
        + fn(x - 2 * TAU * d)
    ) / (12 * TAU)


def _psi1_fd(h, sys, x):
    """``ψ_1 = L_f h + k_1 h`` with ``L_f h`` a central difference along ``f``."""
    return _d(h, x, sys.f(x)) + K1 * h(x)


def _directional(fn, x, dirs):
    """Central differences of ``fn`` at ``x`` `(B, n)` along ``dirs`` `(B, k, n)`."""
    B, k, n = dirs.shape
    xs = x.unsqueeze(1).expand(B, k, n).reshape(-1, n)
    return _d(fn, xs, dirs.reshape(-1, n)).reshape(B, k)


def test_chain_matches_finite_differences(panda, states, assert_close):
    h = tb.SphereBarrier(panda, CENTER, RADIUS)
    x = states
    with torch.no_grad():
        c = tb.hocbf_chain(h, panda, (Linear(K1), Linear(10.0)), x, check=True)
        psi1 = _psi1_fd(h, panda, x)
        fn = lambda y: _psi1_fd(h, panda, y)  # noqa: E731
        eye = torch.eye(14, dtype=x.dtype).expand(len(x), 14, 14)
        grad = _directional(fn, x, eye)
        lie_f = _directional(fn, x, panda.f(x).unsqueeze(1))[:, 0]
        lie_g = _directional(fn, x, panda.g(x).transpose(-1, -2))
    assert_close(c.psi[:, 0], h(x), "exact")
    assert_close(c.psi[:, 1], psi1, FD_TOL, rel=True)
    assert_close(c.grad, grad, FD_TOL, rel=True)
    assert_close(c.lie_f, lie_f, FD_TOL, rel=True)
    assert_close(c.lie_g, lie_g, FD_TOL, rel=True)
    assert_close(c.grad_D, c.grad[:, 7:], "exact")


class _StubGP:
    def mean(self, x):
        return 0.2 * torch.tanh(x[..., 7:])


def test_gpphocbf_batched_equals_loop(panda, states, assert_close):
    h = tb.SphereBarrier(panda, CENTER, RADIUS)
    m = tm.GPPHOCBF(h, panda, _StubGP(), (5.0, 10.0), 3.56, tb.ExpEpsilon(1.0, 10.0))
    x = states[:6].reshape(2, 3, 14)
    A, b, diag, _ = m.constraints(x)
    assert A.shape == (2, 3, 1, 7) and b.shape == (2, 3, 1)
    for i in range(2):
        for j in range(3):
            Ai, bi, di, _ = m.constraints(x[i, j])
            assert_close(Ai, A[i, j], "exact")
            assert_close(bi, b[i, j], "exact", rel=True)
            assert_close(di.h_star, diag.h_star[i, j], "exact")
