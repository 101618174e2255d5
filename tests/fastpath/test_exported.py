"""``SafetyFilter.export()``: the AOTInductor step equals the filter's no-grad
step, and flags, rejects or hands back what the filter would refuse.

Each export or compile builds C++ (tens of seconds, minutes from a cold inductor
cache on a slow machine), so the default run keeps one export (the ``arm``
fixture, a batch of 6 on a user system) and one compile
(``test_compiled_autograd_chain_equals_eager``); the other builds are under
``-m slow``."""

from __future__ import annotations

import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import pytest
import torch

import torchcbf as tc
from torchcbf.apps.benchmark import Arm7
from torchcbf.errors import (
    ConfigurationError,
    InfeasibleQPWarning,
    NonFiniteError,
    ShapeError,
)
from torchcbf.experiments.reproduce import torch_threads
from torchcbf.systems import DoubleIntegrator

F64 = torch.float64
P0 = torch.tensor([1.2, 0.0, 0.0], dtype=F64)


def _position(q):
    phi = torch.cumsum(q, -1)
    return 0.3 * torch.stack(
        [phi.cos().sum(-1), phi.sin().sum(-1), q.sin().sum(-1)], -1
    )


def _barrier():
    # a plain user barrier: its chain is built by autograd (no analytic terms)
    return tc.Barrier(
        lambda x: ((_position(x[..., :7]) - P0) ** 2).sum(-1) - 0.4**2,
        position_only=True,
    )


def _arm_filter(limit=10.0, **kw):
    cbf = tc.HOCBF(_barrier(), Arm7(), alphas=(1.0, 1.0))
    return tc.SafetyFilter([cbf], u_min=-limit, u_max=limit, **kw)


def _arm_states(n, seed):
    g = torch.Generator().manual_seed(seed)
    q, qd, q_des, qd_des = (
        2 * torch.rand(n, 7, generator=g, dtype=F64) - 1 for _ in range(4)
    )
    return torch.cat([q, qd], -1), 5 * (q_des - q) + 2 * (qd_des - qd)


def _assert_same_step(assert_close, out, ref, msg=""):
    (u1, i1), (u0, i0) = out, ref
    assert_close(u1, u0, "tight", rel=True, msg=msg)
    assert torch.equal(i1.feasible, i0.feasible), msg
    assert torch.equal(i1.active, i0.active), msg
    assert_close(i1.slack, i0.slack, "tight", rel=True, msg=msg)
    assert_close(i1.A, i0.A, "tight", msg=msg)
    assert_close(i1.b, i0.b, "tight", rel=True, msg=msg)
    for key in i0.diag[0]._fields:
        a, b = getattr(i1.diag[0], key), getattr(i0.diag[0], key)
        assert_close(a, b, "tight", rel=True, msg=key)
    for field in ("certified", "fallback", "rows_repaired"):
        assert torch.equal(getattr(i1, field), getattr(i0, field)), field


@pytest.fixture(scope="module")
def arm(pick_feasible_infeasible, tmp_path_factory):
    """A tight box (some QPs infeasible), exported for a batch of 6 (its
    package kept)."""
    x, u = _arm_states(256, seed=3)
    pick = pick_feasible_infeasible(_arm_filter(0.5, warn_infeasible=False), x, u, 3, 3)
    filt = _arm_filter(0.5)
    package = tmp_path_factory.mktemp("arm") / "step.pt2"
    exported = filt.export(x[pick], u[pick], package_path=package)
    return filt, exported, x, u, pick


def test_exported_step_equals_filter(arm, assert_close):
    filt, exported, x, u, pick = arm
    ref = _arm_filter(0.5, warn_infeasible=False)
    for shift in (0, 7, 50):  # other values, same shape
        idx = (pick + shift) % len(x)
        with torch.no_grad():
            expected = ref(x[idx], u[idx])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", InfeasibleQPWarning)
            _assert_same_step(
                assert_close, exported(x[idx], u[idx]), expected, f"shift {shift}"
            )
    # feasible and infeasible elements, the warning as the filter's
    with pytest.warns(InfeasibleQPWarning, match="info.infeasible_fraction"):
        u1, i1 = exported(x[pick], u[pick])
    assert i1.feasible.tolist() == [True] * 3 + [False] * 3
    assert i1.infeasible_fraction == 0.5 and bool(i1.certified.all())
    assert i1.path == "exported"
    assert bool((i1.slack[3:] > 0).all())
    # a non-contiguous input gives the same step
    xt = x[pick].t().contiguous().t()
    assert not xt.is_contiguous()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InfeasibleQPWarning)
        assert_close(exported(xt, u[pick])[0], u1, "exact")


def test_batched_library_runs_on_the_callers_threads(arm, assert_close):
    """A batched export tells inductor of more threads than torch has (a
    deeper split of its loops) but pins none in the library's code: it runs
    on the caller's thread count, with the same answer."""
    _, exported, x, u, pick = arm
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InfeasibleQPWarning)
        with torch_threads(1):
            one = exported(x[pick], u[pick])[0]
        with torch_threads(2):
            two = exported(x[pick], u[pick])[0]
    assert_close(one, two, "exact")
    with zipfile.ZipFile(exported.package_path) as archive:
        code = "".join(
            archive.read(n).decode() for n in archive.namelist() if n.endswith(".cpp")
        )
    assert "#pragma omp parallel" in code
    assert "num_threads(" not in code


@pytest.mark.slow
def test_command_only_export_equals_filter(arm, tmp_path, assert_close):
    """``export(..., info=False)``: the library returns the command alone; the
    same command, warning and fallbacks as the filter."""
    filt, _, x, u, pick = arm
    package = tmp_path / "u.pt2"
    command = filt.export(x[pick], u[pick], info=False, package_path=package)
    ref = _arm_filter(0.5, warn_infeasible=False)
    for shift in (0, 11):
        idx = (pick + shift) % len(x)
        with torch.no_grad():
            expected = ref(x[idx], u[idx])[0]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", InfeasibleQPWarning)
            out = command(x[idx], u[idx])
        assert isinstance(out, torch.Tensor)
        assert_close(out, expected, "tight", rel=True)
    with pytest.warns(InfeasibleQPWarning, match="info.slack"):
        command(x[pick], u[pick])
    bad_x = x[pick].clone()
    bad_x[1, 2] = float("nan")
    with pytest.raises(NonFiniteError, match=r"`x` .*index \(1, 2\)"):
        command(bad_x, u[pick])
    bad_u = u[pick].clone()
    bad_u[0, 0] = float("nan")
    with pytest.raises(NonFiniteError, match="`u_nom`"):
        command(x[pick], bad_u)
    loaded = tc.ExportedFilter.load(package, _arm_filter(0.5))
    assert not loaded.info
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InfeasibleQPWarning)
        assert_close(loaded(x[pick], u[pick]), command(x[pick], u[pick]), "exact")


def test_exported_step_rejects_and_hands_back(arm):
    filt, exported, x, u, pick = arm
    x6, u6 = x[pick], u[pick]
    # a NaN state of a user system (which checks nothing itself): the filter
    # raises on every call, and so does the export, naming the first element
    bad_x = x6.clone()
    bad_x[2, 4] = float("nan")
    ref = _arm_filter(0.5, warn_infeasible=False)
    ref(x6, u6)  # validated
    for call in (ref, exported, ref, exported):
        with pytest.raises(NonFiniteError, match=r"`x` holds 1 .*index \(2, 4\)"):
            call(bad_x, u6)
    bad_u = u6.clone()
    bad_u[0, 1] = float("inf")
    with pytest.raises(NonFiniteError, match="`u_nom`"):
        exported(x6, bad_u)
    with pytest.raises(ShapeError, match=r"`x` of shape \(6, 14\)"):
        exported(x[:5], u[:5])
    with pytest.raises(ShapeError, match="`u_nom`"):
        exported(x6, u6[:, :6])
    with pytest.raises(TypeError, match="float64"):
        exported(x6.float(), u6)
    with pytest.raises(TypeError, match="`u_nom`"):
        exported(x6, u6.long())
    with pytest.raises(ConfigurationError, match="requires grad"):
        exported(x6.clone().requires_grad_(True), u6)
    with torch.no_grad(), warnings.catch_warnings():  # no graph asked for: fine
        warnings.simplefilter("ignore", InfeasibleQPWarning)
        exported(x6.clone().requires_grad_(True), u6)


@pytest.mark.slow
def test_exported_step_refuses_a_changed_filter(tmp_path, assert_close):
    x, u = _arm_states(4, seed=4)
    filt = _arm_filter(10.0)
    package = tmp_path / "step.pt2"
    # built for chunks of 2, run on the batch of 4 chunk by chunk
    exported = filt.export(x, u, chunk=2, package_path=package)
    assert exported.package_path == str(package) and package.is_file()
    assert exported.chunk == 2 and exported.x_shape == (4, 14)
    expected = exported(x, u)
    with torch.no_grad():
        _assert_same_step(assert_close, expected, _arm_filter(10.0)(x, u))
    # reloaded without compiling, for an identical filter
    twin = _arm_filter(10.0)
    loaded = tc.ExportedFilter.load(package, twin)
    assert loaded.filter is twin and loaded.x_shape == (4, 14)
    assert loaded.u_shape == (4, 7) and loaded.chunk == 2
    _assert_same_step(assert_close, loaded(x, u), expected)
    with pytest.raises(ConfigurationError, match="`filt` differs"):
        tc.ExportedFilter.load(package, _arm_filter(9.0))
    with pytest.raises(ConfigurationError, match="not a file"):
        tc.ExportedFilter.load(tmp_path / "missing.pt2", twin)
    with torch.no_grad():
        filt.constraint_modules[0].alphas[1].log_k.add_(0.1)  # in place
    with pytest.raises(ConfigurationError, match="log_k.*export"):
        exported(x, u)
    with torch.no_grad():
        filt.constraint_modules[0].alphas[1].log_k.sub_(0.1)
    filt2 = _arm_filter(10.0)
    exported2 = filt2.export(x, u)
    filt2.u_max = filt2.u_max.clone()  # replaced
    with pytest.raises(ConfigurationError, match="`u_max`"):
        exported2(x, u)


def test_export_needs_one_row_method():
    x, u = _arm_states(2, seed=5)
    two = tc.SafetyFilter(
        [tc.HOCBF(_barrier(), Arm7(), (1.0, 1.0)) for _ in range(2)],
        u_min=-1.0,
        u_max=1.0,
    )
    with pytest.raises(ConfigurationError, match="one constraint"):
        two.export(x, u)
    with pytest.raises(ConfigurationError, match="backend"):
        _arm_filter(backend="qpth").export(x, u)
    with pytest.raises(TypeError, match="float64"):
        _arm_filter().export(x.float(), u)
    with pytest.raises(ShapeError, match="batch"):
        _arm_filter().export(x[0], u[0])
    with pytest.raises(ConfigurationError, match="`chunk` to divide"):
        _arm_filter().export(x, u, chunk=3)
    with pytest.raises(ConfigurationError, match="`chunk` a positive int"):
        _arm_filter().export(x, u, chunk=0)

    class ZeroGP(torch.nn.Module):
        def mean(self, x):
            return torch.zeros_like(x[..., 7:])

    per_env = tc.GPPHOCBF(_barrier(), Arm7(), ZeroGP(), (1.0, 1.0), torch.ones(2))
    filt = tc.SafetyFilter([per_env], u_min=-1.0, u_max=1.0)
    with pytest.raises(ConfigurationError, match="cannot be chunked"):
        filt.export(x, u, chunk=1)


@pytest.mark.slow  # 33 s of compiling: the cold-cache CI budget (10 min) is met without it
def test_compiled_autograd_chain_equals_eager(assert_close):
    """``filter.compile()`` of a barrier whose chain is built by autograd (no
    analytic terms): the whole step traces as one graph and equals eager."""
    x, u = _arm_states(8, seed=6)
    eager, comp = (
        _arm_filter(1.0, warn_infeasible=False),
        _arm_filter(1.0, warn_infeasible=False),
    )
    for f in (eager, comp):
        f(x[:1], u[:1])  # validated first calls
    comp.compile(dynamic=False, options={"cpp_wrapper": False})
    calls = []
    step = comp._compiled_step
    comp._compiled_step = lambda *a: (calls.append(1), step(*a))[1]
    with torch.no_grad():
        expected, out = eager(x, u), comp(x, u)
    assert calls == [1]
    _assert_same_step(assert_close, out, expected)
    assert not torch._dynamo.config.trace_autograd_ops  # restored after the call


@pytest.mark.slow
def test_exported_gp_p_hocbf_panda_equals_filter(
    assert_close, pick_feasible_infeasible, toys
):
    """The paper's filter on the Panda (a DisturbanceGP's mean, the analytic
    chain, the one-row QP), exported at batch 1, equals the filter's step state
    by state, on feasible and infeasible states; a NaN state raises."""
    from torchcbf.apps.benchmark import panda_gp as _panda_gp

    panda = tc.robots.Panda()
    lim = 0.05 * panda.torque_limits
    gp = _panda_gp(panda, 40, torch.Generator().manual_seed(8))

    def make():
        sphere = toys.panda_barriers(panda)["sphere"]
        cbf = tc.GPPHOCBF(sphere, panda, gp, (5.0, 10.0), toys.PANDA_ETA)
        return tc.SafetyFilter([cbf], u_min=-lim, u_max=lim, warn_infeasible=False)

    pool = toys.random_panda_states(panda, 64, seed=22)
    g = torch.Generator().manual_seed(5)
    u_pool = 0.9 * lim * torch.sign(torch.randn(64, 7, generator=g, dtype=F64))
    filt, ref = make(), make()
    pick = torch.cat(
        [pick_feasible_infeasible(ref, pool, u_pool, 4, 2), torch.arange(4)]
    )
    xs, us = pool[pick], u_pool[pick]
    exported = filt.export(xs[:1], us[:1])
    assert exported.buffers == "stack"  # no BLAS call left in a graph of one state
    seen = set()
    for i in range(len(xs)):
        x, u = xs[i : i + 1], us[i : i + 1]
        with torch.no_grad():
            expected = ref(x, u)
        out = exported(x, u)
        _assert_same_step(assert_close, out, expected, f"state {i}")
        seen.add(bool(out[1].feasible))
    assert seen == {True, False}
    bad = xs[:1].clone()
    bad[0, 3] = float("nan")  # the Panda validates its inputs: the filter raises
    with pytest.raises(NonFiniteError, match="`x`"):
        exported(bad, us[:1])


@pytest.mark.slow
def test_exported_step_raises_the_epsilon_check():
    """An ε with ∂γ/∂ψ ≥ 1 at a later state (not at the example): the compiled
    check flags it and the filter raises, as it would."""

    class Growing(tc.barriers.Epsilon):
        def log_value(self, psi):
            return 30.0 * psi

        def log_derivative(self, psi):
            return torch.full_like(psi, 30.0)

    class ZeroGP(torch.nn.Module):
        def mean(self, x):
            return torch.zeros_like(x[..., 7:])

    x, u = _arm_states(256, seed=7)
    with torch.no_grad():
        psi1 = _arm_filter().rows(x).diagnostics[0].psi[:, 1]
    low, high = int(torch.argmin(psi1)), int(torch.argmax(psi1))
    assert psi1[low] < -1.0 < 1.0 < psi1[high]
    cbf = tc.GPPHOCBF(_barrier(), Arm7(), ZeroGP(), (1.0, 1.0), 1.0, Growing())
    filt = tc.SafetyFilter([cbf], u_min=-10.0, u_max=10.0, warn_infeasible=False)
    exported = filt.export(x[low : low + 1], u[low : low + 1])
    exported(x[low : low + 1], u[low : low + 1])
    with pytest.raises(ConfigurationError, match="`epsilon`"):
        exported(x[high : high + 1], u[high : high + 1])


# In a fresh interpreter: a library of one state (its buffers on the stack),
# then a library with an external call (the arm's cumsum), run.
_STACK_THEN_EXTERNAL = """
import sys, torch
sys.path[:0] = ["tests/fastpath", "tests"]
import test_exported as E
import torchcbf as tc
from torchcbf.systems import DoubleIntegrator
h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)
toy = tc.SafetyFilter([tc.HOCBF(h, DoubleIntegrator(), alphas=(1.0, 2.0))],
                      u_min=-5.0, u_max=5.0)
one = toy.export(torch.tensor([[0.5, 1.0]], dtype=torch.float64),
                 torch.tensor([[3.0]], dtype=torch.float64))
x, u = E._arm_states(8, seed=3)
filt = E._arm_filter(10.0)
arm = filt.export(x[:6], u[:6])
with torch.no_grad():
    err = (arm(x[:6], u[:6])[0] - filt(x[:6], u[:6])[0]).abs().max().item()
print(one.buffers, err)
"""


def test_a_library_on_the_stack_leaves_later_libraries_working():
    """Torch 2.13 fixes its CPU code generator at a process's first compile;
    the stack's generator, left to later libraries, wrote ones that segfault
    at their first call. The one-state library is compiled by a child process
    instead, so the second library here runs (in its own interpreter: a
    regression kills it, not the test session)."""
    out = subprocess.run(
        [sys.executable, "-c", _STACK_THEN_EXTERNAL],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert out.returncode == 0, out.stderr[-3000:]
    placement, err = out.stdout.split()[-2:]
    assert placement == "stack"
    assert float(err) <= 1e-10


@pytest.mark.parametrize("asked", [False, True])  # the stack by default, or asked
def test_a_failed_child_compile_falls_back_to_pools_visibly(monkeypatch, asked):
    import torchcbf.fastpath.exported as exported_module
    from torchcbf.errors import FallbackWarning
    from torchcbf.fastpath.exported import STACK_ALLOCATION

    # a child that cannot compile: the library is built here, without the stack
    monkeypatch.setattr(
        exported_module, "_CHILD_COMPILE", "import sys; sys.exit('no child today')"
    )
    h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)
    cbf = tc.HOCBF(h, DoubleIntegrator(), alphas=(1.0, 2.0))
    filt = tc.SafetyFilter([cbf], u_min=-5.0, u_max=5.0)
    x = torch.tensor([[0.5, 1.0]], dtype=F64)
    u = torch.tensor([[3.0]], dtype=F64)
    configs = {STACK_ALLOCATION: True} if asked else None
    with pytest.warns(FallbackWarning, match="no child today"):
        one = filt.export(x, u, inductor_configs=configs)
    assert one.buffers == "pools"
    with torch.no_grad():
        assert (one(x, u)[0] - filt(x, u)[0]).abs().max().item() <= 1e-10
