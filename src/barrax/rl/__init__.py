"""Generic learners used by the methods and as baselines."""

from .dqn import DQN, DQNConfig, DQNState, QNetwork

__all__ = ["DQN", "DQNConfig", "DQNState", "QNetwork"]
