"""Safe systems: functional JAX envs with a `SafetySpec`, gymnasium adapters, MuJoCo black-box systems."""

from ._base import EnvState, SafeEnv, SafetySpec
from ._gym import JaxGymEnv, SafetyWrapper
from ._margin import interval_barrier
from ._spaces import Box, Discrete
from .cartpole import CartPole
from .mujoco import GymSystem
from .pendulum import Pendulum
from .registry import env_ids, make, make_jax, summaries

__all__ = [
    "Box",
    "CartPole",
    "Discrete",
    "EnvState",
    "GymSystem",
    "JaxGymEnv",
    "Pendulum",
    "SafeEnv",
    "SafetySpec",
    "SafetyWrapper",
    "env_ids",
    "interval_barrier",
    "make",
    "make_jax",
    "summaries",
]
