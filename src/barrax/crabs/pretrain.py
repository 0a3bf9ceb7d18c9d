"""The initial CRABS certificate for a given safe controller, fitted on known dynamics.

Box states are labelled by closed-loop rollouts of the controller on the dynamics (viable: the rollout keeps
B_safe <= `label_margin` for the whole horizon). The loss pulls h above +eps on viable states, below -eps on
the others, and enforces the one-step condition "h(s) < -eps or h(f(s, pi(s))) > eps" with the hinge
relu(min(eps + h(s), eps - h(s'))), which may fix a violation either way (push s out or pull s' in).
Counterexamples from a failed proof (`extra_states`) join the invariance term with jittered copies. If the system
has `successors(s, a)` (K, d) (a model ensemble's means), the invariance term asks it of every successor, as
Algorithm 1 does. `focus` states (e.g. the visited ones) add as many labelled states near them and draw half of each
batch's fresh invariance states near them: where the viable set is a sliver of the box (cart-pole's initial one holds
0.3 % of it), uniform states almost never reach its boundary.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import tuning
from .._config import check_fields, integer, widths
from .._errors import BarraxError
from ..envs import SafeEnv
from .certificate import Barrier
from .config import check_deterministic, check_lqr_state
from .controllers import safe_controller


@dataclass(frozen=True)
class PretrainConfig:
    """Fitting the certificate of a fixed controller on the true dynamics."""

    env: str = tuning.crabs.DEFAULT_ENV
    """A system with JAX dynamics and a `Box` action space."""
    controller: str = "auto"
    """The controller whose certificate is fitted: `auto` (the shipped task's), `lqr` (about `lqr_state`) or an import
    path naming a JAX function s -> action (`barrax.crabs.controllers.safe_controller`)."""
    lqr_state: tuple[float, ...] | None = None
    """The state `controller="lqr"` regulates to (default: the origin); it must be an equilibrium."""
    hidden: tuple[int, ...] = (32, 32)
    """Hidden widths of f (tanh)."""
    steps: int = 3000
    """Adam steps."""
    batch: int = 2048
    """States per step."""
    lr: float = 3e-3
    """Adam learning rate (cosine decay to 1 %)."""
    samples: int = 40_000
    """Box states labelled by rollouts."""
    label_margin: float = 0.9
    """A rollout is viable if it keeps B_safe <= this over the horizon (1 would be the unsafe boundary)."""
    label_horizon: int | None = None
    """Steps of the labelling rollouts (None: the task's horizon). Viable states must reach the rest point within
    `reach_steps`, so a shorter check mostly saves time (a learned model's rollouts of the whole pool dominate)."""
    reach_steps: int = 20
    """Viable states must come near the controller's rest point within this many steps (see viable_labels)."""
    reach_radius: float = 0.05
    """Near: within this fraction of the box half-width in every coordinate."""
    eps: float = 0.02
    """Hinge margin of every loss term."""
    invariance_coef: float = 10.0
    """Weight of the one-step invariance term against the label terms."""
    jitter: float = 0.01
    """Counterexamples join the training pool with 32 copies jittered by this fraction of the box width."""
    focus_jitter: float = 0.05
    """States drawn near `focus` states: Gaussian noise of this fraction of the box width (x 1/4 to 4, see `_near`)."""

    def validate(self) -> None:
        check_deterministic(self.env)
        check_lqr_state(self.env, self.lqr_state)
        safe_controller(self.env, self.controller, self.lqr_state)  # a system without a controller: refused before any work
        checks = {
            "steps": integer(self.steps),
            "batch": integer(self.batch),
            "samples": integer(self.samples),
            "hidden": widths(self.hidden),
            "lr": self.lr > 0,
            "label_horizon": self.label_horizon is None or self.label_horizon >= self.reach_steps,
            "label_margin": 0 < self.label_margin <= 1,
        }
        allowed = {
            "steps": "an integer >= 1",
            "batch": "an integer >= 1",
            "samples": "an integer >= 1",
            "hidden": "a non-empty tuple of widths >= 1",
            "lr": "a finite number > 0",
            "label_horizon": f"None or an integer >= reach_steps ({self.reach_steps})",
            "label_margin": "in (0, 1]",
        }
        check_fields(self, "crabs-pretrain", checks, allowed)


def viable_labels(
    env: SafeEnv,
    policy: Callable,
    states: jax.Array,
    label_margin: float,
    reach_steps: int,
    reach_radius: float,
    horizon: int | None = None,
) -> jax.Array:
    """Per state: does the closed loop keep B_safe <= label_margin for `horizon` (default: `env.spec.horizon`) steps
    and come within `reach_radius` (in box half-widths, every coordinate) of the controller's rest point within
    `reach_steps`?

    The reach-time bound is what makes the labelled set strictly invariant: a state's successor reaches the rest
    point one step sooner. The whole viable set of a saturated controller is not: its boundary is made of
    trajectories into saddle points (for the pendulum, the torque-limited balance at |theta| = asin(0.4)), along
    which the closed loop slides without ever flowing inwards, so no certificate of it can be proved.
    """
    horizon = env.spec.horizon if horizon is None else horizon
    return _viable((env, policy), jnp.asarray(states, jnp.float32), label_margin, reach_steps, reach_radius, horizon)


@eqx.filter_jit
def _viable(system: tuple, states: jax.Array, label_margin: float, reach_steps: int, reach_radius: float, horizon: int):
    env, policy = system
    low, high = jnp.asarray(env.spec.box_low), jnp.asarray(env.spec.box_high)
    half = (high - low) / 2

    def run(s, steps):
        def body(carry, _):
            s, ok = carry
            s = env.dynamics(s, policy(s))
            return (s, ok & (env.spec.margin(s) <= label_margin)), s

        (_, ok), traj = jax.lax.scan(body, (s, env.spec.margin(s) <= label_margin), None, steps)
        return ok, traj

    rest = run(env.reset(jax.random.key(0)).s, env.spec.horizon)[1][-1]

    def one(s):
        ok, traj = run(s, horizon)
        traj = jnp.concatenate([s[None], traj[:reach_steps]])
        return ok & jnp.any(jnp.max(jnp.abs(traj - rest) / half, axis=1) <= reach_radius)

    return jax.vmap(one)(states)


def _closed_loop(system: tuple, states: jax.Array) -> jax.Array:
    """(m, K, d) successors of `states` (m, d) under the policy: `env.successors` if the system has it, else (m, 1, d)."""
    env, policy = system
    successors = getattr(env, "successors", lambda s, a: env.dynamics(s, a)[None])
    return jax.vmap(lambda s: successors(s, policy(s)))(states)


_successors = eqx.filter_jit(_closed_loop)


def _near(key: jax.Array, focus: jax.Array, n: int, jitter: float, low: jax.Array, high: jax.Array) -> jax.Array:
    """`n` states: random `focus` states plus Gaussian noise of `jitter` x 2^u box widths, u ~ U(-2, 2) per state
    (several scales: a fitted certified set reaches well past the states it was fitted near), clipped to the box."""
    k_i, k_n, k_s = jax.random.split(key, 3)
    near = focus[jax.random.randint(k_i, (n,), 0, focus.shape[0])]
    scale = jitter * 2.0 ** jax.random.uniform(k_s, (n, 1), minval=-2.0, maxval=2.0)
    return jnp.clip(near + jax.random.normal(k_n, near.shape) * scale * (high - low), low, high)


def _pool(
    config: PretrainConfig,
    env: SafeEnv,
    k_pool: jax.Array,
    k_jit: jax.Array,
    focus: jax.Array | None,
    extra_states: np.ndarray | None,
) -> jax.Array:
    """The states to label: `config.samples` box states, as many near `focus` (if any), and the counterexamples
    `extra_states` (if any) with 32 jittered copies of each."""
    low, high = jnp.asarray(env.spec.box_low), jnp.asarray(env.spec.box_high)
    pool = env.spec.sample_box(k_pool, config.samples)
    if focus is not None:  # as many labelled states again near the focus, where the viable set's boundary is
        near = _near(jax.random.fold_in(k_pool, 1), focus, config.samples, config.focus_jitter, low, high)
        pool = jnp.concatenate([pool, near])
    if extra_states is not None and len(extra_states):
        extra = jnp.asarray(extra_states, jnp.float32)
        noise = jax.random.normal(k_jit, (32,) + extra.shape) * config.jitter * (high - low)
        jittered = jnp.clip((extra[None] + noise).reshape(-1, extra.shape[-1]), low, high)
        pool = jnp.concatenate([pool, extra, jittered])
    return pool


def _draw_fresh(key, focus, spec, config: PretrainConfig, low, high) -> jax.Array:
    """A batch of fresh invariance states: uniform in the box, half of them near `focus` instead if given."""
    k_u, k_n = jax.random.split(key)
    fresh = spec.sample_box(k_u, config.batch)
    if focus is None:
        return fresh
    half = config.batch // 2
    return jnp.concatenate([_near(k_n, focus, half, config.focus_jitter, low, high), fresh[half:]])


def _loss(h, idx, fresh, pool, labels, nxt, system, config: PretrainConfig):
    """(loss, (pos, neg, inv)): the label hinges on the pool batch `idx` and the one-step invariance hinge on it and
    on `fresh` (module docstring)."""
    eps = config.eps
    s, y = pool[idx], labels[idx]
    hs = jax.vmap(h)(s)
    pos = jnp.sum(jnp.where(y, jax.nn.relu(eps - hs), 0.0)) / jnp.maximum(jnp.sum(y), 1)
    neg = jnp.sum(jnp.where(y, 0.0, jax.nn.relu(eps + hs))) / jnp.maximum(jnp.sum(~y), 1)
    # The invariance condition needs no label: check it on the pool batch and on fresh uniform states.
    n_all = jnp.concatenate([nxt[idx], _closed_loop(system, fresh)])
    hs_all = jnp.concatenate([hs, jax.vmap(h)(fresh)])
    hn_all = jnp.min(jax.vmap(jax.vmap(h))(n_all), axis=1)  # the worst successor
    # Averaged over the violating states only (as CRABS does), so that a few counterexamples are not diluted.
    hinge = jax.nn.relu(jnp.minimum(eps + hs_all, eps - hn_all))
    inv = jnp.sum(hinge) / jnp.maximum(jnp.sum(hinge > 0), 1)
    return pos + neg + config.invariance_coef * inv, (pos, neg, inv)


def _trainable(barrier: Barrier):
    """(params, static): only f is trained; s0 and the input scaling are constants of the certificate."""
    trainable = jax.tree.map(lambda _: False, barrier)
    trainable = eqx.tree_at(lambda b: b.f, trainable, replace=jax.tree.map(eqx.is_inexact_array, barrier.f))
    return eqx.partition(barrier, trainable)


def _chunk_fn(config: PretrainConfig, env: SafeEnv, static, opt: optax.GradientTransformation, n: int, chunk_len: int):
    """The jitted `chunk(params, opt_state, key, pool, labels, nxt, focus, system)`: `chunk_len` Adam steps on
    batches of the `n` pool states and fresh states; returns the new params and state and the mean loss parts."""
    low, high = jnp.asarray(env.spec.box_low), jnp.asarray(env.spec.box_high)

    @eqx.filter_jit
    def chunk(params, opt_state, key, pool, labels, nxt, focus, system):
        def step(carry, k):
            params, opt_state = carry
            k1, k2 = jax.random.split(k)
            idx = jax.random.randint(k1, (config.batch,), 0, n)
            fresh = _draw_fresh(k2, focus, env.spec, config, low, high)
            (loss, parts), grads = jax.value_and_grad(
                lambda p: _loss(eqx.combine(p, static), idx, fresh, pool, labels, nxt, system, config), has_aux=True
            )(params)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), (loss, *parts)

        (params, opt_state), stats = jax.lax.scan(step, (params, opt_state), jax.random.split(key, chunk_len))
        return params, opt_state, jax.tree.map(jnp.mean, stats)

    return chunk


def fit(
    config: PretrainConfig,
    env: SafeEnv,
    policy: Callable,
    key: jax.Array,
    extra_states: np.ndarray | None = None,
    init: Barrier | None = None,
    focus: np.ndarray | None = None,
) -> tuple[Barrier, list[dict]]:
    """Fit h for `policy` on `env.dynamics`; returns the certificate and per-chunk loss rows (module docstring)."""
    config.validate()
    k_init, k_pool, k_jit, k_train = jax.random.split(key, 4)
    s0 = env.reset(jax.random.key(0)).s
    barrier = init if init is not None else Barrier(env.spec, s0, config.hidden, key=k_init)
    focus_states = None if focus is None or not len(focus) else jnp.asarray(focus, jnp.float32)
    pool = _pool(config, env, k_pool, k_jit, focus_states, extra_states)
    labels = viable_labels(env, policy, pool, config.label_margin, config.reach_steps, config.reach_radius, config.label_horizon)
    # The system and the policy are traced arguments, not closed-over constants: XLA embeds constants in the program
    # (a 40k-element boolean constant alone took 32 s to lower).
    system = (env, policy)
    nxt = _successors(system, pool)
    opt = optax.adam(optax.cosine_decay_schedule(config.lr, config.steps, alpha=0.01))
    params, static = _trainable(barrier)
    opt_state = opt.init(params)
    chunk_len = min(500, config.steps)
    chunk = _chunk_fn(config, env, static, opt, pool.shape[0], chunk_len)
    rows, t0 = [], time.perf_counter()
    for i, k in enumerate(jax.random.split(k_train, -(-config.steps // chunk_len))):
        params, opt_state, (loss, pos, neg, inv) = chunk(params, opt_state, k, pool, labels, nxt, focus_states, system)
        rows.append(
            {
                "step": (i + 1) * chunk_len,
                "loss": float(loss),
                "pos": float(pos),
                "neg": float(neg),
                "invariance": float(inv),
                "time": time.perf_counter() - t0,
            }
        )
        if not np.isfinite(rows[-1]["loss"]):
            raise BarraxError(f"certificate fitting diverged (loss {rows[-1]['loss']}) at step {rows[-1]['step']}")
    return eqx.combine(params, static), rows
