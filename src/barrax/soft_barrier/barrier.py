"""The soft barrier of Wang et al. (ICML'23, Section 3.3): an MLP B(s) in (0, 1) with a sigmoid output, its loss
(the paper's Eq. 4) and a jitted fit.

The lower problem of the paper's Eq. 1 asks for B >= 0 on S, B >= 1 on S_u, B <= eta on S_0 and the supermartingale
condition E[B(s(t+1)) | s(t)] <= B(s(t)) on S \\ S_u. The paper replaces it by sample means and minimises (Eq. 4)

    L_B = 1/N sum_i B(s_0^i) + 1/N sum_i (1 - B(s_u^i)) + 1/N sum_i (1/M sum_j B(s^{i,j}(t+1)) - B(s^i(t))),

with s_0^i in S_0, s_u^i in S_u, s^i(t) in S \\ S_u a state of a synthetic trajectory and s^{i,j}(t+1), j = 1..M,
M draws of its next state under the policy. `barrier_loss` computes these three terms exactly as written (the third
is a plain mean, not a hinge: a state where B increases can be paid for by another where it decreases; the
`decrease_form="hinge"` option averages max(0, .) instead, which is what Theorem 1 needs state by state, but is not
the paper's Eq. 4). The sigmoid output gives B >= 0 (the paper's remark on the third condition of Eq. 1) and also
B < 1, so "B >= 1 on S_u" can only be approached; `bound.eta_star` accounts for that.

The next state comes from a step function `(key, s, a) -> s'`. `as_step` accepts the learned `NeuralSDE` (its
`step`), a barrax `SafeEnv` (the true system's `step`, for ground truth) or any such function, so the same code
certifies against the model or the system. The paper trains against the model only ("L_B cannot be approximated by
the real environment, as we cannot sample from any intermediate time point s(t)"); with a simulator we can.

The original code (`wangyixu14/safe_unknown_control`, e.g. `examples/l1_test.py`) differs from Eq. 4: it uses
max B on S_0 and 1 - min B on S_u instead of means, a "Lie" term mean(B(x_T) - B(x_0)) + sum_t |mean(B(x_{t+1}) -
B(x_t))| over consecutive states of one trajectory (M = 1), and weights such as Lie/2 + 2 (init + unsafe terms).
This module follows the paper; the weights are configurable.

Policies are callables `policy(s) -> a` on one unbatched state. Pass an Equinox module (e.g. a linear gain, or
`jax.tree_util.Partial(fn, params)`): its arrays are traced, so new weights do not recompile `fit_barrier`; a plain
Python function is a static argument (same function, no retrace; a new closure retraces).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optax

from .._config import check_fields, merged
from .._errors import BarraxError, unknown
from ..envs import EnvState, SafeEnv, SafetySpec
from ..models.neural_sde import GaussianTransition, NeuralSDE
from ..nn import ACTIVATIONS

BARRIER_ACTIVATIONS: dict[str, Callable] = {**ACTIVATIONS, "softplus": jax.nn.softplus}
DECREASE_FORMS = ("mean", "hinge")

_TRACES: list[str] = []  # appended each time a jitted body is traced (the tests check "compile once")


# --- the network -----------------------------------------------------------------------------------------------


class SoftBarrier(eqx.Module):
    """B(s) = sigmoid(f((s - centre) * scale)), f an MLP, the state scaled so the state box maps to [-1, 1]^n.

    Takes one unbatched state (float32, shape (dim,)) and returns a scalar in (0, 1); vmap for batches. The box
    scaling is fixed (not trained).
    """

    layers: tuple[eqx.nn.Linear, ...]
    centre: jax.Array
    scale: jax.Array
    activation: Callable = eqx.field(static=True)

    def __init__(
        self,
        spec: SafetySpec,
        hidden: Sequence[int] = (64, 64, 64),
        activation: str = "softplus",
        *,
        key: jax.Array,
    ):
        if activation not in BARRIER_ACTIVATIONS:
            raise BarraxError(f"unknown barrier activation {activation!r}; allowed: {', '.join(sorted(BARRIER_ACTIVATIONS))}")
        if not all(isinstance(w, int) and not isinstance(w, bool) and w >= 1 for w in hidden):
            raise BarraxError(f"barrier hidden widths must be positive integers, got {tuple(hidden)!r}")
        low, high = jnp.asarray(spec.box_low, jnp.float32), jnp.asarray(spec.box_high, jnp.float32)
        if low.shape != (spec.dim,) or high.shape != (spec.dim,) or not bool(jnp.all(high > low)):
            raise BarraxError(f"the state box must have box_high > box_low in each of {spec.dim} coordinates")
        sizes = [spec.dim, *hidden, 1]
        keys = jax.random.split(key, len(sizes) - 1)
        self.layers = tuple(eqx.nn.Linear(a, b, key=k) for a, b, k in zip(sizes[:-1], sizes[1:], keys))
        self.centre, self.scale = (low + high) / 2, 2 / (high - low)
        self.activation = BARRIER_ACTIVATIONS[activation]

    @property
    def dim(self) -> int:
        """The state dimension n."""
        n = self.layers[0].in_features
        assert isinstance(n, int)  # the layers take vectors, never equinox's "scalar"
        return n

    def logit(self, s: jax.Array) -> jax.Array:
        """The pre-sigmoid output f(scaled s), a scalar."""
        x = (jnp.asarray(s, jnp.float32) - jax.lax.stop_gradient(self.centre)) * jax.lax.stop_gradient(self.scale)
        for layer in self.layers[:-1]:
            x = self.activation(layer(x))
        return self.layers[-1](x)[0]

    def __call__(self, s: jax.Array) -> jax.Array:
        return jax.nn.sigmoid(self.logit(s))


# --- config ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BarrierConfig:
    """Soft-barrier network and fit. "paper" = the paper gives it, "code" = the original code, "ours" otherwise."""

    hidden: tuple[int, ...] = (64, 64, 64)
    """Hidden widths of B (code: `BarrierNN`, state -> 64 -> 64 -> 64 -> 1; the paper gives none)."""
    activation: str = "softplus"
    """Hidden activation (code: softplus; one of `BARRIER_ACTIVATIONS`). Smooth, as Definition 3's "twice
    differentiable" asks. The output is a sigmoid (paper and code)."""
    n_next: int = 8
    """M of Eq. 4: model draws of the next state per state for the supermartingale term (paper: symbol only, no
    value; the code uses the one next state of its trajectory, M = 1; 8 is ours)."""
    init_weight: float = 1.0
    """Weight of the S_0 term 1/N sum B(s_0) (paper Eq. 4: 1; code l1_test: 2, on max B instead of the mean)."""
    unsafe_weight: float = 1.0
    """Weight of the S_u term 1/N sum (1 - B(s_u)) (paper Eq. 4: 1; code l1_test: 2, on 1 - min B)."""
    decrease_weight: float = 1.0
    """Weight of the supermartingale term (paper Eq. 4: 1; code l1_test: 1/2 on its Lie term)."""
    decrease_form: str = "mean"
    """"mean": 1/N sum_i (1/M sum_j B(s'_ij) - B(s_i)), Eq. 4 as written (paper); "hinge": 1/N sum_i max(0, .),
    a per-state supermartingale penalty (ours, not the paper's)."""
    learning_rate: float = 1e-3
    """Adam step size, constant (code: torch Adam's default 1e-3; the paper gives none)."""
    steps: int = 2000
    """Adam steps per `fit_barrier` call, one `lax.scan` (ours; the code runs 10-150 barrier iterations per outer
    epoch of its bilevel loop)."""
    init_batch: int = 256
    """N of the S_0 term: fresh draws of `spec.sample_initial` per step (ours; code: 500 on the UAV)."""
    unsafe_batch: int = 256
    """N of the S_u term: draws per step from the pool of unsafe states (ours; code: 500 on the UAV)."""
    decrease_batch: int = 128
    """N of the supermartingale term: states per step drawn from the rollout pool (ours)."""
    rollouts: int = 64
    """Trajectories from S_0 under the policy, through the step function, whose states (those outside the unsafe
    set) form the pool of the supermartingale term; drawn once per `fit_barrier` call (ours)."""
    horizon: int | None = None
    """Steps per pool trajectory; None: the system's `spec.horizon`, the T of Theorem 1 (code: 40 on the 2D
    system, 2.4 s of its 6 s episodes)."""
    unsafe_candidates: int = 16384
    """Uniform state-box draws from which the unsafe ones form the S_u pool, once per call (rejection sampling;
    the S_u term then draws from that pool with replacement). On `sde2d` 1.4 % of the box is unsafe (ours)."""

    def validate(self) -> None:
        def pos_int(x):
            return isinstance(x, int) and not isinstance(x, bool) and x >= 1

        def weight(x):
            return isinstance(x, (int, float)) and not isinstance(x, bool) and x >= 0 and math.isfinite(x)

        checks = {
            "hidden": isinstance(self.hidden, tuple) and len(self.hidden) >= 1 and all(pos_int(w) for w in self.hidden),
            "activation": self.activation in BARRIER_ACTIVATIONS,
            "n_next": pos_int(self.n_next),
            "init_weight": weight(self.init_weight),
            "unsafe_weight": weight(self.unsafe_weight),
            "decrease_weight": weight(self.decrease_weight),
            "decrease_form": self.decrease_form in DECREASE_FORMS,
            "learning_rate": isinstance(self.learning_rate, (int, float)) and 0 < self.learning_rate < math.inf,
            "steps": pos_int(self.steps),
            "init_batch": pos_int(self.init_batch),
            "unsafe_batch": pos_int(self.unsafe_batch),
            "decrease_batch": pos_int(self.decrease_batch),
            "rollouts": pos_int(self.rollouts),
            "horizon": self.horizon is None or pos_int(self.horizon),
            "unsafe_candidates": pos_int(self.unsafe_candidates),
        }
        allowed = {
            "hidden": "a non-empty tuple of positive integers",
            "activation": ", ".join(sorted(BARRIER_ACTIVATIONS)),
            "decrease_form": ", ".join(DECREASE_FORMS),
            "learning_rate": "a finite number > 0",
            "horizon": "None or an integer >= 1",
        }
        defaults = {n: "a finite number >= 0" if n.endswith("_weight") else "an integer >= 1" for n in checks}
        check_fields(self, "barrier", checks, defaults | allowed)


BUDGETS: dict[str, dict[str, Any]] = {
    "paper": {"init_batch": 500, "unsafe_batch": 500, "decrease_batch": 500, "n_next": 16, "rollouts": 256},
    "quick": {"hidden": (32, 32), "steps": 800, "init_batch": 128, "unsafe_batch": 128, "decrease_batch": 128, "rollouts": 32},
}
"""Each preset's changes to `BarrierConfig`'s defaults (the code's network and Adam step, Eq. 4's unit weights):
`paper` sets the batch sizes (the code's where it gives them, ours where it is silent), `quick` takes seconds on 2
cores for a 2-D system with a cheap step function."""

PRESETS: dict[str, BarrierConfig] = {name: merged(BarrierConfig(), changes) for name, changes in BUDGETS.items()}
"""The presets as configs."""


def preset(name: str = "quick", **overrides: Any) -> BarrierConfig:
    """The named preset (`BUDGETS`: `paper` or `quick`) with top-level fields replaced by `overrides`, validated.

    Raises:
        BarraxError: an unknown preset, naming the known ones; an unknown field; a bad value."""
    if name not in BUDGETS:
        raise unknown("barrier preset", name, BUDGETS)
    try:
        cfg = dataclasses.replace(merged(BarrierConfig(), BUDGETS[name]), **overrides)
    except TypeError as e:
        raise BarraxError(f"bad barrier config override: {e}") from None
    cfg.validate()
    return cfg


def init(key: jax.Array, spec: SafetySpec, cfg: BarrierConfig) -> SoftBarrier:
    """A fresh `SoftBarrier` for the system `spec` (Equinox default initialisation; the code uses Kaiming)."""
    cfg.validate()
    return SoftBarrier(spec, cfg.hidden, cfg.activation, key=key)


# --- step functions and rollouts -------------------------------------------------------------------------------


class EnvStep(eqx.Module):
    """The true system's step `(key, s, a) -> s'` of a barrax `SafeEnv` (ground truth: the env's own `step`)."""

    env: SafeEnv = eqx.field(static=True)

    def __call__(self, key: jax.Array, s: jax.Array, a: jax.Array) -> jax.Array:
        state = EnvState(jnp.asarray(s, jnp.float32), jnp.zeros((), jnp.int32))
        return self.env.step(key, state, a)[0].s


def as_step(model_or_step: Any) -> Callable[[jax.Array, jax.Array, jax.Array], jax.Array]:
    """The step function `(key, s, a) -> s'` of a `NeuralSDE` (its `step`), a `SafeEnv` or a callable itself."""
    if isinstance(model_or_step, NeuralSDE):
        return model_or_step.step
    if isinstance(model_or_step, SafeEnv):
        return EnvStep(model_or_step)
    step: Callable[[jax.Array, jax.Array, jax.Array], jax.Array] = model_or_step  # a callable is taken as a step
    if callable(step):
        return step
    raise BarraxError(
        f"model_or_step must be a NeuralSDE, a SafeEnv or a function (key, s, a) -> s', got {type(model_or_step).__name__}"
    )


def rollouts(model_or_step: Any, policy: Callable, s0: jax.Array, key: jax.Array, horizon: int) -> jax.Array:
    """Trajectories `(s(0), ..., s(horizon))` from each row of `s0` (n, d): shape (n, horizon + 1, d).

    One key per trajectory and step; trajectories continue after entering the unsafe set (mask them if needed).
    Jitted; vmapped over trajectories.
    """
    s0 = jnp.asarray(s0, jnp.float32)
    if s0.ndim != 2 or s0.shape[0] < 1:
        raise BarraxError(f"s0 has shape {s0.shape}; expected (n, d) with n >= 1 initial states")
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise BarraxError(f"horizon must be an integer >= 1, got {horizon!r}")
    _check_step_shapes(model_or_step, policy, s0[0])
    return _rollouts_jit(model_or_step, policy, s0, key, horizon)


def _rollouts(model_or_step, policy, s0, key, horizon):
    step = as_step(model_or_step)

    def one(k, s):
        def body(x, kt):
            nxt = step(kt, x, policy(x))
            return nxt, nxt

        _, states = jax.lax.scan(body, s, jax.random.split(k, horizon))
        return jnp.concatenate([s[None], states])

    return jax.vmap(one)(jax.random.split(key, s0.shape[0]), s0)


_rollouts_jit = eqx.filter_jit(_rollouts)


# --- Eq. 4 -----------------------------------------------------------------------------------------------------


def next_state_values(B: Callable, model_or_step: Any, policy: Callable, s: jax.Array, key: jax.Array, n_next: int) -> jax.Array:
    """B at `n_next` draws of the next state of each row of `s` (n, d) under the policy: shape (n, n_next).

    Row i, column j is B(s'_ij), s'_ij = step(k_ij, s_i, policy(s_i)) with independent keys k_ij: the M samples of
    Eq. 4's supermartingale term (their row mean estimates E[B(s(t+1)) | s(t) = s_i]). For the model's
    `GaussianTransition` the draws come in antithetic pairs mean +- std z (same law per draw, lower-variance mean).
    Jitted.
    """
    if isinstance(n_next, bool) or not isinstance(n_next, int) or n_next < 1:
        raise BarraxError(f"n_next must be an integer >= 1, got {n_next!r}")
    s = jnp.asarray(s, jnp.float32)
    if s.ndim != 2 or s.shape[0] < 1:
        raise BarraxError(f"s has shape {s.shape}; expected (N, n) with N >= 1")
    _check_step_shapes(model_or_step, policy, s[0])
    return _next_state_values_jit(B, model_or_step, policy, s, key, n_next)


def _next_state_values(B, model_or_step, policy, s, key, n_next):
    if isinstance(model_or_step, GaussianTransition):
        return _gaussian_next_values(B, model_or_step.model, policy, s, key, n_next)
    step = as_step(model_or_step)
    keys = jax.random.split(key, (s.shape[0], n_next))

    def one(ks, x):
        a = policy(x)
        return jax.vmap(lambda k: B(step(k, x, a)))(ks)

    return jax.vmap(one)(keys, s)


def _gaussian_next_values(B, model, policy, s, key, n_next):
    """`_next_state_values` for the model's Gaussian transition s' = mean + std z, in antithetic pairs (z, -z):
    each draw has the transition's law (so the row mean is still unbiased), the pairs cancel the odd terms of B's
    expansion around the mean (a lower-variance Monte Carlo mean, which also lowers the upward bias of a max over
    states), and the mean, the drift's Euler flow, is computed once per state instead of once per draw."""
    keys = jax.random.split(key, s.shape[0])

    def one(k, x):
        mean, std = model.predict(x, policy(x))
        z = jax.random.normal(k, ((n_next + 1) // 2, mean.shape[0]), jnp.float32)
        return jax.vmap(lambda zz: B(mean + std * zz))(jnp.concatenate([z, -z])[:n_next])

    return jax.vmap(one)(keys, s)


def barrier_loss(
    B: Callable,
    model_or_step: Any,
    policy: Callable,
    s_init: jax.Array,
    s_unsafe: jax.Array,
    s_decrease: jax.Array,
    key: jax.Array,
    cfg: BarrierConfig,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The paper's Eq. 4, `(L_B, terms)`; `terms` has `init`, `unsafe`, `decrease` (unweighted) and `loss`.

        init     = 1/N sum_i B(s_init_i)                                   (states of S_0)
        unsafe   = 1/N sum_i (1 - B(s_unsafe_i))                           (states of S_u)
        decrease = 1/N sum_i (1/M sum_j B(s'_ij) - B(s_decrease_i))        (states of S \\ S_u; "mean" form)
        L_B      = init_weight * init + unsafe_weight * unsafe + decrease_weight * decrease

    with s'_ij = step(k_ij, s_decrease_i, policy(s_decrease_i)), j = 1..M = `cfg.n_next`. `s_decrease` should be
    states of synthetic trajectories outside S_u (the caller's job; `fit_barrier` draws them so). Differentiable
    in B, and in the policy and model through the step function (Algorithm 1, line 7). B may be any callable
    `s -> scalar`; each batch is (N, n) float32 with n the state dimension.
    """
    cfg.validate()
    s_init, s_unsafe, s_decrease = _check_batches(s_init, s_unsafe, s_decrease)
    _check_step_shapes(model_or_step, policy, s_decrease[0])
    return _loss_terms_jit(B, model_or_step, policy, s_init, s_unsafe, s_decrease, key, cfg)


def _loss_terms(B, model_or_step, policy, s_init, s_unsafe, s_decrease, key, cfg):
    init_term = jnp.mean(jax.vmap(B)(s_init))
    unsafe_term = jnp.mean(1.0 - jax.vmap(B)(s_unsafe))
    increase = jnp.mean(_next_state_values(B, model_or_step, policy, s_decrease, key, cfg.n_next), axis=1)
    increase = increase - jax.vmap(B)(s_decrease)
    decrease_term = jnp.mean(increase if cfg.decrease_form == "mean" else jnp.maximum(increase, 0.0))
    loss = cfg.init_weight * init_term + cfg.unsafe_weight * unsafe_term + cfg.decrease_weight * decrease_term
    return loss, {"loss": loss, "init": init_term, "unsafe": unsafe_term, "decrease": decrease_term}


_next_state_values_jit = eqx.filter_jit(_next_state_values)
_loss_terms_jit = eqx.filter_jit(_loss_terms)


# --- fit -------------------------------------------------------------------------------------------------------


def fit_barrier(
    B: SoftBarrier,
    model_or_step: Any,
    policy: Callable,
    spec: SafetySpec,
    key: jax.Array,
    cfg: BarrierConfig,
    *,
    unsafe: Callable[[jax.Array], jax.Array] | None = None,
    unsafe_coords: Sequence[int] | None = None,
) -> tuple[SoftBarrier, dict[str, jax.Array | int]]:
    """`cfg.steps` Adam steps on Eq. 4 (one `lax.scan`), from `B`; returns the fitted barrier and metrics.

    Per call (fixed during the scan; Algorithm 1, line 5, samples synthetic trajectories first):
    - the S \\ S_u pool: `cfg.rollouts` trajectories of `cfg.horizon` (default `spec.horizon`) steps from
      `spec.sample_initial` through the step function under the policy, every state s(0..T) not in the unsafe set;
    - the S_u pool: the unsafe states among `cfg.unsafe_candidates` uniform draws from the state box; with
      `unsafe_coords` (the coordinates the unsafe set depends on, e.g. the position of a cylinder obstacle) also as
      many rollout states with those coordinates replaced by the box draws' (S_u at the velocities and attitudes
      the policy visits, not only at uniform ones: in 13-D, uniform draws of S_u are mostly states no trajectory
      comes near, and a barrier fitted on them alone can be ~0 where trajectories enter S_u).
    Per step: fresh S_0 draws, draws with replacement from both pools, fresh next-state keys.

    `unsafe` is the unsafe-set predicate (default `spec.is_unsafe`); pass `bound.enlarged_unsafe(...)` to train
    against S_u + Delta (Remark 2). The supermartingale pool then excludes that set: Theorem 1 applied to the
    enlarged set needs the condition outside it only. Only B's layers are trained (a fresh Adam state per call).

    Compiles once per (config, spec, shapes, static functions): the model, policy and unsafe predicate are pytree
    arguments, so new weights or a new Delta do not retrace. Metrics: per-step `loss`, `init`, `unsafe`,
    `decrease` (shape (steps,)), and `unsafe_pool`, `decrease_pool`, the number of states each pool drew from.
    Raises `BarraxError` if no box draw is unsafe or every rollout state is.
    """
    cfg.validate()
    if not isinstance(B, SoftBarrier):
        raise BarraxError(f"fit_barrier trains a SoftBarrier, got {type(B).__name__}")
    if B.dim != spec.dim:
        raise BarraxError(f"the barrier takes {B.dim}-D states but the system's state has dim {spec.dim}")
    unsafe = spec.is_unsafe if unsafe is None else unsafe
    s0 = jnp.asarray(spec.sample_initial(jax.random.key(0)), jnp.float32)
    if s0.shape != (spec.dim,):
        raise BarraxError(f"spec.sample_initial returned shape {s0.shape}; expected ({spec.dim},)")
    _check_step_shapes(model_or_step, policy, s0)
    coords = None if unsafe_coords is None else tuple(int(c) for c in unsafe_coords)
    if coords is not None and (not coords or not all(0 <= c < spec.dim for c in coords)):
        raise BarraxError(f"unsafe_coords must be state indices in [0, {spec.dim}), got {unsafe_coords!r}")
    B, metrics = _fit_unchecked(B, model_or_step, policy, unsafe, spec, key, cfg, coords)
    n_unsafe, n_decrease = int(metrics["unsafe_pool"]), int(metrics["decrease_pool"])
    check_pool_sizes(n_unsafe, n_decrease, cfg)
    return B, {**metrics, "unsafe_pool": n_unsafe, "decrease_pool": n_decrease}


def _fit_unchecked(B, model_or_step, policy, unsafe, spec, key, cfg, coords=None):
    """`fit_barrier` without its host-side checks (traceable: jit, vmap); the pool sizes are in the metrics, for
    `check_pool_sizes`."""
    horizon = spec.horizon if cfg.horizon is None else cfg.horizon
    k_pool, k_fit = jax.random.split(key)
    extra = () if coords is None else (coords,)  # the same call signature as before `unsafe_coords` existed
    pools = _pools(model_or_step, policy, unsafe, spec, k_pool, cfg, horizon, *extra)
    B, metrics = _train(B, model_or_step, policy, spec, pools, k_fit, cfg)
    sizes = {"unsafe_pool": jnp.sum(pools["unsafe_mask"]), "decrease_pool": jnp.sum(pools["decrease_mask"])}
    return B, {**metrics, **sizes}


def check_pool_sizes(n_unsafe: int, n_decrease: int, cfg: BarrierConfig, where: str = "") -> None:
    """Raise `BarraxError` (message prefixed by `where`) if a pool of a barrier fit was empty."""
    if n_unsafe == 0:
        raise BarraxError(
            f"{where}none of {cfg.unsafe_candidates} uniform draws from the state box is unsafe; raise "
            "unsafe_candidates or check the unsafe predicate and the state box"
        )
    if n_decrease == 0:
        raise BarraxError(
            f"{where}every state of the {cfg.rollouts} rollouts is unsafe: no state of S \\ S_u for the supermartingale term"
        )


@eqx.filter_jit
def _pools(model_or_step, policy, unsafe, spec, key, cfg, horizon, coords=None):
    _TRACES.append("pools")
    k_init, k_roll, k_box, k_graft = jax.random.split(key, 4)
    s0 = jax.vmap(spec.sample_initial)(jax.random.split(k_init, cfg.rollouts)).astype(jnp.float32)
    states = _rollouts(model_or_step, policy, s0, k_roll, horizon).reshape(-1, spec.dim)
    candidates = spec.sample_box(k_box, cfg.unsafe_candidates)
    if coords is not None:
        idx = jnp.asarray(coords)
        hosts = states[jax.random.randint(k_graft, (cfg.unsafe_candidates,), 0, states.shape[0])]
        candidates = jnp.concatenate([candidates, hosts.at[:, idx].set(candidates[:, idx])])
    return {
        "decrease": states,
        "decrease_mask": ~jax.vmap(unsafe)(states),
        "unsafe": candidates,
        "unsafe_mask": jax.vmap(unsafe)(candidates),
    }


@eqx.filter_jit
def _train(B, model_or_step, policy, spec, pools, key, cfg):
    _TRACES.append("train")
    params, static = eqx.partition(B.layers, eqx.is_inexact_array)
    adam = optax.adam(cfg.learning_rate)
    # uniform draws with replacement from the masked rows: the valid rows first (stable argsort), then randint
    order_u, n_u = jnp.argsort(~pools["unsafe_mask"], stable=True), jnp.sum(pools["unsafe_mask"])
    order_d, n_d = jnp.argsort(~pools["decrease_mask"], stable=True), jnp.sum(pools["decrease_mask"])

    def loss_fn(p, k):
        b = eqx.tree_at(lambda x: x.layers, B, eqx.combine(p, static))
        k_init, k_u, k_d, k_next = jax.random.split(k, 4)
        s_init = jax.vmap(spec.sample_initial)(jax.random.split(k_init, cfg.init_batch)).astype(jnp.float32)
        s_unsafe = pools["unsafe"][order_u[jax.random.randint(k_u, (cfg.unsafe_batch,), 0, n_u)]]
        s_dec = pools["decrease"][order_d[jax.random.randint(k_d, (cfg.decrease_batch,), 0, n_d)]]
        return _loss_terms(b, model_or_step, policy, s_init, s_unsafe, s_dec, k_next, cfg)

    def body(carry, k):
        p, o = carry
        grads, terms = jax.grad(loss_fn, has_aux=True)(p, k)
        updates, o = adam.update(grads, o, p)
        return (optax.apply_updates(p, updates), o), terms

    (params, _), terms = jax.lax.scan(body, (params, adam.init(params)), jax.random.split(key, cfg.steps))
    return eqx.tree_at(lambda x: x.layers, B, eqx.combine(params, static)), terms


# --- the certificate -------------------------------------------------------------------------------------------


class SoftBarrierCertificate(eqx.Module):
    """h(s) = (1 - B(s)) - p: the barrax certificate of a soft barrier at safety-probability level p.

    h >= 0 <=> B(s) <= 1 - p. By Lemma 1 (Prajna et al.) with c = min B on S_u, a process started at s stays out of
    S_u with probability >= 1 - (B(s) + T slack) / c (see `bound.eta_star`); with an exact supermartingale
    (slack <= 0) and c = 1, h(s) >= 0 means that probability is >= p. With the sampled c < 1 and slack > 0 of a
    fitted barrier the level is lower: h is a ranking of states by the barrier's risk, not a guarantee by itself.
    """

    barrier: Callable
    p: jax.Array

    def __call__(self, obs: jax.Array) -> jax.Array:
        return (1.0 - self.barrier(obs)) - self.p


def certificate(B: Callable, p: float) -> SoftBarrierCertificate:
    """The certificate h(s) = (1 - B(s)) - p for a safety-probability level p in (0, 1); h >= 0 is certified."""
    if isinstance(p, bool) or not isinstance(p, numbers.Real) or not 0 < p < 1:
        raise BarraxError(f"the safety-probability level p must be a number in (0, 1), got {p!r}")
    return SoftBarrierCertificate(B, jnp.asarray(float(p), jnp.float32))


# --- checks ----------------------------------------------------------------------------------------------------


def _check_batches(*batches):
    out = []
    names = ("s_init", "s_unsafe", "s_decrease")
    dims = set()
    for name, x in zip(names, batches):
        x = jnp.asarray(x, jnp.float32)
        if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 1:
            raise BarraxError(f"{name} has shape {x.shape}; expected (N, n) with N >= 1 states of dimension n >= 1")
        dims.add(x.shape[1])
        out.append(x)
    if len(dims) != 1:
        raise BarraxError(f"s_init, s_unsafe and s_decrease must have the same state dimension, got {[x.shape for x in out]}")
    return out


def _check_step_shapes(model_or_step, policy, s):
    step = as_step(model_or_step)
    try:
        a = jax.eval_shape(policy, s)
        nxt = jax.eval_shape(step, jax.random.key(0), s, a)
    except BarraxError:
        raise
    except Exception as e:  # a shape error inside the user's policy or step function
        raise BarraxError(f"the policy or step function fails on a state of shape {s.shape}: {e}") from None
    if tuple(nxt.shape) != tuple(s.shape):
        raise BarraxError(f"the step function maps a state of shape {s.shape} to shape {tuple(nxt.shape)}; expected {s.shape}")
