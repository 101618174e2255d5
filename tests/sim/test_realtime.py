"""RealTimeLoop on the throwaway 2-link arm: the trajectory of MujocoLoop's
"loop" stepper bit for bit, the latency record, the tensors reused in place,
and a NaN command refused before MuJoCo gets it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from arm2 import Arm2, arm2_model

from torchcbf.errors import ConfigurationError, NonFiniteError, ShapeError
from torchcbf.sim import MujocoLoop, RealTimeLoop

F64 = torch.float64
Q0 = torch.tensor([[0.3, -0.5], [0.1, 0.2], [-0.4, 0.9]], dtype=F64)


def _pd(x, q_d):
    return 15.0 * (q_d - x[:, :2]) - 3.0 * x[:, 2:]


def _schedule(n_steps, n_envs):
    """A reference `(T, N, 2)` that moves with the step."""
    t = torch.arange(n_steps, dtype=F64)[:, None, None] * 1e-3
    return (0.2 * torch.sin(5.0 * t) + torch.zeros(1, n_envs, 2, dtype=F64)).clone()


@pytest.mark.parametrize("integrator", ["Euler", "RK4"])
def test_equals_mujoco_loop_bit_for_bit(integrator):
    model = arm2_model(dt=0.001, integrator=integrator)
    n_steps, ref = 40, _schedule(40, 3)
    log = RealTimeLoop(model, 3, disturbance_scale=0.2).run(
        _pd, n_steps, inputs=[ref], q0=Q0
    )
    sim = MujocoLoop(Arm2(model), 3, disturbance_scale=0.2, stepper="loop").run(
        lambda t, x: _pd(x, ref[round(t / 1e-3)]), n_steps * 1e-3, q0=Q0,
        progress=False,
    )  # fmt: skip
    assert np.array_equal(log.states[:-1, :, :2], sim.q.numpy())
    assert np.array_equal(log.states[:-1, :, 2:], sim.qd.numpy())
    assert np.array_equal(log.states[-1, :, :2], sim.final_q.numpy())
    assert np.array_equal(log.u, sim.u_cmd.numpy())


def test_latency_record_and_tensors_reused():
    seen = []

    def ctrl(x, q_d):
        seen.append((x, q_d, (x._version, q_d._version), x.clone()))
        return _pd(x, q_d)

    loop = RealTimeLoop(arm2_model(dt=0.001), 1)
    log = loop.run(ctrl, 5, inputs=[_schedule(8, 1)], q0=Q0[0])
    assert log.controller_s.shape == (5,) and bool((log.controller_s > 0).all())
    assert log.wall_s >= log.controller_s.sum()
    assert log.real_time_factor == pytest.approx(5e-3 / log.wall_s)
    s = log.summary()
    assert s["controller_p99_ms"] >= s["controller_median_ms"] > 0
    assert s["n_steps"] == 5
    # the same two tensors every step, written in place with their versions bumped
    assert all(x is seen[0][0] and q is seen[0][1] for x, q, _, _ in seen)
    for j in range(2):  # x's version and the input's
        versions = [v[j] for _, _, v, _ in seen]
        assert versions == sorted(set(versions))
    for k, (_, _, _, x_k) in enumerate(seen):
        assert np.array_equal(x_k.numpy(), log.states[k])


def test_nan_command_refused_before_mujoco():
    def ctrl(x, q_d):
        u = _pd(x, q_d)
        return u.fill_(float("nan")) if bool((q_d > 0.1).any()) else u

    loop = RealTimeLoop(arm2_model(dt=0.001), 1, disturbance_scale=0.0)
    ref = torch.zeros(10, 1, 2, dtype=F64)
    ref[3:] = 0.2
    with pytest.raises(NonFiniteError, match="step 3"):
        loop.run(ctrl, 10, inputs=[ref], q0=Q0[0])
    assert np.isfinite(loop.data[0].ctrl).all()  # MuJoCo never got the NaN
    with pytest.raises(NonFiniteError, match="step 0"):
        loop.run(lambda x: torch.full((1, 2), 1e11, dtype=F64), 3)


def test_bad_arguments():
    model = arm2_model(dt=0.001)
    loop = RealTimeLoop(model, 2)
    with pytest.raises(ShapeError, match="inputs\\[0\\]"):
        loop.run(_pd, 10, inputs=[_schedule(4, 2)])
    with pytest.raises(NonFiniteError, match="inputs\\[0\\]"):
        loop.run(_pd, 2, inputs=[torch.full((2, 2, 2), float("nan"), dtype=F64)])
    with pytest.raises(ShapeError, match="controller's `u`"):
        loop.run(lambda x: torch.zeros(1, 2, dtype=F64), 2)
    with pytest.raises(TypeError, match="torch.Tensor"):
        loop.run(lambda x: [0.0, 0.0], 2)
    with pytest.raises(ConfigurationError, match="n_steps"):
        loop.run(_pd, 0)
    with pytest.raises(ShapeError, match=r"`q0` of shape \(2,\) or \(2, 2\)"):
        loop.run(_pd, 2, q0=np.zeros(3))
    with pytest.raises(NonFiniteError, match="`qd0`"):
        loop.run(_pd, 2, qd0=[0.0, float("nan")])
    with pytest.raises(ConfigurationError, match="n_envs"):
        RealTimeLoop(model, 0)
    with pytest.raises(ConfigurationError, match="disturbance_scale"):
        RealTimeLoop(model, disturbance_scale=float("nan"))
