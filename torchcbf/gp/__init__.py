"""GP disturbance model with a deterministic error bound, and its training data."""

from torchcbf.gp.data import (
    DisturbanceDataset,
    disturbance_targets,
    farthest_point_indices,
    subsample,
)
from torchcbf.gp.disturbance_gp import DisturbanceGP, estimate_rkhs_bound

__all__ = [
    "DisturbanceDataset",
    "DisturbanceGP",
    "disturbance_targets",
    "estimate_rkhs_bound",
    "farthest_point_indices",
    "subsample",
]
