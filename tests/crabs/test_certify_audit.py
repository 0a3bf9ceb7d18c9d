"""The audit before a certificate is accepted finds the counterexamples on the states the policy will visit."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from barrax.crabs.certificate import handcrafted
from barrax.crabs.certify import audit
from barrax.envs import make_jax


class _Model(eqx.Module):
    """A one-member 'ensemble' with a given next-state map."""

    fn: callable = eqx.field(static=True)

    def means(self, s, a):
        return self.fn(s, a)[None]


def _setup():
    env = make_jax("pendulum-upright")
    spec = env.spec
    s0 = env.reset(jax.random.key(0)).s
    h = handcrafted(spec, s0, (8,), key=jax.random.key(1))
    low, high = jnp.asarray(spec.box_low, jnp.float32), jnp.asarray(spec.box_high, jnp.float32)
    return env, h, s0, low, high


def test_audit_finds_the_rollout_that_leaves_the_certified_set():
    env, h, s0, low, high = _setup()
    push = lambda s: jnp.full((1,), 2.0)  # noqa: E731
    model = _Model(lambda s, a: env.dynamics(s, a))
    states, mask = audit(h, model, push, jax.random.key(2), low, high, s0, 0.01, 0, 8, 60)
    mask = np.asarray(mask)
    assert mask.any()
    # every flagged state is certified and its successor is predicted outside C_h (up to eps)
    flagged = states[mask]
    assert np.all(np.asarray(jax.vmap(h)(flagged)) >= 0)
    nxt = jax.vmap(lambda s: env.dynamics(s, push(s)))(flagged)
    assert np.all(np.asarray(jax.vmap(h)(nxt)) - 0.01 < 0)


def test_audit_passes_a_model_that_stays_certified():
    env, h, s0, low, high = _setup()
    back = _Model(lambda s, a: s0)  # every successor is the start state, which h certifies
    states, mask = audit(h, back, lambda s: jnp.zeros(1), jax.random.key(3), low, high, s0, 0.01, 5000, 8, 20)
    assert states.shape == (5000 + 8 * 20, 2) and not np.asarray(mask).any()
