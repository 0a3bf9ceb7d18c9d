"""barrax: learn, use and verify barrier certificates for safe reinforcement learning, in JAX."""

__version__ = "0.1.0"

from . import crabs, envs, evaluate, filters, gym, models, policies, rl, soft_barrier, svf, verify  # noqa: E402
from ._errors import BarraxError  # noqa: E402
from .envs import make  # noqa: E402
from .runs import load  # noqa: E402

__all__ = [
    "BarraxError",
    "crabs",
    "envs",
    "evaluate",
    "filters",
    "gym",
    "load",
    "make",
    "models",
    "policies",
    "rl",
    "soft_barrier",
    "svf",
    "verify",
]
