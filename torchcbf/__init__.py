"""torchcbf: learning-based safety-critical control in PyTorch (GP-P-HOCBF)."""

from torchcbf import errors
from torchcbf.systems import ControlAffineSystem

__version__ = "0.1.0"

__all__ = ["ControlAffineSystem", "errors", "__version__"]
