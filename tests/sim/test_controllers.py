"""QuinticReference and ComputedTorquePD; closed-loop tracking on the Panda."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch
from arm2 import Arm2

from torchcbf.errors import ConfigurationError, ShapeError
from torchcbf.robots import Panda
from torchcbf.sim import (
    PANDA_Q0,
    PANDA_Q_MID,
    ComputedTorquePD,
    MujocoLoop,
    QuinticReference,
)

OBSTACLE = (0.295, 0.038, 0.458)


# ------------------------------------------------------------------ reference
def test_quintic_boundary_values_and_hold(assert_close):
    ref = QuinticReference()
    q0, qf = torch.tensor(PANDA_Q0, dtype=torch.float64), ref.q_final
    for t, q_expect in ((0.0, q0), (4.0, qf), (-1.0, q0), (7.5, qf)):
        q, qd, qdd = ref(t)
        assert_close(q, q_expect, "exact")
        assert_close(qd, torch.zeros(7), "exact")
        assert_close(qdd, torch.zeros(7), "exact")
    assert_close(qf, q0 + 1.5 * (torch.tensor(PANDA_Q_MID, dtype=torch.float64) - q0))


def test_quintic_passes_target_at_two_thirds(assert_close):
    ref = QuinticReference()
    lo, hi = 0.0, 4.0  # bisection for s(t) = 2/3 (s is increasing)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ref.phase(mid)[0].item() < 2 / 3 else (lo, mid)
    assert abs(lo - 2.364) < 1e-3
    assert_close(ref(lo)[0], torch.tensor(PANDA_Q_MID, dtype=torch.float64), 1e-9)


def test_quintic_derivatives_match_autograd(assert_close):
    ref = QuinticReference(duration=2.5, overshoot=1.2)
    t = torch.linspace(0.01, 2.49, 17, dtype=torch.float64, requires_grad=True)
    s, ds, dds = ref.phase(t)
    (ds_ag,) = torch.autograd.grad(s.sum(), t, create_graph=True)
    (dds_ag,) = torch.autograd.grad(ds_ag.sum(), t)
    assert_close(ds, ds_ag, "tight")
    assert_close(dds, dds_ag, "tight")
    q, qd, _ = ref(t.detach())
    assert q.shape == (17, 7)
    delta = 1.2 * (ref.q_target - ref.q0)
    assert_close(qd, ds.detach()[:, None] * delta, "exact")


def test_quintic_batched_reference(assert_close):
    q0 = torch.tensor(PANDA_Q0, dtype=torch.float64) + 0.01 * torch.randn(
        4, 7, generator=torch.Generator().manual_seed(0)
    )
    ref = QuinticReference(q0=q0)
    q, qd, qdd = ref(1.3)
    assert q.shape == qd.shape == qdd.shape == (4, 7)
    for i in range(4):
        qi, qdi, qddi = QuinticReference(q0=q0[i])(1.3)
        assert_close(q[i], qi, "exact")
        assert_close(qdd[i], qddi, "exact")
    q, _, _ = ref(torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64))
    assert q.shape == (3, 4, 7)


def test_quintic_bad_inputs():
    with pytest.raises(ShapeError, match="q_target"):
        QuinticReference(torch.zeros(3, 7), torch.zeros(2, 7))
    with pytest.raises(ConfigurationError, match="duration"):
        QuinticReference(duration=0.0)
    with pytest.raises(ConfigurationError, match="overshoot"):
        QuinticReference(overshoot=-1.0)
    with pytest.raises(ShapeError, match="q0"):
        QuinticReference(q0=torch.tensor(1.0))


# ----------------------------------------------------------------- controller
def _mujoco_dynamics(model, x):
    """(M, qfrc_bias) per row of x from MuJoCo."""
    d = mujoco.MjData(model)
    nq = model.nq
    Ms, bs = [], []
    for row in x.reshape(-1, 2 * nq).numpy():
        d.qpos[:], d.qvel[:] = row[:nq], row[nq:]
        mujoco.mj_forward(model, d)
        M = np.zeros((nq, nq))
        mujoco.mj_fullM(model, d, M)
        Ms.append(M)
        bs.append(d.qfrc_bias.copy())
    return torch.as_tensor(np.array(Ms)), torch.as_tensor(np.array(bs))


class PerfectDisturbance:
    """δ = -M^{-1} c (C q' + G) computed with MuJoCo (mj_solveM), per row scale c."""

    def __init__(self, model, scale):
        self.model, self.scale = model, torch.as_tensor(scale, dtype=torch.float64)
        self.data = mujoco.MjData(model)

    def mean(self, x):
        nq, d = self.model.nq, self.data
        out = np.zeros((x.shape[0], nq))
        for i, row in enumerate(x.numpy()):
            d.qpos[:], d.qvel[:] = row[:nq], row[nq:]
            mujoco.mj_forward(self.model, d)
            mujoco.mj_solveM(self.model, d, out[i : i + 1], d.qfrc_bias[None])
        return -self.scale[:, None] * torch.from_numpy(out)


def test_computed_torque_formula_on_arm2(seed, assert_close):
    robot = Arm2()
    q0 = torch.tensor([0.2, -0.3], dtype=torch.float64)
    ref = QuinticReference(q0, torch.tensor([0.8, 0.4]), 1.0, overshoot=1.0)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(5, 4, dtype=torch.float64, generator=g)
    delta = torch.randn(5, 2, dtype=torch.float64, generator=g)
    ctrl = ComputedTorquePD(robot, ref, kp=30.0, kd=torch.tensor([15.0, 10.0]))
    comp = ComputedTorquePD(robot, ref, disturbance_model=lambda x: delta)
    q_d, qd_d, qdd_d = ref(0.4)
    M, b = _mujoco_dynamics(robot.model, x)
    e, ed = x[:, :2] - q_d, x[:, 2:] - qd_d
    a = qdd_d - 30.0 * e - torch.tensor([15.0, 10.0]) * ed
    assert_close(ctrl(0.4, x), (M @ a[..., None])[..., 0] + b, "tight")
    a = qdd_d - 30.0 * e - 15.0 * ed - delta
    assert_close(comp(0.4, x), (M @ a[..., None])[..., 0] + b, "tight")
    # batched call equals a loop over rows
    rows = torch.stack([ctrl(0.4, x[i]) for i in range(5)])
    assert_close(ctrl(0.4, x), rows, "tight")


def test_computed_torque_tracks_on_arm2():
    robot = Arm2()
    q0 = torch.tensor([0.2, -0.3], dtype=torch.float64)
    ref = QuinticReference(q0, torch.tensor([0.8, 0.4]), 1.0, overshoot=1.0)
    log = MujocoLoop(robot, 1, disturbance=False, dt=1e-3).run(
        ComputedTorquePD(robot, ref), 1.2, q0=q0, progress=False
    )
    err = (log.q[:, 0] - ref(log.t)[0]).abs().max()
    assert err < 1e-3


def test_computed_torque_bad_inputs():
    robot = Arm2()
    ref = QuinticReference(torch.zeros(2), torch.ones(2), 1.0)
    with pytest.raises(ConfigurationError, match="kp"):
        ComputedTorquePD(robot, ref, kp=-1.0)
    with pytest.raises(ConfigurationError, match="kd"):
        ComputedTorquePD(robot, ref, kd=torch.ones(3))
    with pytest.raises(ConfigurationError, match="disturbance_model"):
        ComputedTorquePD(robot, ref, disturbance_model=3.0)
    with pytest.raises(ShapeError, match="x"):
        ComputedTorquePD(robot, ref)(0.0, torch.zeros(2, 3, dtype=torch.float64))
    bad = ComputedTorquePD(robot, ref, disturbance_model=lambda x: torch.zeros(2, 3))
    with pytest.raises(ShapeError, match="disturbance model"):
        bad(0.0, torch.zeros(2, 4, dtype=torch.float64))


# ---------------------------------------------------------------------- Panda
@pytest.fixture(scope="module")
def panda():
    return Panda()


def test_panda_reference_passes_obstacle(panda):
    ref = QuinticReference()
    t = torch.linspace(0.0, 4.0, 4001, dtype=torch.float64)
    q, _, _ = ref(t)
    assert ((q >= panda.q_min) & (q <= panda.q_max)).all()
    dist = (panda.ee_position(q) - torch.tensor(OBSTACLE, dtype=torch.float64)).norm(
        dim=-1
    )
    k = int(dist.argmin())
    assert dist[k] < 1e-3 and abs(t[k].item() - 2.364) < 0.01


def test_panda_closed_loop_tracking(panda, assert_close):
    """Env 0: no disturbance; env 1: 0.2 (C q' + G), uncompensated; env 2:
    the same disturbance with the perfect acceleration-level model. 2.5 s of
    the 4 s reference: past the obstacle (t ≈ 2.36 s), which is what the
    tracking checks below need."""
    ref = QuinticReference()
    scale = torch.tensor([0.0, 0.2, 0.2], dtype=torch.float64)
    comp = PerfectDisturbance(panda.model, [0.0, 0.0, 0.2])
    ctrl = ComputedTorquePD(panda, ref, disturbance_model=comp)
    q0 = torch.tensor(PANDA_Q0, dtype=torch.float64)
    log = MujocoLoop(panda, 3, disturbance_scale=scale).run(
        ctrl, 2.5, q0=q0, progress=False
    )
    assert log.n_steps == 2500 and not log.diverged.any()
    q_ref = ref(log.t)[0]
    err = (log.q - q_ref[:, None]).abs().amax(dim=(0, 2))
    tcp_dev = (log.ee - panda.ee_position(q_ref)[:, None]).norm(dim=-1).amax(0)
    assert err[0] < 1e-3 and err[2] < 1e-3, err
    assert err[1] > 0.05 and tcp_dev[1] > 0.03, (err, tcp_dev)
    assert tcp_dev[0] < 1e-3 and tcp_dev[2] < 1e-3
    assert not log.clipped.any()
    # The logged end effector is the robot's forward kinematics.
    assert_close(log.ee[::400, 1], panda.ee_position(log.q[::400, 1]), 1e-9)
    c = torch.tensor(OBSTACLE, dtype=torch.float64)
    assert (log.ee[:, 0] - c).norm(dim=-1).min() < 1e-3
    assert (log.ee[:, 1] - c).norm(dim=-1).min() > 0.02  # misses the 2 cm sphere
    assert math.isfinite(float(log.u_applied.abs().max()))
