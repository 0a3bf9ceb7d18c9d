"""Soft barriers (Wang et al., ICML'23): a sigmoid barrier B(s) in (0, 1) fitted by Eq. 4 against a neural SDE (or
the true system), Theorem 1's eta*, Remark 2's practical lower bound on the enlarged unsafe set S_u + Delta.

Certificate convention: h(s) = (1 - B(s)) - p for a safety-probability level p (`certificate`); h >= 0 is certified.

Algorithm 1 (model fit, barrier fit, policy update through the model) and the final evaluation are in `train`
(`SoftBarrierConfig`, `train.preset`, `train.train`, `train.train_seeds` for seeds vmapped together); runs
(`barrax train soft-barrier`) in `trained`.
"""

from .barrier import (
    BARRIER_ACTIVATIONS,
    DECREASE_FORMS,
    PRESETS,
    BarrierConfig,
    EnvStep,
    SoftBarrier,
    SoftBarrierCertificate,
    as_step,
    barrier_loss,
    certificate,
    fit_barrier,
    init,
    next_state_values,
    preset,
    rollouts,
)
from .bound import (
    BoxEnlargement,
    DistanceEnlargement,
    EtaStar,
    GridEnlargement,
    PracticalBound,
    enlarged_unsafe,
    eta_bound,
    eta_star,
    paired_deviation,
    practical_bound,
)
from .train import Policy, SoftBarrierConfig, SoftBarrierResult

__all__ = [
    "BARRIER_ACTIVATIONS",
    "DECREASE_FORMS",
    "PRESETS",
    "BarrierConfig",
    "BoxEnlargement",
    "DistanceEnlargement",
    "EnvStep",
    "EtaStar",
    "GridEnlargement",
    "Policy",
    "PracticalBound",
    "SoftBarrier",
    "SoftBarrierCertificate",
    "SoftBarrierConfig",
    "SoftBarrierResult",
    "as_step",
    "barrier_loss",
    "certificate",
    "enlarged_unsafe",
    "eta_bound",
    "eta_star",
    "fit_barrier",
    "init",
    "next_state_values",
    "paired_deviation",
    "practical_bound",
    "preset",
    "rollouts",
]
