"""`barrax.verify.kernel`'s grid and solver settings on the shipped systems (a system not named: the grid by its
dimension, `_SHAPE_BY_DIM`, and `KernelSettings()`)."""

SHAPES: dict[str, tuple[int, ...]] = {
    "pendulum-upright": (201, 201),
    "pendulum-tilt": (201, 201),
    "sde2d": (201, 201),
    "cartpole-balance": (31, 31, 31, 31),
    "cartpole-balance-diverse": (31, 31, 31, 31),
    "cartpole-move": (31, 31, 31, 31),
    "cartpole-swing": (21, 21, 21, 21),
}
"""Default grid per system, over its state box (about the finest that solves in a few minutes on 2 cores for the 4-D
systems)."""

SETTINGS: dict[str, dict] = {
    # Control-affine systems with a 1-D action box: 5 candidate actions instead of 21, ~4x cheaper (on the pendulum at
    # 101 x 101, 3, 5, 7 and 21 candidates give the same kernel node for node).
    "pendulum-upright": {"num_actions": 5},
    "pendulum-tilt": {"num_actions": 5},
    "sde2d": {"num_actions": 5},
    # dynamic programming on the discrete-time map: the upwind PDE does not converge in minutes here
    # (docs/design-decisions.md)
    "cartpole-move": {"num_actions": 5, "scheme": "discrete", "max_time": 60.0, "stop": "kernel", "stable_time": 2.0},
    # stopped at 10 s, slightly optimistic: this kernel keeps shrinking slowly for a long time (docs/design-decisions.md)
    "cartpole-swing": {"num_actions": 5, "max_time": 10.0},
}
"""Per-system changes to `KernelSettings()` when `viability_kernel` gets no settings."""
