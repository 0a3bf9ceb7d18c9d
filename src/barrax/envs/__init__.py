"""Safe systems: functional JAX envs with a `SafetySpec`, gymnasium adapters, MuJoCo black-box systems."""

from . import controllers
from ._base import EnvState, SafeEnv, SafetySpec
from ._gym import JaxGymEnv, SafetyWrapper
from ._margin import box_obstacle_margin, interval_barrier
from ._rigid_body import dir_cosine
from ._spaces import Box, Discrete
from .cartpole import CartPole
from .check import EnvCheckError, check_env
from .discretised import Discretised, discretised
from .function import FunctionEnv, StochasticFunctionEnv, from_function
from .gym_episodes import GymSteps, run_episodes
from .inverted_pendulum import InvertedPendulum
from .mujoco import GymSystem
from .pendulum import Pendulum
from .registry import env_ids, make, make_gym_system, make_jax, register, summaries, unregister
from .sde2d import Sde2d

__all__ = [
    "dir_cosine",
    "Box",
    "CartPole",
    "Discretised",
    "EnvCheckError",
    "FunctionEnv",
    "StochasticFunctionEnv",
    "Discrete",
    "EnvState",
    "GymSteps",
    "GymSystem",
    "InvertedPendulum",
    "JaxGymEnv",
    "Pendulum",
    "SafeEnv",
    "SafetySpec",
    "SafetyWrapper",
    "Sde2d",
    "box_obstacle_margin",
    "check_env",
    "controllers",
    "discretised",
    "env_ids",
    "from_function",
    "interval_barrier",
    "make",
    "make_gym_system",
    "make_jax",
    "register",
    "run_episodes",
    "summaries",
    "unregister",
]
