"""CRABS (Wang et al., 2022): the certificate form, the shipped initial safe controllers and certificate pretraining."""

from .certificate import Barrier
from .controllers import PendulumPD, safe_controller
from .pretrain import PretrainConfig, fit, viable_labels

__all__ = ["Barrier", "PendulumPD", "PretrainConfig", "fit", "safe_controller", "viable_labels"]
