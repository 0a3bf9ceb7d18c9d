"""CRABS' initial safe policy of a task: the shipped task's controller, an LQR of the system's dynamics, or the
user's own by import path.

Each shipped one (`barrax.envs.controllers`, chosen by `barrax.tuning.crabs.CONTROLLERS`) is checked on the true
dynamics from the task's start state (tests/crabs/test_controllers.py); the certificate for it is then learned
(`barrax.crabs.pretrain`) and can be proved (`barrax verify prove`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import cast

import jax

from .. import tuning
from .._errors import BarraxError
from .._imports import IMPORT_PATH, import_callable, is_import_path
from ..envs import make_jax
from ..envs.controllers import CartPoleLQR, CartPoleTube, PendulumPD, lqr

CHOICES = f"auto (the shipped task's), lqr (about lqr_state), or {IMPORT_PATH} naming a JAX function s -> action"
DEFAULT_SAFE_NOISE = 0.3
BLACK_BOX = "-mujoco"


def twin(env_id: str) -> str:
    """The JAX system whose safety spec a black-box task uses (`cartpole-move-mujoco` -> `cartpole-move`)."""
    return env_id.removesuffix(BLACK_BOX)


def safe_noise(env_id: str) -> float:
    """The initial-data action noise of `env_id`'s controller (`tuning.crabs.SAFE_NOISE` of its JAX twin, else 0.3)."""
    return tuning.crabs.SAFE_NOISE.get(twin(env_id), DEFAULT_SAFE_NOISE)


def safe_controller(
    env_id: str, choice: str = "auto", lqr_state: Sequence[float] | None = None
) -> Callable[[jax.Array], jax.Array]:
    """The initial safe policy `pi(s) -> action` of the JAX system `env_id`.

    Args:
        env_id: the system (for a black-box task, its JAX twin's controller).
        choice: `auto`, the shipped task's controller (`tuning.crabs.CONTROLLERS`); `lqr`, the discrete-time LQR of
            the system's dynamics linearised about `lqr_state` and the action that holds it
            (`barrax.envs.controllers.lqr`, Bryson's rule for the costs); or an import path naming the controller.
        lqr_state: the state an `lqr` regulates to (default: the origin); must be an equilibrium.

    Raises:
        BarraxError: `auto` on a system without a shipped controller (the error names the other choices), an import
            path that does not import or is not callable, or an `lqr` about a state that is not an equilibrium.
    """
    env_id = twin(env_id)
    if choice == "auto":
        if env_id not in tuning.crabs.CONTROLLERS:
            raise BarraxError(
                f"{env_id} has no shipped safe controller (those that do: {', '.join(tuning.crabs.CONTROLLERS)}); "
                f"set controller to {CHOICES}"
            )
        return tuning.crabs.CONTROLLERS[env_id]()
    if choice == "lqr":
        return lqr(make_jax(env_id), lqr_state)
    if is_import_path(choice):
        return cast(Callable[[jax.Array], jax.Array], import_callable(choice, "controller"))
    raise BarraxError(f"unknown controller {choice!r}; allowed: {CHOICES}")


__all__ = ["BLACK_BOX", "CHOICES", "CartPoleLQR", "CartPoleTube", "PendulumPD", "safe_controller", "safe_noise", "twin"]
