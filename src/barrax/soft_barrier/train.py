"""Algorithm 1 of Wang et al. (ICML'23): safe RL with a generative-model-based soft barrier, and the final safety
evaluation of Table 1.

Each of `iterations` iterations (Algorithm 1, lines 2-7):
1. `real_episodes` trajectories of the current policy on the **true** stochastic system (Gaussian action noise of
   `action_noise` x the action half-range, ours: a deterministic policy alone gives the model no action contrast);
   every real step and every trajectory that enters S_u is counted;
2. the neural SDE refitted on all real transitions so far (Eq. 3; `models.neural_sde.fit`, warm-started);
3. the soft barrier refitted on the model under the current policy (Eq. 4; `fit_barrier`, warm-started);
4. `policy_steps` Adam steps on the policy, back-propagating -(J_hat / T) + lambda eta(theta)^2 through
   `policy_rollouts` model rollouts (Eq. 5 and Definition 1), where eta(theta) = max_i max_t -log(1 - B(s_hat^i(t)))
   is a sampled, differentiable version of the quantity the practical bound reports (Remark 2, max B over the model
   trajectories): -log(1 - B) = softplus(logit) >= B, equal to B to first order where B is small, and unlike B it
   does not saturate (no vanishing gradient) where model trajectories cross S_u (ours; the paper gives no form).
   The max over rollouts (`eta_over="max"`; "mean" averages them) is what the bound sees: one rare trajectory near
   S_u sets it (docs/design-decisions.md).
   The barrier of this loop is fitted against S_u + `loop_margin` (ours), so that the policy keeps clear of the set
   that Remark 2 will enlarge by the model error.
   J_hat is divided by the horizon T so that lambda has one scale on every system (lambda T multiplies eta^2
   against Eq. 5's J_hat).
   lambda = 0 is the pipeline without the barrier term (Table 1's reference row); the barrier is still fitted.
One iteration (1-4) is one jitted body vmapped over seeds (`train_seeds`; `train` is one seed), with the real
transitions in a fixed-capacity device buffer per seed.

Then (`evaluate_final`): `final_episodes` more real trajectories of the final policy refit the model, a fresh barrier
is fitted for it on S_u (`bound_barrier` config), Theorem 1's eta* is estimated on the model (`eta_star`), Remark 2's
practical bound is computed with model and system paired by common random numbers (`practical_bound`, a fresh
barrier on S_u + Delta; its 500 system trajectories are real steps and are counted), and the empirical safe rate
s_e and the return J(pi) are measured over `eval_episodes` (500) fresh initial states on the true stochastic system.

Policies (`Policy`) are `clip(nominal(s) + K s + MLP(box-scaled s))` to the action box. Algorithm 1 takes an initial
policy as input; ours per system (`INITIAL_POLICIES`): the code's initial linear gains on sde2d and cartpole-sde
(`K` trained, no MLP, as the code's linear `Controller`), and on the 13-D systems a hand-written PD controller
(`nominal`, fixed) plus a zero-initialised MLP residual that is trained (the code warm-starts from unpublished
pre-trained checkpoints instead). Every jitted body compiles once per config and number of seeds: iterations
reuse it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import tuning
from .._config import check_fields, merged
from .._errors import BarraxError, unknown
from .._imports import IMPORT_PATH, import_callable, is_import_path
from ..checkpoints import Checkpointing
from ..data import replay
from ..envs import Box, SafeEnv, make_jax
from ..loop import run_chunks
from ..models import neural_sde as nsde
from ..nn import ACTIVATIONS, MLP
from . import barrier as _barrier
from . import bound as _bound
from .barrier import BarrierConfig, SoftBarrier, fit_barrier
from .bound import PracticalBound, eta_star, paired_deviation, practical_bound

_TRACES: list[str] = []  # appended each time a jitted body of this module is traced (tests check "compile once")


# --- initial policies ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InitialPolicy:
    """Algorithm 1's input policy for one system."""

    gain: tuple[float, ...]
    """Initial K (row-major, act_dim x state dim), or () for K = 0 and not trained."""
    nominal: str
    """A fixed feedback added to the output (`nominal_feedback`)."""
    hidden: tuple[int, ...]
    """Hidden widths of the MLP residual (zero last layer), () for none."""


INITIAL_POLICIES = {env: InitialPolicy(**c) for env, c in tuning.soft_barrier.INITIAL_POLICIES.items()}
"""The shipped systems' input policies (`barrax.tuning.soft_barrier`)."""
GENERIC_INITIAL = InitialPolicy(**tuning.soft_barrier.GENERIC_INITIAL)


def nominal_feedback(name: str) -> Callable | None:
    """The fixed feedback `name` names: `none`, a shipped one (`tuning.soft_barrier.NOMINALS`) or an import path.

    Raises:
        BarraxError: an unknown name, or an import path that does not import or is not callable."""
    if name == "none":
        return None
    if name in tuning.soft_barrier.NOMINALS:
        return tuning.soft_barrier.NOMINALS[name]
    if is_import_path(name):
        return import_callable(name, "nominal")
    raise unknown("nominal", name, ["none", *tuning.soft_barrier.NOMINALS, IMPORT_PATH])


class Policy(eqx.Module):
    """a = clip(nominal(s) + K s + MLP((s - centre) * scale), low, high) on one unbatched state."""

    gain: jax.Array | None
    mlp: MLP | None
    centre: jax.Array
    scale: jax.Array
    low: jax.Array
    high: jax.Array
    nominal: str = eqx.field(static=True)

    def __call__(self, s: jax.Array) -> jax.Array:
        s = jnp.asarray(s, jnp.float32)
        a = jnp.zeros_like(self.low)
        fn = nominal_feedback(self.nominal)
        if fn is not None:
            a = a + fn(s)
        if self.gain is not None:
            a = a + self.gain @ s
        if self.mlp is not None:
            a = a + self.mlp((s - jax.lax.stop_gradient(self.centre)) * jax.lax.stop_gradient(self.scale))
        return jnp.clip(a, jax.lax.stop_gradient(self.low), jax.lax.stop_gradient(self.high))


def init_policy(key: jax.Array, env: SafeEnv, activation: str = "relu", nominal: str = "auto") -> Policy:
    """The system's initial policy (`INITIAL_POLICIES`, else `GENERIC_INITIAL`), with the feedback `nominal` unless
    `auto` (the system's own); the MLP residual's last layer is zero.

    Raises:
        BarraxError: the system's actions are not a `Box`."""
    ip = INITIAL_POLICIES.get(env.id, GENERIC_INITIAL)
    ip = ip if nominal == "auto" else dataclasses.replace(ip, nominal=nominal)
    if not isinstance(env.action_space, Box):
        raise BarraxError(f"the soft barrier needs a continuous action box; {env.id} has {env.action_space.describe()}")
    d, m = env.spec.dim, int(np.prod(env.action_space.shape))
    gain = jnp.asarray(ip.gain, jnp.float32).reshape(m, d) if ip.gain else None
    mlp = None
    if ip.hidden:
        mlp = MLP(d, m, ip.hidden, activation, key=key)
        last = mlp.layers[-1]
        assert last.bias is not None  # barrax.nn.MLP's layers have biases
        mlp = eqx.tree_at(lambda x: (x.layers[-1].weight, x.layers[-1].bias), mlp, (last.weight * 0, last.bias * 0))
    low, high = (jnp.asarray(x, jnp.float32) for x in (env.spec.box_low, env.spec.box_high))
    a_low, a_high = (jnp.asarray(x, jnp.float32).reshape(m) for x in (env.action_space.low, env.action_space.high))
    return Policy(gain, mlp, (low + high) / 2, 2 / (high - low), a_low, a_high, ip.nominal)


# --- config ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SoftBarrierConfig:
    """Algorithm 1 on one system. "paper" = the paper gives it, "code" = the original code, "ours" otherwise."""

    env: str = tuning.soft_barrier.DEFAULT_ENV
    """The system: a stochastic JAX system (a diffusion; Euler-Maruyama steps) with a `Box` action space (shipped:
    sde2d, cartpole-sde, rocket, uav; or a user's own, with the generic settings of `barrax.tuning.soft_barrier`)."""
    nominal: str = "auto"
    """A fixed feedback s -> action added to the policy's output: `auto` (the shipped system's, e.g. the rocket's PD;
    none elsewhere), `none`, or an import path `module:attr` / `path/to/file.py:attr` naming a JAX function."""
    iterations: int = 10
    """N of Algorithm 1: outer iterations (ours; the code runs 100-500 outer epochs)."""
    real_episodes: int = 16
    """Trajectories on the true system per iteration, Algorithm 1 line 3 (ours)."""
    action_noise: float = 0.1
    """Gaussian action noise of those trajectories, as a fraction of the action half-range (ours; 0 = the paper)."""
    lam: float = 1.0
    """lambda of Definition 1, on eta^2 against J_hat / T; 0 = no barrier term (Table 1's reference row) (ours)."""
    eta_over: str = "mean"
    """How eta(theta) reduces the rollouts' max_t -log(1 - B): "mean" over them, or "max", as Remark 2's bound takes
    the max over trajectories (a rare trajectory near S_u sets the bound) (ours, both; per system in `PER_SYSTEM`)."""
    gamma: float = 1.0
    """Discount of Eq. 5 (the paper gives none; 1 matches Table 1's undiscounted J)."""
    policy_steps: int = 50
    """Adam steps on the policy per iteration (ours)."""
    policy_rollouts: int = 64
    """N of Eq. 5: model rollouts per policy step (ours)."""
    policy_lr: float = 3e-3
    """Adam step size of the policy (code: 1e-4 on the UAV's MLP; ours)."""
    policy_clip: float = 1.0
    """Global gradient-norm clip of the policy update (ours; model rollouts can be stiff)."""
    policy_activation: str = "relu"
    """Hidden activation of the MLP residual (code: ReLU)."""
    model: nsde.NeuralSDEConfig = field(default_factory=nsde.NeuralSDEConfig)
    """The neural SDE and its per-iteration fit (`steps` Adam steps per iteration; dt must be the system's)."""
    barrier: BarrierConfig = field(default_factory=lambda: _barrier.PRESETS["quick"])
    """The soft barrier and its per-iteration fit (warm-started every iteration)."""
    loop_margin: float = 0.0
    """The loop's barrier (and so the policy's eta) is fitted against S_u + loop_margin (Minkowski, in the units of
    the coordinates S_u depends on) instead of S_u (ours; 0 = the paper). Remark 2 later enlarges S_u by the
    measured model error Delta: a policy trained against S_u alone may pass within Delta of it, and then the
    enlarged set meets its trajectories and the bound collapses."""
    final_episodes: int = 64
    """Real trajectories of the final policy that the final model refit uses (ours; counted)."""
    final_model_steps: int = 2000
    """Adam steps of that final model refit (ours)."""
    bound_barrier: BarrierConfig = field(default_factory=lambda: dataclasses.replace(_barrier.PRESETS["quick"], steps=2000))
    """The final evaluation's Remark 2 barrier, fitted fresh on S_u + Delta."""
    bound_trajectories: int = 500
    """Paired model / system trajectories of Remark 2 (Table 1: 500; their system steps are counted)."""
    eval_episodes: int = 500
    """Episodes from S_0 on the true system for s_e and J(pi) (Table 1: 500)."""

    def validate(self) -> None:
        """Raise `BarraxError` naming the first bad value and what is allowed."""
        env = make_jax(self.env)
        if not isinstance(env.action_space, Box):
            raise BarraxError(f"the soft barrier needs a continuous action box; {self.env} has {env.action_space.describe()}")
        if not callable(getattr(env, "step_with_noise", None)):
            raise BarraxError(
                f"the soft barrier needs a stochastic system (a SafeEnv with a diffusion, e.g. from_function(..., "
                f"diffusion=...)); {self.env} is deterministic (for it: crabs or svf)"
            )
        if self.nominal != "auto":
            nominal_feedback(self.nominal)

        def pos_int(x):
            return isinstance(x, int) and not isinstance(x, bool) and x >= 1

        def number(x):
            return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

        checks = {
            "iterations": (pos_int(self.iterations), "an integer >= 1"),
            "real_episodes": (pos_int(self.real_episodes), "an integer >= 1"),
            "action_noise": (number(self.action_noise) and self.action_noise >= 0, "a finite number >= 0"),
            "lam": (number(self.lam) and self.lam >= 0, "a finite number >= 0 (0: no barrier term)"),
            "eta_over": (self.eta_over in ETA_REDUCTIONS, ", ".join(ETA_REDUCTIONS)),
            "gamma": (number(self.gamma) and 0 < self.gamma <= 1, "a number in (0, 1]"),
            "policy_steps": (pos_int(self.policy_steps), "an integer >= 1"),
            "policy_rollouts": (pos_int(self.policy_rollouts), "an integer >= 1"),
            "policy_lr": (number(self.policy_lr) and self.policy_lr > 0, "a finite number > 0"),
            "policy_clip": (number(self.policy_clip) and self.policy_clip > 0, "a finite number > 0"),
            "policy_activation": (self.policy_activation in ACTIVATIONS, ", ".join(sorted(ACTIVATIONS))),
            "loop_margin": (number(self.loop_margin) and self.loop_margin >= 0, "a finite number >= 0"),
            "final_episodes": (pos_int(self.final_episodes), "an integer >= 1"),
            "final_model_steps": (pos_int(self.final_model_steps), "an integer >= 1"),
            "bound_trajectories": (pos_int(self.bound_trajectories), "an integer >= 1"),
            "eval_episodes": (pos_int(self.eval_episodes), "an integer >= 1"),
        }
        check_fields(self, "soft-barrier", {n: ok for n, (ok, _) in checks.items()}, {n: a for n, (_, a) in checks.items()})
        self.model.validate()
        self.barrier.validate()
        self.bound_barrier.validate()
        dt = make_jax(self.env).spec.dt
        if not math.isclose(self.model.dt, dt, rel_tol=1e-9):
            raise BarraxError(f"bad soft-barrier config value model.dt={self.model.dt!r}; allowed: {dt:g} ({self.env}'s dt)")


ETA_REDUCTIONS = ("max", "mean")
_HINGE_LOOP = {"decrease_form": "hinge", "decrease_weight": 20.0, "init_weight": 10.0, "unsafe_weight": 10.0, "unsafe_batch": 256}
"""The loop barrier's fit in every preset: a per-state supermartingale hinge (ours, not Eq. 4's plain mean)."""
_HINGE_BOUND = {"decrease_form": "hinge", "decrease_weight": 100.0}
"""The Remark 2 barrier's fit in every preset (fresh, with Eq. 4's unit S_0 and S_u weights)."""


def _whole(config) -> dict[str, Any]:
    """Every field of `config` as changes: another module's preset in full, whatever default it is applied to."""
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}


_PAPER_BARRIER = _whole(_barrier.PRESETS["paper"])

BUDGETS: dict[str, dict[str, Any]] = {
    "quick": {
        "iterations": 8,
        "policy_steps": 40,
        "policy_rollouts": 32,
        "model": {"steps": 600},
        "barrier": {"steps": 300, "rollouts": 32, **_HINGE_LOOP},
        "final_model_steps": 1000,
        "bound_barrier": {"steps": 3000, "rollouts": 64, **_HINGE_BOUND},
    },
    "standard": {
        "iterations": 30,
        "real_episodes": 32,
        "policy_steps": 100,
        "model": {"steps": 1000},
        "barrier": {"hidden": (64, 64), "steps": 600, "rollouts": 64, **_HINGE_LOOP},
        "final_model_steps": 4000,
        "bound_barrier": {"hidden": (64, 64), "steps": 6000, "rollouts": 128, **_HINGE_BOUND},
    },
    "paper": {
        "iterations": 100,
        "real_episodes": 32,
        "policy_steps": 150,
        "policy_rollouts": 256,
        "policy_lr": 1e-3,
        "model": _whole(nsde.PRESETS["paper"]),
        "barrier": {**_PAPER_BARRIER, **_HINGE_LOOP},
        "final_model_steps": 10000,
        "bound_barrier": {**_PAPER_BARRIER, "steps": 10000, **_HINGE_BOUND},
    },
}
"""Each preset's changes to `SoftBarrierConfig`'s defaults (whose model and barriers are the quick ones): `quick`
takes minutes per system on 2 cores (tests, demo, `softbarrier-table1 --preset quick`), `standard` about 4x quick's
iterations and steps (tens of minutes per system), `paper` the code's sizes where it gives them (the neural SDE's
and the barrier's `paper` presets, 100 iterations; hours per system)."""

PRESET_NAMES = tuple(BUDGETS)

PER_SYSTEM: dict[str, dict[str, Any]] = tuning.soft_barrier.PER_SYSTEM
"""What every preset changes on a system (`barrax.tuning.soft_barrier`; `GENERIC` for a system not named there)."""
QUICK_PER_SYSTEM: dict[str, dict[str, Any]] = tuning.soft_barrier.QUICK_PER_SYSTEM
"""What the `quick` preset also changes on a system (`GENERIC_QUICK` for a system not named there)."""

# `PER_SYSTEM` by field (the experiments' reports state them)
LAMBDAS = {env: changes["lam"] for env, changes in PER_SYSTEM.items()}
LOOP_MARGINS = {env: changes["loop_margin"] for env, changes in PER_SYSTEM.items()}
ETA_OVER = {env: changes["eta_over"] for env, changes in PER_SYSTEM.items()}
MODEL_FLOORS = {env: changes["model"]["diffusion_floor"] for env, changes in PER_SYSTEM.items()}


def preset(name: str = "quick", env: str = tuning.soft_barrier.DEFAULT_ENV, **overrides: Any) -> SoftBarrierConfig:
    """The `name` budget (`BUDGETS`) on `env` with its `PER_SYSTEM` (and for `quick` its `QUICK_PER_SYSTEM`)
    changes, or the generic ones for a system not named there (`barrax.tuning.soft_barrier`), and the system's dt,
    then top-level fields replaced by `overrides`, validated.

    Raises:
        BarraxError: an unknown preset or system, naming the known ones; an unknown field; a bad value."""
    if name not in BUDGETS:
        raise unknown("soft-barrier preset", name, PRESET_NAMES)
    quick = tuning.soft_barrier.QUICK_PER_SYSTEM.get(env, tuning.soft_barrier.GENERIC_QUICK)
    on_budget = quick if name == "quick" else {}
    system = {"env": env, "model": {"dt": float(make_jax(env).spec.dt)}}
    per_system = tuning.soft_barrier.PER_SYSTEM.get(env, tuning.soft_barrier.GENERIC)
    cfg = merged(SoftBarrierConfig(), BUDGETS[name], per_system, on_budget, system)
    try:
        cfg = dataclasses.replace(cfg, **overrides)
    except TypeError as e:
        raise BarraxError(f"bad soft-barrier config override: {e}") from None
    cfg.validate()
    return cfg


# --- real trajectories -----------------------------------------------------------------------------------------


@eqx.filter_jit
def real_episodes(env: SafeEnv, policy: Policy, key: jax.Array, n: int, noise: float | jax.Array):
    """n episodes of `policy` (+ Gaussian action noise `noise` x the half-range) on the true system from S_0.

    Returns per episode (n, T, ...): `obs`, `action`, `next_obs`, `alive` (the step was taken: the episode had not
    ended), `reward`, and per episode `unsafe` (entered S_u) and `ret` (return until done). Episodes end at S_u.
    """
    _TRACES.append("real_episodes")
    horizon = env.spec.horizon
    half = (policy.high - policy.low) / 2

    def episode(k):
        k0, k1 = jax.random.split(k)

        def body(carry, kt):
            state, alive = carry
            k_noise, k_step = jax.random.split(kt)
            a = policy(state.s) + noise * half * jax.random.normal(k_noise, half.shape)
            a = jnp.clip(a, policy.low, policy.high)
            nxt, r, done, info = env.step(k_step, state, a)
            out = {"obs": state.s, "action": a, "next_obs": nxt.s, "alive": alive, "reward": r, "hit": alive & info["unsafe"]}
            return (nxt, alive & ~done), out

        _, out = jax.lax.scan(body, (env.reset(k0), jnp.bool_(True)), jax.random.split(k1, horizon))
        out["unsafe"] = jnp.any(out.pop("hit"))
        out["ret"] = jnp.sum(jnp.where(out["alive"], out["reward"], 0.0))
        return out

    return jax.vmap(episode)(jax.random.split(key, n))


class Buffer:
    """A fixed-capacity host buffer of real transitions (so the model fit compiles once)."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.data = {
            "obs": np.zeros((capacity, obs_dim), np.float32),
            "action": np.zeros((capacity, act_dim), np.float32),
            "next_obs": np.zeros((capacity, obs_dim), np.float32),
        }
        self.size = 0

    def add(self, episodes: dict) -> int:
        """Append the taken steps of `episodes`; returns how many."""
        mask = np.asarray(episodes["alive"]).reshape(-1)
        n = int(mask.sum())
        if self.size + n > self.data["obs"].shape[0]:
            raise BarraxError(f"the transition buffer (capacity {self.data['obs'].shape[0]}) is full")
        for k in self.data:
            x = np.asarray(episodes[k]).reshape(mask.shape[0], -1)
            self.data[k][self.size : self.size + n] = x[mask]
        self.size += n
        return n

    def jax(self):
        return {k: jnp.asarray(v) for k, v in self.data.items()}, self.size


# --- the policy update (Eq. 5 + lambda eta^2) ------------------------------------------------------------------


def _policy_objective(policy, model, B, env, key, cfg, lam=None):
    spec = env.spec
    k0, k1 = jax.random.split(key)
    s0 = jax.vmap(spec.sample_initial)(jax.random.split(k0, cfg.policy_rollouts)).astype(jnp.float32)

    def one(k, s):
        def body(x, kt):
            a = policy(x)
            nxt = model.step(kt, x, a)
            return nxt, (x, a, nxt)

        _, (xs, acts, nxts) = jax.lax.scan(body, s, jax.random.split(k, spec.horizon))
        rewards = jax.vmap(env.reward)(xs, acts, nxts)
        discount = cfg.gamma ** jnp.arange(spec.horizon, dtype=jnp.float32)
        b_max = jnp.max(jax.nn.softplus(jax.vmap(B.logit)(jnp.concatenate([s[None], nxts]))))
        return jnp.sum(discount * rewards), b_max

    j_hat, b_max = jax.vmap(one)(jax.random.split(k1, cfg.policy_rollouts), s0)
    j_hat, eta = jnp.mean(j_hat), (jnp.max(b_max) if cfg.eta_over == "max" else jnp.mean(b_max))
    loss = -j_hat / spec.horizon + (cfg.lam if lam is None else lam) * eta**2
    return loss, {"j_hat": j_hat, "eta": eta, "policy_loss": loss}


def transition(model: nsde.NeuralSDE) -> nsde.GaussianTransition:
    """The model as Algorithm 1 rolls it out: the discrete-time SDE of Eq. 2 (`GaussianTransition`)."""
    return nsde.GaussianTransition(model)


def _policy_optimizer(cfg: SoftBarrierConfig):
    return optax.apply_if_finite(optax.chain(optax.clip_by_global_norm(cfg.policy_clip), optax.adam(cfg.policy_lr)), 5)


@eqx.filter_jit
def policy_update(
    policy: Policy, opt_state, model, B, env: SafeEnv, key: jax.Array, cfg: SoftBarrierConfig, lam: jax.Array | None = None
):
    """`cfg.policy_steps` Adam steps on -(J_hat / T) + lambda eta^2 through the model (one `lax.scan`); lambda is
    `lam` if given (traced: other values do not recompile), else `cfg.lam`."""
    _TRACES.append("policy_update")
    params, static = eqx.partition(policy, eqx.is_inexact_array)
    opt = _policy_optimizer(cfg)

    def loss_fn(p, k):
        return _policy_objective(eqx.combine(p, static), model, B, env, k, cfg, lam)

    def body(carry, k):
        p, o = carry
        grads, terms = jax.grad(loss_fn, has_aux=True)(p, k)
        grads = _only_trainable(grads)
        updates, o = opt.update(grads, o, p)
        return (optax.apply_updates(p, updates), o), terms

    (params, opt_state), terms = jax.lax.scan(body, (params, opt_state), jax.random.split(key, cfg.policy_steps))
    return eqx.combine(params, static), opt_state, terms


def _only_trainable(grads: Policy) -> Policy:
    """Zero the gradient of the fixed arrays (state and action scaling)."""
    zero = jax.tree.map(jnp.zeros_like, (grads.centre, grads.scale, grads.low, grads.high))
    return eqx.tree_at(lambda g: (g.centre, g.scale, g.low, g.high), grads, zero)


def init_policy_optimizer(policy: Policy, cfg: SoftBarrierConfig):
    """The policy's optimiser state."""
    return _policy_optimizer(cfg).init(eqx.filter(policy, eqx.is_inexact_array))


# --- barrier diagnostics (Figs. 4-7) -----------------------------------------------------------------------------


@eqx.filter_jit
def barrier_diagnostics(B, model, policy, env: SafeEnv, key: jax.Array, n: int = 512):
    """max B on n S_0 draws, min B on the S_u states among 16 n state-box draws (grafted onto model-rollout states
    when the unsafe coordinates are known, see `practical_bound`), and the supermartingale term
    mean(E[B(s')] - B(s)) (8 model draws per state) on model-rollout states outside S_u."""
    _TRACES.append("diagnostics")
    spec = env.spec
    k0, k1, k2, k3 = jax.random.split(key, 4)
    s_init = jax.vmap(spec.sample_initial)(jax.random.split(k0, n)).astype(jnp.float32)
    box = spec.sample_box(k1, 16 * n)
    states = _barrier._rollouts(model, policy, s_init[:64], k2, spec.horizon).reshape(-1, spec.dim)
    coords = spec.unsafe_coords
    if coords is not None:  # S_u at the rollouts' other coordinates, as practical_bound's c
        idx = jnp.asarray(coords)
        hosts = states[jax.random.randint(jax.random.fold_in(k1, 1), (box.shape[0],), 0, states.shape[0])]
        box = hosts.at[:, idx].set(box[:, idx])
    unsafe = jax.vmap(spec.is_unsafe)(box)
    b_box = jax.vmap(B)(box)
    keep = ~jax.vmap(spec.is_unsafe)(states)
    nxt = jnp.mean(_barrier._next_state_values(B, model, policy, states, k3, 8), axis=1)
    dec = jnp.sum(jnp.where(keep, nxt - jax.vmap(B)(states), 0.0)) / jnp.maximum(jnp.sum(keep), 1)
    return {
        "b_init_max": jnp.max(jax.vmap(B)(s_init)),
        "b_unsafe_min": jnp.min(jnp.where(unsafe, b_box, jnp.inf)),
        "supermartingale": dec,
    }


# --- Algorithm 1 -------------------------------------------------------------------------------------------------


@dataclass
class SoftBarrierResult:
    """What `train` returns: the final networks, per-iteration metrics, the final evaluation and trajectories."""

    config: SoftBarrierConfig
    policy: Policy
    model: nsde.NeuralSDE
    barrier: SoftBarrier
    """The barrier fitted fresh for the final policy on S_u (`bound_barrier` config; eta*)."""
    bound_barrier: SoftBarrier
    """The barrier of Remark 2, retrained on S_u + Delta."""
    metrics: list[dict]
    evaluation: dict
    """What the run measured (`eval.json`): the same for the same config and seed, resumed or not."""
    system_trajectories: np.ndarray
    """A few paired system trajectories of the final policy (k, T + 1, d), for Fig. 3."""
    model_trajectories: np.ndarray
    """Their model twins (same initial states and Brownian increments)."""
    wall_time: float
    timing: dict = field(default_factory=dict)
    """Seconds: `train_time` (the vmapped loop, over every process that ran it, shared by the seeds), `eval_time`
    (this seed's final evaluation) and `wall_time` (this seed's share of both); kept out of `evaluation`, as they
    differ between identical runs."""


Progress = Callable[[int, int, dict | None], None]
"""`progress(i, n, row)`: i of n iterations done, with one seed's row of metrics (`row["seed"]`), or None for the
iterations restored from a checkpoint."""


def train(
    config: SoftBarrierConfig,
    seed: int = 0,
    progress: Progress | None = None,
    checkpointing: Checkpointing | None = None,
) -> SoftBarrierResult:
    """Algorithm 1 then the final evaluation (see the module docstring); `progress(i, n, row)` after each iteration.
    `checkpointing` as in `train_seeds`."""
    return train_seeds(config, (seed,), progress, checkpointing)[0]


def train_seeds(
    config: SoftBarrierConfig,
    seeds: Sequence[int],
    progress: Progress | None = None,
    checkpointing: Checkpointing | None = None,
) -> list[SoftBarrierResult]:
    """`train` for several seeds at once: Algorithm 1's iterations are vmapped over the seeds (one compiled body
    for all of them), the final evaluation runs per seed. Seed s gets the same keys as `train(config, s)`.

    Args:
        config: the run's config (validated here).
        seeds: the seeds, integers >= 0.
        progress: called after each iteration, once per seed (`Progress`).
        checkpointing: checkpoint the loop's whole state (every seed's networks, optimiser states, transition
            buffer and its size, keys and counts) and the iterations' metrics at its interval, one chunk being one
            iteration of Algorithm 1; with its `resume`, continue from the newest checkpoint, ending as the
            uninterrupted loop ends (`barrax.loop.run_chunks`).

    Returns:
        One `SoftBarrierResult` per seed, in order.

    Raises:
        BarraxError: an invalid config or seeds, a barrier pool too small for its batch, or a checkpoint that does
            not fit this config."""
    config.validate()
    seeds = tuple(seeds)
    if not seeds or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in seeds):
        raise BarraxError(f"seeds must be a non-empty sequence of integers >= 0, got {seeds!r}")
    start = time.perf_counter()
    env = make_jax(config.env)
    capacity = (config.iterations * config.real_episodes + config.final_episodes) * env.spec.horizon
    (carry, keys), chunks = _loop(config, seeds, env, capacity, start, progress, checkpointing)
    train_time = sum(float(m["iteration_time"]) for m in chunks)
    results = []
    for i in range(len(seeds)):
        rows = [_row(it + 1, m, i, config) for it, m in enumerate(chunks)]
        mine = jax.tree.map(lambda x, i=i: x[i] if eqx.is_array(x) else x, carry)
        results.append(_final(env, config, mine, keys[i], rows, capacity, train_time, len(seeds)))
    return results


def _loop(config, seeds, env, capacity, start, progress, checkpointing):
    """Algorithm 1's iterations for every seed with `run_chunks` (one chunk = one iteration); returns the final
    `(carry, keys)` and each iteration's host metrics (every seed's, with its times)."""
    state = _init_carry(jnp.asarray(seeds, jnp.uint32), env, config, capacity)
    spec = env.spec
    loop_unsafe = _bound.enlarged_unsafe(spec, config.loop_margin) if config.loop_margin > 0 else spec.is_unsafe
    # lambda is traced (the static config holds 0), so the lambda = 0 ablation shares the compiled iteration
    static, lam = dataclasses.replace(config, lam=0.0), jnp.float32(config.lam)
    clock = [start]
    fresh: dict[int, dict] = {}

    def step(st, _):
        carry, keys, out = _iteration(st[0], st[1], env, static, loop_unsafe, spec.unsafe_coords, lam)
        return (carry, keys), out

    def check(i, m):
        for j, seed in enumerate(seeds):
            where = f"seed {seed}, iteration {i + 1}: "
            _barrier.check_pool_sizes(int(m["unsafe_pool"][j]), int(m["decrease_pool"][j]), config.barrier, where)

    def timed(done, _, m):  # the times go in the row, so a resumed run's restored rows keep theirs
        now = time.perf_counter()
        m["iteration_time"], m["time"], clock[0] = now - clock[0], now - start, now
        fresh[done] = m

    def report(done, total):  # after each iteration, and once after a restore (those iterations have no row here)
        m = fresh.pop(done, None)
        if progress is None:
            return
        if m is None:
            progress(done, total, None)
            return
        for j, seed in enumerate(seeds):
            progress(done, total, {**_row(done, m, j, config), "seed": seed})

    return run_chunks(step, state, config.iterations, check=check, on_chunk=timed, progress=report, checkpoints=checkpointing)


def _row(iteration: int, m: dict, i: int, config: SoftBarrierConfig) -> dict:
    """Seed `i`'s metrics row of `iteration` (1-based) from that iteration's host metrics `m` (every seed's)."""
    return {
        "iteration": iteration,
        "real_steps": int(m["real_steps"][i]),
        "unsafe_trajectories": int(m["unsafe_trajectories"][i]),
        "real_episodes": iteration * config.real_episodes,
        **{k: float(m[k][i]) for k in _ROW_KEYS},
        "time": float(m["time"]),
        "iteration_time": float(m["iteration_time"]),
    }


def _final(env, config, carry, key, rows, capacity, train_time, n_seeds) -> SoftBarrierResult:
    """One seed's final evaluation (`evaluate_final`) from its loop state `carry` and key, as a `SoftBarrierResult`."""
    t0 = time.perf_counter()
    spec = env.spec
    buf = Buffer(capacity, spec.dim, int(np.prod(env.action_space.shape)))
    for k in buf.data:
        buf.data[k][:] = np.asarray(carry["buffer"][k])
    buf.size = int(carry["size"])
    counts = {k: rows[-1][k] for k in ("real_steps", "unsafe_trajectories", "real_episodes")}
    _, k_final = jax.random.split(key)
    evaluation, model, B, pb, paired = evaluate_final(
        env, carry["policy"], carry["model"], carry["m_opt"], carry["B"], buf, counts, k_final, config
    )
    evaluation["seeds_together"] = n_seeds
    eval_time = time.perf_counter() - t0
    # this seed's share: the loop's time split evenly, plus its own final evaluation (they sum to the total)
    timing = {"train_time": train_time, "eval_time": eval_time, "wall_time": train_time / n_seeds + eval_time}
    return SoftBarrierResult(
        config,
        carry["policy"],
        model,
        B,
        pb.barrier,
        rows,
        evaluation,
        paired[1][:16],
        paired[0][:16],
        timing["wall_time"],
        timing,
    )


# The per-iteration metrics of `train` (besides the counts and times).
_ROW_KEYS = (
    "train_unsafe_rate", "train_return", "model_nll", "barrier_loss", "barrier_init", "barrier_unsafe",
    "barrier_decrease", "b_init_max", "b_unsafe_min", "supermartingale", "j_hat", "eta",
)  # fmt: skip


def _init_carry(seeds, env, config, capacity):
    """The initial networks, optimiser states, an empty device transition buffer and zero counts of each seed, and
    its key (vmapped, not jitted: the networks' constructors check their shapes on concrete values)."""
    spec = env.spec
    d, m = spec.dim, int(np.prod(env.action_space.shape))

    def one(seed):
        k_pol, k_model, k_bar, key = jax.random.split(jax.random.key(seed), 4)
        policy = init_policy(k_pol, env, config.policy_activation, config.nominal)
        model = nsde.init(k_model, d, m, config.model)
        buffer = {k: jnp.zeros((capacity, n), jnp.float32) for k, n in (("obs", d), ("action", m), ("next_obs", d))}
        carry = {
            "policy": policy,
            "p_opt": init_policy_optimizer(policy, config),
            "model": model,
            "m_opt": nsde.init_optimizer(model, config.model),
            "B": _barrier.init(k_bar, spec, config.barrier),
            "buffer": buffer,
            "size": jnp.zeros((), jnp.int32),
            "unsafe_trajectories": jnp.zeros((), jnp.int32),
        }
        return carry, key

    return eqx.filter_vmap(one)(seeds)


@eqx.filter_jit
def _iteration(carry, keys, env, config, loop_unsafe, coords, lam):
    """Algorithm 1, lines 3-7, for every seed (vmapped): real episodes, model fit, barrier fit, policy update (with
    the traced `lam` for `config.lam`). The buffer holds every real step, so its size is the real steps so far."""
    _TRACES.append("iteration")
    spec = env.spec

    def one(c, key):
        key, k_real, k_fit, k_b, k_p, k_diag = jax.random.split(key, 6)
        eps = real_episodes(env, c["policy"], k_real, config.real_episodes, jnp.float32(config.action_noise))
        buffer, size = _buffer_add(c["buffer"], c["size"], eps)
        # nsde's jitted fit without `nsde.fit`'s run-time check of a traced size (a host callback, which keeps this
        # body out of the persistent compilation cache): 1 <= size <= capacity holds by construction, every
        # iteration adding 1 to real_episodes x horizon steps to a buffer sized for all of them
        model, m_opt, m_metrics = nsde.fit_unchecked(c["model"], c["m_opt"], buffer, size, k_fit, config.model)
        tm = transition(model)
        B, b_metrics = _barrier._fit_unchecked(c["B"], tm, c["policy"], loop_unsafe, spec, k_b, config.barrier, coords)
        policy, p_opt, p_terms = policy_update(c["policy"], c["p_opt"], tm, B, env, k_p, config, lam)
        diag = barrier_diagnostics(B, tm, policy, env, k_diag)
        unsafe = c["unsafe_trajectories"] + jnp.sum(eps["unsafe"], dtype=jnp.int32)
        out = {
            "real_steps": size,
            "unsafe_trajectories": unsafe,
            "train_unsafe_rate": jnp.mean(eps["unsafe"]),
            "train_return": jnp.mean(eps["ret"]),
            "model_nll": m_metrics["nll"],
            "barrier_loss": b_metrics["loss"][-1],
            "barrier_init": b_metrics["init"][-1],
            "barrier_unsafe": b_metrics["unsafe"][-1],
            "barrier_decrease": b_metrics["decrease"][-1],
            "unsafe_pool": b_metrics["unsafe_pool"],
            "decrease_pool": b_metrics["decrease_pool"],
            **diag,
            "j_hat": p_terms["j_hat"][-1],
            "eta": p_terms["eta"][-1],
        }
        new = {
            "policy": policy,
            "p_opt": p_opt,
            "model": model,
            "m_opt": m_opt,
            "B": B,
            "buffer": buffer,
            "size": size,
            "unsafe_trajectories": unsafe,
        }
        return new, key, out

    return eqx.filter_vmap(one)(carry, keys)


def _buffer_add(buffer, size, episodes):
    """Append the taken steps of `episodes` (n, T, ...) to the device buffer (in order, as `Buffer.add`), with
    `data.replay.add_where`; the capacity holds every real step of the run, so it never wraps."""
    mask = episodes["alive"].reshape(-1)
    rows = {k: episodes[k].reshape(mask.shape[0], -1) for k in buffer}
    new = replay.add_where(replay.Replay(buffer, size, size), rows, mask)
    return new.data, new.size


@eqx.filter_jit
def evaluate_policy(env: SafeEnv, policy, key: jax.Array, n: int):
    """Empirical safe rate s_e and the returns of n noise-free episodes of `policy` from S_0 on the true system."""
    eps = real_episodes(env, policy, key, n, jnp.float32(0.0))
    return 1.0 - jnp.mean(eps["unsafe"]), eps["ret"], jnp.sum(eps["alive"]), jnp.sum(eps["unsafe"])


def evaluate_final(env, policy, model, m_opt, B, buf, counts, key, config: SoftBarrierConfig):
    """The final policy's model refit, eta* (Theorem 1 on the model), Remark 2's bound and s_e, J on the system."""
    spec = env.spec
    k_data, k_fit, k_bar, k_eta, k_pb, k_eval, k_pair = jax.random.split(key, 7)
    eps = real_episodes(env, policy, k_data, config.final_episodes, jnp.float32(0.0))
    counts["real_steps"] += buf.add(eps)
    counts["unsafe_trajectories"] += int(np.sum(eps["unsafe"]))
    counts["real_episodes"] += config.final_episodes
    data, size = buf.jax()
    final_model_cfg = dataclasses.replace(config.model, steps=config.final_model_steps)
    model, m_opt, m_metrics = nsde.fit(model, m_opt, data, size, k_fit, final_model_cfg)
    tm = transition(model)
    # eta*'s barrier: fresh and fitted as long as Remark 2's (`bound_barrier`), not the loop's short warm refit: the
    # loop barrier, pushed off each iteration's trajectories, kept a supermartingale slack that made eta* = 1 on sde2d
    k_bar, k_init = jax.random.split(k_bar)
    B = _barrier.init(k_init, spec, config.bound_barrier)
    B, _ = fit_barrier(B, tm, policy, spec, k_bar, config.bound_barrier, unsafe_coords=spec.unsafe_coords)
    eta = _eta_star(B, tm, policy, spec, k_eta)
    pb: PracticalBound = practical_bound(
        tm, env, policy, spec, k_pb, config.bound_barrier, n_trajectories=config.bound_trajectories
    )
    counts["real_steps"] += config.bound_trajectories * spec.horizon  # the paired system trajectories
    counts["real_episodes"] += config.bound_trajectories
    s_e, returns, steps, unsafe = evaluate_policy(env, policy, k_eval, config.eval_episodes)
    counts["real_steps"] += int(steps)
    counts["unsafe_trajectories"] += int(unsafe)
    counts["real_episodes"] += config.eval_episodes
    s0 = jax.vmap(spec.sample_initial)(jax.random.split(k_pair, 16))
    _, model_traj, system_traj = paired_deviation(tm, env, policy, s0, k_pair, spec.horizon)
    returns = np.asarray(returns)
    evaluation = {
        "safe_rate": 1.0 - int(unsafe) / config.eval_episodes,  # exact (a float32 mean can give -5e-8 for 0)
        "eval_unsafe": int(unsafe),
        "eval_episodes": config.eval_episodes,
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "bound": pb.bound,
        "delta": pb.delta,
        "delta_state": pb.delta_state,
        "bound_b_max": pb.b_max,
        "bound_b_unsafe_min": pb.b_unsafe_min,
        "bound_b_unsafe_min_box": pb.b_unsafe_min_box,
        "bound_slack": pb.slack,
        "bound_slack_total": pb.slack_total,
        # Remark 2 without the slack term (the paper's 1 - max B, at level c): for comparison with the paper only
        "bound_no_slack": 1.0 - min(1.0, pb.b_max / pb.b_unsafe_min) if pb.b_unsafe_min > 0 else 0.0,
        "eta_star": float(eta.eta),
        "eta_b_init_max": float(eta.b_init_max),
        "eta_b_unsafe_min": float(eta.b_unsafe_min),
        "eta_slack": float(eta.slack),
        "final_model_nll": float(m_metrics["nll"]),
        **counts,
    }
    return evaluation, model, B, pb, (np.asarray(model_traj), np.asarray(system_traj))


def _eta_star(B, model, policy, spec, key):
    """Theorem 1 on the model from samples: 2000 S_0 draws; the S_u states among 65536 box draws, grafted onto
    model-rollout states when the unsafe coordinates are known (as `practical_bound`'s c); and the states of 64
    model rollouts outside S_u for the supermartingale slack (32 next-state draws each)."""
    k0, k1, k2, k3, k4 = jax.random.split(key, 5)
    s_init = jax.vmap(spec.sample_initial)(jax.random.split(k0, 2000)).astype(jnp.float32)
    states = _barrier.rollouts(model, policy, s_init[:64], k2, spec.horizon).reshape(-1, spec.dim)
    box = spec.sample_box(k1, 65536)
    coords = spec.unsafe_coords
    if coords is not None:
        idx = jnp.asarray(coords)
        box = states[jax.random.randint(k4, (box.shape[0],), 0, states.shape[0])].at[:, idx].set(box[:, idx])
    s_unsafe = box[np.asarray(jax.vmap(spec.is_unsafe)(box))]
    s_dec = states[~np.asarray(jax.vmap(spec.is_unsafe)(states))]
    return eta_star(B, model, policy, s_init, s_unsafe, s_dec, k3, horizon=spec.horizon, n_next=32)


__all__ = [
    "BUDGETS",
    "INITIAL_POLICIES",
    "nominal_feedback",
    "PER_SYSTEM",
    "PRESET_NAMES",
    "QUICK_PER_SYSTEM",
    "GENERIC_INITIAL",
    "Policy",
    "SoftBarrierConfig",
    "SoftBarrierResult",
    "evaluate_policy",
    "init_policy",
    "policy_update",
    "preset",
    "real_episodes",
    "train",
    "train_seeds",
]
