"""``torchcbf._linalg``: the small SPD factorisation both paths share."""

from __future__ import annotations

import pytest
import torch

from torchcbf import _linalg

F64 = torch.float64


def _batch(seed: int, n: int = 5):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(6, n, n, generator=g, dtype=F64)
    M = A @ A.mT + 0.1 * torch.eye(n, dtype=F64)
    M[2] = -M[2]  # not positive definite
    rhs = torch.randn(6, n, 3, generator=g, dtype=F64)
    return M, rhs


def test_both_paths_equal_lapack_and_flag_the_same_elements(monkeypatch):
    M, rhs = _batch(0)
    eager_L, eager_ok = _linalg.cholesky(M)
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    traced_L, traced_ok = _linalg.cholesky(M)  # the elementwise path
    traced_X = _linalg.cholesky_solve(rhs, traced_L)
    assert (
        eager_ok.tolist() == traced_ok.tolist() == [True, True, False, True, True, True]
    )
    good = eager_ok
    ref = torch.cholesky_solve(rhs[good], torch.linalg.cholesky(M[good]))
    assert torch.allclose(traced_X[good], ref, rtol=1e-12, atol=1e-12)
    assert torch.allclose(eager_L[good], traced_L[good], rtol=1e-12, atol=1e-12)
    eye = torch.eye(M.shape[-1], dtype=F64)
    assert torch.equal(eager_L[2], eye) and torch.equal(traced_L[2], eye)


def test_a_failed_element_leaves_no_nan_in_the_gradient(monkeypatch):
    """LAPACK's backward through a failed factor is NaN even under a zero
    gradient; neither path lets it reach the matrix's gradient."""
    for compiling in (False, True):
        monkeypatch.setattr(torch.compiler, "is_compiling", lambda c=compiling: c)
        M, rhs = _batch(1)
        M.requires_grad_(True)
        L, ok = _linalg.cholesky(M)
        X = _linalg.cholesky_solve(rhs, L)
        torch.where(ok[:, None, None], X, 0.0).sum().backward()
        assert torch.isfinite(M.grad).all(), compiling
        assert float(M.grad[2].abs().max()) == 0.0


def test_gradcheck_through_the_elementwise_path(monkeypatch):
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    M, rhs = _batch(2, n=3)
    M, rhs = M[:2].clone().requires_grad_(True), rhs[:2].clone().requires_grad_(True)

    def solve(M_, rhs_):
        return _linalg.cholesky_solve(rhs_, _linalg.cholesky(M_)[0])

    assert torch.autograd.gradcheck(solve, (M, rhs))


def test_matmul_of_one_row_is_a_broadcast_in_graphs_and_equals_the_product(
    monkeypatch,
):
    g = torch.Generator().manual_seed(3)
    b = torch.randn(14, 400, dtype=F64, generator=g)
    for rows in (1, 3):
        a = torch.randn(rows, 14, dtype=F64, generator=g, requires_grad=True)
        eager = _linalg.matmul(a, b)
        monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
        traced = _linalg.matmul(a, b)
        monkeypatch.undo()
        assert torch.allclose(traced, a @ b, rtol=1e-13, atol=1e-13)
        assert torch.equal(eager, a @ b)
    # the broadcast is what a compiled graph of one row gets: no mm node
    graphs = []

    def backend(gm, example):
        graphs.append(gm)
        return gm

    one = torch.randn(1, 14, dtype=F64, generator=g)
    torch.compile(_linalg.matmul, backend=backend, fullgraph=True)(one, b)
    targets = {str(n.target) for n in graphs[0].graph.nodes}
    assert not any("matmul" in t or "mm" in t for t in targets), targets


def test_batched_small_matmul_is_a_broadcast_in_graphs_and_equals_the_product(
    monkeypatch,
):
    """A batch of small products (inner size up to ELEMENTWISE_MAX_N) is a
    broadcast and a sum in graphs: the same product and gradient as ``@``, no
    BLAS node; a larger inner size or an unbatched product keeps ``@``."""
    g = torch.Generator().manual_seed(5)
    shapes = [((6, 42, 7), (6, 7, 7)), ((6, 5, 7), (6, 7, 5)), ((6, 4, 3), (3, 2))]
    for sa, sb in shapes:
        a = torch.randn(*sa, dtype=F64, generator=g, requires_grad=True)
        b = torch.randn(*sb, dtype=F64, generator=g, requires_grad=True)
        plain = a @ b
        monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
        traced = _linalg.matmul(a, b)
        monkeypatch.undo()
        assert torch.allclose(traced, plain, rtol=1e-13, atol=1e-13)
        grads = torch.autograd.grad(traced.sum(), (a, b))
        ref = torch.autograd.grad(plain.sum(), (a, b))
        for got, want in zip(grads, ref, strict=True):
            assert torch.allclose(got, want, rtol=1e-13, atol=1e-13)

    def targets_of(a, b):
        graphs = []

        def backend(gm, example):
            graphs.append(gm)
            return gm

        torch.compile(_linalg.matmul, backend=backend, fullgraph=True)(a, b)
        return {str(n.target) for n in graphs[0].graph.nodes}

    k = _linalg.ELEMENTWISE_MAX_N
    small = targets_of(torch.ones(4, 3, k, dtype=F64), torch.ones(4, k, 3, dtype=F64))
    assert not any("matmul" in t or "mm" in t for t in small), small
    torch._dynamo.reset()
    big = targets_of(
        torch.ones(4, 3, k + 1, dtype=F64), torch.ones(4, k + 1, 3, dtype=F64)
    )
    assert any("matmul" in t or "mm" in t for t in big), big
    torch._dynamo.reset()
    flat = targets_of(torch.ones(3, k, dtype=F64), torch.ones(k, 3, dtype=F64))
    assert any("matmul" in t or "mm" in t for t in flat), flat


def test_rmatvec_in_graphs_is_padded_and_equals_the_product(monkeypatch):
    """Inside a graph ``Aᵀ v`` sums over columns padded to the vector width
    (the compiled code then parallelises over the batch, not per element):
    the same product, the same gradient, for widths below, at and above it."""
    g = torch.Generator().manual_seed(4)
    for s in (1, 7, 8, 12, 16, 20):
        A = torch.randn(5, 42, s, dtype=F64, generator=g, requires_grad=True)
        v = torch.randn(5, 42, dtype=F64, generator=g, requires_grad=True)
        plain = (A.transpose(-1, -2) @ v.unsqueeze(-1)).squeeze(-1)
        assert torch.equal(_linalg.rmatvec(A, v), plain)
        monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
        traced = _linalg.rmatvec(A, v)
        monkeypatch.undo()
        assert traced.shape == (5, s)
        assert torch.allclose(traced, plain, rtol=1e-13, atol=1e-13)
        grads = torch.autograd.grad(traced.sum(), (A, v))
        ref = torch.autograd.grad(plain.sum(), (A, v))
        for got, want in zip(grads, ref, strict=True):
            assert torch.allclose(got, want, rtol=1e-13, atol=1e-13)


def _kernels(code: str) -> list[str]:
    """The bodies of the C++ kernels in inductor's generated code."""
    parts = code.split('extern "C"')[1:]
    return [p for p in parts if "for(int64_t" in p]


def test_compiled_rmatvec_parallelises_over_the_batch():
    """Compiled at two threads, ``Aᵀ v`` of 7 and of 12 columns opens its
    parallel region outside the loop over the batch on this machine's vector
    ISA (the pad is a multiple of every CPU tiling factor): no region per
    element. The plain sum is the counter-example the test must catch."""
    from torch._inductor import config
    from torch._inductor.utils import run_and_get_code

    def plain(A, v):
        return (A * v.unsqueeze(-1)).sum(-2)

    def nested(fn, s):
        torch._dynamo.reset()
        A = torch.ones(256, 42, s, dtype=F64)
        v = torch.ones(256, 42, dtype=F64)
        with config.patch({"cpp.threads": 2}):
            _, codes = run_and_get_code(torch.compile(fn, fullgraph=True), A, v)
        kernels = _kernels("\n".join(codes))
        assert kernels, "no C++ kernel generated"
        return [
            k
            for k in kernels
            if "#pragma omp parallel" in k
            and k.index("for(int64_t") < k.index("#pragma omp parallel")
        ]

    if not nested(plain, 7):  # e.g. a CPU whose vector step is below 7 columns
        pytest.skip("the plain sum does not nest on this CPU: nothing to catch")
    for s in (7, 12):
        assert not nested(_linalg.rmatvec, s), s
