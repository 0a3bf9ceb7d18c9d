"""The soft barrier (`barrax.soft_barrier.train`) on the shipped systems; a system not named here gets `GENERIC`,
`GENERIC_QUICK` and `GENERIC_INITIAL` (docs/your-own-system.md)."""

from typing import Any

from ..envs.controllers import rocket_pd, uav_pd

DEFAULT_ENV = "sde2d"
"""The system of `SoftBarrierConfig()`."""

NOMINALS = {"rocket-pd": rocket_pd, "uav-pd": uav_pd}
"""Fixed feedbacks an initial policy may add to its output, by name (`nominal`; or an import path, or `none`)."""

INITIAL_POLICIES: dict[str, dict[str, Any]] = {
    "sde2d": {"gain": (-1.0, -1.0), "nominal": "none", "hidden": ()},  # code l1.py: u = K s, K init [-1, -1], no bias
    "cartpole-sde": {"gain": (-0.0652, -0.2577, -1.3080, -0.6947), "nominal": "none", "hidden": ()},  # code cartpole.py
    "rocket": {"gain": (), "nominal": "rocket-pd", "hidden": (64, 64)},  # code: MLP 13 -> 64 -> 64 -> 3; ours: + PD
    "uav": {"gain": (), "nominal": "uav-pd", "hidden": (64, 64)},  # code: MLP 13 -> 64 -> 64 -> 4; ours: + PD
}
"""Algorithm 1's input policy per system (`soft_barrier.train.InitialPolicy`'s fields)."""

GENERIC_INITIAL: dict[str, Any] = {"gain": (), "nominal": "none", "hidden": (64, 64)}
"""The input policy of a system not named in `INITIAL_POLICIES`: the original code's form for its larger systems, an
MLP (64, 64) whose last layer starts at zero (so it starts at a = 0, clipped to the action box), plus the config's
`nominal` if one is given."""

PER_SYSTEM: dict[str, dict[str, Any]] = {
    "sde2d": {"lam": 3.0, "loop_margin": 0.1, "eta_over": "max", "model": {"diffusion_floor": 1e-2}},
    "cartpole-sde": {"lam": 3.0, "loop_margin": 0.2, "eta_over": "max", "model": {"diffusion_floor": 1e-3}},
    "rocket": {"lam": 10.0, "loop_margin": 0.0, "eta_over": "mean", "model": {"diffusion_floor": 3e-3}},
    "uav": {"lam": 30.0, "loop_margin": 1.0, "eta_over": "mean", "model": {"diffusion_floor": 1e-3}},
}
"""What every preset changes on a system (ours; the paper gives none of them): lambda about 3x the initial policy's
reward per step, loop_margin a few times the model error Delta seen without it, eta_over the mean where the max made
the policy flee, and the neural SDE's diffusion floor (docs/design-decisions.md)."""

GENERIC: dict[str, Any] = PER_SYSTEM["sde2d"]
"""`PER_SYSTEM` for a system not named there: sde2d's (the 2-D benchmark; lambda = 3 suits rewards of order 1 per
step, the margin and the diffusion floor assume a state box of order 1 per coordinate: set `lam`, `loop_margin` and
`model.diffusion_floor` for other scales)."""

_CHEAP = {
    "model": {"steps": 400},
    "policy_rollouts": 64,
    "bound_barrier": {"steps": 6000, "rollouts": 256, "decrease_batch": 512},
}
QUICK_PER_SYSTEM: dict[str, dict[str, Any]] = {
    "sde2d": {**_CHEAP, "iterations": 12},
    "cartpole-sde": _CHEAP,
    "rocket": {"final_model_steps": 6000},
    "uav": {"policy_lr": 1e-3, "final_model_steps": 1500},
}
"""What the `quick` preset also changes on a system (docs/design-decisions.md): on sde2d and cart-pole (cheap steps)
shorter model fits, more policy rollouts and larger bound-barrier fits; sde2d 12 iterations; the UAV's policy step
size 1e-3; the 13-D bodies' longer final model fits."""

GENERIC_QUICK: dict[str, Any] = _CHEAP
"""`QUICK_PER_SYSTEM` for a system not named there: the cheap-step systems' settings."""
