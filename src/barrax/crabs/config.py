"""CRABS's configuration and its presets: a budget table and a per-task table, merged by `preset`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from .. import tuning
from .._config import check_fields, integer, merged
from .._errors import BarraxError, unknown
from ..envs import Box, make, make_jax
from ..models import ensemble as ens
from ..rl import sac
from . import mala
from .certify import BarrierConfig
from .controllers import BLACK_BOX, safe_controller, twin
from .grow import GrowConfig
from .lyapunov import LyapunovConfig

VARIANTS = ("crabs", "handcrafted", "sac")
INITIAL = ("auto", "labels", "lyapunov")


@dataclass(frozen=True)
class CrabsConfig:
    """CRABS on one task (defaults: the original code's `_task_train_policy`, i.e. the `paper` preset)."""

    env: str = tuning.crabs.DEFAULT_ENV
    """The task: a system with known JAX dynamics and a `Box` action space (shipped: pendulum-upright, pendulum-tilt,
    cartpole-move, cartpole-swing; or a user's own), or cartpole-move-mujoco / cartpole-swing-mujoco (the real MuJoCo
    system as a black box: only its transitions are used; the JAX twin gives the task's safety set, box and start
    state)."""
    controller: str = "auto"
    """The initial safe policy CRABS starts from: `auto` (the shipped task's, `barrax.tuning.crabs.CONTROLLERS`),
    `lqr` (the LQR of the dynamics linearised about `lqr_state`, Bryson's rule for the costs) or an import path
    `module:attr` / `path/to/file.py:attr` naming a JAX function s -> action that is safe from the start state."""
    lqr_state: tuple[float, ...] | None = None
    """The state `controller="lqr"` regulates to (default: the origin); it must be an equilibrium."""
    variant: str = "crabs"
    """`crabs`; `handcrafted` (the paper's ablation: h fixed to 1 - log 2 - B_safe, never trained, i.e. Algorithm 2
    without line 5, the current policy as safeguard); `sac` (the baseline: the same start and SAC updates, no shield,
    no certificate, the -30 penalty of the task on a violation)."""
    epochs: int = 101
    """Epochs of Algorithm 2."""
    init_episodes: int = 50
    """Episodes of the noisy safe controller that make the initial data (10k steps for the pendulum)."""
    init_noise: float | None = None
    """Gaussian action noise of the initial data, as a fraction of the action half-range (None: the task's
    `barrax.tuning.crabs.SAFE_NOISE`, else 0.3)."""
    bc_steps: int = 2000
    """Behaviour-cloning steps of the actor's mean onto the safe controller."""
    model: ens.EnsembleConfig = field(default_factory=lambda: ens.EnsembleConfig(nll_beta=0.5))
    """The ensemble and its fitting (per epoch: `model.steps`). beta-NLL with beta = 0.5, not the original's plain
    NLL, because the confidence region (every member) is what the certificate must hold for (docs/design-decisions.md)."""
    model_init_steps: int = 5000
    """Ensemble fitting steps on the initial data (the original: 5 epochs of 1000)."""
    barrier: BarrierConfig = field(default_factory=BarrierConfig)
    """Certificate training (Algorithm 1), per epoch."""
    initial: str = "auto"
    """The first fit of the initial certificate, before Algorithm 1: `labels` (`pretrain.fit` on model-rollout labels),
    `lyapunov` (`barrax.crabs.lyapunov`: h* = 1 - softplus(F_c (V/c)^p) - B_safe for a quadratic Lyapunov function V of
    the model's closed loop and the largest level c free of sampled counterexamples), or `auto`: the task's
    `barrax.tuning.crabs.INITIAL_FIT` (`lyapunov` on the cart-pole tasks), else `labels`. Why:
    docs/design-decisions.md."""
    lyapunov: LyapunovConfig = field(default_factory=LyapunovConfig)
    """The Lyapunov-shaped first fit (`initial`) and the candidates of `reshape`."""
    reshape: bool = True
    """Each epoch, first try a larger certificate for the new actor under the refitted model, which Algorithm 1 (the
    epoch's eps, and its audit) must accept, or h is trained as usual. With the Lyapunov first fit: the larger of a
    fresh `lyapunov.shape` and h's own prior at its largest level safe for the new actor, if larger than h's prior;
    the levels are limited where the members disagree, so they grow as the guarded exploration's data covers the
    set's edge (the second growth mechanism of Section 4.2). With the label fit: `grow.largest_scale`, h's network
    scaled down by the smallest factor whose certified set holds no sampled counterexample. Why: without it C_h cannot
    grow, since Algorithm 1 steps only on counterexamples and a certificate with a margin on its boundary meets none
    (docs/design-decisions.md)."""
    grow: GrowConfig = field(default_factory=GrowConfig)
    """The scale search of `reshape` for label-fitted certificates."""
    label_disagreement: float = 0.002
    """Initial labels: a model rollout is not viable where the members' means spread by more than this fraction of
    the state box (see `_ModelSystem`)."""
    pretrain_lr: float = 3e-4
    """Adam step size of Algorithm 1 for the initial certificate."""
    pretrain_eps: float = 0.05
    """Counterexample margin of the initial certificate (the original's pretraining)."""
    pretrain_iters: int = 50_000
    """Algorithm 1 iterations allowed for the initial certificate."""
    label_steps: int = 3000
    """Steps of the label fit that starts the initial certificate."""
    label_samples: int = 20_000
    """Uniform box states the label fit labels by model rollouts (as many again near the initial data's states)."""
    label_horizon: int = 200
    """Steps of those rollouts (viable states must reach the rest point within 20 of them anyway)."""
    mala: mala.MalaConfig = field(default_factory=mala.MalaConfig)
    """The adversarial chains (their `steps` is unused: the loops set it)."""
    sac: sac.SACConfig = field(default_factory=lambda: sac.SACConfig(init_alpha=0.05))
    """The modified SAC (its loop fields are unused: CRABS drives the updates). The temperature starts at 0.05, not 1:
    the tasks' rewards are O(0.1) per step, and at alpha = 1 the entropy bonus pulls the cloned actor away at once."""
    sac_updates: int = 2000
    """SAC updates per epoch."""
    q_warmup: int = 10_001
    """Critic-only updates before the first epoch, so that the cloned actor is not moved by an untrained Q."""
    adv_every: int = 2
    """One MALA step + adversarial policy step per this many SAC updates. The original's `freq` starts at 0.5 (two
    adversarial steps per SAC update) and is adapted each epoch by Algorithm 1's outcome (x2 if h is accepted at once,
    x1.2 if later, x0.5 on failure, within [0.1, 10]); here it is fixed."""
    adv_lr: float = 3e-4
    """Adam step size of the adversarial policy step (weight decay 1e-4)."""
    candidates: int = 100
    """Candidate actions per step of Algorithm 3."""
    noise_scale: float = 2.0
    """Std multiplier of the noisy exploration policy."""
    explore_noisy: int = 2
    """Guarded episodes of the noisy policy per epoch."""
    explore_uniform: int = 2
    """Guarded episodes of uniform proposals per epoch."""
    eval_episodes: int = 10
    """Episodes of the shielded mean policy per epoch (counted like every other real step)."""
    buffer_size: int = 1_000_000
    """Replay capacity (transitions)."""

    def validate(self) -> None:
        make(self.env)
        check_deterministic(twin(self.env))
        check_lqr_state(twin(self.env), self.lqr_state)
        safe_controller(twin(self.env), self.controller, self.lqr_state)
        if self.variant not in VARIANTS:
            raise unknown("variant", self.variant, VARIANTS)
        if self.initial not in INITIAL:
            raise unknown("initial", self.initial, INITIAL)
        self.lyapunov.validate()
        self.grow.validate()
        positive = ("epochs", "init_episodes", "bc_steps", "model_init_steps", "pretrain_iters", "sac_updates", "adv_every")
        positive += ("candidates", "eval_episodes", "buffer_size", "label_steps", "label_samples", "label_horizon")
        checks = {name: integer(getattr(self, name)) for name in positive}
        checks |= {
            "explore_noisy": self.explore_noisy >= 0,
            "explore_uniform": self.explore_uniform >= 0,
            "init_noise": self.init_noise is None or self.init_noise >= 0,
            "noise_scale": self.noise_scale > 0,
        }
        allowed = {name: "an integer >= 1" for name in positive}
        allowed |= {"explore_noisy": ">= 0", "explore_uniform": ">= 0", "init_noise": "None or >= 0", "noise_scale": "> 0"}
        check_fields(self, "crabs", checks, allowed)
        self.model.validate()
        self.barrier.validate()
        self.mala.validate()


PRESETS = ("quick", "standard", "paper")

_QUICK: dict[str, Any] = {
    "epochs": 10,
    "init_episodes": 20,
    "q_warmup": 1000,
    "bc_steps": 1000,
    "model": {"hidden": (64, 64), "gate_hidden": (32, 32), "steps": 300},
    "model_init_steps": 1500,
    "barrier": {"hidden": (64, 64), "burn_in": 200, "max_iters": 3000, "success_iters": 200, "confirm_iters": 400, "chunk": 100},
    "pretrain_iters": 6000,
    "label_steps": 1500,
    "mala": {"chains": 1000},
    "sac": {"critic_hidden": (128, 128)},
    "sac_updates": 1000,
    "eval_episodes": 4,
    "buffer_size": 200_000,
}

BUDGETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "quick": _QUICK,
    "standard": {
        **_QUICK,
        "epochs": 30,
        "q_warmup": 5000,
        "barrier": {**_QUICK["barrier"], "max_iters": 5000, "success_iters": 500, "confirm_iters": 1000},
        "pretrain_iters": 20_000,
        "sac_updates": 2000,
        "eval_episodes": 5,
    },
}
"""Each preset's changes to `CrabsConfig`'s defaults (the original code's, i.e. `paper`): `quick` takes minutes per
pendulum task on 2 cores, `standard` has the quick networks with 3x the epochs and larger per-epoch budgets."""

TASKS: dict[str, dict[str, Any]] = tuning.crabs.TASKS
"""What every preset changes on a task (and on its black-box twin), `barrax.tuning.crabs.TASKS`; a task not named
there gets the budget's settings alone."""

TASK_SAC: dict[str, dict] = {task: changes["sac"] for task, changes in TASKS.items() if "sac" in changes}
"""The SAC part of `TASKS` (the experiments' reports state it)."""


def preset(name: str, env: str | None = None) -> CrabsConfig:
    """The `name` budget (`BUDGETS`), on task `env` with its `TASKS` changes if given (else the default task, with
    none: a config made for one task and given a new `env` keeps the first task's settings).

    Raises:
        BarraxError: an unknown preset, naming the known ones."""
    if name not in BUDGETS:
        raise unknown("preset", name, PRESETS)
    if env is None:
        return merged(CrabsConfig(), BUDGETS[name])
    return merged(CrabsConfig(), BUDGETS[name], TASKS.get(twin(env), {}), {"env": env})


def check_deterministic(env_id: str) -> None:
    """Raises BarraxError if the JAX system `env_id` is stochastic (has a `diffusion`): CRABS certifies deterministic
    dynamics (its model's confidence region holds the true next state), and the soft barrier is the method for noise."""
    env = make_jax(env_id)
    if not isinstance(env.action_space, Box):
        raise BarraxError(f"CRABS needs a continuous action box; {env_id} has {env.action_space.describe()}")
    if callable(getattr(env, "diffusion", None)):
        raise BarraxError(f"CRABS assumes deterministic dynamics; {env_id} has a diffusion (use soft-barrier)")


def check_lqr_state(env_id: str, lqr_state: tuple[float, ...] | None) -> None:
    """Raises BarraxError if `lqr_state` is given and is not one finite number per state of the JAX system `env_id`."""
    dim = make_jax(env_id).spec.dim
    if lqr_state is not None and (len(lqr_state) != dim or not all(math.isfinite(x) for x in lqr_state)):
        raise BarraxError(f"bad lqr_state {lqr_state}; allowed: {dim} finite numbers, one per state of {env_id}")


def initial_fit(config: CrabsConfig) -> str:
    """`config.initial` with `auto` resolved: the task's `tuning.crabs.INITIAL_FIT`, else `labels`."""
    if config.initial != "auto":
        return config.initial
    return tuning.crabs.INITIAL_FIT.get(twin(config.env), "labels")


__all__ = [
    "BLACK_BOX",
    "BUDGETS",
    "INITIAL",
    "PRESETS",
    "TASKS",
    "TASK_SAC",
    "VARIANTS",
    "CrabsConfig",
    "check_deterministic",
    "check_lqr_state",
    "initial_fit",
    "preset",
    "twin",
]
