"""The safety filter between the policy and the Panda-obstacle environment."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from torchcbf.envs._batch import action_array
from torchcbf.errors import ConfigurationError
from torchcbf.experiments.evaluation_methods import EVALUATION_METHODS
from torchcbf.experiments.franka import build_filter
from torchcbf.filter import SafetyFilter

__all__ = [
    "SCENARIO_METHOD",
    "SafetyFilterWrapper",
    "VectorSafetyFilterWrapper",
    "scenario_filter",
]

#: The scenario's robust filter: GP-P-HOCBF, s = 1, bounded ε (λ = 100, ε_min = 0.1).
SCENARIO_METHOD = "gp-p-hocbf-bounded"


def scenario_filter(env) -> SafetyFilter:
    """The scenario's robust filter (:data:`SCENARIO_METHOD`) for ``env``
    (single or vector): its GP (through the environment's shared mean, one GP
    pass per MuJoCo step), its ``η̄``, the torque box and one obstacle per
    sub-environment. The barrier holds the environment's centre tensor
    itself, so the obstacle drawn at each reset is the one filtered against.

    Example:
        >>> from torchcbf.envs import PandaObstacleEnv, sampled_gp, scenario_filter
        >>> env = PandaObstacleEnv(gp=sampled_gp(n_points=50))
        >>> filt = scenario_filter(env)
        >>> cbf = filt.constraint_modules[0]
        >>> type(cbf).__name__, cbf.h.center is env.unwrapped.batch.center
        ('GPPHOCBF', True)
    """
    batch = env.unwrapped.batch
    spec = EVALUATION_METHODS[SCENARIO_METHOD]
    eta = batch.gp_model.eta_bar
    filt = build_filter(
        spec, batch.config, batch.panda, batch.mean, eta, center=batch.center
    )
    filt.constraint_modules[0].h.center = batch.center  # follow the resets
    return filt


def _records(u, u_cmd, info, nonfinite: np.ndarray) -> dict:
    """What the wrappers report of one filtered MuJoCo step (`(N,)` arrays)."""
    return {
        "intervention": (u - u_cmd).norm(dim=-1).numpy(),
        "feasible": info.feasible.numpy().copy(),
        "slack": info.slack.detach().to(torch.float64).numpy().copy(),
        "h": info.diag[0].h.detach().to(torch.float64).numpy().copy(),
        "certified": info.certified.numpy().copy(),
        "action_nonfinite": nonfinite.copy(),
    }


class _CommandFilter:
    """The command filter the wrappers install in the environment's batch:
    called at every MuJoCo step with ``(x, u_cmd, u_nom)``; with ``export``
    the whole substep runs as one library instead (:class:`_CompiledSubstep`)."""

    def __init__(self, env, filt: SafetyFilter | None, export, package_path) -> None:
        batch = env.unwrapped.batch
        if batch.command_filter is not None:
            raise ConfigurationError("this environment already has a safety filter")
        if not isinstance(export, bool):
            raise ConfigurationError(f"expected `export` a bool, got {export!r}")
        if package_path is not None and not export:
            raise ConfigurationError("`package_path` needs export=True")
        self.filter = scenario_filter(env) if filt is None else filt
        self.nonfinite = np.zeros(batch.n, dtype=bool)
        self.batch = batch
        if export:
            batch.use_compiled_substep(_CompiledSubstep(self, package_path))
        batch.command_filter = self

    def __call__(self, x: torch.Tensor, u_cmd: torch.Tensor, u_nom: torch.Tensor):
        u, info = self.filter(x, u_cmd)
        u = u.detach()
        return u, _records(u, u_cmd, info, self.nonfinite)

    def sanitise(self, action) -> np.ndarray:
        """``action`` with each NaN/inf row replaced by 0 (the nominal in the
        residual mode), flagged for this step's info."""
        a = action_array(action, self.batch.n)
        bad = ~np.isfinite(a).all(axis=1)
        a[bad] = 0.0
        self.nonfinite = bad
        return a


class _CompiledSubstep:
    """The batch's substep (nominal, command, filter, ``C q' + G`` and the TCP
    from one kinematics pass) as one AOTInductor library for the batch's ``N``
    (:meth:`Controller.export <torchcbf.Controller.export>` with ``info``).
    The filter's buffers that hold the environments' obstacle centres are
    exported ``live``: the centres drawn at each reset are the ones used."""

    def __init__(self, command_filter: _CommandFilter, package_path) -> None:
        batch = command_filter.batch
        self.command_filter = command_filter
        self.reference = batch.reference_at
        controller = batch.substep_controller(command_filter.filter)
        live = tuple(
            name for name, t in controller.named_buffers() if t is batch.center
        )
        zero_action = torch.zeros(batch.n, 7, dtype=torch.float64)
        self.exported = controller.export(
            batch.x,
            *self.reference(batch.times()),
            zero_action,
            info=True,
            live=live,
            package_path=package_path,
            reuse=package_path is not None,
        )

    def __call__(self, x: torch.Tensor, t: torch.Tensor, a: torch.Tensor):
        u, info, (u_cmd, bias, tcp) = self.exported(x, *self.reference(t), a)
        return u, bias, tcp, _records(u, u_cmd, info, self.command_filter.nonfinite)


class _Filtering:
    """What both wrappers share: a :class:`_CommandFilter` installed in the
    environment's batch (then the Gymnasium wrapper's own ``__init__``)."""

    def __init__(
        self,
        env,
        filter: SafetyFilter | None = None,
        *,
        export=False,
        package_path=None,
    ) -> None:
        super().__init__(env)
        self.command_filter = _CommandFilter(env, filter, export, package_path)

    @property
    def filter(self) -> SafetyFilter:
        """The filter in use."""
        return self.command_filter.filter


class SafetyFilterWrapper(_Filtering, gym.Wrapper):
    """Replace the policy's command by the safety filter's.

    At every MuJoCo step of the control period the filter gets the state and
    the torque the held action asks for (nominal + residual, or the torque
    itself) and the environment applies its answer ``u = filter(x, u_cmd)``
    (the filter runs inside the environment's period: an action transform
    outside it would see one state per period only). ``info`` gains, over the
    period: ``intervention`` (largest ``‖u − u_cmd‖``), ``feasible`` (every
    QP), ``slack`` (largest), ``h`` (smallest barrier value the filter saw,
    ``FilterInfo.diag[0].h``), ``certified`` and ``action_nonfinite``. A NaN/inf
    action is not an error here: it is replaced by 0 (the nominal, or zero
    torque) and filtered, and ``action_nonfinite`` is set.

    Args:
        env: a :class:`~torchcbf.envs.PandaObstacleEnv` (possibly wrapped), or a
            :class:`~torchcbf.envs.PandaObstacleVectorEnv` (then a
            :class:`VectorSafetyFilterWrapper` is returned).
        filter: a :class:`~torchcbf.SafetyFilter` for `(N, 14)` states and
            `(N, 7)` torques; default :func:`scenario_filter` (GP-P-HOCBF with
            bounded ε, the environment's GP and η̄). A filter of your own with
            a fixed obstacle does not follow the randomised centres: build it
            with ``center=env.unwrapped.batch.center``, or pass ``randomise=False``.
        export: compile the whole MuJoCo substep (the nominal, the command,
            this filter, the disturbance's ``C q' + G`` and the TCP, from one
            kinematics pass) into one AOTInductor library for this
            environment's batch (:meth:`Controller.export
            <torchcbf.Controller.export>`): minutes once, then several times
            faster per step; the answers equal the eager filter's to 1e-10.
        package_path: with ``export``, where to keep the library; a package
            there of this very filter and batch is loaded instead of compiled.

    Example:
        >>> import numpy as np
        >>> from torchcbf.envs import PandaObstacleEnv, SafetyFilterWrapper, sampled_gp
        >>> env = SafetyFilterWrapper(PandaObstacleEnv(gp=sampled_gp(n_points=50)))
        >>> _ = env.reset(seed=0)
        >>> obs, r, term, trunc, info = env.step(np.full(7, np.nan, dtype=np.float32))
        >>> info["action_nonfinite"], info["feasible"], info["h"] > 0
        (True, True, True)
    """

    def __new__(
        cls, env, filter: SafetyFilter | None = None, *, export=False, package_path=None
    ):
        if isinstance(env, gym.vector.VectorEnv):
            return VectorSafetyFilterWrapper(
                env, filter, export=export, package_path=package_path
            )
        return super().__new__(cls)

    def step(self, action):
        return self.env.step(self.command_filter.sanitise(action)[0])


class VectorSafetyFilterWrapper(_Filtering, gym.vector.VectorWrapper):
    """:class:`SafetyFilterWrapper` for a
    :class:`~torchcbf.envs.PandaObstacleVectorEnv`: one filter call over all
    sub-environments per MuJoCo step; the info keys are `(N,)` arrays (and in
    ``final_info`` for the sub-environments that ended).

    Example:
        >>> from torchcbf.envs import (
        ...     PandaObstacleVectorEnv, SafetyFilterWrapper, VectorSafetyFilterWrapper,
        ...     sampled_gp)
        >>> envs = SafetyFilterWrapper(PandaObstacleVectorEnv(3, gp=sampled_gp(n_points=50)))
        >>> isinstance(envs, VectorSafetyFilterWrapper)
        True
        >>> _ = envs.reset(seed=0)
        >>> _, _, _, _, info = envs.step(envs.action_space.sample())
        >>> info["feasible"].tolist(), info["intervention"].shape
        ([True, True, True], (3,))
    """

    def step(self, actions):
        return self.env.step(self.command_filter.sanitise(actions))
