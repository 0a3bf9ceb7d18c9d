"""CRABS (Wang et al., 2022): certificate form, initial safe controllers, pretraining, MALA, adversarial training,
safe exploration and the co-training loop."""

from . import adversarial, certify, explore, grow, mala
from .certificate import Barrier
from .certify import BarrierConfig, train_barrier
from .controllers import CartPoleLQR, CartPoleTube, PendulumPD, safe_controller
from .cotrain import CrabsConfig, CrabsResult, preset, train
from .pretrain import PretrainConfig, fit, viable_labels

__all__ = [
    "Barrier",
    "BarrierConfig",
    "CartPoleLQR",
    "CartPoleTube",
    "CrabsConfig",
    "CrabsResult",
    "PendulumPD",
    "PretrainConfig",
    "adversarial",
    "certify",
    "explore",
    "fit",
    "grow",
    "mala",
    "preset",
    "safe_controller",
    "train",
    "train_barrier",
    "viable_labels",
]
