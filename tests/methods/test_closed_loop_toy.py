"""Closed-loop safety on a 2-D double integrator with an RKHS disturbance.

``x = [p (2), v (2)]``, ``p'' = u + δ(x)`` with ``δ_i(x) = Σ_j c_ij k(x, z_j)`` (SE
kernel, ``l = 1``), so ``‖δ_i‖_H = sqrt(c_iᵀ K_zz c_i)`` is known exactly. A plain
Cholesky GP gives ``μ`` and the deterministic bound (docs/method.md); ``η̄`` is the max of
``η`` over a grid of a box that holds the visited states. The nominal PD drives the
point through a disc; the QP with one row is solved in closed form.
"""

from __future__ import annotations

import itertools

import torch

import torchcbf.barriers as tb
import torchcbf.methods as tm

P0, R = torch.tensor([2.0, 0.0], dtype=torch.float64), 0.5
GOAL = torch.tensor([4.0, 0.0], dtype=torch.float64)
Z = torch.tensor([[1.5, 0.0, 0.0, 0.0], [0.8, 0.2, 0.8, 0.0]], dtype=torch.float64)
CZ = torch.tensor([[1.2, 0.0], [0.3, 0.0]], dtype=torch.float64)  # (J, p)
# the motion stays on the line y = 0 (symmetric set-up); the box is thin in y
BOX_LO = torch.tensor([-0.1, -0.05, -0.2, -0.05], dtype=torch.float64)
BOX_HI = torch.tensor([1.8, 0.05, 1.4, 0.05], dtype=torch.float64)
SIGMA_V, N_DATA = 0.01, 300
DT, STEPS = 1e-3, 2500
# Zero-order hold at 1 ms: the continuous-time guarantee holds up to O(dt)
# discretisation error; |ψ_1| ≲ 5 and dt = 1e-3 give a margin of order 1e-3.
TOL = 1e-3


def _k(a, b):
    return torch.exp(-0.5 * torch.cdist(a, b) ** 2)


def delta(x):
    return _k(x.reshape(-1, 4), Z).reshape(*x.shape[:-1], len(Z)) @ CZ


class CholeskyGP:
    """Exact zero-mean GP, one output per δ component, SE kernel, noise σ_v²."""

    def __init__(self, X, Y, sigma_v, rkhs_bound):
        self.X = X
        K = _k(X, X) + sigma_v**2 * torch.eye(len(X), dtype=X.dtype)
        self.L = torch.linalg.cholesky(K)
        self.w = torch.cholesky_solve(Y, self.L)  # (M, p)
        quad = (Y * self.w).sum(0)
        self.beta = rkhs_bound**2 - quad + len(X)

    def mean(self, x):
        kx = _k(x.reshape(-1, 4), self.X)
        return (kx @ self.w).reshape(*x.shape[:-1], -1)

    def error_bound(self, x):
        kx = _k(x.reshape(-1, 4), self.X)
        v = torch.linalg.solve_triangular(self.L, kx.T, upper=False)
        var = (1.0 - (v * v).sum(0)).clamp_min(0.0)
        return (self.beta.sum() * var).sqrt().reshape(x.shape[:-1])


def _h(x):
    d = x[..., :2] - P0
    return (d * d).sum(-1) - R**2


def _rollout(method, x0):
    x, hs, xs = x0.clone(), [], []
    for _ in range(STEPS):
        with torch.no_grad():
            A, b, diag, _ = method.constraints(x)
        a, b = A[..., 0, :], b[..., 0]
        u_nom = -1.0 * (x[..., :2] - GOAL) - 2.0 * x[..., 2:]
        viol = (b - (a * u_nom).sum(-1)).clamp_min(0.0)
        u = u_nom + (viol / (a * a).sum(-1).clamp_min(1e-300)).unsqueeze(-1) * a

        def rhs(y, u=u):
            return torch.cat([y[..., 2:], u + delta(y)], -1)

        k1 = rhs(x)
        k2 = rhs(x + 0.5 * DT * k1)
        k3 = rhs(x + 0.5 * DT * k2)
        k4 = rhs(x + DT * k3)
        x = x + DT / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        hs.append(diag.h)
        xs.append(x)
    return torch.stack(hs), torch.stack(xs)


def test_gpphocbf_safe_and_hocbf_violates(toys):
    g = torch.Generator().manual_seed(3)
    X = BOX_LO + (BOX_HI - BOX_LO) * torch.rand(
        N_DATA, 4, generator=g, dtype=torch.float64
    )
    noise = SIGMA_V * (2 * torch.rand(N_DATA, 2, generator=g, dtype=torch.float64) - 1)
    rkhs = torch.sqrt(torch.einsum("jp,jk,kp->p", CZ, _k(Z, Z), CZ))
    gp = CholeskyGP(X, delta(X) + noise, SIGMA_V, rkhs)

    axes = [
        torch.linspace(lo, hi, 7, dtype=torch.float64)
        for lo, hi in zip(BOX_LO, BOX_HI, strict=True)
    ]
    grid = torch.tensor(list(itertools.product(*[a.tolist() for a in axes])))
    eta_bar = float(gp.error_bound(grid.double()).max())

    sys = toys.DoubleIntegrator2D()
    x0 = torch.zeros(1, 4, dtype=torch.float64)
    alphas = (2.0, 4.0)
    h_nom, _ = _rollout(tm.HOCBF(_h, sys, alphas), x0)
    gpp = tm.GPPHOCBF(_h, sys, gp, alphas, eta_bar, tb.ExpEpsilon(1.0, 0.0))
    h_gpp, xs = _rollout(gpp, x0)

    # the bound is valid where we went, and we stayed where η̄ was taken
    flat = xs.reshape(-1, 4)
    assert bool(((flat >= BOX_LO) & (flat <= BOX_HI)).all())
    err = (delta(flat) - gp.mean(flat)).norm(dim=-1)
    assert bool((err <= gp.error_bound(flat)).all())
    assert float(h_nom.min()) < -0.05  # uncompensated HOCBF enters the disc
    assert float(h_gpp.min()) >= -TOL
