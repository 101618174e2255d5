"""Robot models."""

from torchcbf.robots.panda import Panda

__all__ = ["Panda"]
