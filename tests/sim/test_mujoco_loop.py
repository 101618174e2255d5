"""MujocoLoop mechanics on a throwaway 2-link arm, checked against plain mj_step;
the rollout stepper against the per-environment loop (2-link arm and Panda)."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch
from arm2 import Arm2, arm2_model

from torchcbf.errors import ConfigurationError, ModelError, NumericalWarning, ShapeError
from torchcbf.robots import Panda
from torchcbf.sim import MujocoLoop, SimLog
from torchcbf.sim.mujoco_loop import ROLLOUT_MIN_ENVS, ROLLOUT_MIN_ENVS_SHARED

Q0 = torch.tensor([[0.3, -0.5], [0.1, 0.2], [-0.4, 0.9]], dtype=torch.float64)
STEPPERS = ["loop", "rollout"]


class Arm2Rollout(Arm2):
    """The stub plus ``ee_position`` from MuJoCo's own kinematics: with its
    MuJoCo ``bias`` the rollout stepper must equal the loop bit for bit."""

    def ee_position(self, q):
        site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, self.ee_site)
        d = self._data
        out = []
        for qi in q.detach().reshape(-1, self.nq).numpy():
            d.qpos[:] = qi
            mujoco.mj_kinematics(self.model, d)
            out.append(d.site_xpos[site].copy())
        return torch.as_tensor(np.array(out)).reshape(*q.shape[:-1], 3)


def sine_controller(t, x):
    """A smooth, state-dependent test input of shape (N, 2)."""
    return torch.stack([3.0 * torch.sin(5 * t + x[:, 0]), 1.5 * torch.cos(x[:, 1])], -1)


def manual_run(model, q0, qd0, controller, n_steps, scale):
    """Reference: mj_forward, set ctrl and qfrc_applied = -scale qfrc_bias, mj_step."""
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = q0, qd0
    xs = []
    for k in range(n_steps):
        mujoco.mj_forward(model, d)
        x = np.concatenate([d.qpos, d.qvel])
        xs.append(x)
        u = controller(k * model.opt.timestep, torch.as_tensor(x)[None])[0].numpy()
        d.ctrl[:] = u
        d.qfrc_applied[:] = -scale * d.qfrc_bias
        mujoco.mj_step(model, d)
    xs.append(np.concatenate([d.qpos, d.qvel]))
    return np.array(xs)


def test_log_shapes_and_times(assert_close):
    robot = Arm2()
    loop = MujocoLoop(robot, n_envs=3)

    def ctrl(t, x):
        assert x.shape == (3, 4) and x.dtype == torch.float64
        return sine_controller(t, x), {"h": x[:, 0] ** 2, "flag": x[:, :2] > 0}

    log = loop.run(ctrl, 0.05, q0=Q0, progress=False)
    T = 25
    assert isinstance(log, SimLog) and log.n_steps == T and log.n_envs == 3
    assert_close(log.t, torch.arange(T, dtype=torch.float64) * 0.002, "exact")
    for name, shape in [
        ("q", (T, 3, 2)),
        ("qd", (T, 3, 2)),
        ("u_cmd", (T, 3, 2)),
        ("u_applied", (T, 3, 2)),
        ("clipped", (T, 3, 2)),
        ("ee", (T, 3, 3)),
    ]:
        assert tuple(getattr(log, name).shape) == shape, name
    assert log.clipped.dtype == torch.bool
    assert log.states().shape == (T, 3, 4)
    assert log.extras["h"].shape == (T, 3)
    assert log.extras["flag"].dtype == torch.bool
    assert_close(log.extras["h"], log.q[..., 0] ** 2, "exact")
    assert_close(log.q[0], Q0, "exact")
    assert not log.diverged.any() and (log.diverged_step == -1).all()
    x, u, x_next = log.transitions()
    assert x.shape == (T * 3, 4) and u.shape == (T * 3, 2) and x_next.shape == x.shape
    assert_close(x_next[-3:], log.final_state(), "exact")
    assert_close(x_next[:-3], x[3:], "exact")


def test_ee_is_site_position_of_logged_state(assert_close):
    robot = Arm2()
    log = MujocoLoop(robot, n_envs=3).run(sine_controller, 0.02, q0=Q0, progress=False)
    d = mujoco.MjData(robot.model)
    site = mujoco.mj_name2id(robot.model, mujoco.mjtObj.mjOBJ_SITE, "tip")
    for k in (0, 5, 9):
        for i in range(3):
            d.qpos[:] = log.q[k, i].numpy()
            mujoco.mj_kinematics(robot.model, d)
            assert_close(log.ee[k, i], d.site_xpos[site], "exact")


@pytest.mark.parametrize("integrator", ["Euler", "implicitfast", "RK4"])
def test_disturbance_matches_manual_mj_step(integrator, assert_close):
    model = arm2_model(integrator=integrator)
    scales = torch.tensor([0.0, 0.2, -0.5], dtype=torch.float64)
    qd0 = torch.tensor([0.5, -1.0], dtype=torch.float64)
    loop = MujocoLoop(Arm2(model), n_envs=3, disturbance_scale=scales)
    log = loop.run(sine_controller, 0.04, q0=Q0, qd0=qd0, progress=False)
    for i in range(3):
        ref = manual_run(model, Q0[i], qd0, sine_controller, 20, float(scales[i]))
        assert_close(log.states()[:, i], ref[:-1], "exact", msg=f"env {i}")
        assert_close(log.final_state()[i], ref[-1], "exact")
    off = MujocoLoop(Arm2(model), n_envs=3, disturbance=False)
    log_off = off.run(sine_controller, 0.04, q0=Q0, qd0=qd0, progress=False)
    ref0 = manual_run(model, Q0[2], qd0, sine_controller, 20, 0.0)
    assert_close(log_off.states()[:, 2], ref0[:-1], "exact")
    assert (log_off.states()[-1, 2] - log.states()[-1, 2]).abs().max() > 1e-4


def test_disturbance_is_minus_scale_bias_one_step(assert_close):
    """After one step, qfrc_applied == -0.2 qfrc_bias(x_0) and x_1 equals mj_step's."""
    model = arm2_model()
    loop = MujocoLoop(Arm2(model), n_envs=1, disturbance_scale=0.2)
    u0 = torch.tensor([[1.0, -0.5]], dtype=torch.float64)
    log = loop.run(lambda t, x: u0, 0.002, q0=Q0[0], qd0=[0.7, 0.3], progress=False)
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = Q0[0].numpy(), [0.7, 0.3]
    mujoco.mj_forward(model, d)
    bias0 = d.qfrc_bias.copy()
    assert np.abs(bias0).max() > 1.0
    assert_close(loop.data[0].qfrc_applied, -0.2 * bias0, "exact")
    d.ctrl[:] = u0[0].numpy()
    d.qfrc_applied[:] = -0.2 * bias0
    mujoco.mj_step(model, d)
    assert_close(log.final_q[0], d.qpos, "exact")
    assert_close(log.final_qd[0], d.qvel, "exact")


def test_clipping_logged(assert_close):
    robot = Arm2()
    loop = MujocoLoop(robot, n_envs=3)

    def big(t, x):
        return torch.tensor([[50.0, 1.0], [-50.0, -9.0], [3.0, 4.0]], dtype=x.dtype)

    log = loop.run(big, 0.01, q0=Q0, progress=False)
    expect = torch.tensor([[20.0, 1.0], [-20.0, -5.0], [3.0, 4.0]], dtype=torch.float64)
    assert_close(log.u_applied, expect.expand(5, 3, 2), "exact")
    assert_close(log.u_cmd, big(0, Q0).expand(5, 3, 2), "exact")
    mask = torch.tensor([[True, False], [True, True], [False, False]])
    assert torch.equal(log.clipped, mask.expand(5, 3, 2))
    # What MuJoCo actually applied on the last step.
    for i in range(3):
        assert_close(loop.data[i].actuator_force, expect[i], "exact")


def test_dt_override_copies_model():
    robot = Arm2()
    loop = MujocoLoop(robot, n_envs=1, dt=1e-3)
    assert robot.model.opt.timestep == 0.002 and loop.dt == 1e-3
    log = loop.run(sine_controller, 0.01, progress=False)
    assert log.n_steps == 10 and log.dt == 1e-3
    assert MujocoLoop(robot).dt == 0.002


@pytest.mark.parametrize("stepper", STEPPERS)
def test_nan_controller_marks_only_that_env(stepper, assert_close):
    robot = Arm2Rollout()

    def ctrl(t, x, bad_env=None):
        u = sine_controller(t, x)
        if bad_env is not None and t >= 5 * 0.002 - 1e-12:
            u[bad_env, 0] = float("nan")
        return u

    clean = MujocoLoop(robot, n_envs=3, stepper=stepper).run(
        ctrl, 0.04, q0=Q0, progress=False
    )
    with pytest.warns(NumericalWarning, match="1 of 3"):
        log = MujocoLoop(robot, n_envs=3, stepper=stepper).run(
            lambda t, x: ctrl(t, x, bad_env=1), 0.04, q0=Q0, progress=False
        )
    assert log.stepper == stepper
    assert log.diverged.tolist() == [False, True, False]
    assert log.diverged_step.tolist() == [-1, 5, -1]
    for i in (0, 2):
        assert_close(log.states()[:, i], clean.states()[:, i], "exact")
    assert_close(log.states()[:6, 1], clean.states()[:6, 1], "exact")
    # Frozen at x_5, nothing applied from step 5 on, not reported as clipped.
    assert_close(log.states()[5:, 1], log.states()[5, 1].expand(15, 4), "exact")
    assert_close(log.final_state()[1], log.states()[5, 1], "exact")
    assert (log.u_applied[5:, 1] == 0).all() and not log.clipped[:, 1].any()
    assert torch.isnan(log.u_cmd[5, 1, 0])
    valid = log.valid()
    assert valid[:, 1].sum() == 5 and valid[:, [0, 2]].all()
    x, _, _ = log.transitions()
    assert x.shape[0] == 20 * 2 + 5 and torch.isfinite(x).all()


@pytest.mark.parametrize("stepper", STEPPERS)
@pytest.mark.parametrize("torque", [1e9, 1e12])  # bad qacc; bad ctrl
def test_unstable_state_marks_env_diverged(
    torque, stepper, tmp_path, monkeypatch, assert_close
):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT on its warnings
    model = arm2_model(limits=("", ""))  # no ctrl limits: a huge torque blows up

    def ctrl(t, x):
        u = torch.zeros(3, 2, dtype=x.dtype)
        if t > 0.005:
            u[2] = torque
        return u

    loop = MujocoLoop(Arm2Rollout(model), n_envs=3, stepper=stepper)
    with pytest.warns(NumericalWarning):
        log = loop.run(ctrl, 0.02, q0=Q0, progress=False)
    assert log.diverged.tolist() == [False, False, True]
    k = int(log.diverged_step[2])
    assert k == 3  # the first step with t > 0.005
    assert torch.isfinite(log.states()).all()
    assert_close(log.states()[k:, 2], log.states()[k, 2].expand(10 - k, 4), "exact")
    assert (log.u_applied[k:, 2] == 0).all()


def test_progress_bar_on_and_off(capsys, assert_close):
    loop = MujocoLoop(Arm2(), n_envs=2)
    a = loop.run(sine_controller, 0.4, q0=Q0[:2], progress=True)
    b = loop.run(sine_controller, 0.4, q0=Q0[:2], progress=False)
    assert_close(a.states(), b.states(), "exact")  # reruns start afresh


def test_default_initial_state_is_keyframe_or_qpos0():
    log = MujocoLoop(Arm2(), n_envs=2).run(
        lambda t, x: torch.zeros(2, 2, dtype=x.dtype), 0.004, progress=False
    )
    assert (log.q[0] == 0).all() and (log.qd[0] == 0).all()


def test_bad_inputs():
    robot = Arm2()
    with pytest.raises(ConfigurationError, match="n_envs"):
        MujocoLoop(robot, n_envs=0)
    with pytest.raises(ConfigurationError, match="n_envs"):
        MujocoLoop(robot, n_envs=-2)
    with pytest.raises(ShapeError, match="disturbance_scale"):
        MujocoLoop(robot, n_envs=3, disturbance_scale=torch.ones(2))
    with pytest.raises(ConfigurationError, match="dt"):
        MujocoLoop(robot, dt=0.0)
    with pytest.raises(ModelError, match="nosuch"):
        MujocoLoop(Arm2(ee_site="nosuch"))
    with pytest.raises(ModelError, match="model"):
        MujocoLoop(object())
    loop = MujocoLoop(robot, n_envs=3)
    with pytest.raises(ShapeError, match="q0"):
        loop.run(sine_controller, 0.01, q0=torch.zeros(3), progress=False)
    with pytest.raises(ShapeError, match="q0"):
        loop.run(sine_controller, 0.01, q0=torch.zeros(2, 2), progress=False)
    with pytest.raises(ShapeError, match="qd0"):
        loop.run(sine_controller, 0.01, qd0=torch.zeros(4, 2), progress=False)
    with pytest.raises(ConfigurationError, match="horizon"):
        loop.run(sine_controller, 0.0, progress=False)
    with pytest.raises(ShapeError, match=r"`u` of shape \(3, 2\), got \(3, 3\)"):
        loop.run(lambda t, x: torch.zeros(3, 3), 0.01, progress=False)
    with pytest.raises(ShapeError, match="`u`"):
        loop.run(lambda t, x: torch.zeros(2), 0.01, progress=False)
    with pytest.raises(TypeError, match="torch.Tensor"):
        loop.run(lambda t, x: np.zeros((3, 2)), 0.01, progress=False)
    with pytest.raises(ShapeError, match="extras"):
        loop.run(
            lambda t, x: (torch.zeros(3, 2), {"h": torch.zeros(2)}),
            0.01,
            progress=False,
        )


# ------------------------------------------------------------- rollout stepper
def clipping_controller(t, x):
    """State-dependent, and beyond both ctrlranges (±20, ±5) on env 1."""
    u = sine_controller(t, x)
    u[1] = u[1] * 12.0
    return u


@pytest.mark.parametrize("integrator", ["Euler", "implicitfast", "RK4"])
def test_rollout_equals_loop_bit_for_bit(integrator):
    """With MuJoCo's own bias and site position the two steppers agree exactly."""
    model = arm2_model(integrator=integrator)
    scales = torch.tensor([0.0, 0.3, -0.5], dtype=torch.float64)
    qd0 = torch.tensor([0.5, -1.0], dtype=torch.float64)
    logs = {}
    for stepper in STEPPERS:
        loop = MujocoLoop(
            Arm2Rollout(model), n_envs=3, disturbance_scale=scales, stepper=stepper
        )
        logs[stepper] = loop.run(
            clipping_controller, 0.4, q0=Q0, qd0=qd0, progress=False
        )
        assert logs[stepper].stepper == stepper
    a, b = logs["loop"], logs["rollout"]
    assert a.clipped[:, 1].any() and not a.clipped[:, 0].any()
    for name in ("q", "qd", "u_applied", "ee", "final_q", "final_qd"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert torch.equal(a.clipped, b.clipped)


def panda_pd(panda, target):
    def ctrl(t, x):
        q, qd = x[:, :7], x[:, 7:]
        u = 400.0 * (target - q) - 20.0 * qd + panda.bias(q, qd)
        u[1] = u[1] + 200.0 * math.sin(20.0 * t)  # beyond the torque limits
        return u

    return ctrl


def test_rollout_equals_loop_panda(assert_close):
    """Panda, 300 steps, per-env disturbance scales, clipping, one env pressed
    into a joint limit: the rollout stepper (torch bias and kinematics) agrees
    with the per-environment loop (MuJoCo's qfrc_bias and site_xpos) to 1e-10."""
    panda = Panda()
    g = torch.Generator().manual_seed(0)
    q0 = torch.tensor(panda.model.key_qpos[0], dtype=torch.float64)
    q0 = q0 + 0.05 * torch.randn(4, 7, generator=g, dtype=torch.float64)
    target = q0.clone()
    target[3, 0] = panda.q_max[0] + 0.3  # through the limit of joint 1
    scales = torch.tensor([0.0, 0.1, 0.2, 0.3], dtype=torch.float64)
    logs = {}
    for stepper in STEPPERS:
        loop = MujocoLoop(panda, 4, disturbance_scale=scales, stepper=stepper)
        logs[stepper] = loop.run(panda_pd(panda, target), 0.3, q0=q0, progress=False)
    a, b = logs["loop"], logs["rollout"]
    assert a.clipped[:, 1].any() and not a.clipped[:, 0].any()
    assert a.q[:, 3, 0].max() > panda.q_max[0]  # the limit constraint was active
    assert_close(b.states(), a.states(), "tight")
    assert_close(b.final_state(), a.final_state(), "tight")
    assert_close(b.ee, a.ee, "tight")
    assert_close(b.u_applied, a.u_applied, "tight")
    assert torch.equal(a.clipped, b.clipped)


def test_rollout_data_hold_final_state(assert_close):
    model = arm2_model()
    loop = MujocoLoop(Arm2Rollout(model), n_envs=3, stepper="rollout")
    log = loop.run(sine_controller, 0.02, q0=Q0, progress=False)
    for i in range(3):
        assert_close(loop.data[i].qpos, log.final_q[i], "exact")
        assert_close(loop.data[i].qvel, log.final_qd[i], "exact")
        assert_close(loop.data[i].ctrl, log.u_cmd[-1, i], "exact")


def test_stepper_selection():
    n = ROLLOUT_MIN_ENVS
    assert MujocoLoop(Arm2Rollout(), n_envs=n).stepper == "rollout"
    assert MujocoLoop(Arm2Rollout(), n_envs=n - 1).stepper == "loop"
    assert MujocoLoop(Arm2Rollout(), n_envs=n, stepper="loop").stepper == "loop"
    assert MujocoLoop(Arm2Rollout(), n_envs=1, stepper="rollout").stepper == "rollout"
    # A robot whose controller's pass the stepper reuses: rollout from fewer.
    m = ROLLOUT_MIN_ENVS_SHARED
    assert MujocoLoop(Panda(), n_envs=m).stepper == "rollout"
    assert MujocoLoop(Panda(), n_envs=m - 1).stepper == "loop"
    # The plain stub has no ee_position: auto keeps the loop, rollout refuses.
    assert MujocoLoop(Arm2(), n_envs=n).stepper == "loop"
    with pytest.raises(ConfigurationError, match="ee_position"):
        MujocoLoop(Arm2(), n_envs=2, stepper="rollout")
    # Without an end effector and without a disturbance it needs neither.
    bare = Arm2(ee_site=None)
    loop = MujocoLoop(bare, n_envs=2, disturbance=False, stepper="rollout")
    log = loop.run(sine_controller, 0.01, q0=Q0[:2], progress=False)
    assert (log.ee == 0).all()
    with pytest.raises(ConfigurationError, match="stepper"):
        MujocoLoop(Arm2(), stepper="fast")
    with pytest.raises(ConfigurationError, match="threads"):
        MujocoLoop(Arm2(), threads=0)


def test_rollout_shares_controller_pass_panda(assert_close):
    """A controller that makes the Panda's kinematics pass on the state tensor it
    is given: the rollout stepper takes the disturbance bias and the logged
    end-effector positions from that pass (also after one environment is
    frozen by a NaN command) and still agrees with the per-environment loop
    (MuJoCo's qfrc_bias and site_xpos) to 1e-10."""
    panda = Panda()
    g = torch.Generator().manual_seed(1)
    q0 = torch.tensor(panda.model.key_qpos[0], dtype=torch.float64)
    q0 = q0 + 0.05 * torch.randn(3, 7, generator=g, dtype=torch.float64)
    target = q0 + 0.2
    passes = {"shared": 0}

    def ctrl(t, x):
        terms = panda.second_order_terms(x, validate=False)
        assert panda.cached_terms(x) is terms
        passes["shared"] += 1
        q, qd = x[:, :7], x[:, 7:]
        a = 100.0 * (target - q) - 20.0 * qd
        u = (terms.mass_matrix @ a.unsqueeze(-1)).squeeze(-1) + terms.bias
        if t >= 0.1:
            u[2] = float("nan")
        return u

    scales = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    logs = {}
    for stepper in STEPPERS:
        loop = MujocoLoop(panda, 3, disturbance_scale=scales, stepper=stepper)
        with pytest.warns(NumericalWarning):
            logs[stepper] = loop.run(ctrl, 0.2, q0=q0, progress=False)
    a, b = logs["loop"], logs["rollout"]
    assert a.diverged.tolist() == [False, False, True]
    assert torch.equal(a.diverged_step, b.diverged_step)
    assert_close(b.states(), a.states(), "tight")
    assert_close(b.ee, a.ee, "tight")
    assert_close(b.final_state(), a.final_state(), "tight")
