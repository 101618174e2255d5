"""A KUKA LBR iiwa 14 R820-like 7-DOF arm: a :class:`~torchcbf.robots.Manipulator`
preset of the in-repo ``iiwa14.xml`` (sources of its numbers in
docs/arm_models.md)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from torchcbf.robots.manipulator import Manipulator, PointSet

DEFAULT_MJCF = Path(__file__).with_name("iiwa14.xml")


class IIWA14(Manipulator):
    """iiwa 14 R820-like arm: `n = 14` states, `s = 7` torques, `p = 7`
    disturbances.

    KUKA's datasheet dimensions, joint ranges and torque limits (320, 320,
    176, 176, 110, 40, 40 N m), the commonly used inertial parameters of the
    community iiwa description; armature 0.1 (a simulator choice).

    Args:
        ee_site: the end-effector site (``"flange"``, the media flange's face).
        torque_limits, points, validate_inputs: as for
            :class:`~torchcbf.robots.Manipulator`.

    Example:
        >>> import torch
        >>> from torchcbf.robots import IIWA14
        >>> arm = IIWA14()
        >>> q = torch.zeros(7, dtype=torch.float64)  # pointing straight up
        >>> arm.ee_position(q).round(decimals=4).tolist()
        [0.0, 0.0, 1.306]
        >>> [round(float(a), 4) for a in arm.q_max[:2]]  # 170 and 120 degrees
        [2.9671, 2.0944]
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
