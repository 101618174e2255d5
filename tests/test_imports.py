"""What ``import torchcbf`` and the command line's help import.

Each check runs in a fresh interpreter: this test process has imported
everything already. The times are measured by the benchmark, not asserted here.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

# Seconds-long imports that neither ``import torchcbf``, printing help nor the
# eager filter needs.
HEAVY = ("torch._dynamo", "pytorch_kinematics")


def _run(code: str) -> dict:
    """Run ``code`` in a fresh interpreter; it prints one JSON line last."""
    done = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_import_torchcbf_imports_nothing_heavy():
    out = _run(
        f"""
        import json, sys
        import torchcbf
        print(json.dumps({{m: m in sys.modules for m in {HEAVY + ("torch",)!r}}}))
        """
    )
    assert out == {"torch._dynamo": False, "pytorch_kinematics": False, "torch": False}


def test_public_names_and_eager_filter_without_dynamo_or_kinematics():
    # Every public name resolves (the Panda class and ExportedFilter included), and
    # an eager filter step with a gradient runs, without either heavy import.
    out = _run(
        f"""
        import json, sys
        import torch
        import torchcbf as tc

        names = {{n: type(getattr(tc, n)).__name__ for n in tc.__all__}}
        panda_cls = tc.robots.Panda.__name__
        epsilon = tc.barriers.Epsilon.__name__

        class Integrator(tc.ControlAffineSystem):
            def __init__(self):
                super().__init__(2, 1)

            def f(self, x):
                return torch.cat([x[..., 1:], torch.zeros_like(x[..., 1:])], -1)

            def g(self, x):
                return torch.tensor([[0.0], [1.0]], dtype=x.dtype).expand(
                    *x.shape[:-1], 2, 1
                )

        h = tc.Barrier(lambda x: 1.0 - x[..., 0])
        filt = tc.SafetyFilter(
            [tc.HOCBF(h, Integrator(), alphas=(1.0, 1.0))], u_min=-5.0, u_max=5.0
        )
        x = torch.tensor([[0.5, 1.0]], dtype=torch.float64)
        u_nom = torch.tensor([[3.0]], dtype=torch.float64, requires_grad=True)
        u, info = filt(x, u_nom)
        u.sum().backward()
        print(json.dumps({{
            "heavy": [m for m in {HEAVY!r} if m in sys.modules],
            "names": sorted(names),
            "panda": panda_cls,
            "epsilon": epsilon,
            "u": u.item(),
            "feasible": bool(info.feasible.all()),
            "grad": u_nom.grad.item(),
        }}))
        """
    )
    assert out["heavy"] == []
    assert out["panda"] == "Panda"
    assert out["epsilon"] == "Epsilon"
    assert {"SafetyFilter", "ExportedFilter", "robots", "__version__"} <= set(
        out["names"]
    )
    # h = 1 - p: psi_1 = -v + h = -0.5 and psi_2 = -u - v + psi_1 >= 0 give
    # u <= -1.5; the nominal 3 is cut to -1.5, where the row is active, so the
    # command does not move with u_nom.
    assert out["feasible"]
    assert out["u"] == pytest.approx(-1.5, abs=1e-9)
    assert out["grad"] == pytest.approx(0.0, abs=1e-12)


def test_help_without_torch():
    out = _run(
        """
        import contextlib, io, json, sys
        from torchcbf.cli import main

        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            try:
                main(["--help"])
            except SystemExit as e:
                code = e.code
        print(json.dumps({"code": code, "help": buf.getvalue(),
                          "torch": "torch" in sys.modules}))
        """
    )
    assert out["code"] == 0
    assert out["torch"] is False
    assert "usage: torchcbf" in out["help"]
    for command in ("reproduce", "evaluate", "benchmark", "--version"):
        assert command in out["help"]


def test_console_script_help():
    # The module the ``torchcbf`` entry point calls, run as a program.
    done = subprocess.run(
        [sys.executable, "-m", "torchcbf.cli", "evaluate", "--help"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "usage: torchcbf evaluate" in done.stdout
    assert "gp-p-hocbf-lam0" in done.stdout


def test_unknown_attribute():
    import torchcbf

    with pytest.raises(AttributeError, match="no attribute 'nonexistent'"):
        torchcbf.nonexistent  # noqa: B018
    assert set(torchcbf.__all__) <= set(dir(torchcbf))
