"""tc.Controller: a nominal and a filter as one module, exported as one library."""

from __future__ import annotations

import pytest
import torch

import torchcbf as tc
from torchcbf.errors import (
    ConfigurationError,
    NonFiniteError,
    NumericalWarning,
    ShapeError,
)
from torchcbf.fastpath.batching import DYNAMIC_MIN_BATCH
from torchcbf.fastpath.exported import ExportedController
from torchcbf.systems import DoubleIntegrator

F64 = torch.float64


def _filter():
    h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)
    gp = _ConstantMean(0.3)
    cbf = tc.GPPHOCBF(
        h, DoubleIntegrator(), gp, alphas=(1.0, 2.0), eta_bar=0.5,
        epsilon=tc.BoundedExpEpsilon(1.0, 5.0, 0.1),
    )  # fmt: skip
    return tc.SafetyFilter([cbf], u_min=-5.0, u_max=5.0, warn_infeasible=False)


class _ConstantMean:
    def __init__(self, value):
        self.value = value

    def mean(self, x):
        return torch.full((*x.shape[:-1], 1), self.value, dtype=x.dtype)


def _track(x, p_ref, gain):
    return gain * (p_ref - x[..., :1]) - 2.0 * x[..., 1:]


def _states(n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.stack(
        [
            0.9 * torch.rand(n, generator=g, dtype=F64),
            torch.randn(n, generator=g, dtype=F64),
        ],
        -1,
    )
    return x, torch.full((n, 1), 2.0, dtype=F64), torch.full((n, 1), 4.0, dtype=F64)


def test_controller_is_the_filter_applied_to_the_nominal():
    filt = _filter()
    ctrl = tc.Controller(_track, filt)
    x, p, k = _states()
    u, info = ctrl(x, p, k)
    u_ref, info_ref = filt(x, _track(x, p, k))
    assert torch.equal(u, u_ref) and torch.equal(info.feasible, info_ref.feasible)
    assert bool(info.active.any())  # the barrier cuts some commands


def test_gradient_reaches_the_nominal_module():
    mlp = torch.nn.Linear(3, 1).double()
    ctrl = tc.Controller(lambda x, p: mlp(torch.cat([x, p], -1)), _filter())
    x, p, _ = _states()
    u, _ = ctrl(x, p)
    u.sum().backward()
    assert mlp.weight.grad is not None and bool(torch.isfinite(mlp.weight.grad).all())


def test_bad_arguments():
    with pytest.raises(ConfigurationError, match="nominal"):
        tc.Controller(3.0, _filter())
    with pytest.raises(ConfigurationError, match="filter"):
        tc.Controller(_track, object())
    x, p, k = _states()
    with pytest.raises(NonFiniteError, match="x"):
        tc.Controller(_track, _filter())(x.clone().fill_(float("nan")), p, k)


@pytest.mark.slow
def test_exported_controller_equals_eager():
    ctrl = tc.Controller(_track, _filter())
    x, p, k = _states(8)
    exported = ctrl.export(x, p, k, info=True)
    x2, p2, k2 = _states(8, seed=1)
    with torch.no_grad():
        u_ref, info_ref = ctrl(x2, p2, k2)
    u, info = exported(x2, p2, k2)
    assert info.path == "exported"
    assert (u - u_ref).abs().max().item() <= 1e-10
    assert torch.equal(info.feasible, info_ref.feasible)
    # the checks: shapes, count, NaN (redone eagerly, which raises), stale parameters
    with pytest.raises(ShapeError, match="inputs\\[0\\]"):
        exported(x2, p2[:4], k2)
    with pytest.raises(TypeError, match="takes 3 tensors"):
        exported(x2, p2)
    with pytest.raises(NonFiniteError, match="x"):
        exported(x2.clone().fill_(float("nan")), p2, k2)
    with torch.no_grad():
        ctrl.filter.u_max.fill_(4.0)
    with pytest.raises(ConfigurationError, match="modified or replaced"):
        exported(x2, p2, k2)


class _MLPNominal(torch.nn.Module):
    """A tracking term plus a small network: its BLAS products stay external
    calls in a library of one state."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.net = torch.nn.Sequential(
            torch.nn.Linear(2, 64), torch.nn.Tanh(), torch.nn.Linear(64, 1)
        ).double()

    def forward(self, x, p_ref, gain):
        return _track(x, p_ref, gain) + self.net(x)


@pytest.mark.slow
def test_library_of_one_state_keeps_its_buffers_on_the_stack_or_in_pools(tmp_path):
    """At B = 1 the buffers go on the stack, whatever the process compiled
    before (the library is compiled by a child process); a nominal with BLAS
    calls (an MLP) rules that out, and the export compiles again with pools.
    Both equal the eager controller, and a loaded package reports the same
    placement."""
    from torchcbf.fastpath.exported import buffer_placement

    torch.compile(torch.sin)(torch.zeros(3, dtype=F64))  # a compile came first
    x, p, k = _states(1)
    for nominal, placement in ((_track, "stack"), (_MLPNominal(), "pools")):
        ctrl = tc.Controller(nominal, _filter())
        path = tmp_path / f"{placement}.pt2"
        exported = ctrl.export(x, p, k, package_path=path)
        assert exported.buffers == placement == buffer_placement(path)
        assert ExportedController.load(path, ctrl).buffers == placement
        for seed in range(4):
            x2, p2, k2 = _states(1, seed=seed)
            with torch.no_grad():
                u_ref, _ = ctrl(x2, p2, k2)
            assert (exported(x2, p2, k2) - u_ref).abs().max().item() <= 1e-10


def test_buffer_placement_is_read_from_the_generated_code(tmp_path):
    import zipfile

    from torchcbf.fastpath.exported import buffer_placement

    lines = {
        "stack": "ArrayRefTensor<double> buf0(buf0_storage, ...);",
        "pools": "aoti_torch__alloc_from_pool(pool0, 0, ...);",
        "heap": "aoti_torch_empty_strided(2, sizes, strides, ...);",
    }
    for placement, line in lines.items():
        path = tmp_path / f"{placement}.pt2"
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("m/data/aotinductor/model/abc.wrapper.cpp", line)
        assert buffer_placement(path) == placement
    with zipfile.ZipFile(tmp_path / "none.pt2", "w") as archive:
        archive.writestr("m/data/other.txt", "")
    assert buffer_placement(tmp_path / "none.pt2") == "unknown"


class _FakeLibrary:
    """Stands in for the AOTInductor runner of a controller (no export: minutes
    on the development host): ``run(args)`` gives the eager command and the
    library's flag, set when an input is not finite, as the compiled step does."""

    def __init__(self, ctrl):
        self.loader = self
        self.ctrl = ctrl
        self.calls = 0

    def run(self, args, n_live=0):
        self.calls += 1
        given = args[: len(args) - n_live]  # the live tensors are read in place
        finite = all(bool(torch.isfinite(a).all()) for a in args)
        with torch.no_grad():
            try:
                u, _ = self.ctrl.eager_forward(*given)
            except NonFiniteError:  # a library flags what the eager step raises
                u = torch.full((given[0].shape[0], 1), float("nan"), dtype=F64)
        stats = torch.tensor([0.0 if finite else 1.0, 0.0, 0.0, 0.0, 0.0], dtype=F64)
        return [u, stats]


def _lean(n=4):
    from torchcbf.fastpath.exported import ExportedController

    ctrl = tc.Controller(_track, _filter())
    x, p, k = _states(n)
    library = _FakeLibrary(ctrl)
    lean = ExportedController(ctrl, [x.shape, p.shape, k.shape], library, info=False)
    return lean, library, ctrl, (x, p, k)


def test_lean_call_returns_the_command():
    lean, library, ctrl, (x, p, k) = _lean()
    u = lean(x, p, k)
    with torch.no_grad():
        u_ref, _ = ctrl(x, p, k)
    assert torch.equal(u, u_ref) and library.calls == 1
    # a non-contiguous input of the right shape is copied, not refused
    x_t = torch.stack([x[:, 0], x[:, 1]]).T
    assert not x_t.is_contiguous()
    assert torch.equal(lean(x_t, p, k), u_ref)
    # an input asking for grad passes under no_grad (nothing to differentiate)
    with torch.no_grad():
        assert torch.equal(lean(x.clone().requires_grad_(), p, k), u_ref)


def test_lean_call_keeps_every_check_that_protects():
    lean, library, ctrl, (x, p, k) = _lean()
    with pytest.raises(ShapeError, match="inputs\\[1\\]"):
        lean(x, p, k[:2])
    with pytest.raises(TypeError, match="float64"):
        lean(x, p.float(), k)
    with pytest.raises(TypeError, match="takes 3 tensors"):
        lean(x, p)
    with pytest.raises(ConfigurationError, match="requires grad"):
        lean(x.clone().requires_grad_(), p, k)
    assert library.calls == 0  # refused before the library ran
    with pytest.raises(NonFiniteError, match="x"):  # flagged: redone eagerly
        lean(x.clone().fill_(float("nan")), p, k)
    with torch.no_grad():
        ctrl.filter.u_max.add_(0.0)  # in place: the version moves, the library is stale
    with pytest.raises(ConfigurationError, match="u_max.*modified or replaced"):
        lean(x, p, k)


def test_lean_call_refuses_a_replaced_parameter():
    lean, _, ctrl, (x, p, k) = _lean()
    lean(x, p, k)
    ctrl.filter.u_min = ctrl.filter.u_min.clone()  # a buffer replaced, same values
    with pytest.raises(ConfigurationError, match="u_min"):
        lean(x, p, k)


def test_a_non_finite_input_is_named_not_blamed_on_u_nom():
    ctrl = tc.Controller(_track, _filter())
    x, p, k = _states(4)
    bad = p.clone()
    bad[2, 0] = float("inf")
    for call in (ctrl, ctrl.eager_forward):
        for _ in range(2):  # every call, not only the first
            with pytest.raises(NonFiniteError, match=r"`inputs\[0\]`.*inf"):
                call(x, bad, k)
    lean = ExportedController(
        ctrl, [x.shape, p.shape, k.shape], _FakeLibrary(ctrl), info=False
    )
    with pytest.raises(NonFiniteError, match=r"`inputs\[0\]`"):  # flagged, redone
        lean(x, bad, k)


def test_lean_call_refuses_a_replaced_submodule_or_setting():
    lean, _, ctrl, (x, p, k) = _lean()
    lean(x, p, k)
    ctrl.filter.slack_penalty = 1.0  # the library solved with the old ρ
    with pytest.raises(ConfigurationError, match="slack_penalty"):
        lean(x, p, k)
    lean, _, ctrl, (x, p, k) = _lean()
    lean(x, p, k)
    ctrl.filter.constraint_modules[0] = _filter().constraint_modules[0]  # new tensors
    with pytest.raises(ConfigurationError, match="constraint_modules.0"):
        lean(x, p, k)


def test_lean_call_names_a_non_finite_live_tensor():
    import functools

    ctrl = tc.Controller(_track, _filter())
    x, p, k = _states(4)
    library = _FakeLibrary(ctrl)
    library.run = functools.partial(library.run, n_live=1)
    shapes = [x.shape, p.shape, k.shape]
    lean = ExportedController(ctrl, shapes, library, info=False, live=("filter.u_max",))
    lean(x, p, k)
    with torch.no_grad():
        ctrl.filter.u_max.fill_(float("nan"))  # live: read at the call, not refused
    with pytest.raises(NonFiniteError, match="live `filter.u_max`"):
        lean(x, p, k)


class _GainNominal(torch.nn.Module):
    """``_track`` with a learnable gain."""

    def __init__(self):
        super().__init__()
        self.gain = torch.nn.Parameter(torch.tensor(2.0, dtype=F64))

    def forward(self, x, p_ref, gain):
        return self.gain * _track(x, p_ref, gain)


def test_lean_call_refuses_a_parameter_edited_through_data():
    # `.data` edits (an optimiser's or a soft target update's idiom) move no
    # version counter: the parameters' values are compared instead
    nominal = _GainNominal()
    ctrl = tc.Controller(nominal, _filter())
    x, p, k = _states(4)
    lean = ExportedController(
        ctrl, [x.shape, p.shape, k.shape], _FakeLibrary(ctrl), info=False
    )
    lean(x, p, k)
    nominal.gain.data.mul_(1.5)
    with pytest.raises(ConfigurationError, match="gain`.*modified or replaced"):
        lean(x, p, k)
    nominal.gain.data.div_(1.5)  # the exported value again: the library is right
    lean(x, p, k)
    nominal.gain.data = torch.tensor(3.0, dtype=F64)  # a new tensor behind it
    with pytest.raises(ConfigurationError, match="gain`"):
        lean(x, p, k)


@pytest.mark.slow
def test_exported_controller_loads_from_its_package(tmp_path):
    ctrl = tc.Controller(_track, _filter())
    x, p, k = _states(4)
    path = tmp_path / "controller.pt2"
    exported = ctrl.export(x, p, k, package_path=path)
    loaded = type(exported).load(path, ctrl)
    assert loaded.shapes == exported.shapes and not loaded.info
    assert torch.equal(loaded(x, p, k), exported(x, p, k))
    other = tc.Controller(_track, _filter())
    with torch.no_grad():
        other.filter.u_max.fill_(4.0)
    with pytest.raises(ConfigurationError, match="differs"):
        type(exported).load(path, other)
    with pytest.raises(ConfigurationError, match="controller, not a filter"):
        tc.fastpath.ExportedFilter.load(path, ctrl.filter)


# One library for every batch size (dynamic_batch=True), with a stand-in
# library; the real dynamic export is the slow test at the end.


class _DynamicLibrary:
    """Stands in for an AOTInductor library with a dynamic batch: refuses a
    batch below DYNAMIC_MIN_BATCH as the real one does, records the batches
    it ran, and gives the eager command and the library's stats (flag 2 and a
    count when an element's nominal was cut)."""

    def __init__(self, ctrl):
        self.loader = self
        self.ctrl = ctrl
        self.batches = []

    def run(self, args):
        B = args[0].shape[0]
        assert B >= DYNAMIC_MIN_BATCH, "the library takes batches from 2 on"
        self.batches.append(B)
        with torch.no_grad():
            u, info = self.ctrl.eager_forward(*args)
        finite = all(bool(torch.isfinite(a).all()) for a in args)
        cut = float(info.active.any(-1).sum())
        stats = [0.0 if finite else 1.0, cut, 0.0, 0.0, 0.0]
        return [u, torch.tensor(stats, dtype=F64)]


def _dynamic(chunk=4):
    ctrl = tc.Controller(_track, _filter())
    library = _DynamicLibrary(ctrl)
    shapes = [(None, 2), (None, 1), (None, 1)]
    return ExportedController(ctrl, shapes, library, chunk=chunk), library, ctrl


def test_dynamic_library_runs_any_batch_in_chunks():
    lean, library, ctrl = _dynamic(chunk=4)
    for n, pieces in ((1, [2]), (4, [4]), (10, [4, 4, 2]), (9, [4, 4, 2])):
        library.batches.clear()
        x, p, k = _states(n, seed=n)
        u = lean(x, p, k)
        with torch.no_grad():
            u_ref, _ = ctrl(x, p, k)
        assert u.shape == (n, 1)
        assert torch.equal(u, u_ref)
        assert library.batches == pieces  # the last piece of 9 is one, padded to 2


def test_dynamic_library_checks_shapes_and_values():
    lean, _, _ = _dynamic()
    x, p, k = _states(6)
    with pytest.raises(ShapeError, match=r"inputs\[0\].*\(B, 1\).*B = 6"):
        lean(x, p[:5], k)
    with pytest.raises(ShapeError, match=r"`x` of shape \(B, 2\)"):
        lean(torch.zeros(6, 3, dtype=F64), p, k)
    with pytest.raises(ShapeError, match="B >= 1"):
        lean(x[:0], p[:0], k[:0])
    with pytest.raises(NonFiniteError, match="x"):  # flagged, redone eagerly
        lean(x.clone().fill_(float("nan")), p, k)
    with pytest.raises(ConfigurationError, match="dynamic batch"):
        ExportedController(lean.controller, [x.shape, p.shape, k.shape], None, chunk=4)
    with pytest.raises(ConfigurationError, match="chunk"):
        _dynamic(chunk=0)


def test_static_export_refuses_a_chunk_for_a_controller():
    ctrl = tc.Controller(_track, _filter())
    x, p, k = _states(4)
    with pytest.raises(ConfigurationError, match="dynamic_batch=True"):
        ctrl.export(x, p, k, chunk=2)


@pytest.mark.slow
def test_dynamic_export_equals_eager_at_every_batch(tmp_path):
    ctrl = tc.Controller(_track, _filter())
    x, p, k = _states(1)  # an example batch of one is tiled for the trace
    path = tmp_path / "ctrl.pt2"
    exported = ctrl.export(x, p, k, dynamic_batch=True, chunk=16, package_path=path)
    assert exported.shapes == ((None, 2), (None, 1), (None, 1))
    loaded = ExportedController.load(path, ctrl)
    assert loaded.dynamic and loaded.chunk >= 16  # from this machine's cache
    for n in (1, 2, 3, 16, 37):
        x, p, k = _states(n, seed=n)
        with torch.no_grad():
            u_ref, _ = ctrl(x, p, k)
        assert (exported(x, p, k) - u_ref).abs().max().item() <= 1e-10
        assert (loaded(x, p, k) - u_ref).abs().max().item() <= 1e-10
    with pytest.raises(NonFiniteError, match="x"):
        exported(x.clone().fill_(float("nan")), p, k)
    filt = _filter()
    x, p, k = _states(5)
    u_nom = _track(x, p, k)
    ex_filter = filt.export(x, u_nom, dynamic_batch=True, chunk=4)
    for n in (1, 7):
        x, p, k = _states(n, seed=10 + n)
        u_nom = _track(x, p, k)
        with torch.no_grad():
            u_ref, info_ref = filt(x, u_nom)
        u, info = ex_filter(x, u_nom)
        assert (u - u_ref).abs().max().item() <= 1e-10
        assert torch.equal(info.feasible, info_ref.feasible)


# Extras (what else the loop needs at x, from the same library) and live
# tensors (read at every call instead of baked in).


def _wall_filter():
    """The double integrator kept below a wall ``p <= w`` whose position ``w``
    is a buffer (live in the tests below)."""
    wall = torch.nn.Module()
    wall.register_buffer("w", torch.ones(1, dtype=F64))
    h = tc.Barrier(lambda x: wall.w - x[..., 0], relative_degree=2)
    h.wall = wall  # a submodule: its buffer is the filter's
    cbf = tc.HOCBF(h, DoubleIntegrator(), alphas=(1.0, 2.0))
    return tc.SafetyFilter([cbf], u_min=-5.0, u_max=5.0, warn_infeasible=False)


def _speed_and_gap(x, u_nom, p_ref, gain):
    return x[..., 1:], p_ref - x[..., :1]


WALL = "filter.constraint_modules.0.h.wall.w"


def test_extras_come_back_after_the_command():
    ctrl = tc.Controller(_track, _filter(), extras=_speed_and_gap)
    x, p, k = _states()
    u, info, (speed, gap) = ctrl(x, p, k)
    assert torch.equal(u, ctrl.filter(x, _track(x, p, k))[0])
    assert torch.equal(speed, x[:, 1:]) and torch.equal(gap, p - x[:, :1])
    seen = []
    ctrl = tc.Controller(
        _track, _filter(), extras=lambda x, u_nom, p, k: seen.append(u_nom)
    )
    ctrl(x, p, k)
    assert torch.equal(seen[0], _track(x, p, k))  # extras get the nominal's command
    with pytest.raises(ConfigurationError, match="extras"):
        tc.Controller(_track, _filter(), extras=3)


def test_live_names_are_checked():
    ctrl = tc.Controller(_track, _wall_filter())
    x, p, k = _states(4)
    with pytest.raises(ConfigurationError, match="live.*no parameter or buffer"):
        ctrl.export(x, p, k, live=("filter.constraint_modules.0.h.nothing",))
    with pytest.raises(ConfigurationError, match="static batch"):
        ctrl.export(x, p, k, live=(WALL,), dynamic_batch=True)


@pytest.mark.slow
def test_exported_extras_and_live_tensor_equal_eager(tmp_path):
    ctrl = tc.Controller(_track, _wall_filter(), extras=_speed_and_gap)
    x, p, k = _states(6)
    path = tmp_path / "wall.pt2"
    for info in (False, True):
        exported = ctrl.export(x, p, k, info=info, live=(WALL,), package_path=path)
        for w in (1.0, 0.4, 2.0):  # the wall moves in place: no stale refusal
            ctrl.filter.constraint_modules[0].h.wall.w.fill_(w)
            with torch.no_grad():
                u_ref, info_ref, (s_ref, g_ref) = ctrl(x, p, k)
            out = exported(x, p, k)
            u, (speed, gap) = (out[0], out[2]) if info else out
            assert (u - u_ref).abs().max().item() <= 1e-10
            assert torch.equal(speed, s_ref) and torch.equal(gap, g_ref)
            if info:
                assert torch.equal(out[1].active, info_ref.active)
        assert bool(info_ref.active.any())  # the wall at 0.4 cuts commands
    loaded = ExportedController.load(path, ctrl)  # the wall's value is not baked in
    assert loaded.live == (WALL,)
    assert (loaded(x, p, k)[0] - u_ref).abs().max().item() <= 1e-10
    # a NaN live tensor is flagged and redone eagerly: rows repaired, warned
    ctrl.filter.constraint_modules[0].h.wall.w.fill_(float("nan"))
    with pytest.warns(NumericalWarning, match="repaired"):
        u = exported(x, p, k)[0]  # the last export: info=True
    with torch.no_grad(), pytest.warns(NumericalWarning):
        u_ref, info_ref, _ = ctrl(x, p, k)
    assert torch.equal(u, u_ref) and bool(info_ref.rows_repaired.all())
    # its shape stays the exported one
    ctrl.filter.constraint_modules[0].h.wall.w = torch.ones(2, dtype=F64)
    with pytest.raises(ShapeError, match="live `filter"):
        exported(x, p, k)


def test_an_export_trace_computes_the_gp_mean_once():
    """The nominal and the filter both ask the GP for its mean at ``x``: the
    exported step traces it once (the filter's no-grad path passes the very
    ``x``, which the trace's memo recognises): one kernel matrix of the
    states against the training points in the exported graph."""
    from torchcbf.fastpath.compiled import tracing_autograd
    from torchcbf.fastpath.exported import _Step

    g = torch.Generator().manual_seed(0)
    gp = tc.DisturbanceGP(
        torch.randn(20, 2, generator=g, dtype=F64),
        0.1 * torch.randn(20, 1, generator=g, dtype=F64),
        lengthscale=1.0,
        noise_bound=0.05,
        rkhs_bound=5.0,
    )
    h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)
    cbf = tc.GPPHOCBF(h, DoubleIntegrator(), gp, alphas=(1.0, 2.0), eta_bar=0.5)
    filt = tc.SafetyFilter([cbf], u_min=-5.0, u_max=5.0, warn_infeasible=False)
    ctrl = tc.Controller(lambda x, p: 4.0 * (p - x[..., :1]) - gp.mean(x), filt)
    x, p, _ = _states(3)
    _, _, box = filt.bounds(F64, 1)
    with torch.no_grad(), tracing_autograd():
        program = torch.export.export(_Step(ctrl, box, False), (x, p), strict=True)
    kernels = [
        node
        for node in program.graph.nodes
        if node.target is torch.ops.aten.exp.default
        and tuple(node.meta["val"].shape) == (3, 20)
    ]
    assert len(kernels) == 1


def test_fingerprint_tells_nominal_functions_apart():
    # a plain-function nominal bakes its constants into the library: a package
    # of another PD law must not load for this controller (reuse=, load)
    from torchcbf.fastpath import fingerprint

    def pd(gain):
        return lambda x, p, k: gain * (p - x[..., :1])

    def fp(ctrl):
        return fingerprint(ctrl.filter, ctrl)

    filt = _filter()
    same = tc.Controller(lambda x, p, k: 4.0 * (p - x[..., :1]), filt)
    again = tc.Controller(lambda x, p, k: 4.0 * (p - x[..., :1]), filt)
    other = tc.Controller(lambda x, p, k: 3.0 * (p - x[..., :1]), filt)
    assert fp(same) == fp(again) and fp(same) != fp(other)
    assert fp(tc.Controller(pd(2.0), filt)) != fp(tc.Controller(pd(3.0), filt))
