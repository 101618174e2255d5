"""Simulation: batched MuJoCo loop, the timed real-time loop, reference
trajectories, nominal controllers."""

from torchcbf.sim.controllers import ComputedTorquePD
from torchcbf.sim.mujoco_loop import MujocoLoop, SimLog
from torchcbf.sim.realtime import RealTimeLog, RealTimeLoop
from torchcbf.sim.trajectory import PANDA_Q0, PANDA_Q_MID, QuinticReference

__all__ = [
    "PANDA_Q0",
    "PANDA_Q_MID",
    "ComputedTorquePD",
    "MujocoLoop",
    "QuinticReference",
    "RealTimeLog",
    "RealTimeLoop",
    "SimLog",
]
