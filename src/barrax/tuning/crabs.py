"""CRABS (and `crabs-pretrain`) on the shipped tasks. Tables are keyed by the JAX system; a black-box task
(`cartpole-move-mujoco`) reads its twin's (`cartpole-move`)."""

from typing import Any

from ..envs.controllers import CartPoleLQR, CartPoleTube, PendulumPD

DEFAULT_ENV = "pendulum-upright"
"""The task of `CrabsConfig()` and `PretrainConfig()`."""

CONTROLLERS: dict[str, type] = {
    "pendulum-upright": PendulumPD,
    "pendulum-tilt": PendulumPD,
    "cartpole-move": CartPoleTube,
    "cartpole-swing": CartPoleLQR,
}
"""The initial safe policy CRABS assumes is given, per task (`controller="auto"`); a task not named here needs the
system's own `safe_controller()`, `controller="lqr"` or an import path."""

SAFE_NOISE: dict[str, float] = {"cartpole-move": 0.2}
"""Gaussian action noise (a fraction of the action half-range) of the initial data, where not the generic 0.3:
Move's |theta| <= 0.2 is tight, and 0.3 violates once in 100 episodes (docs/design-decisions.md)."""

INITIAL_FIT: dict[str, str] = {"cartpole-move": "lyapunov", "cartpole-swing": "lyapunov"}
"""`initial="auto"` per task where not the generic `labels` (docs/design-decisions.md)."""

TASKS: dict[str, dict[str, Any]] = {"cartpole-swing": {"sac": {"reward_scale": 100.0}}}
"""What every preset changes on a task. cartpole-swing: the critics' reward scaled 100 times, because its theta^2
reward is O(0.01) per step and the entropy term outweighs it at scale 1 (docs/design-decisions.md)."""
