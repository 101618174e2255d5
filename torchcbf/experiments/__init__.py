"""The paper's Franka experiment: scenario config, the randomised scenario
(:mod:`~torchcbf.experiments.randomisation`) and the pipeline."""

from torchcbf.experiments.config import FrankaScenario, MethodSpec

__all__ = ["FrankaScenario", "MethodSpec"]
