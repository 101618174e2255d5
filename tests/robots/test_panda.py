"""Panda against MuJoCo: kinematics, dynamics, one-step accelerations, errors."""

from __future__ import annotations

import math
import re
import shutil

import mujoco
import numpy as np
import pytest
import pytorch_kinematics as pk
import torch

from torchcbf import ControlAffineSystem
from torchcbf.errors import ModelError, NonFiniteError, ShapeError
from torchcbf.robots import Panda
from torchcbf.robots.panda import DEFAULT_MJCF

Q0 = [0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, 3 * math.pi / 4, math.pi / 4]
N_STATES = 200
# The README's agreement figures with MuJoCo, with a small margin (measured on
# these states: site 6e-16 m, M 7e-15, bias 6e-14, qacc 2.5e-12).
SITE_TOL, M_TOL, BIAS_TOL, QACC_TOL = 1e-14, 2e-14, 2e-13, 1e-11


@pytest.fixture(scope="module")
def panda():
    return Panda()


def random_states(panda, n, seed=0, margin=0.0):
    rng = np.random.default_rng(seed)
    lo = panda.q_min.numpy() + margin
    hi = panda.q_max.numpy() - margin
    q = rng.uniform(lo, hi, size=(n, 7))
    qd = rng.uniform(-2.0, 2.0, size=(n, 7))
    return q, qd


def test_pytorch_kinematics_builds_chain_from_our_mjcf():
    # pytorch-kinematics 0.10 raises KeyError np.int32(3) with mujoco >= 3.12;
    # the package pins mujoco < 3.12. This fails loudly if the pair breaks.
    try:
        chain = pk.build_chain_from_mjcf(DEFAULT_MJCF.read_text())
    except Exception as e:  # noqa: BLE001 - any failure here is the regression
        pytest.fail(
            f"pytorch_kinematics.build_chain_from_mjcf failed with mujoco "
            f"{mujoco.__version__} (pinned < 3.12): {type(e).__name__}: {e}"
        )
    assert chain.get_joint_parameter_names() == [f"joint{i}" for i in range(1, 8)]
    assert "tcp" in chain.frame_to_idx


def test_attributes(panda, assert_close):
    assert isinstance(panda, ControlAffineSystem)
    assert (panda.state_dim, panda.input_dim, panda.disturbance_dim) == (14, 7, 7)
    assert panda.nq == 7 and panda.ee_site == "tcp"
    assert panda.mjcf_path == DEFAULT_MJCF.resolve()
    assert isinstance(panda.model, mujoco.MjModel)
    assert panda.model.opt.timestep == 0.001
    assert_close(panda.torque_limits, [87.0] * 4 + [12.0] * 3, "exact")
    assert_close(panda.q_min[3], -3.0718, "exact")
    assert_close(panda.q_max[5], 3.7525, "exact")
    assert_close(torch.as_tensor(panda.model.dof_armature), [0.1] * 7, "exact")


def test_tcp_and_gravity_at_q0_match_facts(panda, assert_close):
    q0 = torch.tensor(Q0, dtype=torch.float64)
    assert_close(panda.ee_position(q0), [0.4299, 0.0, 0.6107], 1e-4)
    G = panda.bias(q0, torch.zeros(7, dtype=torch.float64))
    # The facts print two decimals.
    assert_close(G, [0.0, -4.53, -0.64, 22.56, 0.63, 2.82, -0.02], 6e-3)


def test_ee_position_matches_mujoco_site(panda, assert_close):
    q, _ = random_states(panda, N_STATES, seed=1)
    model = panda.model
    data = mujoco.MjData(model)
    ref = []
    for qi in q:
        data.qpos[:] = qi
        mujoco.mj_kinematics(model, data)
        ref.append(data.site("tcp").xpos.copy())
    ee = panda.ee_position(torch.as_tensor(q).reshape(4, N_STATES // 4, 7))
    assert ee.shape == (4, N_STATES // 4, 3)
    assert_close(ee.reshape(-1, 3), np.stack(ref), SITE_TOL)


def test_ee_position_second_derivatives(panda):
    # HOCBF chains need d²p/dq²; pytorch-kinematics' analytical backward is
    # first-order only, so ee_position must use plain autograd.
    q = torch.as_tensor(random_states(panda, 2, seed=2)[0]).requires_grad_(True)
    assert torch.autograd.gradcheck(panda.ee_position, (q,))
    assert torch.autograd.gradgradcheck(panda.ee_position, (q,))


def test_mass_matrix_and_bias_match_mujoco(panda, assert_close):
    q, qd = random_states(panda, N_STATES, seed=3)
    model, data = panda.model, mujoco.MjData(panda.model)
    M_ref, b_ref = [], []
    for qi, qdi in zip(q, qd, strict=True):
        data.qpos[:], data.qvel[:] = qi, qdi
        mujoco.mj_forward(model, data)
        M = np.zeros((7, 7))
        mujoco.mj_fullM(model, data, M)
        M_ref.append(M)
        b_ref.append(data.qfrc_bias.copy())
    qt, qdt = torch.as_tensor(q), torch.as_tensor(qd)
    assert_close(panda.mass_matrix(qt), np.stack(M_ref), M_TOL)
    assert_close(panda.bias(qt, qdt), np.stack(b_ref), BIAS_TOL)


@pytest.mark.parametrize("scale", [0.0, 0.2])
def test_one_step_accelerations_match_mujoco(panda, scale, assert_close):
    """qacc from MuJoCo equals f + g u (+ D δ with δ = -M^{-1} scale (C q' + G))."""
    q, qd = random_states(panda, N_STATES, seed=4, margin=0.05)
    rng = np.random.default_rng(5)
    tau = panda.torque_limits.numpy()
    u = rng.uniform(-0.95 * tau, 0.95 * tau, size=(N_STATES, 7))
    model, data = panda.model, mujoco.MjData(panda.model)
    qacc = []
    for qi, qdi, ui in zip(q, qd, u, strict=True):
        data.qpos[:], data.qvel[:], data.ctrl[:] = qi, qdi, ui
        data.qfrc_applied[:] = 0.0
        mujoco.mj_forward(model, data)
        data.qfrc_applied[:] = -scale * data.qfrc_bias
        mujoco.mj_forward(model, data)
        assert_close(data.actuator_force, ui, "exact", msg="actuator clipped")
        assert data.nefc == 0
        qacc.append(data.qacc.copy())
    x = panda.state(torch.as_tensor(q), torch.as_tensor(qd))
    ut = torch.as_tensor(u)
    f, g = panda.dynamics_terms(x)
    M, b = panda.rigid_body.mass_matrix_and_bias(x[..., :7], x[..., 7:])
    delta = -scale * torch.linalg.solve(M, b)
    xdot = f + (g @ ut.unsqueeze(-1)).squeeze(-1)
    xdot = xdot + (panda.D(x) @ delta.unsqueeze(-1)).squeeze(-1)
    assert_close(xdot[..., :7], x[..., 7:], "exact")
    assert_close(xdot[..., 7:], np.stack(qacc), QACC_TOL)
    assert_close(panda.dynamics(x, ut, delta), xdot, 1e-10)
    if scale == 0.0:
        assert_close(panda.forward_dynamics(x, ut), xdot[..., 7:], 1e-10)


def test_f_g_D_shapes_and_consistency(panda, assert_close):
    q, qd = random_states(panda, 12, seed=6)
    x = panda.state(torch.as_tensor(q), torch.as_tensor(qd)).reshape(3, 4, 14)
    f, g = panda.dynamics_terms(x)
    D = panda.D(x)
    assert (
        f.shape == (3, 4, 14) and g.shape == (3, 4, 14, 7) and D.shape == (3, 4, 14, 7)
    )
    assert_close(panda.f(x), f, 1e-12)
    assert_close(panda.g(x), g, 1e-12)
    assert_close(g[..., :7, :], torch.zeros(3, 4, 7, 7), "exact")
    M = panda.mass_matrix(x[..., :7])
    assert_close(M @ g[..., 7:, :], torch.eye(7).expand(3, 4, 7, 7), 1e-10)
    assert_close(D[..., 7:, :], torch.eye(7).expand(3, 4, 7, 7), "exact")
    assert_close(D[..., :7, :], torch.zeros(3, 4, 7, 7), "exact")
    # Batched equals a loop over the slices.
    f_loop = torch.stack([panda.f(xi) for xi in x.reshape(-1, 14)]).reshape(f.shape)
    assert_close(f, f_loop, 1e-12)
    q_back, qd_back = panda.split_state(x)
    assert_close(panda.state(q_back, qd_back), x, "exact")
    panda.validate(x)


def test_gradcheck_f_and_g(panda):
    q, qd = random_states(panda, 1, seed=7)
    x = panda.state(torch.as_tensor(q), torch.as_tensor(qd)).requires_grad_(True)
    assert torch.autograd.gradcheck(panda.f, (x,))
    assert torch.autograd.gradcheck(panda.g, (x,), fast_mode=True)


def test_float32_inputs(panda, assert_close):
    q, qd = random_states(panda, 3, seed=8)
    x64 = panda.state(torch.as_tensor(q), torch.as_tensor(qd))
    x32 = x64.float()
    assert panda.f(x32).dtype == torch.float32
    assert panda.ee_position(x32[..., :7]).dtype == torch.float32
    assert_close(panda.ee_position(x32[..., :7]), panda.ee_position(x64[..., :7]), 1e-5)


@pytest.mark.parametrize(
    ("method", "args", "name", "shape"),
    [
        ("mass_matrix", [(5, 3)], "q", "(5, 3)"),
        ("ee_position", [(5, 3)], "q", "(5, 3)"),
        ("bias", [(5, 7), (5, 6)], "qd", "(5, 6)"),
        ("state", [(7,), (2, 8)], "qd", "(2, 8)"),
        ("f", [(5, 7)], "x", "(5, 7)"),
        ("g", [(14, 1)], "x", "(14, 1)"),
        ("D", [(13,)], "x", "(13,)"),
        ("split_state", [(5, 3)], "x", "(5, 3)"),
    ],
)
def test_wrong_shapes_name_the_argument(panda, method, args, name, shape):
    tensors = [torch.zeros(s, dtype=torch.float64) for s in args]
    with pytest.raises(ShapeError, match=rf"`{name}` of shape \(\.\.\., \d+\), got "):
        getattr(panda, method)(*tensors)
    with pytest.raises(ShapeError, match=re.escape(shape)):
        getattr(panda, method)(*tensors)


def test_u_shape_and_broadcast_errors(panda):
    x = torch.zeros(3, 14, dtype=torch.float64)
    with pytest.raises(ShapeError, match="`u`"):
        panda.forward_dynamics(x, torch.zeros(3, 6, dtype=torch.float64))
    with pytest.raises(ShapeError, match="do not broadcast"):
        panda.state(torch.zeros(3, 7), torch.zeros(2, 7))


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_inputs(panda, bad):
    x = torch.zeros(2, 14, dtype=torch.float64)
    x[1, 9] = bad
    with pytest.raises(NonFiniteError, match="`x`"):
        panda.f(x)
    with pytest.raises(NonFiniteError, match="`qd`"):
        panda.bias(x[..., :7], x[..., 7:])
    with pytest.raises(NonFiniteError, match="`q`"):
        panda.ee_position(x[..., 3:10])


def test_validate_inputs_off_skips_checks():
    panda = Panda(validate_inputs=False)
    x = torch.zeros(2, 14, dtype=torch.float64)
    x[0, 0] = float("nan")
    assert torch.isnan(panda.f(x)[0]).any()


def test_missing_mjcf(tmp_path):
    with pytest.raises(ModelError, match="`mjcf_path`"):
        Panda(mjcf_path=tmp_path / "nope.xml")


def test_unknown_site_lists_available():
    with pytest.raises(ModelError, match=r"`ee_site` 'gripper'.*'tcp'"):
        Panda(ee_site="gripper")


def test_wrong_robot_model(tmp_path):
    path = tmp_path / "one.xml"
    path.write_text(
        "<mujoco><worldbody><body><joint/><geom size='0.1'/><site name='tcp'/>"
        "</body></worldbody></mujoco>"
    )
    with pytest.raises(ModelError, match="7 joints"):
        Panda(mjcf_path=path)


def test_other_mjcf_path_and_site(tmp_path, assert_close):
    path = tmp_path / "copy.xml"
    shutil.copy(DEFAULT_MJCF, path)
    panda = Panda(mjcf_path=str(path), ee_site="flange")
    assert panda.mjcf_path == path.resolve() and panda.ee_site == "flange"
    q = torch.as_tensor(random_states(panda, 5, seed=9)[0])
    data = mujoco.MjData(panda.model)
    ref = []
    for qi in q.numpy():
        data.qpos[:] = qi
        mujoco.mj_kinematics(panda.model, data)
        ref.append(data.site("flange").xpos.copy())
    assert_close(panda.ee_position(q), np.stack(ref), "tight")


@pytest.mark.slow
def test_compiled_kinematics_pass_equals_eager(assert_close):
    """``Panda.compile()``: the no-grad float64 ``second_order_terms`` run one
    compiled graph (the elementwise Cholesky included) equal to the eager pass
    to 1e-10; gradient calls stay eager; the input checks still run; the
    result is still shared through ``cached_terms``."""
    eager, comp = Panda(), Panda()
    # the Python wrapper (quicker to build; the filter's compile test takes the
    # default C++ wrapper)
    assert comp.compile(dynamic=False, options={"cpp_wrapper": False}) is comp
    g = torch.Generator().manual_seed(8)
    lo, hi = eager.q_min, eager.q_max
    q = lo + (hi - lo) * (
        0.1 + 0.8 * torch.rand(6, 7, generator=g, dtype=torch.float64)
    )
    x = torch.cat([q, 0.5 * torch.randn(6, 7, generator=g, dtype=torch.float64)], -1)
    calls = []
    graph = comp._compiled_terms
    comp._compiled_terms = lambda x_: (calls.append(1), graph(x_))[1]
    a = eager.second_order_terms(x.clone())
    xc = x.clone()
    b = comp.second_order_terms(xc)
    assert calls == [1] and comp.cached_terms(xc) is b
    for name in ("acc", "B", "mass_matrix", "bias"):
        assert_close(getattr(b, name), getattr(a, name), "tight", rel=True, msg=name)
    for name in ("p", "J", "v", "dv_dq"):
        assert_close(getattr(b.ee, name), getattr(a.ee, name), "tight", msg=name)
    xg = x.clone().requires_grad_(True)
    out = comp.second_order_terms(xg)
    assert calls == [1] and out.acc.requires_grad
    bad = x.clone()
    bad[2, 9] = float("nan")
    with pytest.raises(NonFiniteError, match="`x`"):
        comp.second_order_terms(bad)
