"""The value-threshold filter intervenes exactly when Q(s, a_nominal) < R and then takes argmax_a Q."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import barrax
from barrax.rl import DQNConfig, QNetwork
from barrax.svf import ValueCertificate


def test_filter_decision_and_certificate_sign():
    q = QNetwork(4, 2, DQNConfig(), key=jax.random.key(0))
    cert = ValueCertificate(q, 50.0)
    flt = cert.filter()
    obs = barrax.make("cartpole-balance").spec.sample_box(jax.random.key(1), 500)
    for a in (0, 1):
        action, info = jax.vmap(flt, in_axes=(None, 0, None))(jax.random.key(0), obs, jnp.int32(a))
        qs = jax.vmap(q)(obs)
        intervene = qs[:, a] < 50.0
        np.testing.assert_array_equal(np.asarray(info["intervened"]), np.asarray(intervene))
        expected = np.where(intervene, np.argmax(qs, axis=1), a)
        np.testing.assert_array_equal(np.asarray(action), expected)
    np.testing.assert_allclose(np.asarray(jax.vmap(cert)(obs)), np.asarray(jnp.max(jax.vmap(q)(obs), 1) - 50.0), rtol=1e-6)


def test_bounded_q_stays_in_zero_to_one_over_one_minus_gamma():
    q = QNetwork(4, 2, DQNConfig(gamma=0.99, bounded=True), key=jax.random.key(0))
    q = eqx.tree_at(lambda m: m.mlps[0].layers[-1].bias, q, jnp.asarray([1e3, -1e3]))
    values = jax.vmap(q)(jax.random.normal(jax.random.key(1), (100, 4)) * 100)
    assert float(values.min()) >= 0.0 and float(values.max()) <= 100.0 + 1e-4
