"""CellBarrier: K rows of a robot cell (link spheres × sphere obstacles,
link spheres × half-spaces, joint limits) with closed-form chain terms, and
the constraint methods' vector rows."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

import torchcbf as tc
import torchcbf.barriers as tb
import torchcbf.methods as tm
from torchcbf import robots
from torchcbf.errors import ConfigurationError, NonFiniteError, ShapeError
from torchcbf.sim import PANDA_Q0

F64 = torch.float64
SPHERES = {
    "ball": ([0.55, 0.25, 0.45], 0.1),
    "box": ([0.45, -0.3, 0.6], 0.08),
    "lamp": ([-0.35, 0.3, 0.8], 0.1),
}
TABLE = {"table": ((0.0, 0.0, 1.0), 0.05)}
ALPHAS = (5.0, 10.0)


@pytest.fixture(scope="module")
def panda():
    arm = robots.Panda()
    return arm.set_points(arm.collision_points(per_link=3))


@pytest.fixture(scope="module")
def cell(panda):
    return tb.CellBarrier(
        panda, spheres=SPHERES, half_spaces=TABLE, joint_limits=True, joint_margin=0.05
    )


def near_start(n: int, seed: int, spread: float = 0.15) -> torch.Tensor:
    """Panda states around PANDA_Q0 (every row of the scene > 0 there)."""
    g = torch.Generator().manual_seed(seed)
    q = torch.tensor(PANDA_Q0, dtype=F64) + spread * torch.randn(
        n, 7, generator=g, dtype=F64
    )
    qd = 0.5 * torch.randn(n, 7, generator=g, dtype=F64)
    return torch.cat([q, qd], -1)


@pytest.fixture(scope="module")
def states(panda, toys):
    return toys.random_panda_states(panda, 6, seed=21)


def test_row_count_and_names(panda, cell):
    names = panda.point_names
    assert len(names) == 30
    assert cell.num_rows == 30 * 3 + 30 + 14 == len(cell.row_names)
    assert cell.row_names[0] == f"{names[0]}|ball"
    assert cell.row_names[3 * 13 + 2] == f"{names[13]}|lamp"
    assert cell.row_names[90 + 29] == f"{names[29]}|table"
    assert cell.row_names[120:124] == ("q0_max", "q0_min", "q1_max", "q1_min")
    assert len(set(cell.row_names)) == cell.num_rows


def test_values_equal_formulas(panda, cell, states, assert_close):
    """h from the points' positions, row by row, against the written formulas."""
    q = states[:, :7]
    p = panda.point_positions(q)
    rho = panda.point_radii
    h = cell(states)
    assert h.shape == (6, 134)
    for k in (0, 7, 29):
        for m, (c, r) in enumerate(SPHERES.values()):
            d = p[:, k] - torch.tensor(c, dtype=F64)
            ref = (d * d).sum(-1) - (r + rho[k]) ** 2
            assert_close(h[:, 3 * k + m], ref, 1e-14)
        assert_close(h[:, 90 + k], p[:, k, 2] - 0.05 - rho[k], 1e-14)
    assert_close(h[:, 120 + 6], panda.q_max[3] - 0.05 - q[:, 3], 1e-14)
    assert_close(h[:, 120 + 7], q[:, 3] - panda.q_min[3] - 0.05, 1e-14)


def _h_and_hdot(cell):
    """``h(q)`` of every row and ``ḣ(q, q') = d/dt h(q + t q')`` at ``t = 0``,
    for torch.func's Jacobians."""

    def h_of(qq):
        return cell.barrier(torch.cat([qq, torch.zeros_like(qq)], -1))

    def hdot(qq, qqd):
        return torch.func.jvp(h_of, (qq,), (qqd,))[1]

    return h_of, hdot


def test_analytic_terms_equal_autograd(panda, cell, states, assert_close):
    """∇_q h and ∂ḣ/∂q of all 134 rows from the pass, against torch.func jacobians of h(q)
    (the points' positions through forward kinematics), and h itself."""
    q, qd = states[:, :7], states[:, 7:]
    h, dh, dhd = cell.analytic_terms(panda.second_order_terms(states), q, qd)
    assert dh.shape == dhd.shape == (6, 134, 7)

    h_of, hdot = _h_and_hdot(cell)

    idx = (0, 3)
    J = torch.stack([torch.func.jacrev(h_of)(q[i]) for i in idx])
    dJ = torch.stack([torch.func.jacfwd(hdot)(q[i], qd[i]) for i in idx])
    assert_close(h, cell(states), 1e-13)
    assert_close(dh[list(idx)], J, 1e-12)
    assert_close(dhd[list(idx)], dJ, 1e-11)


def test_analytic_terms_equal_finite_differences(panda, cell, states, assert_close):
    """Central differences of h and of ḣ = ∇h·q' along a direction in q."""
    x = states[:2]
    q, qd = x[:, :7], x[:, 7:]
    g = torch.Generator().manual_seed(3)
    e = torch.randn(7, generator=g, dtype=F64)
    step = 1e-6
    _, dh, dhd = cell.analytic_terms(panda.second_order_terms(x), q, qd)

    def at(qq):
        xx = torch.cat([qq, qd], -1)
        h, dh_, _ = cell.analytic_terms(panda.second_order_terms(xx), qq, qd)
        return h, (dh_ * qd.unsqueeze(-2)).sum(-1)

    (hp, hdp), (hm, hdm) = at(q + step * e), at(q - step * e)
    assert_close((hp - hm) / (2 * step), dh @ e, 1e-7)
    assert_close((hdp - hdm) / (2 * step), dhd @ e, 1e-7)


def _methods(h, panda, toys, validate=False, chain="auto"):
    gp, eta = toys.PandaGP(), toys.PANDA_ETA
    kw = {"validate": validate, "chain": chain}
    eps = tb.ExpEpsilon(1.0, 10.0)
    return {
        "hocbf": tm.HOCBF(h, panda, ALPHAS, **kw),
        "gp-rhocbf": tm.GPRHOCBF(h, panda, gp, ALPHAS, eta, **kw),
        "issf": tm.ISSfHOCBF(h, panda, gp, ALPHAS, eta, eps, **kw),
        "gpp-s1": tm.GPPHOCBF(h, panda, gp, ALPHAS, eta, eps, 1, **kw),
        "gpp-s0": tm.GPPHOCBF(h, panda, gp, ALPHAS, eta, eps, 0, **kw),
    }


class _Row(tc.Barrier):
    """Row ``k`` of a CellBarrier as a scalar barrier (autograd paths only)."""

    def __init__(self, cell, k):
        super().__init__(relative_degree=2, name=cell.row_names[k], position_only=True)
        self.cell, self.k = cell, k

    def barrier(self, x):
        return self.cell.barrier(x)[..., self.k]


# sphere rows of three points and all three obstacles, table rows, joint rows
CHECKED_ROWS = (0, 40, 89, 105, 126, 133)


def test_rows_equal_scalar_barriers(panda, cell, states, toys, assert_close):
    """Each row of the vector methods equals the method on that row alone as a
    scalar barrier through autograd over the kinematics (the second-order
    path), for every method; A, b and the diagnostics to 1e-10."""
    x = states[:3]
    vec = _methods(cell, panda, toys)
    refs = {
        k: _methods(_Row(cell, k), panda, toys, chain="second-order")
        for k in CHECKED_ROWS
    }
    for name, m in vec.items():
        assert m.chain_path == "analytic" and m.num_rows == 134
        rows = m.constraints(x)
        assert rows.A.shape == (3, 134, 7) and rows.b.shape == (3, 134)
        d = rows.diagnostics
        assert d.psi.shape == d.psi_star.shape == (3, 134, 2)
        assert d.h.shape == d.h_star.shape == (3, 134)
        assert d.row_names == cell.row_names
        assert rows.checks.rows_repaired.shape == (3,)
        for k in CHECKED_ROWS:
            one = refs[k][name].constraints(x)
            msg = f"{name} row {k} ({cell.row_names[k]})"
            assert_close(rows.A[:, k], one.A[:, 0], "tight", msg=msg)
            assert_close(rows.b[:, k], one.b[:, 0], "tight", rel=True, msg=msg)
            for key in ("psi", "psi_star", "h", "h_star"):
                a, b = getattr(d, key)[:, k], getattr(one.diagnostics, key)
                assert_close(a, b, "tight", rel=True, msg=f"{msg} {key}")


def test_all_rows_before_normalisation_equal_scalar_barriers(
    panda, cell, states, toys, assert_close
):
    """All 134 rows of GP-P-HOCBF before normalisation (``_rows``: the row
    times its positive factor) against each row alone on the second-order
    path. Compared before normalisation because a row whose L_g ψ_1 vanishes
    structurally (a point on link 2's axis vs the table: |A| ~ 1e-34) has a
    direction of rounding noise once scaled to unit norm."""
    x = states[:2]
    gp, eta, eps = toys.PandaGP(), toys.PANDA_ETA, tb.ExpEpsilon(1.0, 10.0)
    m = tm.GPPHOCBF(cell, panda, gp, ALPHAS, eta, eps, validate=False)
    raw = m._rows(x, False, False)
    for k in range(cell.num_rows):
        ref = tm.GPPHOCBF(
            _Row(cell, k),
            panda,
            gp,
            ALPHAS,
            eta,
            eps,
            validate=False,
            chain="second-order",
        )
        one = ref._rows(x, False, False)
        scale = max(1.0, float(one.b.abs().max()), float(one.A.abs().max()))
        msg = f"row {k} ({cell.row_names[k]})"
        assert_close(raw.A[:, k], one.A, 1e-12 * scale, msg=msg)
        assert_close(raw.b[:, k], one.b, 1e-12 * scale, msg=msg)
        assert_close(raw.diagnostics.h_star[:, k], one.diagnostics.h_star, 1e-12)


def test_one_row_equals_sphere_barrier(toys, assert_close):
    """K = 1 (the tcp site as the only point, radius 0, one sphere): the
    vector rows equal SphereBarrier's scalar analytic rows to 1e-14."""
    arm = robots.Panda(points=["tcp"])
    center, radius = toys.PANDA_CENTER, toys.PANDA_RADIUS
    one = tb.CellBarrier(arm, spheres=[(center, radius)])
    assert one.row_names == ("tcp|sphere0",)
    x = toys.random_panda_states(arm, 8, seed=4)
    vec = _methods(one, arm, toys)
    ref = _methods(tb.SphereBarrier(arm, center, radius), arm, toys)
    for name, m in vec.items():
        a, r = m.constraints(x), ref[name].constraints(x)
        assert a.A.shape == r.A.shape == (8, 1, 7)
        assert_close(a.A, r.A, 1e-14, msg=name)
        assert_close(a.b, r.b, 1e-14, rel=True, msg=name)
        for key in r.diagnostics._fields:
            got, want = getattr(a.diagnostics, key), getattr(r.diagnostics, key)
            assert_close(
                got.squeeze(-2 if got.dim() == 3 else -1), want, 1e-14, rel=True
            )


def test_joint_rows_equal_joint_limit_barriers(panda, states, toys, assert_close):
    """The joint rows equal joint_limit_barriers' scalar rows (both analytic)."""
    cell = tb.CellBarrier(panda, joint_limits=True, joint_margin=0.1)
    scalars = tb.joint_limit_barriers(panda, margin=0.1)
    assert cell.row_names == tuple(s.name for s in scalars)
    gp = toys.PandaGP()
    rows = tm.GPPHOCBF(cell, panda, gp, ALPHAS, 1.0, validate=False).constraints(states)
    for k, s in enumerate(scalars):
        one = tm.GPPHOCBF(s, panda, gp, ALPHAS, 1.0, validate=False).constraints(states)
        assert_close(rows.A[:, k], one.A[:, 0], 1e-14)
        assert_close(rows.b[:, k], one.b[:, 0], 1e-14, rel=True)


def test_per_element_eta_and_batch_shape(panda, cell, toys, assert_close):
    """A (2, 3) batch with one η̄ per element: each element's rows equal the
    rows at that state alone with its own η̄."""
    x = near_start(6, seed=8).reshape(2, 3, 14)
    eta = torch.tensor([[1.0, 2.0, 3.0], [0.5, 1.5, 2.5]], dtype=F64)
    m = tm.GPPHOCBF(cell, panda, toys.PandaGP(), ALPHAS, eta, validate=False)
    rows = m.constraints(x)
    assert rows.A.shape == (2, 3, 134, 7) and rows.checks.rows_repaired.shape == (2, 3)
    for i, j in ((0, 1), (1, 2)):
        alone = tm.GPPHOCBF(cell, panda, toys.PandaGP(), ALPHAS, float(eta[i, j]))
        one = alone.constraints(x[i, j])
        assert one.A.shape == (134, 7)
        assert_close(rows.A[i, j], one.A, "tight")
        assert_close(rows.b[i, j], one.b, "tight", rel=True)


def test_filter_command_satisfies_every_row(toys, assert_close):
    """The filter with the cell constraint (10 points × 3 spheres + table +
    14 joint rows = 54 rows) on a Panda near its start pose: the nominal
    breaks some rows, the command meets all of them where feasible."""
    arm = robots.Panda()
    arm.set_points(arm.collision_points(per_link=1))
    cell = tb.CellBarrier(arm, spheres=SPHERES, half_spaces=TABLE, joint_limits=True)
    assert cell.num_rows == 54
    method = tm.GPPHOCBF(cell, arm, toys.PandaGP(), ALPHAS, toys.PANDA_ETA)
    lim = arm.torque_limits
    filt = tc.SafetyFilter([method], u_min=-lim, u_max=lim)
    x = near_start(8, seed=2)
    u_nom = (0.8 * lim).expand(8, 7).clone()
    with torch.no_grad():
        u, info = filt(x, u_nom)
    A, b = info.A, info.b
    assert A.shape == (8, 54, 7)
    assert bool(((A @ u_nom.unsqueeze(-1)).squeeze(-1) < b).any())  # it has to act
    assert bool(info.feasible.all())
    gap = (A @ u.unsqueeze(-1)).squeeze(-1) - b
    assert float(gap.min()) >= -1e-6 * (1.0 + float(b.abs().max()))
    assert bool(((u >= -lim - 1e-9) & (u <= lim + 1e-9)).all())
    assert info.diag[0].row_names == cell.row_names


CONVENTIONS_MJCF = Path(__file__).parents[1] / "robots" / "conventions_arm.xml"
OTHER_ARMS = {
    "ur5e": robots.UR5e,
    "iiwa14": robots.IIWA14,
    "conventions": lambda: robots.Manipulator(CONVENTIONS_MJCF, ee_site="tip"),
}


@pytest.mark.parametrize("name", list(OTHER_ARMS))
def test_cell_filter_on_other_arms_meets_every_row(name, assert_close):
    """A cell on the UR5e-like, the iiwa-like and the conventions test arm (a
    ball over a link, a floor under the arm, joint limits): the rows' chain
    terms equal autograd, and the HOCBF filter's command meets every row's
    condition ``ψ̇_1 + α_2 ψ_1 ≥ 0``, computed here by autograd from the
    dynamics, where the nominal breaks some. (Points on the first link's
    axis give rows of ``A ≈ 1e-17``; normalised, their ``b ≈ -1e18`` once
    made the QP certify the nominal.)"""
    arm = OTHER_ARMS[name]()
    arm.set_points(arm.collision_points(per_link=2))
    n = arm.nq
    home = arm.model.key("home").qpos if arm.model.nkey else arm.model.qpos0
    q0 = torch.as_tensor(home.copy())
    p = arm.point_positions(q0)
    ball = (p[len(p) // 2] + torch.tensor([0.0, 0.0, 0.25], dtype=F64)).tolist()
    floor = ((0.0, 0.0, 1.0), float(p[:, 2].min()) - 0.1)
    cell = tb.CellBarrier(
        arm,
        spheres={"ball": (ball, 0.08)},
        half_spaces={"floor": floor},
        joint_limits=True,
        joint_margin=0.05,
    )
    g = torch.Generator().manual_seed(0)
    q = q0 + 0.05 * torch.randn(4, n, generator=g, dtype=F64)
    qd = 0.5 * torch.randn(4, n, generator=g, dtype=F64)
    x = torch.cat([q, qd], -1)
    h, dh, dhd = cell.analytic_terms(arm.second_order_terms(x), q, qd)
    assert bool((h > 0).all())

    h_of, hdot = _h_and_hdot(cell)

    assert_close(dh[0], torch.func.jacrev(h_of)(q[0]), 1e-12)
    assert_close(dhd[0], torch.func.jacfwd(hdot)(q[0], qd[0]), 1e-11)

    a1, a2 = ALPHAS
    lim = arm.torque_limits
    filt = tc.SafetyFilter([tm.HOCBF(cell, arm, ALPHAS)], u_min=-lim, u_max=lim)
    u_nom = (0.8 * lim).expand(4, n).clone()
    with torch.no_grad():
        u, info = filt(x, u_nom)
    assert bool(info.feasible.all()) and bool(info.certified.all())

    def psi1(xx):  # ψ_1 = ḣ + α_1 h for every row
        return hdot(xx[..., :n], xx[..., n:]) + a1 * h_of(xx[..., :n])

    f, G = arm.dynamics_terms(x)
    for i in range(4):
        dpsi = torch.func.jacrev(psi1)(x[i])  # (rows, 2n)
        lhs, gain = dpsi @ f[i] + a2 * psi1(x[i]), dpsi @ G[i]
        scale = 1.0 + float(lhs.abs().max())
        assert float((lhs + gain @ u_nom[i]).min()) < 0  # the filter has to act
        assert float((lhs + gain @ u[i]).min()) >= -1e-9 * scale, i


def test_nan_or_bad_obstacles_are_refused(panda):
    with pytest.raises(NonFiniteError, match=r"spheres\['box'\] center"):
        tb.CellBarrier(panda, spheres={"box": ([0.4, float("nan"), 0.3], 0.1)})
    with pytest.raises(NonFiniteError, match=r"spheres\[1\] radius|sphere1"):
        tb.CellBarrier(
            panda, spheres=[([0.4, 0, 0.3], 0.1), ([0.4, 0, 0.3], float("inf"))]
        )
    with pytest.raises(ConfigurationError, match="radius > 0"):
        tb.CellBarrier(panda, spheres=[([0.4, 0.0, 0.3], 0.0)])
    with pytest.raises(ConfigurationError, match="radius > 0"):
        tb.CellBarrier(panda, spheres=(torch.zeros(2, 3), torch.tensor([0.1, -0.1])))
    with pytest.raises(NonFiniteError, match="normal"):
        tb.CellBarrier(panda, half_spaces=[((0.0, float("nan"), 1.0), 0.0)])
    with pytest.raises(ConfigurationError, match="non-zero normal"):
        tb.CellBarrier(panda, half_spaces=[((0.0, 0.0, 0.0), 0.0)])
    with pytest.raises(ShapeError, match=r"\(3,\)"):
        tb.CellBarrier(panda, spheres=[([0.4, 0.3], 0.1)])
    with pytest.raises(ConfigurationError, match="no rows"):
        tb.CellBarrier(panda)
    with pytest.raises(ConfigurationError, match="has no points"):
        tb.CellBarrier(robots.Panda(), spheres=SPHERES)


def test_obstacle_holding_a_link_point_at_the_start(panda, toys):
    """check_start names the rows; a method's first validated call runs it;
    validate=False leaves the rows to the caller."""
    x0 = near_start(2, seed=5, spread=0.0)
    p = panda.point_positions(x0[:1, :7])[0]
    k = 13  # a sphere around point 13 holds it
    inside = tb.CellBarrier(panda, spheres={"intruder": (p[k].tolist(), 0.05)})
    name = f"{panda.point_names[k]}|intruder"
    with pytest.raises(ConfigurationError, match=r"at 2 state\(s\).*" + name):
        inside.check_start(x0)
    method = tm.GPPHOCBF(inside, panda, toys.PandaGP(), ALPHAS, toys.PANDA_ETA)
    with pytest.raises(ConfigurationError, match="outside the safe set"):
        method.constraints(x0)
    lax = tm.GPPHOCBF(inside, panda, toys.PandaGP(), ALPHAS, 1.0, validate=False)
    assert bool((lax.constraints(x0).diagnostics.h[:, k] < 0).all())


def test_vector_barrier_needs_the_analytic_path(panda, cell):
    for chain in ("generic", "second-order"):
        with pytest.raises(ConfigurationError, match="vector-valued"):
            tm.HOCBF(cell, panda, ALPHAS, chain=chain)
    other = robots.Panda()  # the analytic terms are for the barrier's own robot
    with pytest.raises(ConfigurationError, match="analytic path does not apply"):
        tm.HOCBF(cell, other, ALPHAS)


def test_points_changed_after_build(toys):
    arm = robots.Panda(points=["tcp"])
    cell = tb.CellBarrier(arm, spheres=SPHERES)
    method = tm.HOCBF(cell, arm, ALPHAS, validate=False)
    arm.set_points(arm.link_points(per_link=1))
    with pytest.raises(ConfigurationError, match="build the barrier"):
        method.constraints(near_start(1, seed=1))


class _Growing(tb.Epsilon):
    """``ε = e^ψ``: ``∂γ/∂ψ = K e^ψ`` reaches 1 where ``ψ ≥ −log K``."""

    def log_value(self, psi):
        return psi

    def log_derivative(self, psi):
        return torch.ones_like(psi)


def test_gamma_check_per_row_counts_states(panda, cell, toys):
    """GP-P-HOCBF's ∂γ/∂ψ ≥ 1 check runs on every row: a state counts once,
    however many of its rows fail; ε(ψ_1) per row."""
    x = near_start(6, seed=9)
    gp = toys.PandaGP()
    lax = tm.GPPHOCBF(cell, panda, gp, ALPHAS, 1.0, _Growing(), validate=False)
    top = lax.constraints(x).diagnostics.psi[..., 1].amax(-1).sort().values
    t = 0.5 * float(top[2] + top[3])  # fails at the 3 states of largest ψ_1
    eta = (4.0 * ALPHAS[1] * torch.exp(torch.tensor(-t))).sqrt().item()
    m = tm.GPPHOCBF(cell, panda, gp, ALPHAS, eta, _Growing())
    with pytest.raises(ConfigurationError, match="at 3 states"):
        m.constraints(x)


@pytest.mark.slow
def test_compiled_cell_rows_equal_eager(toys, assert_close):
    """The compiled no-grad rows of the cell (torch.compile of fast_rows)."""
    arm = robots.Panda()
    arm.set_points(arm.collision_points(per_link=1))
    cell = tb.CellBarrier(arm, spheres=SPHERES, half_spaces=TABLE, joint_limits=True)
    m = tm.GPPHOCBF(cell, arm, toys.PandaGP(), ALPHAS, toys.PANDA_ETA)
    x = near_start(4, seed=6)
    m.constraints(x[:1])  # validated, eager
    with torch.no_grad():
        ref = m.constraints(x)
    m.compile(dynamic=False, options={"cpp_wrapper": False})
    calls = []
    compiled = m._compiled
    m._compiled = lambda *a: (calls.append(1), compiled(*a))[1]
    with torch.no_grad():
        got = m.constraints(x.clone())
    assert calls == [1]
    assert_close(got.A, ref.A, "tight")
    assert_close(got.b, ref.b, "tight", rel=True)
    assert got.diagnostics.row_names == cell.row_names
    assert_close(got.diagnostics.psi, ref.diagnostics.psi, "tight", rel=True)


def test_row_gradients_equal_scalar_barriers(panda, cell, states, toys, assert_close):
    """Rows differentiable in x: d b_k/dx and d A_k/dx (through the analytic
    chain with a graph) equal those of row k alone on the second-order path."""
    x = states[:2].clone().requires_grad_(True)
    gp, eta, eps = toys.PandaGP(), toys.PANDA_ETA, tb.ExpEpsilon(1.0, 10.0)
    m = tm.GPPHOCBF(cell, panda, gp, ALPHAS, eta, eps, validate=False)
    rows = m.constraints(x)
    assert rows.b.requires_grad
    for k in (41, 105, 126):
        ref = tm.GPPHOCBF(
            _Row(cell, k),
            panda,
            gp,
            ALPHAS,
            eta,
            eps,
            validate=False,
            chain="second-order",
        )
        one = ref.constraints(x)
        for got, want in (
            (rows.b[:, k], one.b[:, 0]),
            (rows.A[:, k, 2], one.A[:, 0, 2]),
        ):
            (g,) = torch.autograd.grad(got.sum(), x, retain_graph=True)
            (w,) = torch.autograd.grad(want.sum(), x, retain_graph=True)
            assert_close(g, w, "tight", rel=True, msg=f"row {k}")


def test_joint_limit_barriers_skip_infinite_limits():
    # a joint without a range (q_max = +inf) gives no barrier: its h = inf
    # would become the repaired row 0·u >= 1, infeasible at every state
    class Robot:
        nq = 3
        q_min = torch.tensor([-1.0, -math.inf, -2.0], dtype=torch.float64)
        q_max = torch.tensor([1.0, math.inf, math.inf], dtype=torch.float64)

    names = [b.name for b in tb.joint_limit_barriers(Robot(), margin=0.1)]
    assert names == ["q0_max", "q0_min", "q2_min"]
    with pytest.raises(ConfigurationError, match="finite `limit`"):
        tb.JointLimitBarrier(1, math.inf)
