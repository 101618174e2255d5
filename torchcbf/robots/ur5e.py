"""A UR5e-like 6-DOF arm: a :class:`~torchcbf.robots.Manipulator` preset of the
in-repo ``ur5e.xml`` (sources of its numbers in docs/arm_models.md)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from torchcbf.robots.manipulator import Manipulator, PointSet

DEFAULT_MJCF = Path(__file__).with_name("ur5e.xml")


class UR5e(Manipulator):
    """UR5e-like arm: `n = 12` states, `s = 6` torques, `p = 6` disturbances.

    Universal Robots' DH kinematics and published link masses, centres of mass
    and inertias; torque limits 150 N m (base, shoulder, elbow) and 28 N m
    (wrist); armature 0.1 (a simulator choice).

    Args:
        ee_site: the end-effector site (``"flange"``, the tool flange).
        torque_limits, points, validate_inputs: as for
            :class:`~torchcbf.robots.Manipulator`.

    Example:
        >>> import torch
        >>> from torchcbf.robots import UR5e
        >>> arm = UR5e()
        >>> q = torch.zeros(6, dtype=torch.float64)  # stretched out horizontally
        >>> arm.ee_position(q).round(decimals=4).tolist()
        [-0.8172, -0.2329, 0.0628]
        >>> G = arm.bias(q, torch.zeros(6, dtype=torch.float64))  # C q' + G at q' = 0
        >>> round(float(G[1]), 2)  # the shoulder lift holds the whole arm's weight
        -59.76
    """

    def __init__(
        self,
        *,
        ee_site: str = "flange",
        torque_limits: Sequence[float] | torch.Tensor | None = None,
        points: Sequence | PointSet | None = None,
        validate_inputs: bool = True,
    ) -> None:
        super().__init__(
            DEFAULT_MJCF,
            ee_site=ee_site,
            torque_limits=torque_limits,
            points=points,
            validate_inputs=validate_inputs,
        )
