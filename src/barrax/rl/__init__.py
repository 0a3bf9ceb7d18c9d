"""Generic learners used by the methods and as baselines."""

from . import cql, sac, td3bc
from .cql import CQLConfig, CQLState
from .dqn import DQN, DQNConfig, DQNState, QNetwork
from .sac import SACConfig, SACState
from .td3bc import TD3BCConfig, TD3BCState

__all__ = [
    "CQLConfig",
    "CQLState",
    "DQN",
    "DQNConfig",
    "DQNState",
    "QNetwork",
    "SACConfig",
    "SACState",
    "TD3BCConfig",
    "TD3BCState",
    "cql",
    "sac",
    "td3bc",
]
