"""Safe value functions: a critic trained on the zero-one safety reward is a CBF, h = V - R.

Online (`online`: DQN with bounding and supervision) and offline (`offline`: CQL or TD3+BC on MuJoCo datasets made
by `datasets` from the behaviour policies of `behaviour`).
"""

from . import behaviour, datasets, offline
from .certificate import ValueCertificate, default_threshold
from .offline import OfflineConfig, SvfOfflineRun
from .online import PRESETS, SvfConfig, TrainResult, evaluate, preset, supervised_loss, train
from .reward import ZeroOneReward, zero_one
from .run import SvfRun, train_run
from .theory import AdmissibleRange, admissible_range

__all__ = [
    "PRESETS",
    "AdmissibleRange",
    "OfflineConfig",
    "SvfOfflineRun",
    "SvfConfig",
    "SvfRun",
    "TrainResult",
    "ValueCertificate",
    "ZeroOneReward",
    "admissible_range",
    "behaviour",
    "datasets",
    "default_threshold",
    "evaluate",
    "offline",
    "preset",
    "supervised_loss",
    "train",
    "train_run",
    "zero_one",
]
