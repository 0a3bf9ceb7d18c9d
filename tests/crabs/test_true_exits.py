"""The run's true-dynamics diagnostic: certified states whose true successor leaves C_h are counted, and only those."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from barrax.crabs import cotrain, lyapunov
from barrax.crabs.certificate import Barrier
from barrax.envs import make_jax


class _Env(eqx.Module):
    spec: object = eqx.field(static=True)
    fn: callable = eqx.field(static=True)

    def dynamics(self, s, a):
        return self.fn(s)


def test_true_exits_counts_the_certified_states_that_the_true_step_takes_out():
    spec = make_jax("pendulum-upright").spec
    s0 = jnp.zeros(2)
    quad = lyapunov.Quadratic(jnp.diag(jnp.array([4.0, 0.05])), s0, s0, jnp.asarray(0.2), 8.0, spec.margin)
    h = lyapunov.certificate(Barrier(spec, s0, (8,), key=jax.random.key(0)), quad)
    policy = lambda s: jnp.zeros(1)  # noqa: E731
    key = jax.random.key(1)
    checked, exits = cotrain._true_exits(h, _Env(spec, lambda s: 1.1 * s), policy, key, 20_000)
    # the same draws, counted directly: certified, and h < 0 after the expanding step
    s = quad.sample(key, 20_000, 1.3)
    inside = np.asarray(jax.vmap(h)(s) >= 0)
    out = np.asarray(jax.vmap(lambda s: h(1.1 * s))(s) < 0)
    assert int(checked) == inside.sum() > 5000 and int(exits) == (inside & out).sum() > 500
    # a contracting true step takes no certified state out
    assert int(cotrain._true_exits(h, _Env(spec, lambda s: 0.5 * s), policy, key, 20_000)[1]) == 0
    # the handcrafted barrier has no prior: the box is sampled instead
    from barrax.crabs.certificate import handcrafted

    hc = handcrafted(spec, s0, (8,), key=jax.random.key(2))
    checked, exits = cotrain._true_exits(hc, _Env(spec, lambda s: 3.0 * s), policy, key, 20_000)
    assert 0 < int(exits) < int(checked) < 20_000
