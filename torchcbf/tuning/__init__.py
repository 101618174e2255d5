"""Learning the trade-off: ε(ψ) and the class-K gains of GP-P-HOCBF tuned by
gradient through the differentiable filter (``torchcbf tune``), and a policy
trained end to end through the filter (:mod:`torchcbf.tuning.policy`)."""

from torchcbf.tuning.objective import LossWeights, gain_penalty
from torchcbf.tuning.params import (
    METHOD,
    TunedParameters,
    gp_fingerprint,
    load_parameters,
    save_parameters,
)
from torchcbf.tuning.policy import (
    FilteredPolicy,
    ImitationData,
    NominalMLP,
    collect_imitation_data,
    evaluate_in_mujoco,
    fit_policy,
    imitation_filter,
    scenario_gps,
    train_policy,
)
from torchcbf.tuning.rollout import (
    DISTURBANCE_MODES,
    PandaScenarios,
    PandaTuningModel,
    RolloutResult,
    draw_scenarios,
    simulate,
)

__all__ = [
    "DISTURBANCE_MODES",
    "FilteredPolicy",
    "ImitationData",
    "NominalMLP",
    "collect_imitation_data",
    "evaluate_in_mujoco",
    "fit_policy",
    "imitation_filter",
    "scenario_gps",
    "train_policy",
    "METHOD",
    "LossWeights",
    "PandaScenarios",
    "PandaTuningModel",
    "RolloutResult",
    "TunedParameters",
    "draw_scenarios",
    "gain_penalty",
    "gp_fingerprint",
    "load_parameters",
    "save_parameters",
    "simulate",
]
