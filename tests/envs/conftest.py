"""Fixtures of the environment tests: a small GP (no simulation) and one
torch thread (the batched ops are small; threads only contend)."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("gymnasium")


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def gp():
    from torchcbf.envs import sampled_gp

    return sampled_gp(n_points=60, seed=3)
