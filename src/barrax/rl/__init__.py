"""Generic learners used by the methods and as baselines."""

from . import sac
from .dqn import DQN, DQNConfig, DQNState, QNetwork
from .sac import SACConfig, SACState

__all__ = ["DQN", "DQNConfig", "DQNState", "QNetwork", "SACConfig", "SACState", "sac"]
