"""torchcbf.fastpath.batching: the chunk from the cache, the largest
intermediate of an exported graph, the chunked and padded run of a library
(the controller's dynamic batch: tests/fastpath/test_controller.py)."""

from __future__ import annotations

import torch

from torchcbf.fastpath.batching import (
    cache_bytes,
    chunk_for_cache,
    largest_intermediate_bytes,
    run_in_chunks,
)

F64 = torch.float64


def test_chunk_for_cache_is_the_largest_power_of_two_that_fits():
    assert chunk_for_cache(3200, 1 << 20) == 256  # 256 · 3200 ≤ 1 MiB < 512 · 3200
    assert chunk_for_cache(1024, 1 << 20) == 1024
    assert chunk_for_cache(1025, 1 << 20) == 512
    assert chunk_for_cache(10**9, 1 << 20) == 16  # the floor
    assert chunk_for_cache(1, 1 << 30) == 1 << 16  # the ceiling
    size, source = cache_bytes()
    assert size > 0 and source in ("sysconf", "sysfs", "assumed")


def test_largest_intermediate_is_read_per_batch_element():
    weights = torch.randn(400, dtype=F64, generator=torch.Generator().manual_seed(0))

    class Kernel(torch.nn.Module):
        def forward(self, x):  # (B, 3) -> a (B, 3, 400) intermediate, then (B,)
            return torch.exp(x[..., None] * weights).sum((-1, -2))

    batch = torch.export.Dim("batch", min=2)
    program = torch.export.export(
        Kernel(), (torch.randn(5, 3, dtype=F64),), dynamic_shapes=({0: batch},)
    )
    assert largest_intermediate_bytes(program) == 3 * 400 * 8


def test_chunk_stats_are_joined():
    calls = []

    def run(args):  # flags bit 2 on the chunk holding element 5, counts its elements
        x = args[0]
        calls.append(x.shape[0])
        has5 = bool((x[:, 0] == 5).any())
        stats = [
            2.0 if has5 else 0.0,
            float(x.shape[0]),
            0.0,
            0.0,
            float(x[:, 0].max()),
        ]
        return [x * 2, torch.tensor(stats, dtype=F64)]

    x = torch.arange(11, dtype=F64)[:, None]
    out, stats = run_in_chunks(run, [x], 4, min_batch=2)
    assert calls == [4, 4, 3]
    assert torch.equal(out[0], 2 * x)
    assert stats.tolist() == [2.0, 11.0, 0.0, 0.0, 10.0]
    calls.clear()
    out, stats = run_in_chunks(run, [x[:1]], None, min_batch=2)  # padded, cut back
    assert calls == [2] and out[0].shape == (1, 1) and stats[1].item() == 1.0


def test_default_export_options():
    """Exports plan memory (few pools instead of an allocation per buffer),
    except a graph with a ``while_loop``, whose C++ inductor cannot build so;
    a small static batch concatenates with pointwise kernels (no views); a
    batch of one runs on one thread with its buffers on the stack; a graph
    without a loop keeps pointwise results of many ops in buffers; a batch
    of more than one is split across threads deeper."""
    from torch._higher_order_ops.while_loop import while_loop

    from torchcbf.fastpath.exported import (
        POINTWISE_CAT_MAX_BATCH,
        REALIZE_OPCOUNT,
        STACK_ALLOCATION,
        _default_configs,
        _parallel_depth_configs,
    )

    class Straight(torch.nn.Module):
        def forward(self, x):
            return (x * 2).sum()

    class Loop(torch.nn.Module):
        def forward(self, x):
            def cond(i, y):
                return i < 3

            def body(i, y):
                return i + 1, y * 2

            return while_loop(cond, body, (torch.zeros((), dtype=torch.int64), x))

    x = torch.ones(3, dtype=F64)
    straight = torch.export.export(Straight(), (x,))
    loop = torch.export.export(Loop(), (x,))
    realize = {"realize_opcount_threshold": REALIZE_OPCOUNT}  # no loop only
    deep = _parallel_depth_configs()  # any batch but one
    # a dynamic batch: memory planning alone
    assert _default_configs(straight, None) == {
        "memory_planning": True,
        **realize,
        **deep,
    }
    assert _default_configs(loop, None) == {"memory_planning": False, **deep}
    # a small static batch: pointwise concatenation too, up to the limit
    small = {"memory_planning": True, "force_pointwise_cat": True, **realize, **deep}
    assert _default_configs(straight, 2) == small
    assert _default_configs(straight, POINTWISE_CAT_MAX_BATCH) == small
    assert _default_configs(straight, POINTWISE_CAT_MAX_BATCH + 1) == {
        "memory_planning": True,
        **realize,
        **deep,
    }
    # one state: one thread and the buffers on the stack; where the stack
    # cannot be had (or with a loop), pools (unless a loop) and one thread
    one = {
        "memory_planning": False,
        STACK_ALLOCATION: True,
        "cpp.threads": 1,
        "force_pointwise_cat": True,
        **realize,
    }
    assert _default_configs(straight, 1) == one
    fallback = {"cpp.threads": 1, "force_pointwise_cat": True}
    assert _default_configs(loop, 1) == {"memory_planning": False, **fallback}
    assert _default_configs(straight, 1, stack=False) == {
        "memory_planning": True,
        **fallback,
        **realize,
    }
    assert _default_configs(loop, 1, stack=False) == {
        "memory_planning": False,
        **fallback,
    }


def test_default_export_options_of_the_many_row_qp():
    """A graph with a ``torch.cond`` (the many-row QP's relaxed problem) gets
    no memory planning either (its C++ does not compile so); one that calls
    the compiled active-set loop (an external call) is never asked on the
    stack."""
    from torchcbf.fastpath.exported import (
        REALIZE_OPCOUNT,
        STACK_ALLOCATION,
        _default_configs,
        _parallel_depth_configs,
    )
    from torchcbf.qp import native

    class Cond(torch.nn.Module):
        def forward(self, x):
            return torch.cond(x.sum() > 0, lambda x: x * 2, lambda x: x - 1, (x,))

    class Loop(torch.nn.Module):
        def forward(self, z, A, b, lb, ub, tol, skip):
            out = torch.ops.torchcbf.active_set(
                z, A, b, lb, ub, tol, skip, 0.0, 2, 4, 4, 1e-10, 1e-11
            )
            return out[0]

    assert native.load() is not None
    x = torch.ones(3, dtype=F64)
    cond = torch.export.export(Cond(), (x,))
    z, A = torch.zeros(1, 2, dtype=F64), torch.ones(1, 1, 2, dtype=F64)
    box, tol = torch.ones(1, 2, dtype=F64), torch.zeros(1, dtype=F64)
    args = (z, A, z[:, :1] + 1, -box, box, tol, torch.zeros(1, dtype=torch.bool))
    loop = torch.export.export(Loop(), args)
    realize = {
        "realize_opcount_threshold": REALIZE_OPCOUNT,
        **_parallel_depth_configs(),
    }
    assert _default_configs(cond, None) == {"memory_planning": False, **realize}
    assert _default_configs(loop, None) == {"memory_planning": True, **realize}
    one = _default_configs(loop, 1)
    assert STACK_ALLOCATION not in one and one["memory_planning"]
