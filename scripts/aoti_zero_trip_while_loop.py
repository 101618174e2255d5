"""Does AOTInductor return the right values from a ``while_loop`` that runs
zero times? In torch 2.13 it does not (session 13): the loop below, run zero
times, hands back ``x`` for its second carried value instead of ``2 x``. This
is what keeps the many-row QP's exported loop from being compacted (see
``_traced_loop`` in ``torchcbf/qp/many_rows.py``); rerun it on a newer torch.

Usage: ``python scripts/aoti_zero_trip_while_loop.py`` (about 30 s: one AOT
compile). Prints the eager and the compiled results for 0 and 3 trips, and
exits 1 when they differ.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import torch


class TwoLoops(torch.nn.Module):
    """Two loops in a row, each ``n`` trips at most: halve ``a``, add it to
    ``b``."""

    def forward(self, x: torch.Tensor, n: torch.Tensor):
        def cond(k, a, b):
            return (k < n.squeeze()) & (a.sum() > 0)

        def body(k, a, b):
            return k + 1, a * 0.5, b + a

        k0 = torch.zeros((), dtype=torch.long)
        k, a, b = torch.while_loop(cond, body, (k0, x.clone(), x * 2))
        return torch.while_loop(cond, body, (k, a * 1.0, b * 1.0))


def main() -> int:
    x = torch.ones(8, dtype=torch.float64)
    trips = [torch.full((1,), n, dtype=torch.long) for n in (0, 3)]
    module = TwoLoops()
    program = torch.export.export(module, (x, trips[1]))
    with tempfile.TemporaryDirectory() as tmp:
        path = torch._inductor.aoti_compile_and_package(
            program, package_path=str(Path(tmp) / "loops.pt2")
        )
        compiled = torch._inductor.aoti_load_package(path)
        same = True
        for n in trips:
            want = [t.double() for t in module(x, n)]
            got = [t.double() for t in compiled(x, n)]
            ok = all(torch.equal(w, g) for w, g in zip(want, got, strict=True))
            same &= ok
            print(
                f"{int(n)} trips: eager {[w.flatten()[0].item() for w in want]}, "
                f"AOTInductor {[g.flatten()[0].item() for g in got]}"
                + ("" if ok else "  <- differs")
            )
    print(f"torch {torch.__version__}: " + ("the same" if same else "they differ"))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
