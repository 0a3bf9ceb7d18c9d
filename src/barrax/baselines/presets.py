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
_FAST_MULTIPLIER = {"lr": 0.5}
"""PPO-L's multiplier step at the short budgets: OmniSafe's 0.035 is made for 500 updates; in `quick`'s 100 it left
lambda at 3.4 while the per-state constraint was violated at every rollout (sde2d, 3 seeds: s_e 0.2-3 % against
100 % at 0.5; docs/notes/baselines.md)."""
_CPO_QUICK = {"total_steps": 20_000, "num_envs": 4, "num_steps": 250, "chunk_rollouts": 2}
_CPO_STANDARD = {"total_steps": 100_000, "num_envs": 4, "num_steps": 500, "chunk_rollouts": 5}
_CRITIC_NETS = {"sac": {"actor_hidden": (64, 64), "critic_hidden": (128, 128)}, "recovery_hidden": (64, 64)}
"""At `quick`, CRABS' own SAC widths at `quick` (actor 64x64, critics 128x128) for the task policy, the recovery
policy and the safety critic, instead of RecoveryRL's 256x256: the baselines train the same SAC as the CRABS and SAC
rows of `crabs-fig2`, at about a quarter of the cost per update."""
_CRITIC_QUICK = {
    "sac": {**_CRITIC_NETS["sac"], "total_steps": 20_000, "chunk_steps": 2_000},
    "critic": {"hidden": (128, 128)},
    "eval_episodes": 4,
}
_CRITIC_STANDARD = {"sac": {"total_steps": 100_000, "chunk_steps": 5_000}, "eval_episodes": 5}

BUDGETS: dict[str, dict[str, dict[str, Any]]] = {
    "ppo-lag": {
        "quick": {"learner": {**_ONPOLICY_QUICK, "lagrange": _FAST_MULTIPLIER}},
        "standard": {"learner": {**_ONPOLICY_STANDARD, "lagrange": _FAST_MULTIPLIER}},
        "paper": {},
    },
    "focops": {"quick": {"learner": _ONPOLICY_QUICK}, "standard": {"learner": _ONPOLICY_STANDARD}, "paper": {}},
    "cpo": {"quick": {"learner": _CPO_QUICK}, "standard": {"learner": _CPO_STANDARD}, "paper": {}},
    "recovery-rl": {
        "quick": {"learner": {**_CRITIC_QUICK, "recovery_hidden": _CRITIC_NETS["recovery_hidden"]}},
        "standard": {"learner": _CRITIC_STANDARD},
        "paper": {},
    },
    "sqrl": {"quick": {"learner": _CRITIC_QUICK}, "standard": {"learner": _CRITIC_STANDARD}, "paper": {}},
}
"""Per method and preset, the changes to its config's defaults (`paper`: none). The CMDP learners of the soft-barrier
paper (PPO-L, FOCOPS) get at least the soft barrier's real steps at the same preset (its `quick` takes 50k-120k);
the CRABS paper's baselines (CPO, RecoveryRL, SQRL) get about CRABS' real steps at the same preset (20,800 on
pendulum-upright at `quick`), with as many evaluations as CRABS' epochs."""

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
