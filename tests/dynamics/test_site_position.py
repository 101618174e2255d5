"""The fused site kinematics against MuJoCo and pytorch-kinematics."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from torchcbf import robots
from torchcbf.dynamics.rigid_body import SitePosition
from torchcbf.errors import ModelError


@pytest.fixture(scope="module")
def panda():
    return robots.Panda()


def _q(panda, n=100, seed=5):
    g = torch.Generator().manual_seed(seed)
    lo, hi = panda.q_min, panda.q_max
    return lo + (hi - lo) * torch.rand(n, 7, generator=g, dtype=torch.float64)


@pytest.mark.parametrize("site", ["tcp", None])
def test_site_position_matches_mujoco(panda, site, assert_close):
    model = panda.model
    names = [model.site(i).name for i in range(model.nsite)]
    for name in names if site is None else [site]:
        fk = SitePosition(model, name)
        q = _q(panda)
        data = mujoco.MjData(model)
        ref = []
        for qi in q.numpy():
            data.qpos[:] = qi
            mujoco.mj_kinematics(model, data)
            ref.append(data.site_xpos[model.site(name).id].copy())
        # the README's 1e-15 m with a margin (measured: 7e-16 m)
        assert_close(fk(q), torch.as_tensor(np.array(ref)), 1e-14, msg=name)


def test_ee_position_matches_pytorch_kinematics(panda, assert_close):
    q = _q(panda).reshape(4, 25, 7)
    assert_close(panda.ee_position(q), panda._ee_position_pk(q), 1e-14)


def test_site_position_second_derivatives(panda):
    fk = SitePosition(panda.model, "tcp")
    q = _q(panda, 3).requires_grad_(True)
    assert torch.autograd.gradgradcheck(fk, (q,))


def test_unknown_site_raises(panda):
    with pytest.raises(ModelError, match="not a site"):
        SitePosition(panda.model, "nope")
