"""Gymnasium environments of the paper's Franka scenario, and the safety filter
as a wrapper (an optional module: it needs ``pip install -e ".[rl]"``).

- :class:`PandaObstacleEnv`, :class:`PandaObstacleVectorEnv` (autoreset
  ``SAME_STEP``): track the reference past the (randomised) obstacle under the
  disturbance, 10 ms control periods of 1 ms MuJoCo steps by default.
- :class:`SafetyFilterWrapper` (single and vector): the scenario's
  GP-P-HOCBF filter (bounded ε) between the policy and the robot.
- :func:`scenario_gp` / :func:`sampled_gp`: the GP they use.
- :func:`measure_vector_throughput`: env-steps/s of the filtered vector env.

``import torchcbf`` and every other subpackage import neither Gymnasium nor
Stable-Baselines3; :mod:`torchcbf.envs.sb3` (the SB3 ``VecEnv`` adapter) is the
only module that imports the latter.
"""

from torchcbf.envs.env import PandaObstacleEnv, PandaObstacleVectorEnv
from torchcbf.envs.gp import sampled_gp, scenario_gp
from torchcbf.envs.throughput import measure_vector_throughput
from torchcbf.envs.wrapper import (
    SCENARIO_METHOD,
    SafetyFilterWrapper,
    VectorSafetyFilterWrapper,
    scenario_filter,
)

__all__ = [
    "SCENARIO_METHOD",
    "PandaObstacleEnv",
    "PandaObstacleVectorEnv",
    "SafetyFilterWrapper",
    "VectorSafetyFilterWrapper",
    "measure_vector_throughput",
    "sampled_gp",
    "scenario_filter",
    "scenario_gp",
]
