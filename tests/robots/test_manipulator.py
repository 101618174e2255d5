"""Manipulator (any serial hinge arm from MJCF) and its presets against MuJoCo.

For the Panda, the UR5e-like and the iiwa-like model, and a test arm of MJCF
conventions those three do not use (``conventions_arm.xml``: joint reference
angles, off-origin anchors, every frame orientation): ``M``, ``C q' + G``, the
one-step accelerations, the end-effector site's position and Jacobian and a set
of link points (positions, Jacobians, ``J q'``, ``∂(J q')/∂q``) from the shared
pass, against ``mj_fullM``, ``qfrc_bias``, ``qacc``, ``site_xpos``,
``mj_jacSite`` and ``mj_jac`` on random states; the models against the
published numbers they were written from; the refusals; a MuJoCo loop run.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from torchcbf.errors import ConfigurationError, ModelError, ModelWarning
from torchcbf.robots import IIWA14, Manipulator, Panda, PointSet, UR5e
from torchcbf.robots.panda import DEFAULT_MJCF as PANDA_MJCF
from torchcbf.sim import ComputedTorquePD, MujocoLoop, QuinticReference

N_STATES = 100
TOL = 1e-10  # the bound; measured maxima are printed with -s
CONVENTIONS_MJCF = Path(__file__).with_name("conventions_arm.xml")
ARMS = {
    "panda": Panda,
    "ur5e": UR5e,
    "iiwa14": IIWA14,
    "conventions": lambda: Manipulator(CONVENTIONS_MJCF, ee_site="tip"),
}


@pytest.fixture(scope="module", params=list(ARMS))
def arm(request):
    robot = ARMS[request.param]()
    # points from the collision capsules plus the ee site itself, in one pass
    pts = robot.collision_points(per_link=3)
    robot.set_points(
        PointSet(
            (*pts.names, "ee"),
            (*pts.points, robot.ee_site),
            torch.cat([pts.radii, torch.zeros(1, dtype=torch.float64)]),
        )
    )
    return robot


def random_states(arm, n, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(arm.q_min.numpy(), arm.q_max.numpy(), size=(n, arm.nq))
    qd = rng.uniform(-2.0, 2.0, size=(n, arm.nq))
    return q, qd


def _point_body_and_offset(model, spec):
    """(body id, offset in that body's frame) of a point specification."""
    if isinstance(spec, str):
        sid = model.site(spec).id
        return int(model.site_bodyid[sid]), np.array(model.site_pos[sid])
    body, offset = spec
    bid = body if isinstance(body, int) else model.body(body).id
    return bid, np.asarray(offset, dtype=np.float64)


def mujoco_reference(arm, q, qd):
    """MuJoCo's M, qfrc_bias, ee site position and Jacobian, and each point's
    world position and Jacobian (mj_jac on its body), per state."""
    model, data = arm.model, mujoco.MjData(arm.model)
    nv, site = model.nv, model.site(arm.ee_site).id
    points = [_point_body_and_offset(model, s) for s in arm.point_specs]
    out = {k: [] for k in ("M", "bias", "ee_p", "ee_J", "pt_p", "pt_J")}
    for qi, qdi in zip(q, qd, strict=True):
        data.qpos[:], data.qvel[:] = qi, qdi
        mujoco.mj_forward(model, data)
        M = np.zeros((nv, nv))
        mujoco.mj_fullM(model, data, M)
        jacp = np.zeros((3, nv))
        mujoco.mj_jacSite(model, data, jacp, None, site)
        out["M"].append(M)
        out["bias"].append(data.qfrc_bias.copy())
        out["ee_p"].append(data.site_xpos[site].copy())
        out["ee_J"].append(jacp.T.copy())
        ps, Js = [], []
        for body, offset in points:
            p = data.xpos[body] + data.xmat[body].reshape(3, 3) @ offset
            mujoco.mj_jac(model, data, jacp, None, p, body)
            ps.append(p)
            Js.append(jacp.T.copy())
        out["pt_p"].append(ps)
        out["pt_J"].append(Js)
    return {k: torch.as_tensor(np.array(v)) for k, v in out.items()}


def _max_err(a, b) -> float:
    return float((torch.as_tensor(a) - torch.as_tensor(b)).abs().max())


def _report(arm, name, err):
    print(f"{type(arm).__name__:8s} {name:10s} max |err| = {err:.2e}")
    assert err <= TOL, f"{type(arm).__name__} {name}: {err:.3e} > {TOL:.0e}"


# ------------------------------------------------------------ against MuJoCo
def test_pass_matches_mujoco(arm):
    """M, C q' + G, the ee site's p, J, v and every point's p, J, v from one
    second_order_terms call equal MuJoCo to 1e-10."""
    q, qd = random_states(arm, N_STATES, seed=1)
    ref = mujoco_reference(arm, q, qd)
    x = arm.state(torch.as_tensor(q), torch.as_tensor(qd))
    t = arm.second_order_terms(x)
    K = len(arm.point_names)
    assert t.ee.J.shape == (N_STATES, arm.nq, 3) and t.ee.p.shape == (N_STATES, 3)
    assert t.points.p.shape == (N_STATES, K, 3)
    assert t.points.J.shape == (N_STATES, K, arm.nq, 3)
    assert t.points.dv_dq.shape == (N_STATES, K, arm.nq, 3)
    qd_t = torch.as_tensor(qd)
    _report(arm, "M", _max_err(t.mass_matrix, ref["M"]))
    _report(arm, "bias", _max_err(t.bias, ref["bias"]))
    _report(arm, "ee p", _max_err(t.ee.p, ref["ee_p"]))
    _report(arm, "ee J", _max_err(t.ee.J, ref["ee_J"]))
    _report(arm, "ee v", _max_err(t.ee.v, (ref["ee_J"] * qd_t[..., None]).sum(-2)))
    _report(arm, "points p", _max_err(t.points.p, ref["pt_p"]))
    _report(arm, "points J", _max_err(t.points.J, ref["pt_J"]))
    v_ref = (ref["pt_J"] * qd_t[:, None, :, None]).sum(-2)
    _report(arm, "points v", _max_err(t.points.v, v_ref))
    # the ee site as the last point gives the ee terms
    for name in ("p", "J", "v", "dv_dq"):
        last = getattr(t.points, name)[:, -1]
        assert _max_err(last, getattr(t.ee, name)) <= 1e-14, name
    assert _max_err(arm.point_positions(x[..., : arm.nq]), t.points.p) <= 1e-12
    assert _max_err(arm.mass_matrix(x[..., : arm.nq]), t.mass_matrix) == 0.0


def _random_chain_xml(rng: np.random.Generator) -> tuple[int, str]:
    """A random serial hinge chain of 1 to 9 joints: random body poses, joint
    axes (not unit), anchors off the body origin, reference angles, ranges,
    inertias at random poses, welded bodies, a rotated tip site and a random
    gravity vector."""
    n = int(rng.integers(1, 10))

    def vec(scale=1.0):
        return " ".join(f"{x:.6f}" for x in rng.normal(size=3) * scale)

    def quat():
        q = rng.normal(size=4)
        return " ".join(f"{x:.6f}" for x in q / np.linalg.norm(q))

    body = f'<site name="tip" pos="{vec(0.1)}" quat="{quat()}"/>'
    for k in reversed(range(n)):
        lo, hi = sorted(rng.uniform(-3, 3, size=2))
        ref = rng.uniform(-1, 1) if rng.random() < 0.7 else 0.0
        inertia = " ".join(f"{x:.5f}" for x in rng.uniform(0.004, 0.006, size=3))
        welded = ""
        if rng.random() < 0.3:
            welded = (
                f'<body pos="{vec(0.1)}" quat="{quat()}"><geom type="sphere" '
                f'size="0.02" mass="{rng.uniform(0.1, 1):.3f}"/></body>'
            )
        body = (
            f'<body name="l{k}" pos="{vec(0.2)}" quat="{quat()}">'
            f'<joint name="j{k}" axis="{vec()}" pos="{vec(0.05)}" ref="{ref:.5f}" '
            f'range="{lo:.4f} {hi:.4f}"/><inertial pos="{vec(0.05)}" '
            f'quat="{quat()}" mass="{rng.uniform(0.2, 3):.4f}" '
            f'diaginertia="{inertia}"/>{welded}{body}</body>'
        )
    motors = "".join(f'<motor joint="j{k}" ctrlrange="-5 5"/>' for k in range(n))
    xml = (
        f'<mujoco><option gravity="{vec(5)}"/><worldbody>{body}</worldbody>'
        f"<actuator>{motors}</actuator></mujoco>"
    )
    return n, xml


@pytest.mark.parametrize("seed", range(10))
def test_random_serial_chains_match_mujoco(seed):
    """M, C q' + G, the tip site's position and Jacobian, and a point's, on
    random serial chains (not models written for the tests) equal MuJoCo's
    to 1e-10."""
    rng = np.random.default_rng(seed)
    n, xml = _random_chain_xml(rng)
    model = mujoco.MjModel.from_xml_string(xml)
    arm = Manipulator(model, ee_site="tip")
    arm.set_points([(f"l{n - 1}", (0.05, -0.02, 0.1))])
    q = rng.uniform(arm.q_min.numpy(), arm.q_max.numpy(), size=(8, n))
    qd = rng.normal(size=(8, n))
    t = arm.second_order_terms(arm.state(torch.as_tensor(q), torch.as_tensor(qd)))
    ref = mujoco_reference(arm, q, qd)
    for name, ours, theirs in (
        ("M", t.mass_matrix, ref["M"]),
        ("bias", t.bias, ref["bias"]),
        ("ee p", t.ee.p, ref["ee_p"]),
        ("ee J", t.ee.J, ref["ee_J"]),
        ("point p", t.points.p[:, 0], ref["pt_p"][:, 0]),
        ("point J", t.points.J[:, 0], ref["pt_J"][:, 0]),
    ):
        _report(arm, f"{name} (n={n})", _max_err(ours, theirs))


def test_reference_chain_takes_joint_reference_angles(tmp_path, assert_close):
    """The pytorch-kinematics reference rotates by ``q - ref`` as MuJoCo does
    (the conventions arm without its off-origin anchors), and refuses the
    anchors it cannot represent."""
    text = CONVENTIONS_MJCF.read_text()
    text = text.replace(' pos="0.01 0.02 0"', "").replace(' pos="0 0 0.02"', "")
    path = tmp_path / "no_anchors.xml"
    path.write_text(text)
    arm = Manipulator(path, ee_site="tip")
    assert np.any(arm.model.qpos0 != 0.0)
    q = torch.as_tensor(random_states(arm, 20, seed=5)[0])
    assert_close(arm._ee_position_pk(q), arm.ee_position(q), 1e-12)
    with pytest.raises(ModelError, match="nonzero `pos`"):
        ARMS["conventions"]()._ee_position_pk(q)


def test_accelerations_match_mujoco(arm):
    """f + g u equals MuJoCo's qacc under random in-range torques."""
    q, qd = random_states(arm, 40, seed=2)
    rng = np.random.default_rng(3)
    tau = arm.torque_limits.numpy()
    u = rng.uniform(-0.9 * tau, 0.9 * tau, size=(40, arm.nq))
    model, data = arm.model, mujoco.MjData(arm.model)
    qacc = []
    for qi, qdi, ui in zip(q, qd, u, strict=True):
        data.qpos[:], data.qvel[:], data.ctrl[:] = qi, qdi, ui
        mujoco.mj_forward(model, data)
        assert data.nefc == 0  # no limit or contact constraint acts
        qacc.append(data.qacc.copy())
    x = arm.state(torch.as_tensor(q), torch.as_tensor(qd))
    f, g = arm.dynamics_terms(x)
    xdot = f + (g @ torch.as_tensor(u).unsqueeze(-1)).squeeze(-1)
    assert _max_err(xdot[:, : arm.nq], x[:, arm.nq :]) == 0.0
    _report(arm, "qacc", _max_err(xdot[:, arm.nq :], np.array(qacc)))
    D = arm.D(x)
    assert torch.equal(D[:, arm.nq :], torch.eye(arm.nq).expand(40, -1, -1).double())
    assert torch.equal(D[:, : arm.nq], torch.zeros(40, arm.nq, arm.nq).double())


def test_dv_dq_equals_finite_difference(arm, assert_close, tol):
    """∂(J q')/∂q of the ee and of every point by central differences of
    ``v(q) = J(q) q'`` at fixed q'."""
    q, qd = random_states(arm, 3, seed=4)
    q, qd = torch.as_tensor(q), torch.as_tensor(qd)
    t = arm.second_order_terms(arm.state(q, qd))
    h = 1e-6
    for k in range(arm.nq):
        dq = torch.zeros_like(q)
        dq[:, k] = h
        plus = arm.second_order_terms(arm.state(q + dq, qd))
        minus = arm.second_order_terms(arm.state(q - dq, qd))
        fd_pts = (plus.points.v - minus.points.v) / (2 * h)
        fd_ee = (plus.ee.v - minus.ee.v) / (2 * h)
        assert_close(t.points.dv_dq[:, :, k], fd_pts, tol["fd"], msg=f"points q{k}")
        assert_close(t.ee.dv_dq[:, k], fd_ee, tol["fd"], msg=f"ee q{k}")


# ------------------------------------------------- the models' own numbers
def _dh(theta, d, a, alpha):
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def test_ur5e_flange_follows_universal_robots_dh_table():
    """The MJCF's flange equals the product of the published DH transforms."""
    d = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996]
    a = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0]
    alpha = [math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]
    arm = UR5e()
    q, _ = random_states(arm, 20, seed=5)
    ref = []
    for qi in q:
        T = np.eye(4)
        for i in range(6):
            T = T @ _dh(qi[i], d[i], a[i], alpha[i])
        ref.append(T[:3, 3])
    assert _max_err(arm.ee_position(torch.as_tensor(q)), np.array(ref)) <= 1e-14


def test_ur5e_gravity_at_zero_pose_from_published_masses():
    """Stretched out along −x, the shoulder lift carries Σ m_i g x_i of the
    published masses and centres of mass (the DH frames' x axes are world x)."""
    masses = [8.058, 2.846, 1.37, 1.3, 0.365]
    com_x = [-0.425 + 0.2125, -0.8172 + 0.15, -0.8172, -0.8172, -0.8172]
    lever = sum(m * x for m, x in zip(masses, com_x, strict=True))
    G = UR5e().bias(torch.zeros(6, dtype=torch.float64), torch.zeros(6).double())
    assert abs(float(G[1]) - 9.81 * lever) <= 1e-12
    assert abs(float(G[0])) <= 1e-12  # the pan axis is vertical


def test_iiwa_datasheet_dimensions_and_limits(assert_close):
    arm = IIWA14()
    q = torch.zeros(7, dtype=torch.float64)
    assert_close(arm.ee_position(q), [0.0, 0.0, 0.36 + 0.42 + 0.40 + 0.126], 1e-14)
    data = mujoco.MjData(arm.model)
    mujoco.mj_kinematics(arm.model, data)
    heights = data.xanchor[:, 2]  # A2, A4, A6 at 0.36, 0.78, 1.18 m
    assert_close(torch.as_tensor(heights[[1, 3, 5]]), [0.36, 0.78, 1.18], 1e-14)
    deg = torch.tensor([170, 120, 170, 120, 170, 120, 175], dtype=torch.float64)
    assert_close(arm.q_max, torch.deg2rad(deg), 1e-15)
    assert_close(arm.q_min, -torch.deg2rad(deg), 1e-15)
    assert arm.torque_limits.tolist() == [320, 320, 176, 176, 110, 40, 40]


def test_ur5e_limits():
    arm = UR5e()
    assert arm.torque_limits.tolist() == [150.0] * 3 + [28.0] * 3
    assert arm.q_max.tolist() == [2 * math.pi] * 2 + [math.pi] + [2 * math.pi] * 3
    assert (arm.nq, arm.state_dim, arm.input_dim, arm.disturbance_dim) == (6, 12, 6, 6)


# ----------------------------------------------------------------- points
def test_collision_points_cover_the_capsules():
    """Ends and middle of every capsule, with its radius, in world coordinates."""
    arm = UR5e()
    pts = arm.collision_points(per_link=3)
    assert len(pts.names) == 3 * 6  # six link capsules; the base's is skipped
    assert pts.names[:3] == ("shoulder_col/0", "shoulder_col/1", "shoulder_col/2")
    arm.set_points(pts)
    q, _ = random_states(arm, 4, seed=6)
    p = arm.point_positions(torch.as_tensor(q))
    model, data = arm.model, mujoco.MjData(arm.model)
    for i, qi in enumerate(q):
        data.qpos[:] = qi
        mujoco.mj_kinematics(model, data)
        for g, name in enumerate(f"{n}_col" for n in ("shoulder", "upper_arm")):
            gid = model.geom(name).id
            axis = data.geom_xmat[gid].reshape(3, 3)[:, 2] * model.geom_size[gid, 1]
            ends = [
                data.geom_xpos[gid] - axis,
                data.geom_xpos[gid],
                data.geom_xpos[gid] + axis,
            ]
            assert _max_err(p[i, 3 * g : 3 * g + 3], np.array(ends)) <= 1e-14
    assert pts.radii.tolist() == [0.06] * 6 + [0.05] * 3 + [0.045] * 9


def test_link_points_lie_between_joint_origins(assert_close):
    """Links without geoms fall back to points between consecutive joint
    origins (the last link: to the ee site); a zero-length link gets none."""
    xml = """<mujoco><worldbody><body name="a"><joint name="j0" axis="0 0 1"/>
      <inertial pos="0 0 0.1" mass="1" diaginertia="0.01 0.01 0.01"/>
      <body name="b" pos="0 0 0.4"><joint name="j1" axis="0 1 0" pos="0 0 0"/>
        <inertial pos="0.1 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
        <body name="c" pos="0 0 0"><joint name="j2" axis="1 0 0"/>
          <inertial pos="0.1 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
          <site name="tip" pos="0.3 0 0"/></body></body></body></worldbody>
      <actuator><motor joint="j0" ctrlrange="-1 1"/><motor joint="j1" ctrlrange="-1 1"/>
      <motor joint="j2" ctrlrange="-1 1"/></actuator></mujoco>"""
    arm = Manipulator(mujoco.MjModel.from_xml_string(xml), ee_site="tip")
    match = r"links \['a', 'b', 'c'\] have no capsule"
    with pytest.warns(ModelWarning, match=match):
        collision = arm.collision_points(per_link=2)  # no geoms: the link points
    pts = arm.link_points(per_link=2)
    # the zero-length link is named too, and collision_points gives it its
    # joint's anchor (link_points gives it none)
    assert collision.names == (*pts.names, "link1/0")
    assert collision.points[:-1] == pts.points and collision.points[-1] == (
        "b",
        (0.0, 0.0, 0.0),
    )
    # link 0: world origin -> joint 1 at z = 0.4; link 1: zero length; link 2: -> tip
    assert pts.names == ("link0/0", "link0/1", "link2/0", "link2/1")
    arm.set_points(pts)
    p = arm.point_positions(torch.zeros(3, dtype=torch.float64))
    assert_close(p, [[0, 0, 0.1], [0, 0, 0.3], [0.075, 0, 0.4], [0.225, 0, 0.4]], 1e-15)
    assert pts.radii.tolist() == [0.0] * 4


def test_points_of_sites_and_bodies_and_set_points():
    arm = UR5e(points=["flange", ("forearm", (-0.1, 0.0, 0.0))])
    assert arm.point_names == ("flange", "forearm@-0.1,0,0")
    assert arm.point_radii.tolist() == [0.0, 0.0]
    x = torch.zeros(2, 12, dtype=torch.float64)
    t = arm.second_order_terms(x)
    assert t.points.p.shape == (2, 2, 3) and arm.cached_terms(x) is t
    # set_points drops the shared pass; no points: terms.points is None
    arm.set_points(None)
    assert arm.cached_terms(x) is None
    assert arm.second_order_terms(x).points is None
    assert arm.point_positions(x[:, :6]).shape == (2, 0, 3)


def test_points_gradients_flow():
    arm = IIWA14(points=[("link4", (0.0, 0.1, 0.0))])
    q = torch.full((2, 7), 0.3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(arm.point_positions, (q,))


# ------------------------------------------------------------ construction
def test_from_mjmodel_equals_from_path(assert_close):
    model = mujoco.MjModel.from_xml_path(str(PANDA_MJCF))
    arm = Manipulator(model, ee_site="tcp")
    panda = Panda()
    assert isinstance(panda, Manipulator) and arm.mjcf_path is None
    assert arm.model is model and arm.nq == 7
    q, qd = random_states(panda, 5, seed=7)
    x = panda.state(torch.as_tensor(q), torch.as_tensor(qd))
    a, b = arm.second_order_terms(x), panda.second_order_terms(x)
    assert_close(a.acc, b.acc, 0.0)
    assert_close(a.ee.J, b.ee.J, 0.0)
    with pytest.raises(ModelError, match="built from an MjModel"):
        arm._ee_position_pk(torch.as_tensor(q))


def test_torque_limits_override_and_sources():
    arm = UR5e(torque_limits=[100.0] * 6)
    assert arm.torque_limits.tolist() == [100.0] * 6
    # forcerange and actuatorfrcrange count as well as ctrlrange
    xml = _chain(
        motor_attrs=('forcerange="-5 5" forcelimited="true"', 'ctrlrange="-7 7"')
    )
    model = mujoco.MjModel.from_xml_string(xml)
    model.jnt_actfrclimited[1], model.jnt_actfrcrange[1] = 1, (-3.0, 3.0)
    assert Manipulator(model, ee_site="tip").torque_limits.tolist() == [5.0, 3.0]


def _chain(joint0="", body2="", motors=None, motor_attrs=('ctrlrange="-1 1"',) * 2):
    motors = (
        motors
        if motors is not None
        else [f'<motor joint="j{i}" {attrs}/>' for i, attrs in enumerate(motor_attrs)]
    )
    return f"""<mujoco><worldbody>
      <body name="a"><joint name="j0" {joint0}/><geom size="0.05" mass="1"/>
        <body name="b" pos="0 0 0.5"><joint name="j1"/><geom size="0.05" mass="1"/>
          <site name="tip" pos="0 0 0.2"/></body>{body2}
      </body><site name="fixed" pos="1 0 0"/></worldbody>
      <actuator>{"".join(motors)}</actuator></mujoco>"""


BAD_MODELS = {
    "free joint": (_chain(joint0='type="free"'), "free joint"),
    "ball joint": (_chain(joint0='type="ball"'), "ball joint"),
    "slide joint": (_chain(joint0='type="slide"'), "slide joint"),
    "tree": (
        _chain(body2='<body pos="0 0.5 0"><joint/><geom size="0.05" mass="1"/></body>'),
        "kinematic tree.*'b'",
    ),
    "no actuators, no limits": (_chain(motors=[]), "no actuators.*torque_limits="),
    "one actuator": (
        _chain(motors=['<motor joint="j0"/>']),
        "1 actuators for 2 joints",
    ),
    "actuators out of order": (
        _chain(motors=['<motor joint="j1"/>', '<motor joint="j0"/>']),
        "must drive joint k",
    ),
    "position actuator": (
        _chain(motors=['<motor joint="j0"/>', '<position joint="j1" kp="10"/>']),
        "not a plain torque motor",
    ),
    "gear": (
        _chain(motors=['<motor joint="j0"/>', '<motor joint="j1" gear="50"/>']),
        r"'.*' has gear 50.*gear=\"1\" and its ctrlrange times 50",
    ),
    "no torque limit": (
        _chain(motor_attrs=('ctrlrange="-1 1"', "")),
        r"no torque limit for joints \['j1'\].*torque_limits=",
    ),
    "one-sided ctrlrange": (
        _chain(motor_attrs=('ctrlrange="-1 1"', 'ctrlrange="0 5"')),
        r"zero torque limit for joints \['j1'\].*torque_limits=",
    ),
}


@pytest.mark.parametrize("case", list(BAD_MODELS))
def test_refused_models_name_the_problem(case):
    xml, match = BAD_MODELS[case]
    with pytest.raises(ModelError, match=match):
        Manipulator(mujoco.MjModel.from_xml_string(xml), ee_site="tip")


def test_terms_under_inference_mode_equal_the_no_grad_ones():
    # an inference tensor has no version counter, on which the pass's cache
    # is keyed: the pass runs uncached, and the filter on top of it too
    arm = Manipulator(
        mujoco.MjModel.from_xml_string(_chain(motor_attrs=('ctrlrange="-1 1"',) * 2)),
        ee_site="tip",
    )
    x = torch.tensor(
        [[0.3, -0.2, 0.1, 0.4], [0.0, 0.5, -0.3, 0.0]], dtype=torch.float64
    )
    with torch.no_grad():
        ref = arm.second_order_terms(x)
    with torch.inference_mode():
        xi = x.clone()
        for _ in range(2):
            out = arm.second_order_terms(xi)
            assert torch.equal(out.B, ref.B) and torch.equal(out.ee.p, ref.ee.p)


def test_a_model_without_actuators_takes_given_torque_limits(assert_close):
    """No actuators: the arm loads with ``torque_limits`` (``u`` is the joint
    torque), its M equals MuJoCo's, and the MuJoCo loop refuses it."""
    model = mujoco.MjModel.from_xml_string(_chain(motors=[]))
    arm = Manipulator(model, ee_site="tip", torque_limits=[3.0, 2.0])
    assert arm.torque_limits.tolist() == [3.0, 2.0]
    q = torch.tensor([[0.3, -0.7]], dtype=torch.float64)
    data = mujoco.MjData(model)
    data.qpos[:] = q[0].numpy()
    mujoco.mj_forward(model, data)
    M = np.zeros((2, 2))
    mujoco.mj_fullM(model, data, M)
    assert_close(arm.mass_matrix(q)[0], torch.as_tensor(M), 1e-12)
    with pytest.raises(ModelError, match="no actuators"):
        MujocoLoop(arm, n_envs=1)


_TOP = "<mujoco><worldbody>"
PASSIVE_MODELS = {  # (joint j0's attributes, an edit of the XML, the warning)
    "damping": ('damping="0.5"', None, r"damping on \['j0'\]"),
    "stiffness": ('stiffness="2"', None, r"stiffness on \['j0'\]"),
    "friction loss": ('frictionloss="0.1"', None, r"frictionloss on \['j0'\]"),
    "gravity compensation": (
        "",
        ('<body name="a">', '<body name="a" gravcomp="1">'),
        "gravity compensation",
    ),
    "tendon spring": (
        "",
        (
            "</worldbody>",
            '</worldbody><tendon><fixed stiffness="3"><joint '
            'joint="j0" coef="1"/><joint joint="j1" coef="-1"/></fixed></tendon>',
        ),
        "tendon stiffness",
    ),
    **{
        name: (
            "",
            (
                "</worldbody>",
                f"</worldbody><tendon><fixed {attr}><joint "
                'joint="j0" coef="1"/><joint joint="j1" coef="-1"/></fixed></tendon>',
            ),
            match,
        )
        for name, attr, match in (
            ("tendon friction", 'frictionloss="2"', "tendon friction loss"),
            ("tendon armature", 'armature="0.3"', "tendon armature"),
            ("tendon limits", 'limited="true" range="-1 1"', "tendon limits"),
        )
    },
    "fluid": ("", (_TOP, '<mujoco><option density="1.2"/><worldbody>'), "fluid"),
    "equality": (
        "",
        (
            "</worldbody>",
            '</worldbody><equality><joint joint1="j0" joint2="j1"/></equality>',
        ),
        "1 equality constraint",
    ),
}


@pytest.mark.parametrize("case", list(PASSIVE_MODELS))
def test_passive_joint_forces_are_named_in_a_warning(case):
    """Passive forces and constraints MuJoCo applies and ``f`` leaves out
    warn, naming what; the arm still loads (its ``M`` and ``C q' + G`` are
    MuJoCo's)."""
    joint0, edit, match = PASSIVE_MODELS[case]
    xml = _chain(joint0=joint0)
    if edit is not None:
        assert edit[0] in xml
        xml = xml.replace(*edit)
    with pytest.warns(ModelWarning, match=match):
        arm = Manipulator(mujoco.MjModel.from_xml_string(xml), ee_site="tip")
    assert arm.nq == 2


def test_the_in_repo_arms_load_without_a_model_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelWarning)
        for make in ARMS.values():
            make()


def test_refused_arguments(tmp_path):
    model = mujoco.MjModel.from_xml_string(_chain())
    with pytest.raises(ModelError, match=r"`ee_site` 'hand'.*'tip'"):
        Manipulator(model, ee_site="hand")
    with pytest.raises(ModelError, match="`mjcf`.*does not exist"):
        Manipulator(tmp_path / "none.xml", ee_site="tip")
    with pytest.raises(ModelError, match="path or a mujoco.MjModel"):
        Manipulator(3, ee_site="tip")
    with pytest.raises(ConfigurationError, match=r"shape \(2,\)"):
        Manipulator(model, ee_site="tip", torque_limits=[1.0, 2.0, 3.0])
    with pytest.raises(ConfigurationError, match="positive"):
        Manipulator(model, ee_site="tip", torque_limits=[1.0, -2.0])
    with pytest.raises(ModelError, match="not a site"):
        Manipulator(model, ee_site="tip", points=["nowhere"])
    with pytest.raises(ModelError, match="not a body"):
        Manipulator(model, ee_site="tip", points=[("nobody", (0, 0, 0))])
    with pytest.raises(ModelError, match="welded to the world"):
        Manipulator(model, ee_site="tip", points=["fixed"])
    with pytest.raises(ModelError, match="welded to the world"):
        Manipulator(model, ee_site="fixed")
    with pytest.raises(ModelError, match="site name or"):
        Manipulator(model, ee_site="tip", points=[("a", (0, 0))])
    with pytest.raises(ConfigurationError, match="per_link"):
        Manipulator(model, ee_site="tip").link_points(per_link=0)


# -------------------------------------------------------------- simulation
def test_ur5e_mujoco_loop_with_computed_torque():
    """300 steps (0.3 s) of 3 UR5e environments under the computed-torque
    nominal (sharing the arm's pass) and the default disturbance: finite, and
    the disturbance-free environment tracks the reference."""
    arm = UR5e()
    q0 = arm.model.key("home").qpos.copy()
    target = q0 + np.array([0.3, -0.2, 0.3, 0.2, -0.3, 0.5])
    ref = QuinticReference(q0, target, duration=0.3, overshoot=1.0)
    ctrl = ComputedTorquePD(arm, ref, kp=100.0, kd=20.0)
    scale = torch.tensor([0.0, 0.2, 0.2], dtype=torch.float64)
    loop = MujocoLoop(arm, 3, disturbance_scale=scale)
    q_init = torch.as_tensor(q0).expand(3, 6).clone()
    log = loop.run(ctrl, 0.3, q0=q_init, progress=False)
    assert log.n_steps == 300 and not bool(log.diverged.any())
    assert bool(torch.isfinite(log.states()).all() and torch.isfinite(log.ee).all())
    err = (log.final_q[0] - torch.as_tensor(target)).abs().max()
    assert float(err) < 1e-2, float(err)


@pytest.mark.slow
def test_compiled_pass_equals_eager(assert_close):
    """``Manipulator.compile()`` on the UR5e with link points: equal to eager."""
    eager = UR5e()
    eager.set_points(eager.collision_points(per_link=2))
    comp = UR5e(points=eager.collision_points(per_link=2))
    assert comp.compile(dynamic=False, options={"cpp_wrapper": False}) is comp
    q, qd = random_states(eager, 6, seed=8)
    x = eager.state(torch.as_tensor(q), torch.as_tensor(qd))
    a, b = eager.second_order_terms(x.clone()), comp.second_order_terms(x.clone())
    for name in ("acc", "B", "mass_matrix", "bias"):
        assert_close(getattr(b, name), getattr(a, name), "tight", rel=True, msg=name)
    for part in ("ee", "points"):
        for name in ("p", "J", "v", "dv_dq"):
            got, want = getattr(getattr(b, part), name), getattr(getattr(a, part), name)
            assert_close(got, want, "tight", msg=f"{part}.{name}")
