"""The tuned GP-P-HOCBF: learnable ε(ψ) and class-K gains, saved and reloaded.

:class:`TunedParameters` holds what ``torchcbf tune`` learns for the method
``"gp-p-hocbf-tuned"`` (shrink order ``s = m − 1 = 1``, the paper's QP):

- ``epsilon``: a learnable :class:`~torchcbf.barriers.epsilon.MonotoneSigmoidEpsilon`
  (``ε = ε_min + Σ_j a_j σ((c_j − ψ)/s)``, parameters ``log ε_min`` and
  ``log a_j``) or :class:`~torchcbf.barriers.BoundedExpEpsilon` (``log ε_min``,
  ``log(ε_0 − ε_min)``, ``λ = softplus(lam_raw)``). Every real value of these
  gives ``ε > 0``, ``dε/dψ ≤ 0`` and so ``∂γ/∂ψ = K ε'(ψ) ≤ 0 < 1``: the
  theorem's conditions hold for every parameter an optimiser can reach.
- ``alphas``: two :class:`~torchcbf.classk.Linear` gains stored as ``log k``
  (``k > 0`` for every value).

A parameter file (``tuned.pt``) is a plain dict (``torch.save``; loaded with
``weights_only=True``): the method name, the format version, the ε kind and its
fixed configuration (centres, width), the ``state_dict``, the fingerprint of
the GP data it was tuned on and free-form metadata. :func:`load_parameters`
refuses a file of another method, kind or shape, a non-finite parameter and,
when asked, a file from another GP, each with a message naming what is wrong.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from torchcbf.barriers import SphereBarrier
from torchcbf.barriers.epsilon import BoundedExpEpsilon, MonotoneSigmoidEpsilon
from torchcbf.classk import Linear
from torchcbf.errors import ConfigurationError, NonFiniteError
from torchcbf.experiments.config import MethodSpec
from torchcbf.filter import SafetyFilter
from torchcbf.methods import GPPHOCBF

__all__ = [
    "METHOD",
    "EPSILON_KINDS",
    "TunedMethodSpec",
    "TunedParameters",
    "tuned_filter",
    "tuned_spec",
    "gp_fingerprint",
    "load_parameters",
    "save_parameters",
]

METHOD = "gp-p-hocbf-tuned"
FORMAT = 1
EPSILON_KINDS = ("sigmoid", "bounded-exp")
# The hand-set starting point: the best feasible safe variant of the sweep
# (bounded ε, λ = 100, ε_min = 0.1, ε_0 = 1; k = (5, 10)).
START_LAM, START_EPS_MIN, START_EPS0 = 100.0, 0.1, 1.0
START_GAINS = (5.0, 10.0)
# Sigmoid centres: ψ_1 = ḣ + k_1 h is O(0.1) on the Panda scenario, and
# ε = e^{-100ψ} needs a width below 1/λ = 0.01 to be matched (see
# MonotoneSigmoidEpsilon's docstring): 27 steps 0.005 apart on [-0.03, 0.1].
START_CENTRES = tuple(-0.03 + 0.005 * j for j in range(27))
START_WIDTH = 0.005


class TunedParameters(nn.Module):
    """Learnable ε(ψ) and gains ``k_1, k_2`` of GP-P-HOCBF (``s = 1``).

    Args:
        epsilon_kind: ``"sigmoid"`` (default, a monotone sum of logistic
            steps fitted to the hand-set bounded exponential) or
            ``"bounded-exp"`` (the exponential family itself, learnable).
        gains: starting ``(k_1, k_2) > 0``.
        centres, width: the sigmoid's fixed centres and width (ignored for
            ``"bounded-exp"``).

    Raises:
        ConfigurationError: unknown ``epsilon_kind``, or bad gains / centres.

    Example:
        The ``"bounded-exp"`` kind starts at the hand-set ``ε = 0.1 + 0.9
        e^{-100ψ}``, ``k = (5, 10)`` (the default ``"sigmoid"`` kind is first
        fitted to it, which takes seconds):

        >>> import torch
        >>> from torchcbf.robots import Panda
        >>> from torchcbf.tuning import TunedParameters
        >>> params = TunedParameters("bounded-exp")
        >>> [round(k, 6) for k in params.gains]
        [5.0, 10.0]
        >>> {k: round(v, 6) for k, v in params.summary().items() if k != "gains"}
        {'eps_min': 0.1, 'eps0': 1.0, 'lam': 100.0}
        >>> class ZeroMean:  # any object with mean(x) -> (..., 7)
        ...     def mean(self, x):
        ...         return torch.zeros(*x.shape[:-1], 7, dtype=x.dtype)
        >>> panda = Panda()
        >>> filt = params.safety_filter(panda, (0.295, 0.038, 0.458), 0.02,
        ...                             ZeroMean(), 0.1, panda.torque_limits)
        >>> x = torch.tensor([[0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785] + [0.0] * 7],
        ...                  dtype=torch.float64)
        >>> u, info = filt(x, torch.zeros(1, 7, dtype=torch.float64))
        >>> u.shape, bool(info.feasible.all())
        (torch.Size([1, 7]), True)
    """

    def __init__(
        self,
        epsilon_kind: str = "sigmoid",
        gains=START_GAINS,
        *,
        centres=START_CENTRES,
        width: float = START_WIDTH,
    ) -> None:
        super().__init__()
        if epsilon_kind not in EPSILON_KINDS:
            raise ConfigurationError(
                f"expected `epsilon_kind` one of {EPSILON_KINDS}, got {epsilon_kind!r}"
            )
        gains = tuple(float(k) for k in gains)
        if len(gains) != 2:
            raise ConfigurationError(f"expected two `gains` (k_1, k_2), got {gains}")
        self.epsilon_kind = epsilon_kind
        start = BoundedExpEpsilon(START_EPS0, START_LAM, START_EPS_MIN, learnable=True)
        if epsilon_kind == "bounded-exp":
            self.epsilon = start
        else:
            self.epsilon = MonotoneSigmoidEpsilon.fit(
                start, list(centres), START_EPS_MIN, width=width
            )
        self.alphas = nn.ModuleList(Linear(k, learnable=True) for k in gains)

    def config(self) -> dict:
        """The fixed (non-learned) configuration a file must match."""
        out = {"epsilon_kind": self.epsilon_kind}
        if self.epsilon_kind == "sigmoid":
            out["centres"] = self.epsilon.centres.tolist()
            out["width"] = float(self.epsilon.width)
        return out

    @property
    def gains(self) -> list[float]:
        """``[k_1, k_2]`` as floats."""
        return [float(a.k.detach()) for a in self.alphas]

    def check_finite(self) -> None:
        """Raise :class:`NonFiniteError` naming a non-finite parameter."""
        self.epsilon.check_finite("epsilon")
        for i, a in enumerate(self.alphas):
            a.check_finite(f"alphas[{i}]")

    def constraint(self, panda, center, radius: float, gp, eta_bar) -> GPPHOCBF:
        """The GP-P-HOCBF row of the sphere obstacle with these parameters
        (shared, so gradients reach them).

        Args:
            panda: the robot.
            center: obstacle centre `(3,)` or one per element `(B, 3)`.
            radius: obstacle radius [m].
            gp: anything with ``mean(x)``.
            eta_bar: η̄, a float or `(B,)`.
        """
        h = SphereBarrier(panda, center, radius)
        return GPPHOCBF(
            h, panda, gp, tuple(self.alphas), eta_bar, self.epsilon, shrink_order=1
        )

    def safety_filter(
        self, panda, center, radius, gp, eta_bar, torque_limits
    ) -> SafetyFilter:
        """:meth:`constraint` in a :class:`SafetyFilter` (exact backend) with
        the box ``|u| ≤ torque_limits`` `(7,)`."""
        cbf = self.constraint(panda, center, radius, gp, eta_bar)
        return SafetyFilter(
            [cbf],
            u_min=-torque_limits,
            u_max=torque_limits,
            backend="exact",
            warn_infeasible=False,
        )

    def summary(self) -> dict:
        """The learned values, for JSON."""
        eps = self.epsilon
        out = {"gains": self.gains, "eps_min": float(eps.eps_min.detach())}
        if self.epsilon_kind == "bounded-exp":
            out["eps0"] = float(eps.eps0.detach())
            out["lam"] = float(eps.lam.detach())
        else:
            out["amplitudes"] = eps.amplitudes.detach().tolist()
        return out


def gp_fingerprint(gps) -> str:
    """SHA-256 (16 hex digits) of the GPs' training data and hyper-parameters.

    Args:
        gps: a sequence of :class:`~torchcbf.DisturbanceGP` (or of
            ``(gp, eta_bar)`` pairs, whose η̄ then counts too).
    """
    digest = hashlib.sha256()
    for item in gps:
        gp, eta = item if isinstance(item, tuple) else (item, None)
        for t in (gp.train_x, gp.train_y, gp.rkhs_bound):
            digest.update(t.detach().to(torch.float64).contiguous().numpy().tobytes())
        digest.update(repr((float(gp.lengthscale), float(gp.noise_bound))).encode())
        if eta is not None:
            digest.update(repr(float(eta)).encode())
    return digest.hexdigest()[:16]


def save_parameters(
    path,
    params: TunedParameters,
    *,
    fingerprint: str | None,
    meta: dict | None = None,
    optimizer: dict | None = None,
) -> Path:
    """Write ``params`` to ``path`` atomically (a partial file never replaces a
    good one). ``optimizer``: an optimiser ``state_dict`` to resume from (a
    checkpoint). Returns the path."""
    path = Path(path)
    blob = {
        "optimizer": optimizer,
        "method": METHOD,
        "format": FORMAT,
        "config": params.config(),
        "state_dict": {k: v.detach().clone() for k, v in params.state_dict().items()},
        "gp_fingerprint": fingerprint,
        "meta": meta or {},
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return path


def load_parameters(
    path, *, fingerprint: str | None = None
) -> tuple[TunedParameters, dict]:
    """Read a parameter file written by :func:`save_parameters`.

    Args:
        path: the ``tuned.pt`` file.
        fingerprint: when given, the file must have been tuned on GP data of
            this :func:`gp_fingerprint` (resuming a tuning run).

    Returns:
        ``(params, blob)``: the parameters and the whole file's dict.

    Raises:
        ConfigurationError: unreadable file, another method, format, ε kind,
            configuration or parameter shape, or another GP.
        NonFiniteError: a parameter holds NaN or inf.
    """
    path = Path(path)
    import pickle

    try:
        blob = torch.load(path, weights_only=True)
    except (OSError, RuntimeError, ValueError, EOFError, pickle.UnpicklingError) as e:
        raise ConfigurationError(f"cannot read `params` file {str(path)!r}: {e}") from e
    if not isinstance(blob, dict) or blob.get("method") != METHOD:
        got = blob.get("method") if isinstance(blob, dict) else type(blob).__name__
        raise ConfigurationError(
            f"`params` file {str(path)!r} holds method {got!r}; expected {METHOD!r} "
            f"(a tuned.pt written by `torchcbf tune`)"
        )
    if blob.get("format") != FORMAT:
        raise ConfigurationError(
            f"`params` file {str(path)!r} has format {blob.get('format')!r}; "
            f"expected {FORMAT}"
        )
    cfg = dict(blob.get("config") or {})
    kind = cfg.pop("epsilon_kind", None)
    if kind not in EPSILON_KINDS:
        raise ConfigurationError(
            f"`params` file {str(path)!r}: epsilon kind {kind!r}; expected one of "
            f"{EPSILON_KINDS}"
        )
    try:
        params = TunedParameters(kind, **cfg)
    except TypeError as e:  # a configuration key TunedParameters does not take
        raise ConfigurationError(
            f"`params` file {str(path)!r}: its configuration {sorted(cfg)} does not "
            f"fit TunedParameters ({e})"
        ) from e
    state = blob.get("state_dict") or {}
    if not isinstance(state, dict) or not all(
        isinstance(v, torch.Tensor) for v in state.values()
    ):
        raise ConfigurationError(
            f"`params` file {str(path)!r}: its state_dict is not a dict of tensors"
        )
    own = params.state_dict()
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    if missing or extra:
        raise ConfigurationError(
            f"`params` file {str(path)!r}: parameters missing {missing}, unexpected "
            f"{extra} for a {kind!r} {METHOD}"
        )
    for k, v in own.items():
        if tuple(state[k].shape) != tuple(v.shape):
            raise ConfigurationError(
                f"`params` file {str(path)!r}: `{k}` has shape "
                f"{tuple(state[k].shape)}; expected {tuple(v.shape)}"
            )
    params.load_state_dict(state)
    try:
        params.check_finite()
    except NonFiniteError as e:
        raise NonFiniteError(f"`params` file {str(path)!r}: {e}") from e
    saved = blob.get("gp_fingerprint")
    if fingerprint is not None and saved != fingerprint:
        raise ConfigurationError(
            f"`params` file {str(path)!r} was tuned on GP data with fingerprint "
            f"{saved!r}, not this GP's {fingerprint!r}; start a new run (another "
            f"--out) or use the same GP data"
        )
    return params, blob


@dataclass(frozen=True)
class TunedMethodSpec(MethodSpec):
    """The ``gp-p-hocbf-tuned`` method of ``torchcbf evaluate`` /
    ``reproduce``: GP-P-HOCBF (``s = 1``) with the parameters of ``params``
    (a ``tuned.pt``), whose filter :func:`tuned_filter` builds.

    Example:
        >>> import os, tempfile
        >>> import torch
        >>> from torchcbf.experiments.config import FrankaScenario
        >>> from torchcbf.robots import Panda
        >>> from torchcbf.tuning import TunedParameters, save_parameters
        >>> from torchcbf.tuning.params import TunedMethodSpec, tuned_spec
        >>> class ZeroMean:  # any object with mean(x) -> (..., 7)
        ...     def mean(self, x):
        ...         return torch.zeros(*x.shape[:-1], 7, dtype=x.dtype)
        >>> with tempfile.TemporaryDirectory() as d:
        ...     path = save_parameters(os.path.join(d, "tuned.pt"),
        ...                            TunedParameters("bounded-exp"), fingerprint=None)
        ...     spec = tuned_spec(path)  # checks the file now
        ...     filt = spec.own_filter(FrankaScenario(), Panda(), ZeroMean(), 0.1)
        >>> spec.label, spec.kind, spec.shrink_order, spec.params.endswith("tuned.pt")
        ('gp-p-hocbf-tuned', 'gp-p-hocbf', 1, True)
        >>> type(filt).__name__
        'SafetyFilter'
        >>> TunedMethodSpec("tuned", "gp-p-hocbf")
        Traceback (most recent call last):
        ...
        torchcbf.errors.ConfigurationError: method 'tuned' needs `params`, ...
    """

    params: str = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.params:
            raise ConfigurationError(
                f"method {self.label!r} needs `params`, the tuned.pt of `torchcbf "
                f"tune` (--params DIR/tuned.pt)"
            )

    def own_filter(self, config, panda, gp, eta_bar, center=None) -> SafetyFilter:
        """:func:`tuned_filter`."""
        return tuned_filter(self, config, panda, gp, eta_bar, center=center)


def tuned_spec(params_path, label: str = METHOD) -> TunedMethodSpec:
    """A :class:`TunedMethodSpec` for ``params_path``, checked now (so that a bad
    file fails before any simulation)."""
    load_parameters(params_path)
    return TunedMethodSpec(label, "gp-p-hocbf", shrink_order=1, params=str(params_path))


def tuned_filter(spec, config, panda, gp, eta_bar, *, center=None) -> SafetyFilter:
    """The safety filter of a :class:`TunedMethodSpec` in the Franka scenario
    (obstacle, radius, torque limits times ``config.torque_scale``); its
    parameters do not require grad (evaluation)."""
    params, _ = load_parameters(spec.params)
    params.requires_grad_(False)
    center = config.obstacle_center if center is None else center
    limits = panda.torque_limits * config.torque_scale
    return params.safety_filter(
        panda, center, config.obstacle_radius, gp, eta_bar, limits
    )
