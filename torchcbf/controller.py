"""A nominal policy and a safety filter as one module: the whole controller of
a control loop, ``u = filter(x, nominal(x, *inputs))``, compiled ahead of time
as one library by :meth:`Controller.export`."""

from __future__ import annotations

import torch
from torch import nn

from torchcbf.errors import ConfigurationError
from torchcbf.filter import SafetyFilter
from torchcbf.info import FilterStep
from torchcbf.systems.protocols import shared_terms

__all__ = ["Controller"]


class Controller(nn.Module):
    """``u = filter(x, nominal(x, *inputs))``.

    Args:
        nominal: ``nominal(x, *inputs) -> u_nom`` `(..., s)`: an ``nn.Module``
            (its parameters become the controller's) or any torch function of
            the state and further tensors, e.g. a reference, such as
            :meth:`ComputedTorquePD.torque <torchcbf.sim.ComputedTorquePD.torque>`
            ``(x, q_d, q'_d, q''_d)``.
        filter: the :class:`~torchcbf.SafetyFilter`.

    A system that keeps its kinematics pass (``SharedPassSystem``, e.g. the
    Panda) makes it once per call: the nominal's pass at ``x`` is the one the
    filter's rows read.

    Example:
        >>> import torch
        >>> import torchcbf as tc
        >>> from torchcbf.systems import DoubleIntegrator
        >>> h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)
        >>> filt = tc.SafetyFilter(
        ...     [tc.HOCBF(h, DoubleIntegrator(), alphas=(1.0, 2.0))], u_min=-5.0, u_max=5.0)
        >>> def track(x, p_ref):  # a PD toward a reference position
        ...     return 4.0 * (p_ref - x[..., :1]) - 2.0 * x[..., 1:]
        >>> controller = tc.Controller(track, filt)
        >>> x = torch.tensor([[0.5, 1.0]], dtype=torch.float64)
        >>> u, info = controller(x, torch.tensor([[2.0]], dtype=torch.float64))
        >>> u.tolist(), info.feasible.tolist()  # the nominal 4.0 is cut to -2
        ([[-2.0]], [True])
    """

    def __init__(self, nominal, filter: SafetyFilter) -> None:
        super().__init__()
        if not callable(nominal):
            raise ConfigurationError(
                f"expected `nominal` a callable nominal(x, *inputs) -> u_nom, got "
                f"{type(nominal).__name__}"
            )
        if not isinstance(filter, SafetyFilter):
            raise ConfigurationError(
                f"expected `filter` a SafetyFilter, got {type(filter).__name__}"
            )
        self.nominal = nominal
        self.filter = filter

    def forward(self, x: torch.Tensor, *inputs: torch.Tensor):
        """``(u, FilterInfo)``: the filter (compiled, when compiled) applied to
        the nominal at ``x``."""
        return self.filter(x, self.nominal(x, *inputs))

    def eager_forward(self, x: torch.Tensor, *inputs: torch.Tensor):
        """:meth:`forward` with the filter's eager step (the exported
        controller hands it the calls it flags)."""
        return self.filter.eager_forward(x, self.nominal(x, *inputs))

    def step(self, x: torch.Tensor, *inputs: torch.Tensor, box) -> FilterStep:
        """The controller's pure no-grad step: the nominal, then
        :meth:`SafetyFilter.step <torchcbf.SafetyFilter.step>` on the
        kinematics pass the nominal made (what :meth:`export` compiles)."""
        u_nom = self.nominal(x, *inputs)
        system = self.filter.constraint_modules[0].system
        return self.filter.step(x, u_nom, box, shared_terms(system, x))

    def export(
        self,
        x: torch.Tensor,
        *inputs: torch.Tensor,
        info: bool = False,
        package_path=None,
        inductor_configs: dict | None = None,
        dynamic_batch: bool = False,
        chunk: int | None = None,
    ):
        """Compile the nominal, the shared kinematics pass, the GP mean and the
        filter into one AOTInductor library for the shapes of ``x`` and
        ``inputs`` (float64, CPU), with the checks and fallbacks of
        :meth:`SafetyFilter.export <torchcbf.SafetyFilter.export>`.

        Args:
            x, inputs: example state `(B, n)` and further inputs, each with
                the batch first.
            info: ``True`` returns ``(u, FilterInfo)``; ``False`` the command
                alone, the lean call of a control loop.
            package_path: where to keep the ``.pt2`` package
                (:meth:`ExportedController.load
                <torchcbf.fastpath.ExportedController.load>` reloads it).
            inductor_configs: AOTInductor options; they override the
                defaults: memory planning on except for a step with a
                ``while_loop`` (many rows), where inductor cannot take it,
                and pointwise concatenation for a static batch up to
                :data:`~torchcbf.fastpath.exported.POINTWISE_CAT_MAX_BATCH`.
            dynamic_batch: one library for every batch size (dimension 0 of
                every input symbolic): a batch of one runs as two copies
                (for a 1 kHz loop at ``B = 1`` export that shape instead; it
                is the faster call), a large batch in chunks. Compiling takes
                longer (measured on the Panda controller: 5 min against 1.5).
                Refused, with the reason, for a step that depends on the batch
                size (e.g. a per-environment parameter).
            chunk: with ``dynamic_batch``, the chunk a batch runs in; default
                from this CPU's L2 cache and the library's largest
                intermediate per element (:mod:`torchcbf.fastpath.batching`).

        Returns:
            :class:`~torchcbf.fastpath.ExportedController`: ``exported(x,
            *inputs) -> u`` (``info=False``, the lean call of a control loop)
            or ``(u, FilterInfo)``.
        """
        from torchcbf.fastpath.exported import export_controller

        return export_controller(
            self,
            x,
            inputs,
            info=info,
            package_path=package_path,
            inductor_configs=inductor_configs,
            dynamic_batch=dynamic_batch,
            chunk=chunk,
        )
