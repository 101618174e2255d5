"""GP model of the disturbance ``δ(x)`` with a deterministic error bound.

One independent zero-mean GP per component ``δ_i`` with the squared-exponential
kernel ``k(x, x') = exp(-‖x - x'‖² / 2l²)`` (no output scale) and noise
variance ``σ_v²``. All outputs share inputs, kernel and noise, so one Cholesky
``L Lᵀ = K + σ_v² I`` serves all of them:

    μ_i(x) = k(x)ᵀ (K + σ_v² I)⁻¹ y_i,    σ²(x) = 1 - ‖L⁻¹ k(x)‖²   (same for all i)

and (Hashimoto et al. 2022, the paper's Lemma) ``‖μ(x) - δ(x)‖ ≤ η(x) =
sqrt(Σ_i β_i σ_i²(x))`` with ``β_i = B_i² - y_iᵀ (K + σ_v² I)⁻¹ y_i + M`` when
``‖δ_i‖_k ≤ B_i`` and ``|v|_∞ ≤ σ_v``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import gpytorch
import torch
from torch import nn

from torchcbf._linalg import matmul
from torchcbf._validation import (
    check_finite,
    check_last_dim,
    check_positive,
    check_tensor,
)
from torchcbf.errors import ConfigurationError, NumericalWarning, ShapeError
from torchcbf.fastpath.trace_memo import once

__all__ = ["DisturbanceGP", "estimate_rkhs_bound"]

# Exact Cholesky (never Lanczos/CG) for every M this class is meant for.
_MAX_CHOLESKY_SIZE = 100_000
# Corners of a box are all enumerated up to this many, else sampled.
_MAX_CORNERS = 2**16


# --------------------------------------------------------------------------- maths


def _straight_through_clamp(sq: torch.Tensor) -> torch.Tensor:
    """Clamp squared distances at 0 in value only.

    Rounding can make ``|x|² + |x'|² - 2 x·x'`` slightly negative; the clamp
    fixes the value while keeping the (exact) derivatives of the polynomial,
    so gradients at a training point are not zeroed.
    """
    d = sq.detach()
    return sq + (d.clamp_min(0.0) - d)


def _cross_kernel(
    xs: torch.Tensor, zs: torch.Tensor, zs_sq: torch.Tensor | None = None
) -> torch.Tensor:
    """``k(x, z)`` for inputs already divided by the lengthscale.

    Args:
        xs: `N x d` scaled queries.
        zs: `M x d` scaled training inputs.
        zs_sq: `M` cached ``‖z‖²`` (computed if ``None``).

    Returns:
        `N x M` kernel matrix.
    """
    if zs_sq is None:
        zs_sq = (zs * zs).sum(-1)
    sq = (xs * xs).sum(-1, keepdim=True) + zs_sq - 2.0 * matmul(xs, zs.mT)
    return torch.exp(-0.5 * _straight_through_clamp(sq))


def _gram(zs: torch.Tensor) -> torch.Tensor:
    """Training Gram matrix `M x M` with an exact unit diagonal."""
    zs_sq = (zs * zs).sum(-1)
    sq = (zs_sq.unsqueeze(-1) + zs_sq - 2.0 * (zs @ zs.mT)).clamp_min(0.0)
    sq.diagonal().zero_()
    return torch.exp(-0.5 * sq)


def _cholesky(A: torch.Tensor, what: str) -> tuple[torch.Tensor, float]:
    """Cholesky of a symmetric matrix; jitter only on failure, and then warned.

    Returns:
        ``(L, jitter)`` with ``L Lᵀ = A + jitter I``.
    """
    L, info = torch.linalg.cholesky_ex(A)
    if int(info) == 0:
        return L, 0.0
    jitter0 = 1e-10 if A.dtype == torch.float64 else 1e-6
    scale = float(A.diagonal().abs().mean())
    eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    for i in range(8):
        jitter = jitter0 * scale * 10.0**i
        L, info = torch.linalg.cholesky_ex(A + jitter * eye)
        if int(info) == 0:
            warnings.warn(
                f"{what} is not numerically positive definite; added jitter "
                f"{jitter:.1e} to its diagonal (the effective noise variance is "
                "larger than noise_bound**2 by that amount)",
                NumericalWarning,
                stacklevel=3,
            )
            return L, jitter
    raise ConfigurationError(
        f"{what} is not positive definite even with jitter {jitter:.1e}; "
        "increase `noise_bound` or remove duplicate inputs"
    )


def _check_data(train_x, train_y) -> tuple[torch.Tensor, torch.Tensor]:
    check_tensor(train_x, "train_x")
    check_tensor(train_y, "train_y")
    if train_x.dim() != 2:
        raise ShapeError(
            f"expected `train_x` of shape (M, d), got {tuple(train_x.shape)}"
        )
    if train_y.dim() != 2:
        raise ShapeError(
            f"expected `train_y` of shape (M, p), got {tuple(train_y.shape)}"
        )
    if train_x.shape[0] != train_y.shape[0]:
        raise ShapeError(
            f"expected `train_x` (M, d) and `train_y` (M, p) with the same M, got "
            f"{tuple(train_x.shape)} and {tuple(train_y.shape)}"
        )
    if train_x.shape[0] == 0:
        raise ShapeError(
            "`train_x` is empty: expected at least one data point (M >= 1)"
        )
    if train_x.shape[1] == 0 or train_y.shape[1] == 0:
        raise ShapeError(
            f"expected d >= 1 and p >= 1, got `train_x` {tuple(train_x.shape)}, "
            f"`train_y` {tuple(train_y.shape)}"
        )
    check_finite(train_x, "train_x")
    check_finite(train_y, "train_y")
    return train_x, train_y


def _quad_terms(
    train_x: torch.Tensor, train_y: torch.Tensor, lengthscale: float, noise_bound: float
) -> torch.Tensor:
    """``y_iᵀ (K + σ_v² I)⁻¹ y_i`` for every output, `p`."""
    zs = train_x / lengthscale
    A = _gram(zs)
    A.diagonal().add_(noise_bound**2)
    L, _ = _cholesky(A, "K + noise_bound**2 I")
    W = torch.linalg.solve_triangular(L, train_y, upper=False)
    return (W * W).sum(0)


# ------------------------------------------------------------ gpytorch reference


class _BatchExactGP(gpytorch.models.ExactGP):
    """``p`` independent exact GPs (batch shape ``[p]``) with one shared RBF kernel."""

    def __init__(self, train_x, train_y, likelihood) -> None:
        p = train_y.shape[-1]
        super().__init__(
            train_x.expand(p, *train_x.shape), train_y.mT.contiguous(), likelihood
        )
        self.mean_module = gpytorch.means.ZeroMean(batch_shape=torch.Size([p]))
        # No ScaleKernel: k(x, x) = 1 as in the paper. The lengthscale is shared
        # by all outputs so that the posterior variance is common to them.
        self.covar_module = gpytorch.kernels.RBFKernel()

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(
            self.mean_module(x), self.covar_module(x)
        )


class _ReWarnGPyTorch(warnings.catch_warnings):
    """Re-emit GPyTorch/linear_operator numerical warnings as ours."""

    def __init__(self) -> None:
        super().__init__(record=True)

    def __enter__(self):
        self._log = super().__enter__()
        warnings.simplefilter("always")
        return self._log

    def __exit__(self, *exc):
        super().__exit__(*exc)
        for w in self._log:
            if "NumericalWarning" in type(w.message).__name__ or issubclass(
                w.category, NumericalWarning
            ):
                warnings.warn(f"gpytorch: {w.message}", NumericalWarning, stacklevel=3)
            else:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        return False


def _gpytorch_settings():
    return (
        gpytorch.settings.max_cholesky_size(_MAX_CHOLESKY_SIZE),
        gpytorch.settings.fast_pred_var(False),
        gpytorch.settings.debug(False),
    )


# ------------------------------------------------------------------------- model


class DisturbanceGP(nn.Module):
    r"""GP regression of the disturbance ``δ(x)`` with Hashimoto's deterministic bound.

    The control-loop path (:meth:`mean`, :meth:`variance`, :meth:`error_bound`)
    is plain torch on one cached Cholesky factor of ``K + σ_v² I``; the
    equivalent GPyTorch ``ExactGP`` (batch shape ``[p]``, zero mean, RBF
    kernel without output scale, fixed noise ``σ_v²`` with no floor) is kept
    as the reference path (:attr:`gpytorch_model`, :attr:`likelihood`,
    :meth:`posterior_gpytorch`) and for :meth:`fit_hyperparameters`.

    Args:
        train_x: `M x d` training states.
        train_y: `M x p` noisy disturbance targets ``y = δ(x) + v``.
        lengthscale: kernel lengthscale ``l > 0`` (shared by all outputs).
        noise_bound: ``σ_v > 0``, the bound on ``‖v‖_∞``; the GP uses noise
            variance ``σ_v²``.
        rkhs_bound: ``B`` (float) or ``(B_1, …, B_p)`` (`p` tensor), bounds on
            the RKHS norms ``‖δ_i‖_k``. Needed only for the error bounds;
            ``None`` allows :meth:`mean`/:meth:`variance` only. See
            :func:`estimate_rkhs_bound` for a data-driven estimate.
        fit: fit the lengthscale by marginal likelihood at construction
            (:meth:`fit_hyperparameters` with its defaults).
        dtype: dtype of the model (data are cast to it); ``None`` keeps the
            dtype of ``train_x``.

    Raises:
        ShapeError: ``train_x``/``train_y`` not `M x d` / `M x p` with equal
            ``M >= 1``.
        NonFiniteError: NaN/inf in the data.
        ConfigurationError: non-positive ``lengthscale``, ``noise_bound`` or
            ``rkhs_bound``, or some ``β_i <= 0`` (``B_i`` inconsistent with the
            data).

    Example:
        ``δ(x) = 0.5 sin 3x`` from 20 exact samples on ``[-1, 1]``: the mean
        is close inside the data and the bound ``η`` small there, large outside.

        >>> import torch
        >>> from torchcbf.gp import DisturbanceGP, estimate_rkhs_bound
        >>> x = torch.linspace(-1, 1, 20, dtype=torch.float64).unsqueeze(-1)  # (M, d)
        >>> y = 0.5 * torch.sin(3 * x)  # (M, p)
        >>> B = estimate_rkhs_bound(x, y, lengthscale=0.5, noise_bound=0.01)
        >>> gp = DisturbanceGP(x, y, lengthscale=0.5, noise_bound=0.01, rkhs_bound=B)
        >>> x_test = torch.tensor([[0.25], [2.0]], dtype=torch.float64)
        >>> gp.mean(x_test).squeeze(-1).round(decimals=3).tolist()  # δ: 0.341, -0.140
        [0.341, -0.198]
        >>> gp.error_bound(x_test).round(decimals=3).tolist()  # ‖μ - δ‖ ≤ η
        [0.028, 4.402]
    """

    def __init__(
        self,
        train_x: torch.Tensor,
        train_y: torch.Tensor,
        *,
        lengthscale: float = 1.0,
        noise_bound: float = 0.02,
        rkhs_bound: float | torch.Tensor | None = None,
        fit: bool = False,
        dtype: torch.dtype | None = torch.float64,
    ) -> None:
        super().__init__()
        train_x, train_y = _check_data(train_x, train_y)
        dtype = train_x.dtype if dtype is None else dtype
        train_x = train_x.detach().to(dtype)
        train_y = train_y.detach().to(dtype=dtype, device=train_x.device)
        self._lengthscale = check_positive(lengthscale, "lengthscale")
        self._noise_bound = check_positive(noise_bound, "noise_bound")
        M, p = train_y.shape

        self.register_buffer("train_x", train_x)
        self.register_buffer("train_y", train_y)
        self.register_buffer(
            "rkhs_bound", self._check_rkhs_bound(rkhs_bound, p, train_x)
        )

        # FixedGaussianNoise would round σ_v² up to gpytorch's min_fixed_noise.
        with gpytorch.settings.min_fixed_noise(0.0, 0.0, 0.0):
            noise = torch.full((p, M), self._noise_bound**2, dtype=dtype)
            self.likelihood = gpytorch.likelihoods.FixedNoiseGaussianLikelihood(
                noise=noise.to(train_x.device),
                learn_additional_noise=False,
                batch_shape=torch.Size([p]),
            )
        self.gpytorch_model = _BatchExactGP(train_x, train_y, self.likelihood).to(
            dtype=dtype, device=train_x.device
        )
        # As a tensor of the model's dtype: gpytorch would round a Python float
        # through float32 (l off by ~1e-8).
        self.gpytorch_model.covar_module.lengthscale = torch.tensor(
            self._lengthscale, dtype=dtype, device=train_x.device
        )
        self.gpytorch_model.eval()
        self.likelihood.eval()

        for name in (
            "_zs",
            "_zs_sq",
            "_chol",
            "_alpha",
            "_quad",
            "_beta",
            "_zc",
            "_zc_norm",
            "_centre",
            "_alpha_w",
        ):
            self.register_buffer(name, None)
        self._jitter = 0.0
        if fit:
            self.fit_hyperparameters()
        else:
            self._refresh()

    # -- construction helpers --------------------------------------------------

    @staticmethod
    def _check_rkhs_bound(
        rkhs_bound, p: int, like: torch.Tensor
    ) -> torch.Tensor | None:
        if rkhs_bound is None:
            return None
        B = torch.as_tensor(rkhs_bound, dtype=like.dtype, device=like.device)
        if B.dim() == 0:
            B = B.expand(p).clone()
        if tuple(B.shape) != (p,):
            raise ShapeError(
                f"expected `rkhs_bound` to be a float or of shape ({p},), "
                f"got {tuple(B.shape)}"
            )
        if not bool((torch.isfinite(B) & (B > 0)).all()):
            raise ConfigurationError(
                f"expected `rkhs_bound` > 0 and finite, got {B.tolist()}"
            )
        return B

    def _refresh(self) -> None:
        """Recompute the Cholesky factor, ``α``, and ``β`` from the current data."""
        with torch.no_grad():
            zs = self.train_x / self._lengthscale
            A = _gram(zs)
            A.diagonal().add_(self._noise_bound**2)
            L, self._jitter = _cholesky(A, "K + noise_bound**2 I")
            W = torch.linalg.solve_triangular(L, self.train_y, upper=False)
            self._zs = zs
            self._zs_sq = (zs * zs).sum(-1)
            self._chol = L
            self._alpha = torch.cholesky_solve(self.train_y, L)
            # factorised mean: k(x, z) = e^{-|x-c|²/2} e^{(x-c)·(z-c)} e^{-|z-c|²/2}
            centre = zs.mean(0)
            zc = zs - centre
            self._centre, self._zc = centre, zc
            self._zc_norm = zc.norm(dim=-1).max()
            self._alpha_w = torch.exp(-0.5 * (zc * zc).sum(-1)).unsqueeze(-1) * (
                self._alpha
            )
            self._quad = (W * W).sum(0)
            self._beta = None
            if self.rkhs_bound is not None:
                beta = self.rkhs_bound**2 - self._quad + self.M
                bad = (beta <= 0).nonzero().flatten().tolist()
                if bad:
                    need = (self._quad[bad] - self.M).clamp_min(0).sqrt().tolist()
                    raise ConfigurationError(
                        f"`rkhs_bound` inconsistent with the data: β_i <= 0 for "
                        f"outputs {bad}; need B_i > sqrt(y_iᵀ(K+σ_v²I)⁻¹y_i - M) = "
                        f"{[f'{v:.4g}' for v in need]}, got "
                        f"{self.rkhs_bound[bad].tolist()}"
                    )
                self._beta = beta

    @classmethod
    def from_dataset(cls, dataset, **kwargs) -> DisturbanceGP:
        """Build from a :class:`~torchcbf.gp.DisturbanceDataset`.

        ``noise_bound`` defaults to the dataset's; other keywords are passed on.
        """
        kwargs.setdefault("noise_bound", dataset.noise_bound)
        return cls(dataset.x, dataset.y, **kwargs)

    # -- properties ------------------------------------------------------------

    @property
    def M(self) -> int:
        """Number of training points."""
        return int(self.train_x.shape[0])

    @property
    def input_dim(self) -> int:
        """``d``, the dimension of the GP input (the state)."""
        return int(self.train_x.shape[1])

    @property
    def output_dim(self) -> int:
        """``p``, the dimension of ``δ``."""
        return int(self.train_y.shape[1])

    @property
    def lengthscale(self) -> float:
        return self._lengthscale

    @property
    def noise_bound(self) -> float:
        return self._noise_bound

    @property
    def beta(self) -> torch.Tensor:
        """``β_i = B_i² - y_iᵀ(K + σ_v² I)⁻¹y_i + M``, `p`.

        Raises:
            ConfigurationError: the model was built without ``rkhs_bound``.
        """
        self._require_rkhs_bound()
        return self._beta

    def _require_rkhs_bound(self) -> None:
        if self.rkhs_bound is None:
            raise ConfigurationError(
                "the error bound needs `rkhs_bound`; pass it to DisturbanceGP "
                "(see estimate_rkhs_bound for a data-driven estimate)"
            )

    # -- fast path -------------------------------------------------------------

    def _flat(self, x: torch.Tensor) -> tuple[torch.Tensor, tuple[int, ...]]:
        check_last_dim(x, self.input_dim, "x")
        batch = tuple(x.shape[:-1])
        return x.reshape(-1, self.input_dim).to(self._zs.dtype), batch

    def _kernel_vector(self, xf: torch.Tensor) -> torch.Tensor:
        return _cross_kernel(xf / self._lengthscale, self._zs, self._zs_sq)

    def _shared_variance(self, kx: torch.Tensor) -> torch.Tensor:
        V = torch.linalg.solve_triangular(self._chol, kx.mT, upper=False)
        return (1.0 - (V * V).sum(-2)).clamp_min(0.0)

    def mean_parameters(self) -> list:
        """The parameters :meth:`mean` depends on: none. The control-loop path
        reads the fixed lengthscale (a float) and buffers; GPyTorch's
        ``raw_lengthscale`` belongs to the reference model and
        :meth:`fit_hyperparameters`, which refreshes the buffers. A
        constraint method therefore needs no graph for the GP
        (:meth:`ConstraintMethod.needs_graph
        <torchcbf.barriers.ConstraintMethod.needs_graph>`)."""
        return []

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Posterior mean ``μ(x)``; O(M·p) per state, differentiable in ``x``.

        Args:
            x: `... x d` states.

        Returns:
            `... x p`, in the dtype of ``x``.

        Raises:
            ShapeError: ``x`` is not `... x d`.
        """
        if torch.compiler.is_compiling():  # traced once per x (trace_memo)
            return once(self, x, lambda: self._traced_mean(x))
        xf, batch = self._flat(x)
        mu = self._factorised_mean(xf)
        if mu is None:
            mu = self._kernel_vector(xf) @ self._alpha
        return mu.reshape(*batch, self.output_dim).to(x.dtype)

    def _traced_mean(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`mean` by the direct formula (what a compiled graph takes)."""
        xf, batch = self._flat(x)
        K = self._kernel_vector(xf)
        if xf.shape[0] > 1:
            # (αᵀ Kᵀ)ᵀ: MKL takes the (p x M)(M x N) product faster than the
            # (N x M)(M x p) one (the Panda's GP, N = 256, M = 400, p = 7,
            # compiled: 436 -> 381 µs at 2 threads, 629 -> 584 at one)
            mu = (self._alpha.mT @ K.mT).mT
        else:
            mu = matmul(K, self._alpha)
        return mu.reshape(*batch, self.output_dim).to(x.dtype)

    # Largest exponent the factorised mean may meet: e^{±300} is far from the
    # float64 range (e^{±709}) and loses no more than the direct formula.
    _FACTORISED_EXPONENT = 300.0

    def _factorised_mean(self, xf: torch.Tensor) -> torch.Tensor | None:
        """``μ = e^{-|x_c|²/2} · (e^{x_c Z_cᵀ} α_w)`` with ``x_c = x/l − c``: one
        exponential over the `N x M` matrix instead of the squared distances.

        Queries far from the training data (an exponent beyond ±300) take the
        direct formula row by row; ``None`` for float32 or small batches (the
        direct formula is as fast there).
        """
        if xf.dtype != torch.float64 or xf.shape[0] < 64:
            return None
        xc = xf / self._lengthscale - self._centre
        sq = (xc * xc).sum(-1)
        limit = self._FACTORISED_EXPONENT
        ok = (0.5 * sq < limit) & (sq.sqrt() * self._zc_norm < limit)
        if not bool(ok.any()):
            return None
        all_ok = bool(ok.all())
        if not all_ok:  # far rows computed on a harmless point, then replaced
            xc = torch.where(ok.unsqueeze(-1), xc, torch.zeros_like(xc))
            sq = torch.where(ok, sq, torch.zeros_like(sq))
        mu = torch.exp(-0.5 * sq).unsqueeze(-1) * (
            torch.exp(xc @ self._zc.mT) @ self._alpha_w
        )
        if not all_ok:
            far = ~ok
            mu = mu.index_put((far,), self._kernel_vector(xf[far]) @ self._alpha)
        return mu

    def variance(self, x: torch.Tensor) -> torch.Tensor:
        """Posterior variances ``σ_i²(x)`` (equal for all ``i``); O(M²) per state.

        Args:
            x: `... x d` states.

        Returns:
            `... x p`, in the dtype of ``x`` (clamped at 0).
        """
        xf, batch = self._flat(x)
        var = self._shared_variance(self._kernel_vector(xf))
        var = var.reshape(*batch, 1).expand(*batch, self.output_dim)
        return var.contiguous().to(x.dtype)

    def posterior(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and variance together (one kernel evaluation).

        Args:
            x: `... x d` states.

        Returns:
            ``(mean, variance)``, each `... x p`.
        """
        xf, batch = self._flat(x)
        kx = self._kernel_vector(xf)
        mu = (kx @ self._alpha).reshape(*batch, self.output_dim)
        var = self._shared_variance(kx).reshape(*batch, 1)
        var = var.expand(*batch, self.output_dim).contiguous()
        return mu.to(x.dtype), var.to(x.dtype)

    def error_bound(self, x: torch.Tensor) -> torch.Tensor:
        """``η(x) = sqrt(Σ_i β_i σ_i²(x))`` with ``‖μ(x) - δ(x)‖ ≤ η(x)``.

        Args:
            x: `... x d` states.

        Returns:
            `...`, in the dtype of ``x``.

        Raises:
            ConfigurationError: built without ``rkhs_bound``.
        """
        beta_sum = self.beta.sum()
        xf, batch = self._flat(x)
        var = self._shared_variance(self._kernel_vector(xf))
        return torch.sqrt(beta_sum * var).reshape(batch).to(x.dtype)

    def max_error_bound(
        self,
        region: torch.Tensor | Sequence[torch.Tensor],
        *,
        batch_size: int = 4096,
        n_samples: int = 100_000,
        seed: int = 0,
    ) -> float:
        """``η̄_D = max_{x ∈ X} η(x)`` over an operating region, in batches.

        ``region`` is either a tensor of states (`N x d`; the max over exactly
        these states) or a box ``(lower, upper)`` of `d` tensors. For a box the
        max is taken over ``n_samples`` uniform samples (seeded), the box's
        centre and its corners (all of them up to ``2**16``, else as many
        random ones): this is an *estimate from below* of the true supremum,
        not a guarantee. Rigorous upper bounds are ``sqrt(Σ_i β_i)`` (since
        ``σ_i² ≤ k(x, x) = 1``) and :meth:`data_independent_bound`.

        Args:
            region: `N x d` states, or ``(lower, upper)``.
            batch_size: states per batch.
            n_samples: uniform samples for a box.
            seed: seed of the box sampling.

        Returns:
            ``η̄_D`` as a float.

        Raises:
            ShapeError: wrong shapes; ConfigurationError: ``lower > upper`` or
            no ``rkhs_bound``.
        """
        dtype, device, d = self._zs.dtype, self._zs.device, self.input_dim
        if isinstance(region, torch.Tensor):
            check_last_dim(region, d, "region")
            if region.dim() != 2 or region.shape[0] == 0:
                raise ShapeError(
                    f"expected `region` of shape (N, {d}) with N >= 1, "
                    f"got {tuple(region.shape)}"
                )
            check_finite(region, "region")
            points = [region.to(dtype=dtype, device=device)]
        else:
            points = self._box_points(region, n_samples, seed)
        beta_sum = self.beta.sum()
        best = torch.zeros((), dtype=dtype, device=device)
        size = int(check_positive(batch_size, "batch_size"))
        with torch.no_grad():
            for block in points:
                for chunk in block.split(size):
                    var = self._shared_variance(self._kernel_vector(chunk))
                    best = torch.maximum(best, var.max())
        return math.sqrt(float(beta_sum * best))

    def _box_points(self, region, n_samples: int, seed: int) -> list[torch.Tensor]:
        dtype, device, d = self._zs.dtype, self._zs.device, self.input_dim
        if len(region) != 2:
            raise ShapeError("expected `region` as an (N, d) tensor or (lower, upper)")
        lower, upper = (
            torch.as_tensor(b, dtype=dtype, device=device).expand(d).clone()
            if torch.as_tensor(b).dim() == 0
            else torch.as_tensor(b, dtype=dtype, device=device)
            for b in region
        )
        for name, b in (("lower", lower), ("upper", upper)):
            if tuple(b.shape) != (d,):
                raise ShapeError(
                    f"expected box `{name}` of shape ({d},), got {tuple(b.shape)}"
                )
            check_finite(b, name)
        if bool((lower > upper).any()):
            raise ConfigurationError("box `lower` must be <= `upper` elementwise")
        gen = torch.Generator(device="cpu").manual_seed(seed)
        width = upper - lower
        u = torch.rand(int(n_samples), d, generator=gen, dtype=dtype).to(device)
        samples = lower + width * u
        if 2**d <= _MAX_CORNERS:
            bits = torch.arange(2**d, device=device).unsqueeze(-1)
            mask = ((bits >> torch.arange(d, device=device)) & 1).to(dtype)
        else:
            mask = torch.randint(0, 2, (_MAX_CORNERS, d), generator=gen).to(dtype)
            mask = mask.to(device)
        corners = lower + width * mask
        return [samples, corners, (0.5 * (lower + upper)).unsqueeze(0)]

    def data_independent_bound(self) -> float:
        """``η̄ = sqrt(Σ_i (B_i² + M) max_x k(x, x)) = sqrt(Σ_i (B_i² + M))``.

        Raises:
            ConfigurationError: built without ``rkhs_bound``.
        """
        self._require_rkhs_bound()
        return math.sqrt(float((self.rkhs_bound**2 + self.M).sum()))

    # -- gpytorch reference path ----------------------------------------------

    def posterior_gpytorch(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """GPyTorch's posterior of the latent ``δ`` (exact Cholesky path).

        Args:
            x: `... x d` states.

        Returns:
            ``(mean, variance)``, each `... x p`. Jitter GPyTorch adds is
            reported as :class:`~torchcbf.errors.NumericalWarning`.
        """
        xf, batch = self._flat(x)
        p = self.output_dim
        with _ReWarnGPyTorch():
            s1, s2, s3 = _gpytorch_settings()
            with s1, s2, s3:
                post = self.gpytorch_model(xf.expand(p, *xf.shape))
                mean, var = post.mean, post.variance
        mean = mean.mT.reshape(*batch, p).to(x.dtype)
        var = var.mT.reshape(*batch, p).to(x.dtype)
        return mean, var

    def fit_hyperparameters(self, iters: int = 100, *, lr: float = 0.05) -> float:
        """Fit the shared lengthscale by exact marginal likelihood (noise fixed).

        Maximises ``Σ_i log p(y_i | X, l)`` with Adam, then refreshes the
        cached factor and ``β`` (which may then raise if ``rkhs_bound`` is no
        longer consistent with the data under the new kernel).

        Args:
            iters: Adam iterations.
            lr: Adam learning rate.

        Returns:
            The fitted lengthscale.
        """
        model, lik = self.gpytorch_model, self.likelihood
        model.train()
        lik.train()
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)
        opt = torch.optim.Adam(model.covar_module.parameters(), lr=lr)
        with _ReWarnGPyTorch():
            s1, s2, s3 = _gpytorch_settings()
            with s1, s2, s3, torch.enable_grad():
                for _ in range(int(iters)):
                    opt.zero_grad()
                    out = model(*model.train_inputs)
                    loss = -mll(out, model.train_targets).sum()
                    loss.backward()
                    opt.step()
        model.eval()
        lik.eval()
        self._lengthscale = float(
            model.covar_module.lengthscale.detach().reshape(-1)[0]
        )
        self._refresh()
        return self._lengthscale

    def get_extra_state(self) -> dict:
        """The hyperparameters held as Python floats (the mean and the bound
        divide by them), so that ``state_dict`` / ``load_state_dict`` carry
        them with the buffers computed from them."""
        return {
            "lengthscale": self._lengthscale,
            "noise_bound": self._noise_bound,
            "jitter": self._jitter,
        }

    def set_extra_state(self, state: dict) -> None:
        self._lengthscale = float(state["lengthscale"])
        self._noise_bound = float(state["noise_bound"])
        self._jitter = float(state["jitter"])

    def extra_repr(self) -> str:
        return (
            f"M={self.M}, d={self.input_dim}, p={self.output_dim}, "
            f"lengthscale={self._lengthscale:.4g}, noise_bound={self._noise_bound:.4g}"
        )


# ----------------------------------------------------------------- RKHS estimate


def estimate_rkhs_bound(
    train_x: torch.Tensor,
    train_y: torch.Tensor,
    *,
    lengthscale: float,
    noise_bound: float,
    holdout_fraction: float = 0.2,
    safety_factor: float = 2.0,
    seed: int = 0,
) -> torch.Tensor:
    """Data-driven *estimate* (not a guarantee) of the RKHS norm bounds ``B_i``.

    The regularised minimum-norm interpolant of output ``i`` has squared
    norm at most ``y_iᵀ(K + σ_v² I)⁻¹y_i`` (the RKHS norm plus the noise
    penalty ``σ_v²‖α‖²``). This is computed on all the data and, when
    ``holdout_fraction > 0``, on a random split that leaves that fraction
    out; the larger of the two, times ``safety_factor``, is returned. The norm
    of the true ``δ_i`` can exceed any such value (structure the data do not
    show); the safety factor is a stated margin, and the bound of
    :class:`DisturbanceGP` is only as valid as this input. The noise inflates
    the value (under the assumptions ``y_iᵀ(K + σ_v² I)⁻¹y_i ≤ ‖δ_i‖_k² + M``,
    and bounded noise can contribute up to ``M`` to it), so on noisy data the
    estimate errs large for the smooth part. With ``safety_factor >= 1``
    every ``β_i`` is positive.

    Args:
        train_x: `M x d` states.
        train_y: `M x p` targets.
        lengthscale: kernel lengthscale ``l > 0``.
        noise_bound: ``σ_v > 0``.
        holdout_fraction: fraction in ``[0, 1)`` left out of the split.
        safety_factor: multiplier ``>= 1``.
        seed: seed of the split.

    Returns:
        `p` tensor of estimated ``B_i`` (dtype of ``train_y``).

    Raises:
        ShapeError, NonFiniteError, ConfigurationError: bad data or options.
    """
    train_x, train_y = _check_data(train_x, train_y)
    lengthscale = check_positive(lengthscale, "lengthscale")
    noise_bound = check_positive(noise_bound, "noise_bound")
    if not (0.0 <= float(holdout_fraction) < 1.0):
        raise ConfigurationError(
            f"expected `holdout_fraction` in [0, 1), got {holdout_fraction}"
        )
    safety_factor = check_positive(safety_factor, "safety_factor")
    if safety_factor < 1.0:
        raise ConfigurationError(f"expected `safety_factor` >= 1, got {safety_factor}")
    x = train_x.detach().to(torch.float64)
    y = train_y.detach().to(dtype=torch.float64, device=x.device)
    with torch.no_grad():
        norm2 = _quad_terms(x, y, lengthscale, noise_bound)
        M = x.shape[0]
        n_out = int(round(holdout_fraction * M))
        if 0 < n_out < M:
            gen = torch.Generator(device="cpu").manual_seed(seed)
            keep = torch.randperm(M, generator=gen)[n_out:].to(x.device)
            norm2 = torch.maximum(
                norm2, _quad_terms(x[keep], y[keep], lengthscale, noise_bound)
            )
    return (safety_factor * norm2.sqrt()).to(train_y.dtype)
