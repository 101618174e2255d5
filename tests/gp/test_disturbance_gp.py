"""DisturbanceGP against a plain Cholesky GP, GPyTorch, autograd and its bound."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from torchcbf.errors import (
    ConfigurationError,
    NonFiniteError,
    NumericalWarning,
    ShapeError,
)
from torchcbf.gp import DisturbanceGP, estimate_rkhs_bound

F64 = torch.float64
SIGMA = 0.02
# The README's fast-path agreement (1e-13) with a margin; measured up to 1.7e-13
# on the queries below (|mean| up to 3.3).
FAST_TOL = 5e-13


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _data(M=200, d=14, p=7, seed=0):
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(M, d, generator=gen, dtype=F64) - 0.5
    y = torch.randn(M, p, generator=gen, dtype=F64)
    return x, y


def _queries(x, n=150, seed=1):
    gen = torch.Generator().manual_seed(seed)
    d = x.shape[1]
    near = x[:40] + 1e-3 * torch.randn(40, d, generator=gen, dtype=F64)
    inside = torch.rand(n - 50, d, generator=gen, dtype=F64) - 0.5
    far = 2.0 * torch.randn(10, d, generator=gen, dtype=F64)
    return torch.cat([x[:0], near, inside, far, x[:0]])


def _plain_gp(x, y, xq, lengthscale, sigma):
    """Textbook GP: explicit K by broadcast differences, one Cholesky."""

    def k(a, b):
        return torch.exp(-((a[:, None] - b[None]) ** 2).sum(-1) / (2 * lengthscale**2))

    K = k(x, x) + sigma**2 * torch.eye(x.shape[0], dtype=F64)
    L = torch.linalg.cholesky(K)
    ks = k(xq, x)
    mean = ks @ torch.cholesky_solve(y, L)
    V = torch.linalg.solve_triangular(L, ks.T, upper=False)
    var = 1.0 - (V**2).sum(0)
    quad = (torch.linalg.solve_triangular(L, y, upper=False) ** 2).sum(0)
    return mean, var, quad


@pytest.mark.parametrize("lengthscale", [1.0, 0.7])
def test_posterior_matches_plain_cholesky_and_gpytorch(lengthscale, assert_close):
    x, y = _data()
    xq = _queries(x)
    gp = DisturbanceGP(
        x, y, lengthscale=lengthscale, noise_bound=SIGMA, rkhs_bound=60.0
    )
    mean_ref, var_ref, quad_ref = _plain_gp(x, y, xq, lengthscale, SIGMA)
    mean, var = gp.mean(xq), gp.variance(xq)
    assert mean.shape == (xq.shape[0], 7) and var.shape == (xq.shape[0], 7)
    assert_close(mean, mean_ref, FAST_TOL)
    assert_close(var, var_ref[:, None].expand(-1, 7), FAST_TOL)
    assert_close(gp.beta, 60.0**2 - quad_ref + x.shape[0], 1e-8, rel=True)
    with torch.no_grad():
        mean_g, var_g = gp.posterior_gpytorch(xq)
    assert_close(mean_g, mean, FAST_TOL)
    assert_close(var_g, var, FAST_TOL)
    m2, v2 = gp.posterior(xq)
    assert_close(m2, mean, "tight")  # the direct formula; mean() factorises
    assert_close(v2, var, "exact")


@pytest.mark.parametrize("lengthscale", [1.0, 0.4])
def test_factorised_mean_equals_direct_formula(lengthscale, assert_close):
    """``mean`` on ≥ 64 queries takes e^{-|x_c|²/2} e^{x_c·z_c} α_w; it equals the
    squared-distance kernel (and its gradient) and falls back far from the data."""
    x, y = _data()
    gp = DisturbanceGP(x, y, lengthscale=lengthscale, noise_bound=SIGMA)
    xq = _queries(x, n=300).requires_grad_(True)  # 10 far rows take the direct formula
    assert gp._factorised_mean(xq.detach()) is not None
    direct = gp._kernel_vector(xq) @ gp._alpha
    mean = gp.mean(xq)
    assert_close(mean, direct, 1e-12, rel=True)
    w = torch.randn(mean.shape, generator=torch.Generator().manual_seed(4), dtype=F64)
    (g1,) = torch.autograd.grad((mean * w).sum(), xq)
    (g2,) = torch.autograd.grad((direct * w).sum(), xq)
    assert_close(g1, g2, 1e-12, rel=True)
    far = 200.0 * torch.ones(64, x.shape[1], dtype=F64)
    assert gp._factorised_mean(far) is None
    mixed = torch.cat([far[:8], xq.detach()[:100]])
    for q in (far, mixed):
        mean_ref, _, _ = _plain_gp(x, y, q, lengthscale, SIGMA)
        assert torch.isfinite(gp.mean(q)).all()
        assert_close(gp.mean(q), mean_ref, "tight")


def test_variance_range_and_training_points(assert_close):
    x, y = _data(M=100, d=3, p=2)
    gp = DisturbanceGP(x, y, noise_bound=SIGMA)
    var = gp.variance(x)
    assert bool((var >= 0).all()) and bool((var <= SIGMA**2 * 1.0001).all())
    assert_close(gp.variance(100.0 + x[:3]), torch.ones(3, 2), "tight")


def test_batched_query_equals_loop(assert_close):
    x, y = _data(M=60, d=4, p=3)
    gp = DisturbanceGP(x, y, noise_bound=SIGMA, rkhs_bound=1000.0)
    xq = torch.rand(3, 5, 4, dtype=F64, generator=_gen(2)) - 0.5
    mean, var, eta = gp.mean(xq), gp.variance(xq), gp.error_bound(xq)
    assert mean.shape == (3, 5, 3) and var.shape == (3, 5, 3) and eta.shape == (3, 5)
    for i in range(3):
        for j in range(5):
            assert_close(mean[i, j], gp.mean(xq[i, j]), "tight", rel=True)
            assert_close(var[i, j], gp.variance(xq[i, j]), "tight")
            assert_close(eta[i, j], gp.error_bound(xq[i, j]), "tight", rel=True)
    assert gp.mean(xq[0, 0]).shape == (3,)
    assert gp.error_bound(xq[0, 0]).shape == ()


def test_autograd_matches_finite_differences():
    x, y = _data(M=25, d=3, p=2)
    gp = DisturbanceGP(x, y, lengthscale=0.8, noise_bound=SIGMA, rkhs_bound=1000.0)
    xq = (torch.rand(4, 3, dtype=F64, generator=_gen(3)) - 0.5).requires_grad_()
    assert torch.autograd.gradcheck(gp.mean, (xq,))
    assert torch.autograd.gradgradcheck(gp.mean, (xq,))
    assert torch.autograd.gradcheck(gp.variance, (xq,))
    assert torch.autograd.gradcheck(gp.error_bound, (xq,))


def test_gradient_at_a_training_point_is_exact(assert_close):
    """The value clamp of squared distances must not zero derivatives."""
    x, y = _data(M=30, d=3, p=2)
    gp = DisturbanceGP(x, y, noise_bound=SIGMA)
    xq = x[:5].clone().requires_grad_()
    (jac,) = torch.autograd.grad(gp.mean(xq)[:, 0].sum(), xq)
    K = torch.exp(-((xq.detach()[:, None] - x[None]) ** 2).sum(-1) / 2)
    alpha = gp._alpha[:, 0]
    ref = ((K * alpha)[..., None] * (x[None] - xq.detach()[:, None])).sum(1)
    assert_close(jac, ref, 1e-9)


def _rkhs_function(d, p, n_centers, seed):
    """δ_i(x) = Σ_j c_ij k(x, z_j); ‖δ_i‖_k² = c_iᵀ K_z c_i."""
    gen = torch.Generator().manual_seed(seed)
    z = 2.0 * torch.rand(n_centers, d, generator=gen, dtype=F64) - 1.0
    c = torch.randn(p, n_centers, generator=gen, dtype=F64)
    Kz = torch.exp(-((z[:, None] - z[None]) ** 2).sum(-1) / 2)
    norms = torch.einsum("pi,ij,pj->p", c, Kz, c).sqrt()

    def delta(xq):
        kq = torch.exp(-((xq[:, None] - z[None]) ** 2).sum(-1) / 2)
        return kq @ c.T

    return delta, norms


@pytest.mark.parametrize(
    "noise, d, p, M",
    [("uniform", 2, 3, 150), ("extreme", 2, 3, 150), ("extreme", 14, 7, 400)],
)
def test_error_bound_has_no_violations(noise, d, p, M):
    sigma = 0.05
    delta, norms = _rkhs_function(d, p, 25, seed=3)
    gen = torch.Generator().manual_seed(4)
    x = 2.0 * torch.rand(M, d, generator=gen, dtype=F64) - 1.0
    u = torch.rand(M, p, generator=gen, dtype=F64)
    v = sigma * (2 * u - 1) if noise == "uniform" else sigma * torch.sign(u - 0.5)
    gp = DisturbanceGP(
        x, delta(x) + v, noise_bound=sigma, rkhs_bound=norms * (1 + 1e-9)
    )
    xt = 3.0 * torch.rand(10_000, d, generator=gen, dtype=F64) - 1.5
    err = (gp.mean(xt) - delta(xt)).abs()
    per_comp = gp.beta.sqrt() * gp.variance(xt).sqrt()
    eta = gp.error_bound(xt)
    assert int((err > per_comp).sum()) == 0
    assert int((err.norm(dim=-1) > eta).sum()) == 0
    ratio = float((err.norm(dim=-1) / eta).max())
    print(
        f"\n[{noise}, d={d}] tightness max ‖μ-δ‖/η = {ratio:.3f}, "
        f"max |μ_i-δ_i|/(sqrt(β_i)σ) = {float((err / per_comp).max()):.3f}"
    )
    assert 0.0 < ratio <= 1.0


def test_bound_ordering_and_region_forms():
    x, y = _data(M=80, d=3, p=2)
    gp = DisturbanceGP(x, y, noise_bound=SIGMA, rkhs_bound=torch.tensor([500.0, 600.0]))
    states = torch.rand(500, 3, dtype=F64, generator=_gen(4)) - 0.5
    eta_states = gp.max_error_bound(states, batch_size=64)
    assert math.isclose(eta_states, float(gp.error_bound(states).max()), rel_tol=1e-12)
    eta_box = gp.max_error_bound((-torch.ones(3), torch.ones(3)), n_samples=2000)
    eta_box_scalar = gp.max_error_bound((-1.0, 1.0), n_samples=2000)
    assert eta_box == eta_box_scalar
    # The data lie in [-0.5, 0.5]^3: the box corners are far from all of them.
    assert eta_box >= eta_states
    upper = math.sqrt(float(gp.beta.sum()))
    assert eta_box <= upper <= gp.data_independent_bound()
    assert math.isclose(
        gp.data_independent_bound(), math.sqrt(500**2 + 600**2 + 2 * 80)
    )
    with pytest.raises(ShapeError, match="region"):
        gp.max_error_bound(torch.rand(5, 4, dtype=F64, generator=_gen(5)))
    with pytest.raises(ShapeError, match="lower"):
        gp.max_error_bound((torch.zeros(2), torch.ones(3)))
    with pytest.raises(ConfigurationError, match="lower"):
        gp.max_error_bound((torch.ones(3), torch.zeros(3)))


def test_nonpositive_beta_raises():
    x, y = _data(M=50, d=2, p=2)
    with pytest.raises(ConfigurationError, match="rkhs_bound"):
        DisturbanceGP(x, 50.0 * y, noise_bound=SIGMA, rkhs_bound=1.0)


def test_without_rkhs_bound_only_the_posterior():
    x, y = _data(M=20, d=2, p=2)
    gp = DisturbanceGP(x, y, noise_bound=SIGMA)
    assert gp.mean(x).shape == (20, 2)
    for call in (
        lambda: gp.beta,
        lambda: gp.error_bound(x),
        gp.data_independent_bound,
        lambda: gp.max_error_bound(x),
    ):
        with pytest.raises(ConfigurationError, match="rkhs_bound"):
            call()


_X, _Y = _data(M=10, d=3, p=2)


@pytest.mark.parametrize(
    "kwargs, error, name",
    [
        (dict(noise_bound=0.0), ConfigurationError, "noise_bound"),
        (dict(noise_bound=-0.1), ConfigurationError, "noise_bound"),
        (dict(lengthscale=0.0), ConfigurationError, "lengthscale"),
        (dict(lengthscale=float("nan")), ConfigurationError, "lengthscale"),
        (dict(rkhs_bound=-1.0), ConfigurationError, "rkhs_bound"),
        (dict(rkhs_bound=torch.ones(3)), ShapeError, "rkhs_bound"),
        (dict(train_y=_Y[:9]), ShapeError, "train_y"),
        (dict(train_x=_X[:, 0]), ShapeError, "train_x"),
        (dict(train_y=_Y[:, 0]), ShapeError, "train_y"),
        (dict(train_x=_X[:0], train_y=_Y[:0]), ShapeError, "empty"),
        (
            dict(train_x=_X.clone().index_fill_(0, torch.tensor([2]), float("nan"))),
            NonFiniteError,
            "train_x",
        ),
        (
            dict(train_y=_Y.clone().index_fill_(0, torch.tensor([1]), float("inf"))),
            NonFiniteError,
            "train_y",
        ),
        (dict(train_x=_X.long()), TypeError, "train_x"),
    ],
)
def test_bad_inputs_raise_naming_the_argument(kwargs, error, name):
    args = dict(train_x=_X, train_y=_Y)
    args.update({k: kwargs.pop(k) for k in list(kwargs) if k.startswith("train_")})
    with pytest.raises(error, match=name):
        DisturbanceGP(args["train_x"], args["train_y"], **kwargs)


def test_bad_query_raises():
    gp = DisturbanceGP(_X, _Y)
    for call in (gp.mean, gp.variance, gp.posterior, gp.posterior_gpytorch):
        with pytest.raises(ShapeError, match=r"`x` of shape \(\.\.\., 3\)"):
            call(torch.zeros(5, 4, dtype=F64))


def test_jitter_is_warned_not_silent():
    x = torch.zeros(4, 2, dtype=F64)  # identical inputs: K is rank one
    y = torch.zeros(4, 1, dtype=F64)
    with pytest.warns(NumericalWarning, match="jitter"):
        DisturbanceGP(x, y, noise_bound=1e-170)
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericalWarning)
        DisturbanceGP(*_data(M=50, d=3, p=2), noise_bound=SIGMA)


def test_dtype_conversion_and_float32_queries(assert_close):
    x, y = _data(M=40, d=3, p=2)
    gp = DisturbanceGP(x, y, noise_bound=SIGMA, rkhs_bound=1000.0)
    # seeded: over 200 query sets the float32 mean's relative error has a
    # median of 6e-4 and a maximum of 1.9e-3 (unseeded, 1 run in 6 failed)
    xq = torch.rand(7, 3, dtype=F64, generator=_gen(6)) - 0.5
    ref = gp.mean(xq)
    assert gp.mean(xq.float()).dtype == torch.float32
    gp32 = gp.to(torch.float32)
    assert gp32.train_x.dtype == torch.float32 and gp32.beta.dtype == torch.float32
    assert_close(gp32.mean(xq.float()), ref, 1e-3, rel=True)
    m32, _ = gp32.posterior_gpytorch(xq.float())
    assert_close(m32, ref, 1e-3, rel=True)


def test_estimate_rkhs_bound(assert_close):
    delta, norms = _rkhs_function(2, 2, 15, seed=5)
    gen = torch.Generator().manual_seed(6)
    x = 2.0 * torch.rand(200, 2, generator=gen, dtype=F64) - 1.0
    y = delta(x) + 0.01 * (2 * torch.rand(200, 2, generator=gen, dtype=F64) - 1)
    B1 = estimate_rkhs_bound(
        x, y, lengthscale=1.0, noise_bound=0.01, safety_factor=1.0, holdout_fraction=0.0
    )
    _, _, quad = _plain_gp(x, y, x[:1], 1.0, 0.01)
    assert_close(B1, quad.sqrt(), 1e-8, rel=True)
    B = estimate_rkhs_bound(x, y, lengthscale=1.0, noise_bound=0.01)
    assert B.shape == (2,) and bool((B >= 2.0 * B1 * (1 - 1e-12)).all())
    # Under the assumptions yᵀ(K+σ²I)⁻¹y <= ‖δ‖_k² + M (so β > 0); the noise
    # inflates the estimate, the smooth part is recovered from dense data.
    assert bool((B1**2 <= norms**2 + x.shape[0]).all())
    assert bool((B1 >= 0.9 * norms).all())
    gp = DisturbanceGP(x, y, noise_bound=0.01, rkhs_bound=B)
    assert bool((gp.beta > 0).all())
    with pytest.raises(ConfigurationError, match="holdout_fraction"):
        estimate_rkhs_bound(
            x, y, lengthscale=1.0, noise_bound=0.01, holdout_fraction=1.0
        )
    with pytest.raises(ConfigurationError, match="safety_factor"):
        estimate_rkhs_bound(x, y, lengthscale=1.0, noise_bound=0.01, safety_factor=0.5)


def test_fit_hyperparameters(assert_close):
    gen = torch.Generator().manual_seed(7)
    x = 2.0 * torch.rand(80, 1, generator=gen, dtype=F64) - 1.0
    y = torch.cat([torch.sin(4 * x), torch.cos(4 * x)], -1)
    gp = DisturbanceGP(x, y, lengthscale=1.0, noise_bound=SIGMA)
    ls = gp.fit_hyperparameters(iters=60, lr=0.1)
    assert ls < 0.6 and gp.lengthscale == ls
    xq = torch.linspace(-1, 1, 25, dtype=F64)[:, None]
    with torch.no_grad():
        mean_g, var_g = gp.posterior_gpytorch(xq)
    assert_close(gp.mean(xq), mean_g, "tight")
    assert_close(gp.variance(xq), var_g, "tight")
    assert_close(
        gp.mean(xq), torch.cat([torch.sin(4 * xq), torch.cos(4 * xq)], -1), 0.05
    )
    # the fitted lengthscale travels with the state_dict: a GP built with
    # another one and loaded from it answers as the fitted GP does
    fresh = DisturbanceGP(x, y, lengthscale=1.0, noise_bound=2 * SIGMA)
    fresh.load_state_dict(gp.state_dict())
    assert fresh.lengthscale == ls and fresh.noise_bound == gp.noise_bound
    assert torch.equal(fresh.mean(xq), gp.mean(xq))
    assert torch.equal(fresh.variance(xq), gp.variance(xq))
