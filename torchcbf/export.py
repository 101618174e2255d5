"""An ahead-of-time compiled filter step (AOTInductor) for fixed shapes.

:meth:`SafetyFilter.export <torchcbf.SafetyFilter.export>` exports the whole
no-grad step (rows and the one-row QP, as :meth:`~torchcbf.SafetyFilter.compile`)
with ``torch.export`` and compiles it with AOTInductor into a shared library.
Calling it skips dynamo's guards and Python dispatch: the input and QP checks
run inside the compiled code and come back as one flag; a flagged call is
redone by the filter itself, which raises the precise error (or returns its
own result). The library holds a snapshot of the filter's tensors; a call
after a parameter or buffer was changed or replaced raises.
"""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

import torch
from torch import nn

from torchcbf._compile import tracing_autograd
from torchcbf._validation import check_tensor
from torchcbf.errors import ConfigurationError, InfeasibleQPWarning, ShapeError

_RERUN = 1  # flag bit: non-finite input or QP check, or an ε check failed
_INFEASIBLE = 2  # flag bit: some element's hard QP was infeasible


class _Step(nn.Module):
    """The filter's compiled step, with its checks folded into one flag."""

    def __init__(self, filt, box) -> None:
        super().__init__()
        self.filt = filt
        self.box = box

    def forward(self, x: torch.Tensor, u_nom: torch.Tensor):
        sink: list = []
        u, feasible, slack, check, active, rows = self.filt._hot_step(
            x, u_nom, self.box, sink, None
        )
        rerun = ~(torch.isfinite(x).all() & torch.isfinite(check).all())
        for bad, _ in sink:
            rerun = rerun | bad.any()
        feasible = feasible.squeeze(-1)
        flag = rerun.long() * _RERUN + (~feasible.all()).long() * _INFEASIBLE
        return (u, feasible, slack.squeeze(-1), active, *rows, flag)


def _tensors(module: nn.Module) -> list:
    """``(owner dict, name, tensor, version)`` for every parameter and buffer."""
    out = []
    for mod in module.modules():
        for store in (mod._parameters, mod._buffers):
            for name, t in store.items():
                if t is not None:
                    out.append((store, name, t, t._version))
    return out


class ExportedFilter:
    """A :class:`~torchcbf.SafetyFilter` step compiled ahead of time for one
    shape of ``x`` and ``u_nom`` (float64, CPU). Built by
    :meth:`SafetyFilter.export <torchcbf.SafetyFilter.export>`.

    ``exported(x, u_nom)`` returns ``(u, FilterInfo)`` equal to the filter's
    no-grad step (tested to 1e-10). It keeps no graph: for gradients call the
    filter. Inputs of another shape, dtype or device raise; so does a call
    after a parameter or buffer of the filter was modified in place or
    replaced (export again).

    Attributes:
        filter: the filter it was exported from (its eager step handles
            flagged calls).
        x_shape, u_shape: the shapes it was compiled for.
        package_path: the ``.pt2`` package, when one was kept.
    """

    def __init__(self, filt, x_shape, u_shape, runner, package_path=None) -> None:
        self.filter = filt
        self.x_shape = tuple(x_shape)
        self.u_shape = tuple(u_shape)
        self.package_path = package_path
        self._run = runner.loader.run
        self._runner = runner
        self._tensors = _tensors(filt)

    def _check_inputs(self, x, u_nom) -> None:
        for value, name, shape in (
            (x, "x", self.x_shape),
            (u_nom, "u_nom", self.u_shape),
        ):
            check_tensor(value, name)
            if tuple(value.shape) != shape:
                raise ShapeError(
                    f"this exported filter takes `{name}` of shape {shape}, got "
                    f"{tuple(value.shape)}; export again for another shape or "
                    f"call the filter"
                )
            if value.dtype != torch.float64 or value.device.type != "cpu":
                raise TypeError(
                    f"this exported filter takes float64 CPU `{name}`, got "
                    f"{value.dtype} on {value.device}"
                )
            if value.requires_grad and torch.is_grad_enabled():
                raise ConfigurationError(
                    f"`{name}` requires grad, but an exported filter keeps no "
                    f"graph; call the filter for gradients"
                )

    def _stale(self) -> str | None:
        for store, name, t, version in self._tensors:
            if store.get(name) is not t or t._version != version:
                return name
        return None

    def __call__(self, x: torch.Tensor, u_nom: torch.Tensor):
        """Filter ``u_nom`` at ``x``: ``(u, FilterInfo)``, as
        :meth:`SafetyFilter.forward <torchcbf.SafetyFilter.forward>`.

        Raises:
            ShapeError, TypeError: ``x`` or ``u_nom`` of another shape, dtype
                or device than exported for.
            ConfigurationError: gradients asked for, or the filter changed
                since the export.
            NonFiniteError: (from the filter) NaN/inf in ``x`` or ``u_nom``.
        """
        if (
            type(x) is not torch.Tensor
            or type(u_nom) is not torch.Tensor
            or x.shape != self.x_shape
            or u_nom.shape != self.u_shape
            or x.dtype != torch.float64
            or u_nom.dtype != torch.float64
            or x.device.type != "cpu"
            or u_nom.device.type != "cpu"
            or ((x.requires_grad or u_nom.requires_grad) and torch.is_grad_enabled())
        ):
            self._check_inputs(x, u_nom)  # raises, naming the argument
        stale = self._stale()
        if stale is not None:
            raise ConfigurationError(
                f"the filter's tensor `{stale}` was modified or replaced after "
                f"export(); call export() again"
            )
        if not x.is_contiguous():
            x = x.contiguous()
        if not u_nom.is_contiguous():
            u_nom = u_nom.contiguous()
        u, feasible, slack, active, A, b, psi, psi_star, h_star, flag = self._run(
            [x, u_nom]
        )
        code = int(flag)
        if code & _RERUN:
            with torch.no_grad():
                return self.filter._eager_forward(x, u_nom)
        from torchcbf.filter import FilterInfo

        if code & _INFEASIBLE:
            self.filter._warn(feasible, slack)
        diag = {"psi": psi, "psi_star": psi_star, "h": psi[..., 0], "h_star": h_star}
        return u, FilterInfo(feasible, slack, active, A, b, [diag])


def export_filter(filt, x, u_nom, *, package_path=None, inductor_configs=None):
    """Export and AOT-compile ``filt``'s no-grad step at the shapes of ``x``
    and ``u_nom``; see :meth:`SafetyFilter.export <torchcbf.SafetyFilter.export>`."""
    if not filt._step_compilable():
        raise ConfigurationError(
            "export() needs a filter of one constraint method with rows "
            "(e.g. GPPHOCBF, HOCBF), the 'exact' or 'auto' backend and a finite "
            "`slack_penalty`"
        )
    for value, name in ((x, "x"), (u_nom, "u_nom")):
        check_tensor(value, name)
        if value.dtype != torch.float64 or value.device.type != "cpu":
            raise TypeError(
                f"export() takes float64 CPU `{name}`, got {value.dtype} on "
                f"{value.device}"
            )
        if value.dim() < 2:
            raise ShapeError(
                f"expected `{name}` of shape (B, ...) with a batch dimension, got "
                f"{tuple(value.shape)}"
            )
    x = x.detach().contiguous()
    u_nom = u_nom.detach().contiguous()
    c = filt.constraint_modules[0]
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", InfeasibleQPWarning)  # only an example
        filt._eager_forward(x, u_nom)  # checks the example, validates the method
        applies = c.hot_path_applies(x)
    if not applies:
        raise ConfigurationError(
            f"the rows of {type(c).__name__} at `x` need a graph or validation; "
            f"export() needs its no-grad step"
        )
    _, _, box = filt._bounds(u_nom.dtype, u_nom.shape[-1])
    step = _Step(filt, box)
    configs = dict(inductor_configs or {})
    with torch.no_grad(), tracing_autograd(), warnings.catch_warnings():
        # torch's own deprecation notices from inside export / AOTInductor
        warnings.filterwarnings(
            "ignore", message=".*LeafSpec.*", category=FutureWarning
        )
        warnings.filterwarnings(
            "ignore", message=".*torch.jit.*deprecated.*", category=DeprecationWarning
        )
        program = torch.export.export(step, (x, u_nom), strict=True)
        if package_path is None:
            with tempfile.TemporaryDirectory() as tmp:
                path = torch._inductor.aoti_compile_and_package(
                    program,
                    package_path=str(Path(tmp) / "step.pt2"),
                    inductor_configs=configs,
                )
                runner = torch._inductor.aoti_load_package(path)
            kept = None
        else:
            kept = str(Path(package_path))
            path = torch._inductor.aoti_compile_and_package(
                program, package_path=kept, inductor_configs=configs
            )
            runner = torch._inductor.aoti_load_package(path)
    return ExportedFilter(filt, x.shape, u_nom.shape, runner, kept)
