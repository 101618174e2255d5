"""Bad input across the public API: each case checks the error type and that the
message names the offending argument.

Classes: wrong shapes, wrong dtypes (integer tensors), NaN/inf, negative radii or
bounds, empty data, unknown names, MJCF elements that do not exist, unwritable
output directories; for systems, barriers, GP, filter, simulation, experiments.
"""

from __future__ import annotations

import math

import pytest
import torch

import torchcbf as tc
from torchcbf.apps.evaluation import Randomisation, run_evaluation
from torchcbf.errors import (
    ConfigurationError,
    ModelError,
    NonFiniteError,
    ShapeError,
)
from torchcbf.experiments.config import MethodSpec
from torchcbf.gp import DisturbanceDataset, disturbance_targets
from torchcbf.sim import ComputedTorquePD, MujocoLoop, QuinticReference

NAN = float("nan")
F64 = torch.float64


@pytest.fixture(scope="module")
def panda():
    return tc.robots.Panda()


@pytest.fixture(scope="module")
def gp():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(20, 14, generator=g, dtype=F64)
    y = torch.randn(20, 7, generator=g, dtype=F64)
    return tc.DisturbanceGP(x, y, lengthscale=1.0, noise_bound=0.02, rkhs_bound=10.0)


@pytest.fixture(scope="module")
def x0(panda):
    q0 = torch.tensor(tc.sim.trajectory.PANDA_Q0, dtype=F64)
    return torch.cat([q0, torch.zeros(7, dtype=F64)]).expand(3, 14).clone()


@pytest.fixture(scope="module")
def sphere(panda):
    return tc.SphereBarrier(panda, (0.295, 0.038, 0.458), 0.02)


@pytest.fixture(scope="module")
def filt(panda, sphere):
    cbf = tc.HOCBF(sphere, panda, alphas=(5.0, 10.0))
    lim = panda.torque_limits
    return tc.SafetyFilter([cbf], u_min=-lim, u_max=lim)


def _raises(fn, exc, name: str):
    with pytest.raises(exc) as info:
        fn()
    assert f"`{name}`" in str(info.value), str(info.value)


def _with_nan(x: torch.Tensor) -> torch.Tensor:
    x = x.clone()
    x.view(-1)[0] = NAN
    return x


# ----------------------------------------------------------------- systems
def test_system_wrong_shape(panda):
    _raises(lambda: panda.f(torch.zeros(3, 13, dtype=F64)), ShapeError, "x")
    _raises(lambda: panda.mass_matrix(torch.zeros(2, 6, dtype=F64)), ShapeError, "q")


def test_system_integer_dtype(panda):
    _raises(lambda: panda.g(torch.zeros(3, 14, dtype=torch.int64)), TypeError, "x")


def test_system_nan(panda, x0):
    _raises(lambda: panda.f(_with_nan(x0)), NonFiniteError, "x")
    _raises(lambda: panda.bias(_with_nan(x0[:, :7]), x0[:, 7:]), NonFiniteError, "q")


def test_system_site_not_in_mjcf():
    _raises(lambda: tc.robots.Panda(ee_site="no_such_site"), ModelError, "ee_site")


def test_system_missing_mjcf(tmp_path):
    _raises(
        lambda: tc.robots.Panda(mjcf_path=tmp_path / "missing.xml"),
        ModelError,
        "mjcf_path",
    )


def test_system_joints_not_in_mjcf(tmp_path):
    # a 1-joint model: the Panda's 7 joints are not in it
    xml = tmp_path / "one_joint.xml"
    xml.write_text(
        """<mujoco><worldbody><body><joint name="j1" type="hinge"/>
        <geom type="sphere" size="0.1" mass="1"/><site name="tcp"/></body></worldbody>
        <actuator><motor joint="j1"/></actuator></mujoco>"""
    )
    _raises(lambda: tc.robots.Panda(mjcf_path=xml), ModelError, "mjcf_path")


# ----------------------------------------------------------------- barriers
def test_barrier_center_wrong_shape(panda):
    _raises(lambda: tc.SphereBarrier(panda, (0.1, 0.2), 0.02), ShapeError, "center")


def test_barrier_center_nan(panda):
    _raises(
        lambda: tc.SphereBarrier(panda, (0.1, NAN, 0.2), 0.02), NonFiniteError, "center"
    )


@pytest.mark.parametrize("radius", [-0.02, 0.0, NAN, math.inf])
def test_barrier_negative_radius(panda, radius):
    _raises(
        lambda: tc.SphereBarrier(panda, (0.1, 0.2, 0.3), radius),
        ConfigurationError,
        "radius",
    )


def test_barrier_per_env_center_broadcasts(panda, x0):
    centers = torch.tensor([[0.3, 0.0, 0.5], [0.2, 0.1, 0.4], [0.0, 0.0, 1.0]])
    h = tc.SphereBarrier(panda, centers, 0.02)(x0)
    for i in range(3):
        hi = tc.SphereBarrier(panda, centers[i], 0.02)(x0[i])
        assert torch.allclose(h[i], hi)


def test_barrier_integer_state(sphere):
    _raises(lambda: sphere(torch.zeros(2, 14, dtype=torch.int32)), TypeError, "x")


def test_barrier_bad_relative_degree_and_joint():
    _raises(
        lambda: tc.Barrier(lambda x: x[..., 0], relative_degree=0),
        ConfigurationError,
        "relative_degree",
    )
    _raises(lambda: tc.JointLimitBarrier(-1, 1.0), ConfigurationError, "joint")


def test_method_wrong_state_shape_and_nan(panda, sphere, x0):
    cbf = tc.HOCBF(sphere, panda, alphas=(5.0, 10.0))
    _raises(lambda: cbf.constraints(torch.zeros(3, 12, dtype=F64)), ShapeError, "x")
    _raises(lambda: cbf.constraints(_with_nan(x0)), NonFiniteError, "x")


def test_method_bad_options(panda, sphere, gp):
    _raises(lambda: tc.HOCBF(sphere, panda, alphas=()), ConfigurationError, "alphas")
    _raises(
        lambda: tc.HOCBF(sphere, panda, alphas=(5.0,)), ConfigurationError, "alphas"
    )
    for bad in (-1.0, 0.0, NAN):
        _raises(
            lambda bad=bad: tc.GPRHOCBF(sphere, panda, gp, (5.0, 10.0), bad),
            ConfigurationError,
            "eta_bar",
        )
    _raises(lambda: tc.ExpEpsilon(1.0, -5.0), ConfigurationError, "lam")
    _raises(lambda: tc.ExpEpsilon(-1.0, 0.0), ConfigurationError, "eps0")


def test_unknown_method_name(panda, sphere):
    _raises(
        lambda: tc.method_from_name("gp-magic", sphere, panda, alphas=(5.0, 10.0)),
        ConfigurationError,
        "name",
    )
    _raises(lambda: MethodSpec("x", "gp-magic"), ConfigurationError, "kind")


# ----------------------------------------------------------------------- GP
def test_gp_wrong_shapes():
    x, y = torch.zeros(5, 14, dtype=F64), torch.zeros(5, 7, dtype=F64)
    _raises(lambda: tc.DisturbanceGP(x[0], y), ShapeError, "train_x")
    _raises(lambda: tc.DisturbanceGP(x, y[:4]), ShapeError, "train_y")


def test_gp_query_shape_and_dtype(gp):
    _raises(lambda: gp.mean(torch.zeros(3, 13, dtype=F64)), ShapeError, "x")
    _raises(lambda: gp.mean(torch.zeros(3, 14, dtype=torch.int64)), TypeError, "x")


def test_gp_integer_data():
    x, y = torch.zeros(5, 14, dtype=torch.int64), torch.zeros(5, 7, dtype=F64)
    _raises(lambda: tc.DisturbanceGP(x, y), TypeError, "train_x")


def test_gp_nan_data():
    x, y = torch.randn(5, 14, dtype=F64), torch.zeros(5, 7, dtype=F64)
    _raises(lambda: tc.DisturbanceGP(x, _with_nan(y)), NonFiniteError, "train_y")


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"noise_bound": -0.02}, "noise_bound"),
        ({"noise_bound": 0.0}, "noise_bound"),
        ({"lengthscale": -1.0}, "lengthscale"),
        ({"rkhs_bound": -3.0}, "rkhs_bound"),
    ],
)
def test_gp_negative_bounds(kwargs, name):
    x, y = torch.randn(5, 14, dtype=F64), torch.zeros(5, 7, dtype=F64)
    _raises(lambda: tc.DisturbanceGP(x, y, **kwargs), ConfigurationError, name)


def test_gp_empty_data(panda):
    x, y = torch.zeros(0, 14, dtype=F64), torch.zeros(0, 7, dtype=F64)
    _raises(lambda: tc.DisturbanceGP(x, y), ShapeError, "train_x")
    _raises(lambda: DisturbanceDataset(x, y, 0.02), ShapeError, "x")
    _raises(
        lambda: disturbance_targets(x, y, x, 1e-3, panda, noise_bound=0.02),
        ShapeError,
        "x_k",
    )


def test_gp_dataset_negative_noise_bound():
    x, y = torch.zeros(2, 14, dtype=F64), torch.zeros(2, 7, dtype=F64)
    _raises(lambda: DisturbanceDataset(x, y, -0.1), ConfigurationError, "noise_bound")


def test_gp_dataset_unwritable_path(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    ds = DisturbanceDataset(
        torch.zeros(2, 14, dtype=F64), torch.zeros(2, 7, dtype=F64), 0.02
    )
    _raises(lambda: ds.save(blocker / "data.npz"), ConfigurationError, "path")


# ------------------------------------------------------------------- filter
def test_filter_wrong_shape(filt, x0):
    _raises(lambda: filt(x0, torch.zeros(3, 6, dtype=F64)), ShapeError, "u_nom")
    _raises(lambda: filt(x0, torch.zeros(2, 7, dtype=F64)), ShapeError, "u_nom")


def test_filter_integer_dtype(filt, x0):
    _raises(lambda: filt(x0, torch.zeros(3, 7, dtype=torch.int64)), TypeError, "u_nom")


def test_filter_nan_nominal(filt, x0):
    _raises(
        lambda: filt(x0, _with_nan(torch.zeros(3, 7, dtype=F64))),
        NonFiniteError,
        "u_nom",
    )


def test_filter_bad_options(panda, sphere):
    cbf = tc.HOCBF(sphere, panda, alphas=(5.0, 10.0))
    _raises(
        lambda: tc.SafetyFilter([], u_min=-1.0, u_max=1.0),
        ConfigurationError,
        "constraints",
    )
    _raises(
        lambda: tc.SafetyFilter([cbf], u_min=-1.0, u_max=1.0, backend="cvx"),
        ConfigurationError,
        "backend",
    )
    _raises(
        lambda: tc.SafetyFilter([cbf], u_min=-math.inf, u_max=1.0),
        NonFiniteError,
        "u_min",
    )
    _raises(
        lambda: tc.SafetyFilter([cbf], u_min=1.0, u_max=-1.0),
        ConfigurationError,
        "u_min",
    )
    _raises(
        lambda: tc.SafetyFilter([cbf], u_min=-1.0, u_max=1.0, slack_penalty=-1.0),
        ConfigurationError,
        "slack_penalty",
    )


def test_qp_bad_inputs():
    u = torch.zeros(4, 2, dtype=F64)
    A = torch.zeros(4, 1, 3, dtype=F64)
    b = torch.zeros(4, 1, dtype=F64)
    _raises(lambda: tc.solve_cbf_qp(u, A, b, -1.0, 1.0), ShapeError, "A")
    _raises(
        lambda: tc.solve_cbf_qp(u, A[..., :2], b, -1.0, 1.0, backend="osqp"),
        ConfigurationError,
        "backend",
    )
    _raises(
        lambda: tc.solve_cbf_qp(u.long(), A[..., :2], b, -1.0, 1.0), TypeError, "u_nom"
    )


# --------------------------------------------------------------- simulation
@pytest.mark.parametrize("n_envs", [0, -2, 1.5, True])
def test_sim_bad_n_envs(panda, n_envs):
    _raises(lambda: MujocoLoop(panda, n_envs), ConfigurationError, "n_envs")


def test_sim_bad_disturbance_scale_and_dt(panda):
    _raises(
        lambda: MujocoLoop(panda, 3, disturbance_scale=torch.ones(2)),
        ShapeError,
        "disturbance_scale",
    )
    _raises(
        lambda: MujocoLoop(panda, 3, disturbance_scale=NAN),
        ConfigurationError,
        "disturbance_scale",
    )
    _raises(lambda: MujocoLoop(panda, 1, dt=-1e-3), ConfigurationError, "dt")


def test_sim_bad_initial_state(panda):
    loop = MujocoLoop(panda, 2)
    ctrl = lambda t, x: torch.zeros(2, 7, dtype=F64)  # noqa: E731
    _raises(lambda: loop.run(ctrl, 0.01, q0=torch.zeros(3, 7)), ShapeError, "q0")
    _raises(
        lambda: loop.run(ctrl, 0.01, qd0=torch.full((7,), NAN)), NonFiniteError, "qd0"
    )
    _raises(lambda: loop.run(ctrl, -1.0), ConfigurationError, "horizon")


def test_sim_bad_controller_output(panda):
    loop = MujocoLoop(panda, 2)
    _raises(
        lambda: loop.run(lambda t, x: torch.zeros(2, 6, dtype=F64), 0.01),
        ShapeError,
        "u",
    )


def test_sim_site_not_in_mjcf(panda):
    class Robot:
        model = panda.model
        ee_site = "no_such_site"

    _raises(lambda: MujocoLoop(Robot(), 1), ModelError, "robot.ee_site")


def test_sim_controller_bad_gains(panda):
    ref = QuinticReference()
    _raises(lambda: ComputedTorquePD(panda, ref, kp=-30.0), ConfigurationError, "kp")
    _raises(
        lambda: ComputedTorquePD(panda, ref, kd=torch.ones(3)), ConfigurationError, "kd"
    )


# -------------------------------------------------------------- experiments
def test_evaluate_bad_arguments(tmp_path):
    _raises(
        lambda: run_evaluation(tmp_path, episodes=0), ConfigurationError, "episodes"
    )
    _raises(
        lambda: run_evaluation(tmp_path, methods=["gp-magic"]),
        ConfigurationError,
        "methods",
    )
    _raises(
        lambda: run_evaluation(tmp_path, horizon=-1.0), ConfigurationError, "horizon"
    )
    _raises(lambda: run_evaluation(tmp_path, workers=0), ConfigurationError, "workers")
    _raises(
        lambda: run_evaluation(tmp_path, episodes=4, gp_seeds=8),
        ConfigurationError,
        "gp_seeds",
    )
    _raises(
        lambda: run_evaluation(tmp_path, episodes=4, fault_episodes=[9]),
        ConfigurationError,
        "fault_episodes",
    )
    _raises(lambda: Randomisation(center_std=-0.01), ConfigurationError, "center_std")
    _raises(
        lambda: Randomisation(scale_range=(0.3, 0.1)), ConfigurationError, "scale_range"
    )


def test_evaluate_unwritable_out_dir(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    _raises(
        lambda: run_evaluation(blocker / "out", episodes=2, gp_seeds=1),
        ConfigurationError,
        "out_dir",
    )
