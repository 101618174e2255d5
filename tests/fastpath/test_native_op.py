"""An AOTInductor library that calls the many-row QP's compiled loop runs in
a fresh interpreter: loading the package loads the op first."""

from __future__ import annotations

import subprocess
import sys

import torch

from torchcbf.fastpath.exported import _calls_active_set
from torchcbf.qp import native

F64 = torch.float64

# a fresh interpreter: load the package through torchcbf and run it
_CHILD = (
    "import sys, torch; "
    "from torchcbf.fastpath.exported import _load_package; "
    "runner, meta, _ = _load_package(sys.argv[1], 'a test'); "
    "z = torch.tensor([[3.0, 0.0]], dtype=torch.float64); "
    "A = torch.tensor([[[1.0, 1.0]]], dtype=torch.float64); "
    "box = torch.ones(1, 2, dtype=torch.float64) * 2; "
    "args = [z, A, torch.full((1, 1), 1.0, dtype=torch.float64), -box, box, "
    "torch.full((1,), 1e-12, dtype=torch.float64), torch.zeros(1, dtype=torch.bool)]; "
    "print(runner.loader.run(args)[0].tolist())"
)


class _Loop(torch.nn.Module):
    def forward(self, z, A, b, lb, ub, tol, skip):
        out = torch.ops.torchcbf.active_set(
            z, A, b, lb, ub, tol, skip, 0.0, 2, 4, 4, 1e-10, 1e-11
        )
        return out[0]


def test_a_package_calling_the_op_runs_in_a_fresh_interpreter(tmp_path):
    assert native.load() is not None
    z = torch.zeros(1, 2, dtype=F64)
    box = 2 * torch.ones(1, 2, dtype=F64)
    args = (z, torch.ones(1, 1, 2, dtype=F64), torch.ones(1, 1, dtype=F64), -box, box)
    args = (*args, torch.full((1,), 1e-12, dtype=F64), torch.zeros(1, dtype=torch.bool))
    program = torch.export.export(_Loop(), args)
    path = torch._inductor.aoti_compile_and_package(
        program,
        package_path=str(tmp_path / "loop.pt2"),
        inductor_configs={"aot_inductor.metadata": {"torchcbf_fingerprint": "test"}},
    )
    assert _calls_active_set(path)
    done = subprocess.run(
        [sys.executable, "-c", _CHILD, path], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-2000:]
    # z_nom = (3, 0) clipped to (2, 0) meets z_0 + z_1 >= 1: the loop stops there
    assert done.stdout.strip().splitlines()[-1] == "[[2.0, 0.0]]"
