"""The registry of safe systems: `make(env_id)` and the table behind `barrax envs`."""

from __future__ import annotations

from collections.abc import Callable

from .._errors import unknown
from ._base import SafeEnv
from .cartpole import make_cartpole_balance
from .cartpole_sde import make_cartpole_sde
from .inverted_pendulum import make_inverted_pendulum, make_inverted_pendulum_mujoco
from .mujoco import HOPPER, WALKER2D, GymSystem
from .pendulum import make_pendulum
from .rocket import make_rocket
from .sde2d import make_sde2d
from .uav import make_uav

_REGISTRY: dict[str, Callable[[], SafeEnv | GymSystem]] = {
    "cartpole-balance": lambda: make_cartpole_balance(diverse=False),
    "cartpole-balance-diverse": lambda: make_cartpole_balance(diverse=True),
    "cartpole-move": lambda: make_inverted_pendulum("move"),
    "cartpole-swing": lambda: make_inverted_pendulum("swing"),
    "pendulum-upright": lambda: make_pendulum("upright"),
    "pendulum-tilt": lambda: make_pendulum("tilt"),
    "sde2d": make_sde2d,
    "cartpole-sde": make_cartpole_sde,
    "rocket": make_rocket,
    "uav": make_uav,
    "hopper": lambda: HOPPER,
    "walker2d": lambda: WALKER2D,
    "cartpole-move-mujoco": lambda: make_inverted_pendulum_mujoco("move"),
    "cartpole-swing-mujoco": lambda: make_inverted_pendulum_mujoco("swing"),
}
_CACHE: dict[str, SafeEnv | GymSystem] = {}


def env_ids() -> list[str]:
    """Every registered system id."""
    return list(_REGISTRY)


def make(env_id: str) -> SafeEnv | GymSystem:
    """The safe system `env_id`: a functional JAX `SafeEnv`, or a black-box `GymSystem` for MuJoCo systems.

    The same object is returned for the same id, so jitted functions that close over it compile once.
    """
    if env_id not in _REGISTRY:
        raise unknown("env", env_id, _REGISTRY)
    if env_id not in _CACHE:
        _CACHE[env_id] = _REGISTRY[env_id]()
    return _CACHE[env_id]


def make_jax(env_id: str) -> SafeEnv:
    """Like `make`, but only for systems with JAX dynamics."""
    env = make(env_id)
    if not isinstance(env, SafeEnv):
        jax_ids = [i for i in _REGISTRY if isinstance(make(i), SafeEnv)]
        raise unknown("JAX env (this needs known dynamics)", env_id, jax_ids)
    return env


def make_gym_system(env_id: str) -> GymSystem:
    """Like `make`, but only for black-box gymnasium (MuJoCo) systems."""
    env = make(env_id)
    if not isinstance(env, GymSystem):
        gym_ids = [i for i in _REGISTRY if isinstance(make(i), GymSystem)]
        raise unknown("black-box gymnasium system", env_id, gym_ids)
    return env


def summaries() -> list[dict[str, str]]:
    """One row per system for `barrax envs`."""
    return [make(i).summary() for i in _REGISTRY]
