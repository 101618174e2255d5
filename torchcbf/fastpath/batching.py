"""Running an exported library over a batch: one library for every batch size
(a dynamic batch dimension), its chunks, and the chunk size chosen from the
CPU's cache.

A library exported with a dynamic batch takes any batch from
:data:`DYNAMIC_MIN_BATCH` on: ``torch.export`` specialises a dimension of
size 1, so a batch of one runs as two copies of itself. A large batch runs
chunk by chunk: past the cache, the library's per-element intermediates
spill to memory and each state costs more (measured on the Panda controller,
2-core Xeon, 1 MiB L2: 56k states/s in chunks of 256 against 33k in one call
of 4096).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

__all__ = [
    "DYNAMIC_MIN_BATCH",
    "cache_bytes",
    "chunk_for_cache",
    "largest_intermediate_bytes",
    "run_in_chunks",
]

DYNAMIC_MIN_BATCH = 2
# The chunk is a power of two within these bounds: below, the per-call cost
# dominates; above, no cache holds a useful share of the working set.
_MIN_CHUNK, _MAX_CHUNK = 16, 1 << 16
_FALLBACK_CACHE = 1 << 20  # bytes, when the OS does not say (a common L2)


def cache_bytes() -> tuple[int, str]:
    """``(bytes, source)``: the size of one core's L2 cache as the OS reports
    it (``sysconf``, else ``/sys``), or 1 MiB with ``source="assumed"``."""
    try:
        size = int(os.sysconf("SC_LEVEL2_CACHE_SIZE"))
    except (AttributeError, ValueError, OSError):
        size = 0
    if size > 0:
        return size, "sysconf"
    path = Path("/sys/devices/system/cpu/cpu0/cache/index2/size")
    try:
        text = path.read_text().strip().upper()
        scale = {"K": 1 << 10, "M": 1 << 20}.get(text[-1:], 1)
        size = int(text.rstrip("KM")) * scale
    except (OSError, ValueError):
        size = 0
    if size > 0:
        return size, "sysfs"
    return _FALLBACK_CACHE, "assumed"


def chunk_for_cache(bytes_per_element: int, cache: int) -> int:
    """The largest power of two ``c`` with ``c · bytes_per_element <= cache``
    (within 16 and 65536): the chunk whose largest intermediate fits the cache.

    Example:
        >>> from torchcbf.fastpath.batching import chunk_for_cache
        >>> chunk_for_cache(3200, 1 << 20)  # a GP kernel row of 400 points, 1 MiB
        256
        >>> chunk_for_cache(0, 1 << 20)
        65536
    """
    if bytes_per_element <= 0:
        return _MAX_CHUNK
    c = max(1, cache // bytes_per_element)
    c = 1 << (c.bit_length() - 1)
    return min(max(c, _MIN_CHUNK), _MAX_CHUNK)


def largest_intermediate_bytes(program: torch.export.ExportedProgram) -> int:
    """Bytes per batch element of the largest tensor the exported graph makes
    (e.g. the GP's kernel row of ``M`` float64 values: ``8 M``): what must stay
    in cache for a chunk to run from cache. The batch is the program's one
    symbolic size."""
    (batch,) = program.range_constraints
    largest = 0
    for node in program.graph.nodes:
        values = node.meta.get("val")
        for value in values if isinstance(values, (list, tuple)) else (values,):
            if not isinstance(value, torch.Tensor):
                continue
            numel = value.numel()
            if not isinstance(numel, torch.SymInt):
                continue  # no batch dimension
            per_element = numel.node.expr.diff(batch)  # numel is linear in B
            if per_element.is_number:
                largest = max(largest, int(per_element) * value.element_size())
    return largest


def _stats_of_parts(parts: list) -> torch.Tensor:
    """The stats of a call from those of its chunks: the flags or-ed, the
    counts summed, the largest slack."""
    per_chunk = torch.stack(parts)
    code = 0
    for part_code in per_chunk[:, 0].tolist():
        code |= int(part_code)
    return torch.cat(
        [
            torch.tensor([float(code)], dtype=per_chunk.dtype),
            per_chunk[:, 1:-1].sum(0),
            per_chunk[:, -1].amax().reshape(1),
        ]
    )


def run_in_chunks(run, args: list, chunk: int | None, min_batch: int = 1):
    """``(outputs, stats)`` of the library ``run`` over the batch of ``args``
    (every tensor batch-first): in chunks of ``chunk`` (the last may be
    smaller; ``None``: one call), a piece smaller than ``min_batch`` padded
    with copies of its first element and cut back."""
    B = args[0].shape[0]
    c = B if chunk is None else chunk
    outs, stats = [], []
    for start in range(0, B, c):
        piece = [a[start : start + c] for a in args] if c < B else args
        n = piece[0].shape[0]
        if n < min_batch:
            pad = min_batch - n
            piece = [torch.cat([a, a[:1].expand(pad, *a.shape[1:])]) for a in piece]
        *out, s = run(piece)
        if n < min_batch:  # the copies count as the element they copy
            out = [o[:n] for o in out]
            s = torch.cat([s[:1], s[1:-1].clamp(max=n), s[-1:]])
        outs.append(out)
        stats.append(s)
    if len(outs) == 1:
        return outs[0], stats[0]
    return [torch.cat(pieces) for pieces in zip(*outs, strict=True)], _stats_of_parts(
        stats
    )
