"""SafetyFilter with small hand-written constraints (double integrators)."""

from __future__ import annotations

import warnings

import pytest
import torch
from torch import nn

from torchcbf.errors import (
    ConfigurationError,
    InfeasibleQPWarning,
    NonFiniteError,
    ShapeError,
)
from torchcbf.filter import FilterInfo, SafetyFilter

f64 = torch.float64


class WallCBF(nn.Module):
    """7 double integrators x = (p, v); wall p_k <= c: h = c − p_k, ψ1 = −v_k + k1 h.

    Row: ψ1' + k2 ψ1 ≥ 0, i.e. −u_k − k1 v_k + k2 (−v_k + k1 h) ≥ 0.
    """

    def __init__(self, k, c=1.0, gain=2.0):
        super().__init__()
        self.k, self.c = k, c
        self.gain = nn.Parameter(torch.tensor(gain, dtype=f64))

    def constraints(self, x):
        p, v = x[..., self.k], x[..., 7 + self.k]
        h = self.c - p
        psi1 = -v + self.gain * h
        A = torch.zeros(*x.shape[:-1], 1, 7, dtype=x.dtype)
        A[..., 0, self.k] = -1.0
        b = (self.gain * v - self.gain * psi1).unsqueeze(-1)
        return A, b, {"h": h, "psi": torch.stack([h, psi1], -1)}


def _states(B, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.cat(
        [
            0.5 * torch.rand(B, 7, generator=g, dtype=f64) + 0.3,
            torch.rand(B, 7, generator=g, dtype=f64),
        ],
        -1,
    )
    u_nom = 3 * torch.rand(B, 7, generator=g, dtype=f64)
    return x, u_nom


@pytest.mark.parametrize("backend", ["exact", "qpth"])
def test_filter_solution_and_info(backend, assert_close):
    filt = SafetyFilter(
        [WallCBF(0), WallCBF(3, gain=1.5)], u_min=-5.0, u_max=5.0, backend=backend
    )
    x, u_nom = _states(64)
    u, info = filt(x, u_nom)
    assert isinstance(info, FilterInfo) and u.shape == (64, 7)
    assert info.A.shape == (64, 2, 7) and info.b.shape == (64, 2)
    assert info.active.shape == (64, 2) and bool(info.feasible.all())
    # separable: coordinate k clipped to the row's bound -b
    for j, k in enumerate((0, 3)):
        assert_close(
            u[:, k], torch.minimum(u_nom[:, k], -info.b[:, j]).clamp(-5, 5), 1e-6
        )
        assert torch.equal(info.active[:, j], u_nom[:, k] > -info.b[:, j])
    assert len(info.diag) == 2 and "psi" in info.diag[0]  # a user module's dict
    assert {n for n, _ in filt.named_parameters()} == {
        "constraint_modules.0.gain",
        "constraint_modules.1.gain",
    }


@pytest.mark.parametrize("backend", ["exact", "qpth"])
def test_filter_gradcheck(backend, assert_close):
    wall = WallCBF(0)
    filt = SafetyFilter([wall], u_min=-5.0, u_max=5.0, backend=backend)
    x, u_nom = _states(5, seed=1)
    x.requires_grad_()
    u_nom.requires_grad_()
    gain = wall.gain

    atol = 1e-7 if backend == "exact" else 1e-4
    # qpth: a random projection of the Jacobian (each column is a qpth solve);
    # the full Jacobian under -m slow (test_filter_gradcheck_qpth_full)
    assert torch.autograd.gradcheck(
        lambda x, u: filt(x, u)[0],
        (x, u_nom),
        eps=1e-6,
        atol=atol,
        fast_mode=backend == "qpth",
    )
    # parameter gradient against a finite difference
    u = filt(x, u_nom)[0]
    (g_auto,) = torch.autograd.grad(u.sum(), gain)
    with torch.no_grad():
        gain += 1e-6
        up = filt(x, u_nom)[0].sum()
        gain -= 2e-6
        um = filt(x, u_nom)[0].sum()
        gain += 1e-6
    assert_close(g_auto, (up - um) / 2e-6, atol)


@pytest.mark.slow
def test_filter_gradcheck_qpth_full():
    filt = SafetyFilter([WallCBF(0)], u_min=-5.0, u_max=5.0, backend="qpth")
    x, u_nom = _states(5, seed=1)
    assert torch.autograd.gradcheck(
        lambda x, u: filt(x, u)[0],
        (x.requires_grad_(), u_nom.requires_grad_()),
        eps=1e-6,
        atol=1e-4,
    )


def test_filter_gradients_agree_between_backends(assert_close):
    x, u_nom = _states(16, seed=2)
    grads = []
    for backend in ("exact", "qpth"):
        torch.manual_seed(0)
        wall = WallCBF(2)
        filt = SafetyFilter([wall, WallCBF(5)], u_min=-5.0, u_max=5.0, backend=backend)
        xx, uu = x.clone().requires_grad_(), u_nom.clone().requires_grad_()
        u, _ = filt(xx, uu)
        grads.append(torch.autograd.grad(u.pow(2).sum(), (xx, uu, wall.gain)))
    for ge, gq in zip(*grads, strict=True):
        assert_close(gq, ge, 1e-4)


def test_filter_infeasible_warns_and_reports(assert_close):
    filt = SafetyFilter([WallCBF(0)], u_min=-0.1, u_max=0.1)
    x, u_nom = _states(8)
    x[:4, 7] = 3.0  # fast towards the wall: needs more braking than the box allows
    with pytest.warns(InfeasibleQPWarning):
        u, info = filt(x, u_nom)
    assert not bool(info.feasible[:4].any()) and bool(info.slack[:4].gt(0).all())
    assert bool(torch.isfinite(u).all()) and bool((u.abs() <= 0.1).all())
    assert_close(u[:4, 0], torch.full((4,), -0.1, dtype=f64))


def test_filter_batch_shape_and_validation():
    filt = SafetyFilter([WallCBF(1)], u_min=-5 * torch.ones(7), u_max=5.0)
    x, u_nom = _states(12)
    u, info = filt(x.view(3, 4, 14), u_nom.view(3, 4, 7))
    assert u.shape == (3, 4, 7) and info.feasible.shape == (3, 4)
    with pytest.raises(ShapeError, match="u_nom"):
        filt(x, u_nom[:5])
    with pytest.raises(ConfigurationError):
        SafetyFilter([], u_min=-1.0, u_max=1.0)
    with pytest.raises(ConfigurationError, match="u_min"):
        SafetyFilter([WallCBF(0)], u_min=1.0, u_max=-1.0)
    with pytest.raises(ConfigurationError, match="choose one of"):
        SafetyFilter([WallCBF(0)], u_min=-1.0, u_max=1.0, backend="cvx")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        filt(x, u_nom)  # feasible: no warning


class FixedRows(nn.Module):
    """Rows that do not depend on ``x``: ``A u ≥ b`` as given."""

    def __init__(self, A, b):
        super().__init__()
        self.A, self.b = A, b

    def constraints(self, x):
        return self.A, self.b, {}


def _one_row_problems(B, seed):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, 1, 7, generator=g, dtype=f64)
    A = A * (torch.rand(B, 1, 7, generator=g) > 0.2)
    u_nom = 6 * torch.rand(B, 7, generator=g, dtype=f64) - 3
    b = (A @ u_nom.unsqueeze(-1)).squeeze(-1) + 4 * torch.randn(B, 1, generator=g)
    return torch.zeros(B, 14, dtype=f64), u_nom, A, b


def test_filter_one_row_equals_general_solve(assert_close):
    from torchcbf.qp.solve import solve_cbf_qp_with_report

    x, u_nom, A, b = _one_row_problems(300, 3)
    lim = torch.tensor([2.0, 2, 2, 2, 1, 1, 1], dtype=f64)
    filt = SafetyFilter([FixedRows(A, b)], u_min=-lim, u_max=lim, warn_infeasible=False)
    u, info = filt(x, u_nom)
    ref, _ = solve_cbf_qp_with_report(u_nom, A, b, -lim, lim, one_row=False)
    assert_close(u, ref.u)
    assert_close(info.slack, ref.slack)
    assert torch.equal(info.feasible, ref.feasible)
    assert 20 < int((~info.feasible).sum()) < 280
    gap = (A @ ref.u.unsqueeze(-1)).squeeze(-1) - b
    assert torch.equal(info.active, gap <= 1e-7 * (1.0 + b.abs()))
    assert info.A is A and info.b is b  # one module: its rows, not a copy
    # a float32 nominal with float64 states is refused, naming both
    with pytest.raises(TypeError, match="expected `u_nom` of the dtype.*float64"):
        filt(x, u_nom.float())
    # float32 states and nominal: bounds rounded to float32 first
    u32, info32 = filt(x.float(), u_nom.float())
    ref32, _ = solve_cbf_qp_with_report(
        u_nom.float(), A, b, -lim.float(), lim.float(), one_row=False
    )
    assert u32.dtype == ref32.u.dtype
    assert_close(u32, ref32.u)


def test_filter_sees_changed_bounds():
    x, u_nom, A, b = _one_row_problems(50, 4)
    filt = SafetyFilter([FixedRows(A, b)], u_min=-3.0, u_max=3.0, warn_infeasible=False)
    filt(x, u_nom)
    with torch.no_grad():
        filt.u_max.fill_(0.5)  # in place: the prepared box is rebuilt
    fresh = SafetyFilter(
        [FixedRows(A, b)], u_min=-3.0, u_max=0.5, warn_infeasible=False
    )
    assert torch.equal(filt(x, u_nom)[0], fresh(x, u_nom)[0])
    filt.u_min = torch.tensor(-0.25, dtype=f64)  # replaced
    fresh = SafetyFilter(
        [FixedRows(A, b)], u_min=-0.25, u_max=0.5, warn_infeasible=False
    )
    assert torch.equal(filt(x, u_nom)[0], fresh(x, u_nom)[0])
    with torch.no_grad():
        filt.u_min.fill_(float("nan"))
    with pytest.raises(NonFiniteError, match="`u_min`"):
        filt(x, u_nom)
    with torch.no_grad():
        filt.u_min.fill_(1.0)
    with pytest.raises(ConfigurationError, match="u_min"):
        filt(x, u_nom)


def test_filter_nonfinite_rows_and_nominal():
    x, u_nom, A, b = _one_row_problems(4, 5)
    bad_A = A.clone()
    bad_A[2, 0, 1] = float("inf")
    filt = SafetyFilter([FixedRows(bad_A, b)], u_min=-3.0, u_max=3.0)
    with pytest.raises(NonFiniteError, match="`A`"):
        filt(x, u_nom)
    filt = SafetyFilter([FixedRows(A, b)], u_min=-3.0, u_max=3.0)
    u_bad = u_nom.clone()
    u_bad[1, 1] = float("nan")
    with pytest.raises(NonFiniteError, match="`u_nom`"):
        filt(x, u_bad)
