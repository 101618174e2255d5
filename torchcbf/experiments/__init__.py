"""The paper's Franka experiment: scenario config and pipeline."""

from torchcbf.experiments.config import FrankaScenario, MethodSpec

__all__ = ["FrankaScenario", "MethodSpec"]
