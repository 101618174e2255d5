"""Robot models: any serial hinge arm from MJCF (:class:`Manipulator`) and the
in-repo arms as presets of it (:class:`Panda`, :class:`UR5e`, :class:`IIWA14`)."""

from torchcbf.robots.iiwa14 import IIWA14
from torchcbf.robots.manipulator import Manipulator, PointSet, SecondOrderTerms
from torchcbf.robots.panda import Panda
from torchcbf.robots.ur5e import UR5e

__all__ = ["IIWA14", "Manipulator", "Panda", "PointSet", "SecondOrderTerms", "UR5e"]
