"""The Franka Emika Panda: a :class:`~torchcbf.robots.Manipulator` preset.

State ``x = (q, q')`` in R^14, input the joint torques ``τ`` in R^7:

    q'' = M(q)^{-1} (τ − C(q, q') q' − G(q)) + δ,

so ``f = [q'; −M^{-1}(C q' + G)]``, ``g = [0; M^{-1}]`` and ``D = [0; I_7]``
(``δ = −M^{-1} τ_d`` is the acceleration-level disturbance). ``M`` includes
MuJoCo's armature. Everything but the model file and its checks lives in
:class:`~torchcbf.robots.Manipulator` (docs/panda_model.md gives the numbers'
sources).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from torchcbf.errors import ModelError
from torchcbf.robots.manipulator import (
    Manipulator,
    PointSet,
    SecondOrderTerms,  # noqa: F401  (importable from here, where it lived)
)

DEFAULT_MJCF = Path(__file__).with_name("panda.xml")


class Panda(Manipulator):
    """Franka Emika Panda: `n = 14` states, `s = 7` torques, `p = 7` disturbances.

    Args:
        mjcf_path: MJCF file; default the in-repo ``panda.xml``. Any 7-joint
            serial hinge chain with torque actuators works.
        ee_site: name of the MJCF site used as the end effector.
        torque_limits, points: as for :class:`~torchcbf.robots.Manipulator`.
        validate_inputs: check shapes and finiteness of every tensor argument
            (turn off in hot loops once the inputs are known to be sound).

    Attributes:
        model: the compiled ``mujoco.MjModel``.
        mjcf_path: resolved :class:`~pathlib.Path` of the MJCF.
        ee_site: the end-effector site name.
        rigid_body: the :class:`~torchcbf.dynamics.RigidBodyDynamics` module.
        torque_limits, q_min, q_max: `(7,)` float64 buffers (``inf`` where the
            MJCF sets no limit).

    Raises:
        ModelError: the file is missing or does not compile, the model is not
            a 7-joint hinge chain, or ``ee_site`` is not one of its sites (and
            the other cases of :class:`~torchcbf.robots.Manipulator`).

    Example:
        >>> import torch
        >>> from torchcbf.robots import Panda
        >>> from torchcbf.sim import PANDA_Q0
        >>> panda = Panda()
        >>> q = torch.tensor(PANDA_Q0, dtype=torch.float64)
        >>> x = panda.state(q, torch.zeros(7, dtype=torch.float64))  # [q, q']
        >>> panda.f(x).shape, panda.g(x).shape, panda.D(x).shape
        (torch.Size([14]), torch.Size([14, 7]), torch.Size([14, 7]))
        >>> panda.ee_position(q).round(decimals=3).tolist()  # the TCP, metres
        [0.43, 0.0, 0.611]
        >>> panda.torque_limits.tolist()
        [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]

        Gravity compensation ``u = C q' + G`` holds the arm still:

        >>> u = panda.bias(q, torch.zeros(7, dtype=torch.float64))
        >>> float(panda.forward_dynamics(x, u).abs().max())
        0.0
    """

    nq = 7
    _mjcf_arg = "mjcf_path"

    def __init__(
        self,
        mjcf_path: str | Path | None = None,
        ee_site: str = "tcp",
        *,
        torque_limits: Sequence[float] | torch.Tensor | None = None,
        points: Sequence | PointSet | None = None,
        validate_inputs: bool = True,
    ) -> None:
        super().__init__(
            DEFAULT_MJCF if mjcf_path is None else Path(mjcf_path),
            ee_site=ee_site,
            torque_limits=torque_limits,
            points=points,
            validate_inputs=validate_inputs,
        )

    def _check_model(self, model, mjcf) -> None:
        # before the general checks: a file that is no 7-joint arm is named as
        # such (the Panda's defaults, e.g. the sim's PANDA_Q0, assume 7 joints)
        if model.nv != self.nq:
            raise ModelError(
                f"expected a model with {self.nq} joints at `mjcf_path` {str(mjcf)!r}, "
                f"got nv={model.nv}"
            )
