"""A batch of randomised Franka episodes and the controller that runs them.

:class:`Episodes` holds what each episode draws (obstacle centre, disturbance
scale, ``q(0)``, GP group); :class:`EvaluationController` runs one method, or
several (one per environment), over all of them as one batch of MuJoCo
environments: per control step one :class:`~torchcbf.SafetyFilter` call per
method over its live environments, never a loop over environments.

Faults: an environment whose state or nominal input is non-finite is masked out
of the filter (it is never fed NaN rows), given a NaN command so the loop
freezes it, and recorded (``fault``, ``fault_step``); the others continue.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from torchcbf.errors import NumericalWarning, ShapeError
from torchcbf.experiments.config import FrankaScenario, MethodSpec
from torchcbf.experiments.franka import build_filter, reference, solver_flags
from torchcbf.filter import SafetyFilter
from torchcbf.robots import Panda
from torchcbf.sim import ComputedTorquePD

__all__ = ["FAULT_NAMES", "EvaluationController", "Episodes", "quiet_divergence"]

#: ``EvaluationController.fault`` codes and what they mean (0: no fault).
FAULT_NAMES = {0: None, 1: "non-finite state", 2: "non-finite nominal input"}


@dataclass
class Episodes:
    """Drawn episodes (shared by every method: common random numbers).

    Attributes:
        center: `(E, 3)` obstacle centres.
        scale: `(E,)` disturbance scales the episodes run at.
        q0: `(E, 7)` initial joint positions.
        group: `(E,)` int64 GP index of each episode.
        gp_scale: `(E,)` training scale of each episode's GP (equal to
            ``scale`` in the ``"per-gp"`` mode).
        method: `(E,)` int64 index into the controller's methods (exploration
            runs several methods in one batch); ``None``: all the first.

    Example:
        Four episodes in two GP groups, drawn around the scenario:

        >>> from torchcbf.experiments.config import FrankaScenario
        >>> from torchcbf.experiments.randomisation import Randomisation, draw_episodes
        >>> eps = draw_episodes(4, 2, FrankaScenario(), Randomisation(), seed=0)
        >>> len(eps), eps.center.shape, eps.q0.shape, eps.method
        (4, torch.Size([4, 3]), torch.Size([4, 7]), None)
        >>> eps.group.tolist(), eps.scale.tolist()  # "per-gp": the group's scale
        ([0, 0, 1, 1], [0.1, 0.1, 0.3, 0.3])
    """

    center: torch.Tensor
    scale: torch.Tensor
    q0: torch.Tensor
    group: torch.Tensor
    gp_scale: torch.Tensor
    method: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.scale.shape[0])


class quiet_divergence:
    """Divergence is reported in the results; silence the loop's warning.

    Example:
        >>> import warnings
        >>> from torchcbf.errors import NumericalWarning
        >>> from torchcbf.experiments.episodes import quiet_divergence
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     with quiet_divergence():
        ...         warnings.warn("1 of 2 environments diverged", NumericalWarning)
        ...     warnings.warn("outside", NumericalWarning)
        >>> [str(w.message) for w in caught]
        ['outside']
    """

    def __enter__(self):
        self._cm = warnings.catch_warnings()
        self._cm.__enter__()
        warnings.simplefilter("ignore", NumericalWarning)
        return self

    def __exit__(self, *exc):
        return self._cm.__exit__(*exc)


class _GivenMean:
    """``mean(x)`` returning this step's precomputed ``μ`` (one GP pass per step
    shared by the nominal and the filter)."""

    def __init__(self) -> None:
        self.value: torch.Tensor | None = None

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        v = self.value
        if v is None or tuple(v.shape[:-1]) != tuple(x.shape[:-1]):
            raise ShapeError("the precomputed GP mean does not match `x`")
        return v

    __call__ = mean


class EvaluationController:
    """Controller ``(t, x) -> (u, extras)`` of one method (or several, one per
    environment) over all episodes.

    Per step: ``μ`` from each episode's GP (one pass per GP group), the
    computed-torque PD nominal with it, then ONE batched filter call per method
    over its live environments (per-environment obstacle centre and ``η̄``).
    Rows with a non-finite state or nominal are left out of the filter, get a
    NaN command (the loop then freezes them) and are recorded in ``fault`` /
    ``fault_step``.

    Args:
        panda: the robot.
        scenario: gains, obstacle radius, torque scale.
        spec: the method, or a sequence of methods indexed by ``episodes.method``.
        gps: one ``(gp, eta_bar)`` per group.
        episodes: the drawn episodes (their ``center``, ``group`` and ``method``).
        fault_episodes: episodes whose state is overwritten with NaN from
            ``fault_time`` on (fault injection, for testing the fault path).
        fault_time: time [s] of the injected fault.

    Example:
        HOCBF on two episodes (a zero GP mean, ``η̄ = 0.1``); episode 1's state
        turns NaN at the second step:

        >>> import torch
        >>> from torchcbf.experiments.config import FrankaScenario, MethodSpec
        >>> from torchcbf.experiments.episodes import Episodes, EvaluationController
        >>> from torchcbf.robots import Panda
        >>> class ZeroMean:  # any object with mean(x) -> (..., 7)
        ...     def mean(self, x):
        ...         return torch.zeros(*x.shape[:-1], 7, dtype=x.dtype)
        >>> config = FrankaScenario()
        >>> f64 = torch.float64
        >>> eps = Episodes(
        ...     center=torch.tensor([config.obstacle_center] * 2, dtype=f64),
        ...     scale=torch.full((2,), 0.2, dtype=f64),
        ...     q0=torch.tensor([config.q0] * 2, dtype=f64),
        ...     group=torch.zeros(2, dtype=torch.int64),
        ...     gp_scale=torch.full((2,), 0.2, dtype=f64))
        >>> ctrl = EvaluationController(
        ...     Panda(), config, MethodSpec("hocbf", "hocbf"), [(ZeroMean(), 0.1)], eps)
        >>> x = torch.cat([eps.q0, torch.zeros(2, 7, dtype=f64)], -1)  # at rest
        >>> u, extras = ctrl(0.0, x)
        >>> u.shape, extras["feasible"].tolist(), ctrl.fault.tolist()
        (torch.Size([2, 7]), [1.0, 1.0], [0, 0])
        >>> x[1] = float("nan")
        >>> u, extras = ctrl(0.001, x)
        >>> ctrl.fault.tolist(), ctrl.fault_step.tolist(), bool(u[1].isnan().all())
        ([0, 1], [-1, 1], True)
    """

    def __init__(
        self,
        panda: Panda,
        scenario: FrankaScenario,
        spec: MethodSpec | Sequence[MethodSpec],
        gps: Sequence[tuple[object, float]],
        episodes: Episodes,
        *,
        fault_episodes: Sequence[int] = (),
        fault_time: float = 0.0,
    ) -> None:
        n = len(episodes)
        self.n = n
        self.specs = [spec] if isinstance(spec, MethodSpec) else list(spec)
        self.gps = [gp for gp, _ in gps]
        self.group = episodes.group
        self.center = episodes.center
        self.eta_bar = torch.tensor([float(e) for _, e in gps])[episodes.group]
        self.method = (
            torch.zeros(n, dtype=torch.int64)
            if episodes.method is None
            else episodes.method
        )
        self.mean = _GivenMean()
        self.nominal = ComputedTorquePD(
            panda,
            reference(scenario),
            kp=scenario.kp,
            kd=scenario.kd,
            disturbance_model=self.mean,
        )
        self._build_filters(panda, scenario)
        self.fault = torch.zeros(n, dtype=torch.int64)
        self.fault_step = torch.full((n,), -1, dtype=torch.int64)
        self.inject = torch.as_tensor(list(fault_episodes), dtype=torch.int64)
        self.fault_time = float(fault_time)
        self.step = 0
        self.filter_seconds = 0.0

    def _build_filters(self, panda: Panda, scenario: FrankaScenario) -> None:
        """One filter per method over its environments (``None`` for a method
        no environment runs)."""
        self.filters: list[SafetyFilter | None] = []
        self.live: list[torch.Tensor] = []
        for j, s in enumerate(self.specs):
            rows = torch.nonzero(self.method == j).flatten()
            filt = None
            if rows.numel():
                filt = build_filter(
                    s,
                    scenario,
                    panda,
                    self.mean,
                    self.eta_bar[rows],
                    center=self.center[rows],
                )
            self.filters.append(filt)
            self.live.append(rows)

    @property
    def filter(self) -> SafetyFilter | None:
        """The first method's filter (the only one for a single method)."""
        return self.filters[0]

    def _stop(self, rows: torch.Tensor, code: int) -> None:
        new = rows[self.fault[rows] == 0]
        self.fault[new] = code
        self.fault_step[new] = self.step

    def _gp_mean(self, x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        mu = torch.empty(x.shape[0], 7, dtype=x.dtype)
        grp = self.group[rows]
        for g, gp in enumerate(self.gps):
            sel = grp == g
            if bool(sel.any()):
                mu[sel] = gp.mean(x[sel])
        return mu

    def _injected(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """``x`` with the injected faults' rows NaN from ``fault_time`` on."""
        if self.inject.numel() and t >= self.fault_time:
            x = x.clone()
            x[self.inject] = float("nan")
        return x

    def _empty_extras(self) -> dict[str, torch.Tensor]:
        n = self.n
        return {
            "feasible": torch.ones(n, dtype=torch.float64),
            "slack": torch.zeros(n, dtype=torch.float64),
            "h_star": torch.full((n,), float("nan"), dtype=torch.float64),
            "solver_flags": torch.zeros(n, dtype=torch.float64),
        }

    def _nominal(self, t: float, x: torch.Tensor, rows: torch.Tensor):
        """The GP mean and the nominal on the live ``rows``; rows whose nominal
        is non-finite are stopped and dropped: ``(rows, x, u_nom, mu)``."""
        # every environment live: the very tensor the loop holds, so the
        # nominal, the filter and the loop's disturbance share one pass
        xr = x if rows.numel() == self.n else x[rows]
        mu = self._gp_mean(xr, rows)
        self.mean.value = mu
        u_nom = self.nominal(t, xr)
        good = torch.isfinite(u_nom).all(-1)
        if not bool(good.all()):
            self._stop(rows[~good], 2)
            rows, xr, u_nom, mu = rows[good], xr[good], u_nom[good], mu[good]
        return rows, xr, u_nom, mu

    def _follow_live_rows(self, j: int, filt: SafetyFilter, rj: torch.Tensor) -> None:
        """An environment stopped: method ``j``'s per-row buffers follow the
        live rows ``rj``."""
        if rj.numel() != self.live[j].numel():
            cbf = filt.constraint_modules[0]
            cbf.h.center = self.center[rj]
            cbf.eta_bar = self.eta_bar[rj]
            self.live[j] = rj

    def _filter(self, rows, xr, u_nom, mu, u, extras) -> None:
        """Each method's filter on its live rows, into ``u`` and ``extras``."""
        method = self.method[rows]
        for j, filt in enumerate(self.filters):
            if filt is None or not rows.numel():
                continue
            sel = method == j
            rj = rows[sel]
            if not rj.numel():
                continue
            self._follow_live_rows(j, filt, rj)
            whole = bool(sel.all())  # one method on every live row: no copies,
            # so the filter reuses the nominal's kinematics pass on xr
            self.mean.value = mu if whole else mu[sel]
            start = time.perf_counter()
            ur, info = filt(xr, u_nom) if whole else filt(xr[sel], u_nom[sel])
            self.filter_seconds += time.perf_counter() - start
            u[rj] = ur
            extras["feasible"][rj] = info.feasible.to(torch.float64)
            extras["slack"][rj] = info.slack.to(torch.float64)
            extras["h_star"][rj] = info.diag[0].h_star.to(torch.float64)
            extras["solver_flags"][rj] = solver_flags(info)

    def __call__(self, t: float, x: torch.Tensor):
        x = self._injected(t, x)
        u = torch.full((self.n, 7), float("nan"), dtype=x.dtype)
        extras = self._empty_extras()
        finite = torch.isfinite(x).all(-1)
        if not bool(finite.all()):
            self._stop(torch.nonzero(~finite).flatten(), 1)
        rows = torch.nonzero(self.fault == 0).flatten()
        if rows.numel():
            rows, xr, u_nom, mu = self._nominal(t, x, rows)
            u[rows] = u_nom
            self._filter(rows, xr, u_nom, mu, u, extras)
        self.step += 1
        return u.detach(), extras
