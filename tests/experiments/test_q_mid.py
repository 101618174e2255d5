"""``FrankaScenario.q_mid`` is a constant: check what the README says it is."""

import mujoco
import numpy as np
import torch

from torchcbf.experiments.config import FrankaScenario
from torchcbf.robots import Panda

# The README and the config docstring state "within 5e-5 m of the obstacle centre".
TOLERANCE_M = 5e-5


def test_q_mid_puts_the_tcp_site_at_the_obstacle_centre():
    config = FrankaScenario()
    panda = Panda()
    data = mujoco.MjData(panda.model)
    data.qpos[:7] = config.q_mid
    mujoco.mj_kinematics(panda.model, data)
    site = mujoco.mj_name2id(panda.model, mujoco.mjtObj.mjOBJ_SITE, panda.ee_site)
    error = np.linalg.norm(data.site_xpos[site] - np.asarray(config.obstacle_center))
    assert error < TOLERANCE_M, f"TCP at q_mid is {error:.2e} m from the centre"
    # and q0 is not such a point: the check can tell the two apart
    data.qpos[:7] = config.q0
    mujoco.mj_kinematics(panda.model, data)
    assert np.linalg.norm(data.site_xpos[site] - config.obstacle_center) > 0.1


def test_q_mid_torch_kinematics_agree():
    config = FrankaScenario()
    q = torch.tensor(config.q_mid, dtype=torch.float64)
    p = Panda().ee_position(q)
    centre = torch.tensor(config.obstacle_center, dtype=torch.float64)
    assert float((p - centre).norm()) < TOLERANCE_M
