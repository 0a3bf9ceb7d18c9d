"""Safe value functions: a critic trained on the zero-one safety reward is a CBF, h = V - R."""

from .certificate import ValueCertificate, default_threshold
from .online import PRESETS, SvfConfig, TrainResult, evaluate, preset, supervised_loss, train
from .reward import ZeroOneReward, zero_one
from .run import SvfRun, train_run
from .theory import AdmissibleRange, admissible_range

__all__ = [
    "PRESETS",
    "AdmissibleRange",
    "SvfConfig",
    "SvfRun",
    "TrainResult",
    "ValueCertificate",
    "ZeroOneReward",
    "admissible_range",
    "default_threshold",
    "evaluate",
    "preset",
    "supervised_loss",
    "train",
    "train_run",
    "zero_one",
]
