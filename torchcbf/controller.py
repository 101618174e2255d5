"""A nominal policy and a safety filter as one module: the whole controller of
a control loop, ``u = filter(x, nominal(x, *inputs))``, compiled ahead of time
as one library by :meth:`Controller.export`."""

from __future__ import annotations

import torch
from torch import nn

from torchcbf._captured import captured_modules
from torchcbf._validation import check_finite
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
            ``(x, q_d, q'_d, q''_d)``. The modules a function reads (a bound
            method's owner, a network in its closure or globals) are
            registered as ``captured``: their parameters are the controller's.
        filter: the :class:`~torchcbf.SafetyFilter`.
        extras: optional ``extras(x, u_nom, *inputs) -> Tensor | tuple[Tensor,
            ...]``, each with the batch first: what else the loop needs at
            ``x``, given the nominal's command ``u_nom`` (e.g. the intervention
            ``u - u_nom``'s reference, the disturbance a simulation applies, or
            a position for a termination test), returned after the command
            and compiled into the same library by :meth:`export`.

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

    def __init__(self, nominal, filter: SafetyFilter, extras=None) -> None:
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
        if extras is not None and not callable(extras):
            raise ConfigurationError(
                f"expected `extras` a callable extras(x, *inputs) or None, got "
                f"{type(extras).__name__}"
            )
        self.nominal = nominal
        self.filter = filter
        self.extras = extras
        # networks the nominal or extras read without being one (a bound
        # method ``policy.act``, a closure over ``policy``): their parameters
        # are the controller's, and export() can name them
        found = captured_modules(nominal, extras, exclude=(self, filter))
        if found:
            self.captured = nn.ModuleList(found)

    def forward(self, x: torch.Tensor, *inputs: torch.Tensor):
        """``(u, FilterInfo)``: the filter (compiled, when compiled) applied to
        the nominal at ``x``; with ``extras``, ``(u, FilterInfo, extras)``."""
        _check_inputs_finite(inputs)
        u_nom = self.nominal(x, *inputs)
        u, info = self.filter(x, u_nom)
        if self.extras is None:
            return u, info
        return u, info, self.extras(x, u_nom, *inputs)

    def eager_forward(self, x: torch.Tensor, *inputs: torch.Tensor):
        """:meth:`forward` with the filter's eager step (the exported
        controller hands it the calls it flags)."""
        _check_inputs_finite(inputs)
        u_nom = self.nominal(x, *inputs)
        u, info = self.filter.eager_forward(x, u_nom)
        if self.extras is None:
            return u, info
        return u, info, self.extras(x, u_nom, *inputs)

    def step(self, x: torch.Tensor, *inputs: torch.Tensor, box) -> FilterStep:
        """The controller's pure no-grad step: the nominal, then
        :meth:`SafetyFilter.step <torchcbf.SafetyFilter.step>` on the
        kinematics pass the nominal made (what :meth:`export` compiles)."""
        return self.step_and_extras(x, *inputs, box=box)[0]

    def step_and_extras(self, x: torch.Tensor, *inputs: torch.Tensor, box) -> tuple:
        """``(FilterStep, extras)``: :meth:`step` and the ``extras`` at the
        same nominal command, as a tuple of tensors (empty without them)."""
        u_nom = self.nominal(x, *inputs)
        system = self.filter.constraint_modules[0].system
        step = self.filter.step(x, u_nom, box, shared_terms(system, x))
        if self.extras is None:
            return step, ()
        extras = self.extras(x, u_nom, *inputs)
        return step, tuple(extras) if isinstance(extras, (tuple, list)) else (extras,)

    def export(
        self,
        x: torch.Tensor,
        *inputs: torch.Tensor,
        info: bool = False,
        package_path=None,
        inductor_configs: dict | None = None,
        dynamic_batch: bool = False,
        chunk: int | None = None,
        live: tuple[str, ...] = (),
        reuse: bool = False,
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
                ``while_loop`` (the many-row QP's torch loop, where its
                compiled loop is unavailable), which inductor cannot take,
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
            live: names of the controller's parameters or buffers (as in
                ``named_buffers()``, e.g. ``"filter.constraint_modules.0.h.center"``)
                that the library reads at every call instead of baking them
                in: an obstacle that moves, or one per environment redrawn at
                reset. Modifying them in place is then expected (no stale
                refusal); their shape and dtype stay those of the export.
                Static batch only.
            reuse: load the package at ``package_path`` instead of compiling
                when it was exported from this controller (:func:`fingerprint
                <torchcbf.fastpath.exported.fingerprint>`) with these shapes,
                ``info`` and ``live``; else export into it as usual.

        Returns:
            :class:`~torchcbf.fastpath.ExportedController`: ``exported(x,
            *inputs) -> u`` (``info=False``, the lean call of a control loop)
            or ``(u, FilterInfo)``; with ``extras``, the extras after them.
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
            live=live,
            reuse=reuse,
        )


def _check_inputs_finite(inputs) -> None:
    """Raise :class:`~torchcbf.errors.NonFiniteError` naming ``inputs[k]`` for
    a NaN/inf in a floating tensor input: the nominal would turn it into a NaN
    command that the filter then blames on ``u_nom``."""
    for k, value in enumerate(inputs):
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            check_finite(value, f"inputs[{k}]")
