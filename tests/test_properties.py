"""Property-based tests (hypothesis) of the Panda safety filter and the GP bound."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import torchcbf as tc
from torchcbf.gp import DisturbanceGP

F64 = torch.float64


class _GP:
    def mean(self, x):
        return 0.3 * torch.tanh(x[..., 7:]) + 0.2 * torch.sin(x[..., :7])


@pytest.fixture(scope="module")
def panda():
    return tc.robots.Panda()


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    radius=st.floats(0.01, 0.3),
    lam=st.sampled_from([0.0, 1.0, 10.0]),
    shrink=st.sampled_from([0, 1]),
    scale=st.floats(0.1, 3.0),
)
def test_filter_properties(panda, seed, radius, lam, shrink, scale, assert_close):
    """For random states, obstacles, nominals and ε: the command is finite and
    in the box; a feasible element meets its row; a nominal that already meets
    the row and the box is returned unchanged; and where the clipped nominal
    breaks a row that the box can meet (made so for every element whose row
    allows it, at least one per example), the element is feasible, its row
    active, and the command the one-row QP's KKT point ``clip(u_nom + ν a)``,
    ``ν > 0``."""
    g = torch.Generator().manual_seed(seed)
    n = 16
    lo, hi = panda.q_min, panda.q_max
    q = lo + (hi - lo) * (0.05 + 0.9 * torch.rand(n, 7, generator=g, dtype=F64))
    qd = torch.randn(n, 7, generator=g, dtype=F64)
    x = torch.cat([q, qd], -1)
    centre = 0.5 * torch.randn(n, 3, generator=g, dtype=F64)
    # half the obstacles just beyond the end effector: rows the box can meet
    d = torch.randn(n, 3, generator=g, dtype=F64)
    d = d / d.norm(dim=-1, keepdim=True)
    dist = radius + 0.05 * torch.rand(n, 1, generator=g, dtype=F64)
    centre[n // 2 :] = (panda.ee_position(q) + dist * d)[n // 2 :]
    lim = panda.torque_limits
    cbf = tc.GPPHOCBF(
        tc.SphereBarrier(panda, centre, radius),
        panda,
        _GP(),
        alphas=(5.0, 10.0),
        eta_bar=1.5,
        epsilon=tc.ExpEpsilon(1.0, lam),
        shrink_order=shrink,
    )
    filt = tc.SafetyFilter([cbf], u_min=-lim, u_max=lim, warn_infeasible=False)
    u_nom = scale * lim * (2 * torch.rand(n, 7, generator=g, dtype=F64) - 1)
    # The rows do not depend on the nominal: where -0.9 max_box <= b <= 0.9
    # max_box, t lim sign(a) (t = b / max_box) meets the row with equality inside
    # the box, and (t - 0.1) lim sign(a) breaks it.
    with torch.no_grad():
        _, info0 = filt(x, u_nom)
    a, b = info0.A[:, 0], info0.b[:, 0]
    box_max = (a.abs() * lim).sum(-1)
    cut = b.abs() <= 0.9 * box_max
    assert int(cut.sum()) >= 1
    t = (b / box_max).unsqueeze(-1)
    u_nom = torch.where(cut.unsqueeze(-1), (t - 0.1) * lim * torch.sign(a), u_nom)
    with torch.no_grad():
        u, info = filt(x, u_nom)
    assert bool(torch.isfinite(u).all())
    assert bool((u.abs() <= lim).all())
    gap = (info.A @ u.unsqueeze(-1)).squeeze(-1) - info.b
    feasible = info.feasible
    assert bool((gap[feasible] >= -1e-9 * (1 + info.b[feasible].abs())).all())
    # the clipped nominal where it already meets its row: unchanged
    u_clip = u_nom.clamp(-lim, lim)
    meets = ((info.A @ u_clip.unsqueeze(-1)).squeeze(-1) >= info.b).all(-1)
    assert torch.equal(u[meets], u_clip[meets])
    # the cut elements: feasible, row active, the KKT point of the one-row QP
    assert not bool(meets[cut].any())
    assert bool(info.feasible[cut].all()) and bool(info.active[cut, 0].all())
    row_scale = 1 + b[cut].abs()
    assert bool((gap[cut, 0].abs() <= 1e-9 * row_scale).all())
    for i in torch.nonzero(cut).flatten().tolist():
        free = u[i].abs() < lim - 1e-9 * lim
        assert bool(free.any())
        nu = ((u[i] - u_nom[i])[free] @ a[i][free]) / (a[i][free] @ a[i][free])
        assert nu > 0
        kkt = (u_nom[i] + nu * a[i]).clamp(-lim, lim)
        assert_close(u[i], kkt, 1e-9, rel=True, msg=f"element {i}")


def _rkhs_target(d, p, n_centres, gen, lengthscale):
    """δ_i = Σ_j c_ij k(·, z_j) and its RKHS norm ‖δ_i‖² = c_iᵀ K_z c_i."""
    z = 2.0 * torch.rand(n_centres, d, generator=gen, dtype=F64) - 1.0
    c = torch.randn(p, n_centres, generator=gen, dtype=F64)

    def k(a, b):
        return torch.exp(-((a[:, None] - b[None]) ** 2).sum(-1) / (2 * lengthscale**2))

    norms = torch.einsum("pi,ij,pj->p", c, k(z, z), c).sqrt()
    return (lambda xq: k(xq, z) @ c.T), norms


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    d=st.integers(1, 6),
    p=st.integers(1, 4),
    M=st.integers(20, 150),
    lengthscale=st.floats(0.5, 2.0),
    sigma=st.floats(1e-3, 0.2),
    factor=st.floats(1.0, 3.0),
)
def test_gp_bound_holds_under_its_assumptions(
    seed, d, p, M, lengthscale, sigma, factor
):
    """‖μ(x) − δ(x)‖ ≤ η(x) whenever δ lies in the kernel's RKHS with
    ‖δ_i‖ ≤ B_i and the noise is bounded by σ_v (uniform, any draw)."""
    gen = torch.Generator().manual_seed(seed)
    delta, norms = _rkhs_target(d, p, 12, gen, lengthscale)
    x = 2.0 * torch.rand(M, d, generator=gen, dtype=F64) - 1.0
    noise = sigma * (2.0 * torch.rand(M, p, generator=gen, dtype=F64) - 1.0)
    gp = DisturbanceGP(
        x,
        delta(x) + noise,
        lengthscale=lengthscale,
        noise_bound=sigma,
        rkhs_bound=factor * norms + 1e-9,
    )
    xq = 2.5 * torch.rand(300, d, generator=gen, dtype=F64) - 1.25
    with torch.no_grad():
        err = (gp.mean(xq) - delta(xq)).norm(dim=-1)
        eta = gp.error_bound(xq)
    assert bool((err <= eta).all()), float((err / eta).max())
