"""GP training data: finite-difference targets, datasets on disk, subsampling."""

from __future__ import annotations

import pytest
import torch

from torchcbf.errors import ConfigurationError, NonFiniteError, ShapeError
from torchcbf.gp import (
    DisturbanceDataset,
    DisturbanceGP,
    disturbance_targets,
    farthest_point_indices,
    subsample,
)
from torchcbf.systems import ControlAffineSystem

F64 = torch.float64
DT = 1e-3


class DoubleIntegrator(ControlAffineSystem):
    """``q'' = u + δ`` in 2-D: n = 4, s = 2, D = [0; I]."""

    def __init__(self):
        super().__init__(state_dim=4, input_dim=2, disturbance_dim=2)

    def f(self, x):
        return torch.cat([x[..., 2:], torch.zeros_like(x[..., 2:])], -1)

    def g(self, x):
        g = torch.cat([torch.zeros(2, 2), torch.eye(2)]).to(x)
        return g.expand(*x.shape[:-1], 4, 2)

    def D(self, x):
        return self.g(x)


class SkewDisturbance(DoubleIntegrator):
    """A state-dependent, full-column-rank D that also enters the position rows."""

    def D(self, x):
        D = torch.zeros(*x.shape[:-1], 4, 2, dtype=x.dtype)
        D[..., 0, 0] = 0.5
        D[..., 2, 0] = 1.0 + 0.1 * torch.sin(x[..., 0])
        D[..., 2, 1] = 0.3
        D[..., 3, 1] = 2.0
        return D


def delta(x):
    return torch.stack(
        [torch.sin(x[..., 0]) + 0.5 * x[..., 3], 0.3 * torch.cos(x[..., 1])], -1
    )


def _rollout(system, steps=300, n_envs=3, substeps=4):
    """RK4 with ``substeps`` per control step (zero-order-hold input)."""
    gen = torch.Generator().manual_seed(0)
    x = 0.5 * torch.randn(n_envs, 4, generator=gen, dtype=F64)
    phase = torch.rand(n_envs, 2, generator=gen, dtype=F64) * 6.0
    xs, us, xn = [], [], []

    def rhs(x, u):
        return system.dynamics(x, u, delta(x))

    for k in range(steps):
        u = torch.sin(3.0 * k * DT + phase)
        x0, h = x, DT / substeps
        for _ in range(substeps):
            k1 = rhs(x, u)
            k2 = rhs(x + 0.5 * h * k1, u)
            k3 = rhs(x + 0.5 * h * k2, u)
            k4 = rhs(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        xs.append(x0), us.append(u), xn.append(x)
    return torch.stack(xs), torch.stack(us), torch.stack(xn)  # (T, N, .)


@pytest.mark.parametrize("system", [DoubleIntegrator(), SkewDisturbance()])
def test_targets_recover_the_disturbance(system):
    xk, uk, xn = _rollout(system)
    clean = disturbance_targets(xk, uk, xn, DT, system, noise_bound=0.0)
    assert clean.x.shape == (xk.shape[0] * xk.shape[1], 4) and clean.y.shape[-1] == 2
    err = (clean.y - delta(clean.x)).abs().max()
    assert err < 5e-3  # forward-difference error O(dt · |dδ/dt|)
    sigma = 0.02
    noisy = disturbance_targets(xk, uk, xn, DT, system, noise_bound=sigma, seed=3)
    assert float((noisy.y - clean.y).abs().max()) <= sigma
    assert float((noisy.y - clean.y).abs().max()) > 0.9 * sigma
    assert float((noisy.y - delta(noisy.x)).abs().max()) <= sigma + float(err)
    again = disturbance_targets(xk, uk, xn, DT, system, noise_bound=sigma, seed=3)
    other = disturbance_targets(xk, uk, xn, DT, system, noise_bound=sigma, seed=4)
    assert torch.equal(again.y, noisy.y) and not torch.equal(other.y, noisy.y)
    assert noisy.noise_bound == sigma and noisy.metadata["noise_added"]


def test_targets_exact_for_an_euler_step(assert_close):
    system = DoubleIntegrator()
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(50, 4, generator=gen, dtype=F64)
    u = torch.randn(50, 2, generator=gen, dtype=F64)
    xn = x + DT * system.dynamics(x, u, delta(x))
    data = disturbance_targets(x, u, xn, DT, system, noise_bound=0.0)
    assert_close(data.y, delta(x), 1e-9)


def test_targets_second_order_shortcut_equals_pinv(assert_close):
    """A declared second-order system with D = [0; I] takes the lower rows (and
    chunked dynamics); the result equals the general D⁺ formula."""

    class Declared(DoubleIntegrator):
        second_order = True
        nq = 2

    gen = torch.Generator().manual_seed(2)
    x = torch.randn(20000, 4, generator=gen, dtype=F64)  # > one chunk
    u = torch.randn(20000, 2, generator=gen, dtype=F64)
    xn = x + DT * torch.randn(20000, 4, generator=gen, dtype=F64)
    fast = disturbance_targets(x, u, xn, DT, Declared(), noise_bound=0.0)
    system = DoubleIntegrator()
    residual = (xn - x) / DT - system.f(x) - (system.g(x) @ u[..., None])[..., 0]
    ref = (torch.linalg.pinv(system.D(x)) @ residual[..., None])[..., 0]
    assert_close(fast.y, ref, 1e-10, rel=True)
    assert_close(
        disturbance_targets(x, u, xn, DT, system, noise_bound=0.0).y,
        ref,
        1e-10,
        rel=True,
    )


def test_targets_bad_inputs():
    system = DoubleIntegrator()
    x, u = torch.zeros(5, 4, dtype=F64), torch.zeros(5, 2, dtype=F64)
    with pytest.raises(ShapeError, match="x_next"):
        disturbance_targets(x, u, x[:4], DT, system, noise_bound=0.01)
    with pytest.raises(ShapeError, match="u_k"):
        disturbance_targets(x, u[:4], x, DT, system, noise_bound=0.01)
    with pytest.raises(ConfigurationError, match="dt"):
        disturbance_targets(x, u, x, 0.0, system, noise_bound=0.01)
    with pytest.raises(ConfigurationError, match="noise_bound"):
        disturbance_targets(x, u, x, DT, system, noise_bound=-1.0)
    with pytest.raises(NonFiniteError, match="x_next"):
        disturbance_targets(
            x, u, torch.full_like(x, float("nan")), DT, system, noise_bound=0.1
        )
    with pytest.raises(ShapeError, match="empty"):
        disturbance_targets(x[:0], u[:0], x[:0], DT, system, noise_bound=0.1)


@pytest.mark.parametrize("suffix", [".npz", ".pt"])
def test_dataset_save_load_roundtrip(tmp_path, suffix):
    gen = torch.Generator().manual_seed(2)
    data = DisturbanceDataset(
        torch.randn(30, 4, generator=gen, dtype=F64),
        torch.randn(30, 2, generator=gen, dtype=F64),
        0.02,
        {"dt": 0.001, "note": "test", "nested": {"a": [1, 2]}},
    )
    path = tmp_path / f"data{suffix}"
    data.save(path)
    back = DisturbanceDataset.load(path)
    assert torch.equal(back.x, data.x) and torch.equal(back.y, data.y)
    assert back.x.dtype == F64 and back.noise_bound == 0.02
    assert back.metadata == data.metadata and len(back) == 30


def test_dataset_validation():
    x, y = torch.zeros(5, 3, dtype=F64), torch.zeros(5, 2, dtype=F64)
    with pytest.raises(ShapeError, match="same number of rows"):
        DisturbanceDataset(x, y[:4], 0.1)
    with pytest.raises(ShapeError, match="empty"):
        DisturbanceDataset(x[:0], y[:0], 0.1)
    with pytest.raises(NonFiniteError, match="`y`"):
        DisturbanceDataset(x, torch.full_like(y, float("inf")), 0.1)
    with pytest.raises(ConfigurationError, match="noise_bound"):
        DisturbanceDataset(x, y, -0.1)
    with pytest.raises(ConfigurationError, match="metadata"):
        DisturbanceDataset(x, y, 0.1, {"bad": object()})


def _covering_radius(x, chosen):
    return float(torch.cdist(x, chosen).min(-1).values.max())


def test_farthest_point_subsample_covers_the_region():
    # A trajectory: dense along a slow stretch, sparse along a fast one.
    t = torch.cat([torch.linspace(0, 1, 3000), torch.linspace(1, 6, 300)]).to(F64)
    x = torch.stack([torch.cos(t), torch.sin(t), 0.1 * t], -1)
    y = x[:, :2].clone()
    idx = farthest_point_indices(x, 40, seed=0)
    assert idx.shape == (40,) and len(set(idx.tolist())) == 40
    chosen = x[idx]
    r_fps = _covering_radius(x, chosen)
    # Greedy property: covering radius <= the smallest distance between chosen points.
    pair = torch.cdist(chosen, chosen) + torch.eye(40, dtype=F64) * 1e9
    assert r_fps <= float(pair.min()) + 1e-12
    xs, ys = subsample(x, y, 40)
    assert torch.equal(xs, chosen) and torch.equal(ys, y[idx])
    xr, _ = subsample(x, y, 40, method="random", seed=0)
    assert r_fps < _covering_radius(x, xr)
    data = DisturbanceDataset(x, y, 0.01)
    sub = data.subsample(40)
    assert torch.equal(sub.x, chosen) and sub.metadata["subsample"]["M"] == 40
    gp = DisturbanceGP.from_dataset(sub, rkhs_bound=50.0)
    assert gp.noise_bound == 0.01 and gp.M == 40


def _plain_farthest_points(x, M, seed):
    """The greedy farthest-point selection as one full pass per step."""
    gen = torch.Generator().manual_seed(seed)
    idx = [int(torch.randint(x.shape[0], (1,), generator=gen))]
    mind = ((x - x[idx[0]]) ** 2).sum(-1)
    for _ in range(1, M):
        idx.append(int(torch.argmax(mind)))
        mind = torch.minimum(mind, ((x - x[idx[-1]]) ** 2).sum(-1))
    return torch.tensor(idx)


def test_farthest_point_blocks_equal_the_plain_greedy(monkeypatch):
    """Blocked distance updates (a last partial block too) choose exactly the
    points of the plain full-pass greedy loop."""
    import torchcbf.gp.data as data_module

    g = torch.Generator().manual_seed(3)
    x = torch.randn(2500, 14, generator=g, dtype=F64)
    x[::7] *= 3.0
    ref = _plain_farthest_points(x, 60, seed=5)
    for block in (2500, 1000, 333):
        monkeypatch.setattr(data_module, "_FPS_BLOCK", block)
        assert torch.equal(farthest_point_indices(x, 60, seed=5), ref), block


def test_subsample_bad_inputs():
    x, y = torch.zeros(5, 3, dtype=F64), torch.zeros(5, 2, dtype=F64)
    with pytest.raises(ConfigurationError, match="`M`"):
        subsample(x, y, 6)
    with pytest.raises(ConfigurationError, match="`M`"):
        subsample(x, y, 0)
    with pytest.raises(ConfigurationError, match="method"):
        subsample(x, y, 2, method="kmeans")
    with pytest.raises(ShapeError, match="`y`"):
        subsample(x, y[:4], 2)
