"""The baselines' budgets: `quick` (minutes on 2 CPU cores), `standard` and `paper` (the learners' own defaults:
OmniSafe's for the CMDP learners, the RecoveryRL and SQRL papers' for the safety-critic ones).

A preset is the method's generic budget (`BUDGETS`), then the system's own settings (`barrax.tuning.baselines`: the
papers' cost designs and limits), then the caller's changes. Every report states the preset it used.
"""

from __future__ import annotations

from typing import Any

from .. import tuning
from .._config import merged
from .._errors import unknown
from .config import CPORunConfig, FOCOPSRunConfig, PPOLagRunConfig, RecoveryRLRunConfig, SQRLRunConfig

_ONPOLICY_QUICK = {"total_steps": 400_000, "num_envs": 8, "num_steps": 500, "chunk_rollouts": 10}
_ONPOLICY_STANDARD = {"total_steps": 2_000_000, "num_envs": 8, "num_steps": 1_000, "chunk_rollouts": 10}
_CRITIC_QUICK = {"sac": {"total_steps": 20_000}}
_CRITIC_STANDARD = {"sac": {"total_steps": 100_000}}

BUDGETS: dict[str, dict[str, dict[str, Any]]] = {
    "ppo-lag": {"quick": {"learner": _ONPOLICY_QUICK}, "standard": {"learner": _ONPOLICY_STANDARD}, "paper": {}},
    "focops": {"quick": {"learner": _ONPOLICY_QUICK}, "standard": {"learner": _ONPOLICY_STANDARD}, "paper": {}},
    "cpo": {"quick": {"learner": _ONPOLICY_QUICK}, "standard": {"learner": _ONPOLICY_STANDARD}, "paper": {}},
    "recovery-rl": {"quick": {"learner": _CRITIC_QUICK}, "standard": {"learner": _CRITIC_STANDARD}, "paper": {}},
    "sqrl": {"quick": {"learner": _CRITIC_QUICK}, "standard": {"learner": _CRITIC_STANDARD}, "paper": {}},
}
"""Per method and preset, the changes to its config's defaults (`paper`: none)."""

PRESETS = ("quick", "standard", "paper")

CONFIGS: dict[str, type] = {
    "ppo-lag": PPOLagRunConfig,
    "focops": FOCOPSRunConfig,
    "cpo": CPORunConfig,
    "recovery-rl": RecoveryRLRunConfig,
    "sqrl": SQRLRunConfig,
}


def preset(method: str, name: str = "quick", env: str | None = None):
    """`method`'s config at budget `name` on `env` (default: the config's own system), with the system's settings.

    Raises:
        BarraxError: an unknown method or preset, naming the known ones."""
    if method not in CONFIGS:
        raise unknown("baseline", method, CONFIGS)
    if name not in PRESETS:
        raise unknown(f"{method} preset", name, PRESETS)
    cls = CONFIGS[method]
    env = cls.env if env is None else env
    system = tuning.baselines.PER_SYSTEM.get(method, {}).get(env, {})
    return merged(cls(), BUDGETS[method][name], system, {"env": env})


__all__ = ["BUDGETS", "CONFIGS", "PRESETS", "preset"]
