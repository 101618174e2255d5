"""The analytic chain (site kinematics from one pass) against autograd and MuJoCo."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch
from test_fast_chain import _methods, row_gradients

import torchcbf.barriers as tb
import torchcbf.methods as tm
from torchcbf import robots
from torchcbf.barriers.chain import analytic_chain_applies


@pytest.fixture(scope="module")
def panda():
    return robots.Panda()


@pytest.fixture(scope="module")
def states(panda, toys):
    return toys.random_panda_states(panda, 64, seed=5)


def _site_terms(panda, x):
    ee = panda._ee
    return panda.rigid_body.terms(x[..., :7], x[..., 7:], (ee.link, ee.offset))


def test_site_terms_match_autograd(panda, states, assert_close):
    t = _site_terms(panda, states)
    q, qd = states[:, :7], states[:, 7:]
    fk = panda._ee  # the site FK without input checks (vmap cannot branch)
    J = torch.func.vmap(torch.func.jacrev(fk))(q)  # (B, 3, 7)

    def velocity(qq, qqd):
        return torch.func.jacrev(fk)(qq) @ qqd

    dv = torch.func.vmap(torch.func.jacrev(velocity))(q, qd)  # (B, 3, 7)
    assert_close(t.site.p, panda.ee_position(q), 1e-14)
    assert_close(t.site.J, J.transpose(-1, -2), 1e-13)
    assert_close(t.site.v, (J @ qd.unsqueeze(-1)).squeeze(-1), 1e-13)
    assert_close(t.site.dv_dq, dv.transpose(-1, -2), 1e-12)
    M, bias = panda.rigid_body.mass_matrix_and_bias(q, qd)
    assert_close(t.mass_matrix, M, "exact")
    assert_close(t.bias, bias, "exact")


def test_site_terms_match_mujoco(panda, states, assert_close):
    """J from ``mj_jacSite``, ``J' q'`` from ``mj_jacDot`` (independent reference)."""
    model = panda.model
    data = mujoco.MjData(model)
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    t = _site_terms(panda, states)
    for i in range(16):
        data.qpos[:] = states[i, :7].numpy()
        data.qvel[:] = states[i, 7:].numpy()
        mujoco.mj_forward(model, data)
        jacp = np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jacp, None, sid)
        jdot = np.zeros((3, model.nv))
        point = data.site_xpos[sid].copy().reshape(3, 1)
        mujoco.mj_jacDot(model, data, jdot, None, point, int(model.site_bodyid[sid]))
        assert_close(t.site.p[i], data.site_xpos[sid], 1e-14)
        assert_close(t.site.J[i].T, jacp, 1e-13)
        jdot_qd = (t.site.dv_dq[i] * states[i, 7:, None]).sum(0)
        assert_close(jdot_qd, jdot @ data.qvel, 1e-12)


CHAIN_KEYS = ("generic", "second-order", "analytic")


def _compare_paths(assert_close, m, x):
    """Rows of the analytic, the autograd fast and the generic path agree."""
    m.constraints(x[:1])  # validated first call
    assert m.chain_path == "analytic"
    out = {key: m.with_chain(key).constraints(x) for key in CHAIN_KEYS}
    A0, b0, d0, _ = out["generic"]
    for key in ("second-order", "analytic"):
        A, b, d, _ = out[key]
        assert_close(A, A0, "tight", msg=key)
        assert_close(b, b0, "tight", rel=True, msg=key)
        for name in d0._fields:
            a, a0 = getattr(d, name), getattr(d0, name)
            assert_close(a, a0, "tight", rel=True, msg=f"{key} {name}")


@pytest.mark.parametrize("barrier", ["sphere", "joint"])
def test_analytic_rows_equal_reference(panda, states, barrier, assert_close, toys):
    h = toys.panda_barriers(panda)[barrier]
    for name, m in _methods(h, panda, toys.PandaGP(), toys.PANDA_ETA).items():
        assert analytic_chain_applies(m.h, m.system, m.relative_degree), name
        _compare_paths(assert_close, m, states)


@pytest.mark.parametrize("s", [0, 1])
def test_analytic_gradients_equal_autograd(panda, states, s, assert_close, toys):
    """Row gradients w.r.t. x through the analytic chain equal those through
    autograd over the kinematics (gradcheck of the default, analytic path is in
    test_fast_chain.py::test_fast_gradcheck)."""
    eps = tb.ExpEpsilon(1.0, 1.0)
    h = toys.panda_barriers(panda)["sphere"]
    m = tm.GPPHOCBF(h, panda, toys.PandaGP(), (5.0, 10.0), toys.PANDA_ETA, eps, s)
    m.constraints(states[:1])
    analytic, autograd = row_gradients(m, states[:8], ("analytic", "second-order"))
    assert_close(analytic, autograd, "tight", rel=True)


def test_other_robot_falls_back(panda, states, assert_close, toys):
    """A sphere on another Panda instance cannot use this one's site terms."""
    other = robots.Panda()
    h = tb.SphereBarrier(other, toys.PANDA_CENTER, toys.PANDA_RADIUS)
    assert not analytic_chain_applies(h, panda, 2)
    assert analytic_chain_applies(h, other, 2)
    m = tm.HOCBF(h, panda, (5.0, 10.0))
    ref = tm.HOCBF(
        tb.SphereBarrier(panda, toys.PANDA_CENTER, toys.PANDA_RADIUS),
        panda,
        (5.0, 10.0),
    )
    A, b, _, _ = m.constraints(states)
    A0, b0, _, _ = ref.constraints(states)
    assert_close(A, A0, "tight")
    assert_close(b, b0, "tight", rel=True)


def test_terms_cache_follows_the_state(panda, states, assert_close):
    """The shared pass is reused for the same tensor only while it is unchanged."""
    x = states[:4].clone()
    t1 = panda.second_order_terms(x)
    assert panda.second_order_terms(x) is t1
    x[:, 7:] += 0.1  # in place: version changes
    t2 = panda.second_order_terms(x)
    assert t2 is not t1
    fresh = robots.Panda().second_order_terms(x.clone())
    for a, b in zip(t2.ee, fresh.ee, strict=True):
        assert_close(a, b, "exact")
    assert_close(t2.acc, fresh.acc, "exact")
    y = x.clone()
    assert panda.second_order_terms(y) is not t2
    # f and g agree with the shared pass
    f, g = panda.dynamics_terms(x)
    assert_close(t2.acc, f[:, 7:], 1e-12, rel=True)
    assert_close(t2.B, g[:, 7:], 1e-12, rel=True)


def test_one_kinematics_pass_per_control_step(panda, states, monkeypatch, toys):
    """Nominal and every constraint of the filter share one pass at the same x."""
    from torchcbf.filter import SafetyFilter
    from torchcbf.sim import ComputedTorquePD, QuinticReference

    lim = panda.torque_limits
    filt = SafetyFilter(
        [
            tm.GPPHOCBF(
                toys.panda_barriers(panda)["sphere"],
                panda,
                toys.PandaGP(),
                (5.0, 10.0),
                toys.PANDA_ETA,
            ),
            tm.HOCBF(toys.panda_barriers(panda)["joint"], panda, (5.0, 10.0)),
        ],
        u_min=-lim,
        u_max=lim,
    )
    nominal = ComputedTorquePD(
        panda, QuinticReference(), disturbance_model=toys.PandaGP()
    )
    filt(states[:4], nominal(0.0, states[:4]))  # validated first calls
    calls = []
    terms = panda.rigid_body.terms
    monkeypatch.setattr(
        panda.rigid_body, "terms", lambda *a, **k: calls.append(1) or terms(*a, **k)
    )
    x = states[4:12].clone()
    with torch.no_grad():
        filt(x, nominal(0.0, x))
    assert len(calls) == 1
