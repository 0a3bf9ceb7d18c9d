"""Generic learners used by the methods and as baselines."""

from . import cpo, cql, focops, lagrange, onpolicy, ppo_lag, recovery_rl, sac, safety_critic, sqrl, td3bc
from .cpo import CPOConfig
from .cql import CQLConfig, CQLState
from .dqn import DQN, DQNConfig, DQNState, QNetwork
from .focops import FOCOPSConfig
from .lagrange import LagrangeConfig
from .onpolicy import GaussianActor
from .ppo_lag import PPOLagConfig
from .recovery_rl import RecoveryRLConfig
from .sac import SACConfig, SACState
from .safety_critic import SafetyCriticConfig
from .sqrl import SQRLConfig
from .td3bc import TD3BCConfig, TD3BCState

__all__ = [
    "CPOConfig",
    "CQLConfig",
    "CQLState",
    "DQN",
    "DQNConfig",
    "DQNState",
    "FOCOPSConfig",
    "GaussianActor",
    "LagrangeConfig",
    "PPOLagConfig",
    "QNetwork",
    "RecoveryRLConfig",
    "SACConfig",
    "SACState",
    "SQRLConfig",
    "SafetyCriticConfig",
    "TD3BCConfig",
    "TD3BCState",
    "cpo",
    "cql",
    "focops",
    "lagrange",
    "onpolicy",
    "ppo_lag",
    "recovery_rl",
    "sac",
    "safety_critic",
    "sqrl",
    "td3bc",
]
