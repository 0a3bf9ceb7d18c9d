"""barrax: learn, use and verify barrier certificates for safe reinforcement learning, in JAX."""

__version__ = "0.1.0"

from . import envs, evaluate, filters, gym, policies, rl, svf, verify  # noqa: E402
from ._errors import BarraxError  # noqa: E402
from .envs import make  # noqa: E402
from .runs import load  # noqa: E402

__all__ = [
    "BarraxError",
    "envs",
    "evaluate",
    "filters",
    "gym",
    "load",
    "make",
    "policies",
    "rl",
    "svf",
    "verify",
]
