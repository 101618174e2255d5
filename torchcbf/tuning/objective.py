"""The tuning objective: tracking, QP slack, sampled-time safety, a gain cap.

Per step and scenario the stage loss is

    tracking · ‖q − q_d‖²/n_q + slack · s + unsafe · max(0, −h)/r²,

averaged over the steps and the batch, plus once per rollout
``gain · Σ_i max(0, log k_i − log k_max)²``.

- Tracking is what the hand-set variants give up: it is the RMSE of the
  evaluation, squared.
- The slack ``s`` of the relaxed QP is 0 when the QP is feasible and grows
  with how infeasible it is; it is differentiable (``FilterInfo.slack``), so it
  pushes the parameters away from infeasibility before the torque box makes a
  step infeasible (the guarantee needs every QP feasible).
- ``max(0, −h)`` is the barrier violation of the *sampled* rollout: the
  guarantee is a continuous-time one, and large gains or a tiny ε make the
  sampled loop overshoot; it is 0 on every safe trajectory.
- The gain cap keeps ``k dt`` small, because gains far above the closed loop's
  bandwidth are where the sampled loop stops following the continuous-time
  theory (and they buy nothing the ε cannot).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchcbf.errors import ConfigurationError

__all__ = ["LossWeights", "gain_penalty"]


@dataclass(frozen=True)
class LossWeights:
    """Weights of the stage loss (per step, averaged over steps and batch).

    ``tracking · ‖q − q_d‖²/n_q + slack · s + unsafe · max(0, −h)/r²`` plus,
    once per rollout, ``gain · Σ_i max(0, log k_i − log k_max)²``.

    Attributes:
        tracking: weight of the mean squared joint tracking error [rad²].
        slack: weight of the QP slack (the relaxed problem's; 0 when feasible),
            the differentiable infeasibility signal.
        unsafe: weight of the barrier violation ``max(0, −h)`` over ``r²``: the
            guarantee is for continuous time, the rollout is sampled.
        gain: weight of the soft cap on the gains.
        k_max: the cap: ``k dt`` must stay small for the 1 ms loop and the
            tuning step alike.

    Example:
        >>> from torchcbf.classk import Linear
        >>> from torchcbf.tuning import LossWeights, gain_penalty
        >>> w = LossWeights(unsafe=100.0)
        >>> w.tracking, w.slack, w.unsafe, w.k_max
        (1.0, 1.0, 100.0, 40.0)
        >>> # the soft gain cap: only k = 80 > k_max counts, (log 80 - log 40)² = log² 2
        >>> round(float(gain_penalty([Linear(5.0), Linear(80.0)], w)), 4)
        0.4805
        >>> LossWeights(slack=-1.0)
        Traceback (most recent call last):
        ...
        torchcbf.errors.ConfigurationError: expected `slack` >= 0, got -1.0
    """

    tracking: float = 1.0
    slack: float = 1.0
    unsafe: float = 10.0
    gain: float = 1.0
    k_max: float = 40.0

    def __post_init__(self) -> None:
        for name in ("tracking", "slack", "unsafe", "gain"):
            v = getattr(self, name)
            if not v >= 0:
                raise ConfigurationError(f"expected `{name}` >= 0, got {v}")
        if not self.k_max > 0:
            raise ConfigurationError(f"expected `k_max` > 0, got {self.k_max}")


def gain_penalty(alphas, weights: LossWeights) -> torch.Tensor:
    """``weights.gain · Σ_i max(0, log k_i − log k_max)²`` (0-d)."""
    cap = math.log(weights.k_max)
    pen = sum(torch.relu(a.log_k - cap) ** 2 for a in alphas)
    return weights.gain * pen
