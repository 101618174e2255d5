"""RigidBodyDynamics against MuJoCo's mj_fullM / qfrc_bias / xpos."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from torchcbf.dynamics import RigidBodyDynamics
from torchcbf.errors import ModelError
from torchcbf.robots.panda import DEFAULT_MJCF

N_STATES = 200


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_path(str(DEFAULT_MJCF))


@pytest.fixture(scope="module")
def rb(model):
    return RigidBodyDynamics(model)


def random_states(model, n, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    q = rng.uniform(lo, hi, size=(n, model.nv))
    qd = rng.uniform(-2.0, 2.0, size=(n, model.nv))
    return q, qd


def mujoco_reference(model, q, qd):
    data = mujoco.MjData(model)
    Ms, bs, Rs, ps = [], [], [], []
    for qi, qdi in zip(q, qd, strict=True):
        data.qpos[:], data.qvel[:] = qi, qdi
        mujoco.mj_forward(model, data)
        M = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, M)
        Ms.append(M)
        bs.append(data.qfrc_bias.copy())
        Rs.append(data.xmat.copy().reshape(-1, 3, 3))
        ps.append(data.xpos.copy())
    return np.stack(Ms), np.stack(bs), np.stack(Rs), np.stack(ps)


def test_matches_mujoco(model, rb, assert_close):
    q, qd = random_states(model, N_STATES)
    M_ref, b_ref, R_ref, p_ref = mujoco_reference(model, q, qd)
    qt, qdt = torch.as_tensor(q), torch.as_tensor(qd)
    M, b = rb.mass_matrix_and_bias(qt, qdt)
    assert_close(M, M_ref, 1e-8, msg="mass matrix")
    assert_close(b, b_ref, 1e-8, msg="bias")
    assert_close(rb.mass_matrix(qt), M, "exact")
    assert_close(rb.bias(qt, qdt), b, "exact")
    R, p = rb.forward_kinematics(qt)
    bodies = list(rb.joint_bodies)
    assert_close(R, R_ref[:, bodies], "tight", msg="link rotations")
    assert_close(p, p_ref[:, bodies], "tight", msg="link origins")


def test_armature_on_diagonal(model, rb, assert_close):
    q = torch.zeros(model.nv, dtype=torch.float64)
    no_arm = mujoco.MjModel.from_xml_path(str(DEFAULT_MJCF))
    no_arm.dof_armature[:] = 0.0
    diff = rb.mass_matrix(q) - RigidBodyDynamics(no_arm).mass_matrix(q)
    assert_close(diff, torch.diag(torch.as_tensor(model.dof_armature)), "exact")


@pytest.mark.parametrize("batch", [(4, 50), (3, 1, 2)])
def test_batched_equals_loop(model, rb, batch, assert_close):
    n = int(np.prod(batch))
    q, qd = random_states(model, n, seed=1)
    q = torch.as_tensor(q).reshape(*batch, model.nv)
    qd = torch.as_tensor(qd).reshape(*batch, model.nv)
    M, b = rb.mass_matrix_and_bias(q, qd)
    assert M.shape == (*batch, model.nv, model.nv) and b.shape == (*batch, model.nv)
    flat_q, flat_qd = q.reshape(-1, model.nv), qd.reshape(-1, model.nv)
    M_loop = torch.stack([rb.mass_matrix(qi) for qi in flat_q]).reshape(M.shape)
    b_loop = torch.stack(
        [rb.bias(qi, qdi) for qi, qdi in zip(flat_q, flat_qd, strict=True)]
    )
    assert_close(M, M_loop, "exact")
    assert_close(b, b_loop.reshape(b.shape), "exact")


def test_gradcheck(model, rb):
    q, qd = random_states(model, 2, seed=2)
    q = torch.as_tensor(q).requires_grad_(True)
    qd = torch.as_tensor(qd).requires_grad_(True)
    assert torch.autograd.gradcheck(rb.mass_matrix, (q,))
    assert torch.autograd.gradcheck(rb.bias, (q, qd))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_follows_input(model, rb, dtype, assert_close):
    q, qd = random_states(model, 5, seed=3)
    M, b = rb.mass_matrix_and_bias(
        torch.as_tensor(q, dtype=dtype), torch.as_tensor(qd, dtype=dtype)
    )
    assert M.dtype == dtype and b.dtype == dtype
    M64, b64 = rb.mass_matrix_and_bias(torch.as_tensor(q), torch.as_tensor(qd))
    tol = 1e-4 if dtype == torch.float32 else 1e-12
    assert_close(M, M64, tol)
    assert_close(b, b64, tol * 10)


def test_gravity_disabled(model, assert_close):
    m = mujoco.MjModel.from_xml_path(str(DEFAULT_MJCF))
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)
    q = torch.as_tensor(random_states(m, 3, seed=4)[0])
    assert_close(RigidBodyDynamics(m).bias(q, torch.zeros_like(q)), torch.zeros_like(q))


CHAIN = """
<mujoco><worldbody>
  <body name="a"><joint name="j0" type="{t0}"/><geom size="0.1" mass="1"/>
    <body name="b" pos="0 0 0.5"><joint name="j1"/><geom size="0.1" mass="1"/></body>
    {extra}
  </body>
</worldbody></mujoco>
"""


@pytest.mark.parametrize(
    ("t0", "extra", "match"),
    [
        ("slide", "", "slide joint"),
        ("ball", "", "nq == nv"),
        (
            "hinge",
            '<body pos="0 0.5 0"><joint/><geom size="0.1" mass="1"/></body>',
            "serial",
        ),
    ],
)
def test_unsupported_models(t0, extra, match):
    model = mujoco.MjModel.from_xml_string(CHAIN.format(t0=t0, extra=extra))
    with pytest.raises(ModelError, match=match):
        RigidBodyDynamics(model)


def test_small_chain_on_welded_base_matches_mujoco(assert_close):
    # An off-axis chain on a welded, rotated base, joint anchors away from the
    # body origins and a jointless body hanging from the last link.
    xml = """
    <mujoco><option gravity="0.3 -1 -9.81"/><worldbody>
      <body name="base" pos="0.3 -0.2 0.1" quat="0.8 0 0.3 0.5">
      <geom size="0.1" mass="5"/>
      <body pos="0.1 0.2 0.3" quat="0.9 0.1 0.3 0.2">
        <joint pos="0.05 0 0.1" axis="0.3 1 0.2" armature="0.05"/>
        <geom type="box" size="0.1 0.2 0.05" pos="0.2 0 0" mass="1.3"/>
        <body pos="0.4 0 0" quat="0.7 0.7 0 0">
          <joint pos="0 0.1 0" axis="1 0 0"/>
          <geom type="capsule" size="0.05" fromto="0 0 0 0.3 0.1 0" mass="0.7"/>
          <body pos="0.3 0.1 0" quat="0.5 0.5 0.5 0.5">
            <geom type="box" size="0.02 0.04 0.06" pos="0.05 0 0" mass="0.4"/>
          </body>
        </body>
      </body>
      </body>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    rng = np.random.default_rng(5)
    q, qd = rng.uniform(-3, 3, (20, 2)), rng.uniform(-2, 2, (20, 2))
    M_ref, b_ref, _, _ = mujoco_reference(model, q, qd)
    M, b = RigidBodyDynamics(model).mass_matrix_and_bias(
        torch.as_tensor(q), torch.as_tensor(qd)
    )
    assert_close(M, M_ref, 1e-10)
    assert_close(b, b_ref, 1e-10)


def test_elementwise_spd_solve_equals_lapack(rb, assert_close):
    """The compiled graphs' elementwise Cholesky and solve (``_linalg``) equals LAPACK's
    ``cholesky_solve`` on Panda mass matrices and random SPD matrices, flags
    matrices that are not positive definite, and differentiates (gradcheck)."""
    from torchcbf._linalg import cholesky_elementwise, cholesky_solve_elementwise

    def spd_solve(M, rhs):
        L, ok = cholesky_elementwise(M)
        return cholesky_solve_elementwise(rhs, L), ok

    g = torch.Generator().manual_seed(4)
    q = torch.randn(600, 7, generator=g, dtype=torch.float64)
    M = rb.mass_matrix(q)
    rhs = torch.randn(600, 7, 8, generator=g, dtype=torch.float64)
    X, ok = spd_solve(M, rhs)
    ref = torch.cholesky_solve(rhs, torch.linalg.cholesky(M))
    assert ok.all()
    assert_close(X, ref, "tight", rel=True)
    A = torch.randn(3, 5, 4, 4, generator=g, dtype=torch.float64)
    S = A @ A.mT + 0.1 * torch.eye(4, dtype=torch.float64)
    S[1, 2, 3, 3] = -1.0  # not positive definite
    b = torch.randn(3, 5, 4, 2, generator=g, dtype=torch.float64)
    X, ok = spd_solve(S, b)
    assert X.shape == (3, 5, 4, 2) and ok.shape == (3, 5)
    assert ok.sum() == 14 and not ok[1, 2]
    good = ok.unsqueeze(-1).unsqueeze(-1)
    ref = torch.cholesky_solve(b, torch.linalg.cholesky_ex(S)[0])
    assert_close(
        torch.where(good, X, 0.0), torch.where(good, ref, 0.0), "tight", rel=True
    )
    Sg = S[0, :2].clone().requires_grad_(True)
    bg = b[0, :2].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda S_, b_: spd_solve(S_, b_)[0], (Sg, bg))
