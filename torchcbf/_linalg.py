"""Cholesky factorisation and solves of small SPD matrices, for every graph.

Eagerly these are LAPACK's batched routines. Inside ``torch.compile`` or
``torch.export`` a matrix of at most :data:`ELEMENTWISE_MAX_N` rows is instead
factorised and solved by elementwise operations over the batch, which the
compiler fuses into one loop: an AOTInductor library has no C shim for
``linalg.cholesky_ex`` or ``linalg.solve`` (each call goes through the slow
proxy executor), and a per-matrix LAPACK call costs more than the arithmetic
of a 7 x 7 matrix. Larger matrices keep LAPACK (an unrolled factorisation is
``O(n²)`` graph nodes). This module is the one place that choice is made.

It also holds :func:`matmul`, the matrix product of a graph traced at one
state: there a BLAS call is the only thing that keeps AOTInductor from
placing every buffer of the library on the stack; and :func:`rmatvec`,
whose compiled form steers clear of a parallelisation inductor gets wrong.
"""

from __future__ import annotations

import torch

__all__ = ["ELEMENTWISE_MAX_N", "cholesky", "cholesky_solve", "matmul", "rmatvec"]

#: Largest matrix the compiled graphs factorise elementwise.
ELEMENTWISE_MAX_N = 16


def _elementwise(n: int) -> bool:
    return torch.compiler.is_compiling() and n <= ELEMENTWISE_MAX_N


def matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for ``a`` `(..., m, k)` and ``b`` `(..., k, n)`.

    Inside a compiled graph the product is a broadcast and a sum, which the
    compiler fuses into its own loops instead of calling BLAS, where

    - ``m == 1`` (one state, as a control loop calls it): an exported library
      of one state without any such external call keeps its buffers on the
      stack and allocates nothing per call
      (``fastpath.exported._default_configs``);
    - or the product is batched (either operand has a batch dimension) with
      ``k <= ELEMENTWISE_MAX_N``: MKL's batched product of a thousand 7 x 7
      matrices costs more than their arithmetic
      (``benchmarks/small_products_ab.json``, from
      ``scripts/small_products_ab.py``).
    """
    if torch.compiler.is_compiling() and (
        a.shape[-2] == 1
        or (max(a.dim(), b.dim()) > 2 and a.shape[-1] <= ELEMENTWISE_MAX_N)
    ):
        return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)
    return a @ b


#: The multiple :func:`rmatvec` pads columns to in graphs: inductor's CPU
#: kernels step a vectorised loop by its tiling factor, counted in float32
#: lanes whatever the dtype (4 with NEON, 8 with AVX2, 16 with AVX-512), and
#: 16 is a multiple of each. A constant, not a query of the machine: asking
#: inductor would import it (and dynamo) with the filter.
VECTOR_PAD = 16


def rmatvec(A: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``Aᵀ v`` for ``A`` `(N, r, s)` and ``v`` `(N, r)`: `(N, s)`.

    Inside a compiled graph ``A``'s columns are padded with zeros to a
    multiple of :data:`VECTOR_PAD` first. Inductor (torch 2.13) vectorises
    a loop over fewer columns than its tiling factor as one masked step,
    counts it as zero steps (``max_parallel_depth`` in its C++ code
    generator), and so runs the sum over the ``r`` rows as a parallel region
    inside the serial loop over the batch: one region per element. At ``N = 1024``, ``r = 42``,
    ``s = 7`` (the many-row QP's certificate):
    ``benchmarks/small_products_ab.json`` (``scripts/small_products_ab.py``).
    """
    s = A.shape[-1]
    if torch.compiler.is_compiling() and s % VECTOR_PAD:
        padded = torch.nn.functional.pad(A, (0, VECTOR_PAD - s % VECTOR_PAD))
        return (padded * v.unsqueeze(-1)).sum(-2)[..., :s]
    return (A.transpose(-1, -2) @ v.unsqueeze(-1)).squeeze(-1)


def cholesky(M: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower Cholesky factor of ``M`` `(..., n, n)` and ``ok`` `(...)` bool,
    False where ``M`` is not (numerically) positive definite; ``L`` is the
    identity there, and neither its value nor its gradient is NaN in the other
    elements. Differentiable."""
    if _elementwise(M.shape[-1]):
        return cholesky_elementwise(M)
    L, info = torch.linalg.cholesky_ex(M)
    ok = info == 0
    eye = torch.eye(M.shape[-1], dtype=M.dtype, device=M.device)
    ok_ = ok[..., None, None]
    if torch.compiler.is_compiling() and not M.requires_grad:
        return torch.where(ok_, L, eye), ok  # traced: no data-dependent branch
    if torch.compiler.is_compiling() or not bool(ok.all()):
        # a failed factor's backward is NaN even under a zero gradient
        L = torch.linalg.cholesky_ex(torch.where(ok_, M, eye))[0]
    return L, ok


def cholesky_solve(rhs: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
    """``(L Lᵀ)⁻¹ rhs`` for ``rhs`` `(..., n, k)`. Differentiable."""
    if _elementwise(L.shape[-1]):
        return cholesky_solve_elementwise(rhs, L)
    return torch.cholesky_solve(rhs, L)


def cholesky_elementwise(M: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`cholesky` as elementwise operations over the batch.

    The factor is formed column by column, about ``n²/2`` vector operations
    on `(n − j, B)` slices of the batch-last layout. A non-positive pivot is
    replaced by 1 before its square root (``ok`` False there), so that no NaN
    enters the gradient.
    """
    batch, n = M.shape[:-2], M.shape[-1]
    A = M.reshape(-1, n, n).permute(1, 2, 0)  # (n, n, B), a view
    cols: list[torch.Tensor] = []  # cols[j]: L[j:, j], (n - j, B)
    ok = torch.ones(A.shape[-1], dtype=torch.bool, device=M.device)
    for j in range(n):
        s = A[j:, j]
        for i, c in enumerate(cols):  # − Σ_{i<j} L[j:, i] L[j, i]
            s = torch.addcmul(s, c[j - i :], c[j - i], value=-1.0)
        pd = s[0] > 0
        ok = ok & pd
        cols.append(s / torch.where(pd, s[0], 1.0).sqrt())
    L = torch.stack(
        [torch.nn.functional.pad(c, (0, 0, j, 0)) for j, c in enumerate(cols)], 1
    )
    L = L.permute(2, 0, 1).reshape(*batch, n, n)
    ok = ok.reshape(batch)
    eye = torch.eye(n, dtype=M.dtype, device=M.device)
    return torch.where(ok[..., None, None], L, eye), ok


def cholesky_solve_elementwise(rhs: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
    """:func:`cholesky_solve` as elementwise operations: ``L Y = rhs``, then
    ``Lᵀ X = Y``, one row at a time (about ``n²`` vector operations)."""
    batch, n, k = rhs.shape[:-2], rhs.shape[-2], rhs.shape[-1]
    Lt = L.expand(*batch, n, n).reshape(-1, n, n).permute(1, 2, 0)  # (n, n, B)
    R = rhs.reshape(-1, n, k).permute(1, 2, 0)  # (n, k, B)
    Y: list[torch.Tensor] = []
    for i in range(n):
        y = R[i]
        for j in range(i):
            y = torch.addcmul(y, Lt[i, j], Y[j], value=-1.0)
        Y.append(y / Lt[i, i])
    X: list[torch.Tensor] = [R[0]] * n
    for i in range(n - 1, -1, -1):
        x = Y[i]
        for j in range(i + 1, n):
            x = torch.addcmul(x, Lt[j, i], X[j], value=-1.0)
        X[i] = x / Lt[i, i]
    out = torch.stack(X, 0).permute(2, 0, 1)  # (B, n, k)
    return out.reshape(*batch, n, k)
