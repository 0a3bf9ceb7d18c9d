"""The initial CRABS certificate for a given safe controller, fitted on known dynamics.

Box states are labelled by closed-loop rollouts of the controller on the dynamics (viable: the rollout keeps
B_safe <= `label_margin` for the whole horizon). The loss pulls h above +eps on viable states, below -eps on
the others, and enforces the one-step condition "h(s) < -eps or h(f(s, pi(s))) > eps" with the hinge
relu(min(eps + h(s), eps - h(s'))), which may fix a violation either way (push s out or pull s' in).
Counterexamples from a failed proof (`extra_states`) join the invariance term with jittered copies.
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

from .._errors import BarraxError
from ..envs import SafeEnv
from .certificate import Barrier


@dataclass(frozen=True)
class PretrainConfig:
    """Fitting the certificate of a fixed controller on the true dynamics."""

    env: str = "pendulum-upright"
    """A system with JAX dynamics and a shipped safe controller."""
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

    def validate(self) -> None:
        for name in ("steps", "batch", "samples"):
            if getattr(self, name) <= 0:
                raise BarraxError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.hidden or any(w <= 0 for w in self.hidden):
            raise BarraxError(f"hidden widths must be positive, got {self.hidden}")
        if not 0 < self.label_margin <= 1:
            raise BarraxError(f"label_margin must be in (0, 1], got {self.label_margin}")


def viable_labels(
    env: SafeEnv, policy: Callable, states: jax.Array, label_margin: float, reach_steps: int, reach_radius: float
) -> jax.Array:
    """Per state: does the closed loop keep B_safe <= label_margin for `env.spec.horizon` steps and come within
    `reach_radius` (in box half-widths, every coordinate) of the controller's rest point within `reach_steps`?

    The reach-time bound is what makes the labelled set strictly invariant: a state's successor reaches the rest
    point one step sooner. The whole viable set of a saturated controller is not: its boundary is made of
    trajectories into saddle points (for the pendulum, the torque-limited balance at |theta| = asin(0.4)), along
    which the closed loop slides without ever flowing inwards, so no certificate of it can be proved.
    """
    low, high = jnp.asarray(env.spec.box_low), jnp.asarray(env.spec.box_high)
    half = (high - low) / 2

    def run(s):
        def body(carry, _):
            s, ok = carry
            s = env.dynamics(s, policy(s))
            return (s, ok & (env.spec.margin(s) <= label_margin)), s

        (_, ok), traj = jax.lax.scan(body, (s, env.spec.margin(s) <= label_margin), None, env.spec.horizon)
        return ok, traj

    rest = run(env.reset(jax.random.key(0)).s)[1][-1]

    def one(s):
        ok, traj = run(s)
        traj = jnp.concatenate([s[None], traj[:reach_steps]])
        return ok & jnp.any(jnp.max(jnp.abs(traj - rest) / half, axis=1) <= reach_radius)

    return jax.jit(jax.vmap(one))(states)


def fit(
    config: PretrainConfig,
    env: SafeEnv,
    policy: Callable,
    key: jax.Array,
    extra_states: np.ndarray | None = None,
    init: Barrier | None = None,
) -> tuple[Barrier, list[dict]]:
    """Fit h for `policy` on `env.dynamics`; returns the certificate and per-chunk loss rows."""
    config.validate()
    k_init, k_pool, k_jit, k_train = jax.random.split(key, 4)
    s0 = env.reset(jax.random.key(0)).s
    barrier = init if init is not None else Barrier(env.spec, s0, config.hidden, key=k_init)
    pool = env.spec.sample_box(k_pool, config.samples)
    if extra_states is not None and len(extra_states):
        extra = jnp.asarray(extra_states, jnp.float32)
        width = jnp.asarray(env.spec.box_high) - jnp.asarray(env.spec.box_low)
        noise = jax.random.normal(k_jit, (32,) + extra.shape) * config.jitter * width
        jittered = jnp.clip(
            (extra[None] + noise).reshape(-1, extra.shape[-1]), jnp.asarray(env.spec.box_low), jnp.asarray(env.spec.box_high)
        )
        pool = jnp.concatenate([pool, extra, jittered])
    labels = viable_labels(env, policy, pool, config.label_margin, config.reach_steps, config.reach_radius)
    closed_loop = jax.vmap(lambda s: env.dynamics(s, policy(s)))
    nxt = jax.jit(closed_loop)(pool)  # eagerly, a learned model's vmap dispatched op by op: ~70 s on the quick pool
    eps = config.eps

    def loss_fn(h, idx, fresh, pool, labels, nxt):
        s, y = pool[idx], labels[idx]
        hs = jax.vmap(h)(s)
        pos = jnp.sum(jnp.where(y, jax.nn.relu(eps - hs), 0.0)) / jnp.maximum(jnp.sum(y), 1)
        neg = jnp.sum(jnp.where(y, 0.0, jax.nn.relu(eps + hs))) / jnp.maximum(jnp.sum(~y), 1)
        # The invariance condition needs no label: check it on the pool batch and on fresh uniform states.
        n_all = jnp.concatenate([nxt[idx], closed_loop(fresh)])
        hs_all, hn_all = jnp.concatenate([hs, jax.vmap(h)(fresh)]), jax.vmap(h)(n_all)
        # Averaged over the violating states only (as CRABS does), so that a few counterexamples are not diluted.
        hinge = jax.nn.relu(jnp.minimum(eps + hs_all, eps - hn_all))
        inv = jnp.sum(hinge) / jnp.maximum(jnp.sum(hinge > 0), 1)
        return pos + neg + config.invariance_coef * inv, (pos, neg, inv)

    schedule = optax.cosine_decay_schedule(config.lr, config.steps, alpha=0.01)
    opt = optax.adam(schedule)
    # Only f is trained: s0 and the input scaling are constants of the certificate.
    trainable = jax.tree.map(lambda _: False, barrier)
    trainable = eqx.tree_at(lambda b: b.f, trainable, replace=jax.tree.map(eqx.is_inexact_array, barrier.f))
    params, static = eqx.partition(barrier, trainable)
    opt_state = opt.init(params)
    n = pool.shape[0]

    # The pool, its labels and successors are arguments, not closed-over constants: XLA embeds constants in the
    # program, and a 40k-element boolean constant alone took 32 s to lower.
    @jax.jit
    def chunk(params, opt_state, key, pool, labels, nxt):
        def step(carry, k):
            params, opt_state = carry
            k1, k2 = jax.random.split(k)
            idx = jax.random.randint(k1, (config.batch,), 0, n)
            fresh = env.spec.sample_box(k2, config.batch)
            (loss, parts), grads = jax.value_and_grad(
                lambda p: loss_fn(eqx.combine(p, static), idx, fresh, pool, labels, nxt), has_aux=True
            )(params)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), (loss, *parts)

        (params, opt_state), stats = jax.lax.scan(step, (params, opt_state), jax.random.split(key, chunk_len))
        return params, opt_state, jax.tree.map(jnp.mean, stats)

    chunk_len = min(500, config.steps)
    rows, t0 = [], time.perf_counter()
    for i, k in enumerate(jax.random.split(k_train, -(-config.steps // chunk_len))):
        params, opt_state, (loss, pos, neg, inv) = chunk(params, opt_state, k, pool, labels, nxt)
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
