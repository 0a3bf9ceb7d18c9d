"""Branch-and-bound proofs: true certificates are PROVED, wrong ones REFUTED with states that really violate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax._errors import BarraxError
from barrax.envs import interval_barrier
from barrax.verify import ClosedLoop, prove

BOX = ((-1.2, -1.2), (1.2, 1.2))


def _margin(s):
    return jnp.maximum(interval_barrier(s[0], -1.0, 1.0), interval_barrier(s[1], -1.0, 1.0))


def _disk(s):
    return 0.5 - jnp.sum(s**2)


def _linear_loop(gain, alpha=1.0):
    return ClosedLoop(_disk, lambda s, a: gain * s + a, _margin, *BOX, alpha=alpha, policy=lambda s: jnp.zeros(2))


@pytest.mark.parametrize("alpha", [1.0, 0.5])
def test_contracting_system_is_proved(alpha):
    result = prove(_linear_loop(0.8, alpha), budget=60)
    assert result.status == "PROVED", result.summary()
    assert result.proved_fraction == pytest.approx(1.0) and result.unresolved_fraction == 0.0


def test_expanding_system_is_refuted_with_real_counterexamples():
    loop = _linear_loop(1.1)
    result = prove(loop, budget=60)
    assert result.status == "REFUTED"
    states = jnp.asarray(result.counterexamples, jnp.float32)
    assert len(states) > 0
    h, h_next = jax.vmap(_disk)(states), jax.vmap(lambda s: _disk(1.1 * s))(states)
    assert bool(jnp.all(h >= 0)) and bool(jnp.all(h_next < 0))


def test_decrease_condition_is_checked_not_only_invariance():
    """h(s) = 0.5 - s0 and s0' = s0 / 2 + 0.1 give h(s') = h(s) / 2 + 0.15: invariant, and h(s') >= (1 - alpha) h(s)
    holds everywhere for alpha = 0.6 but fails where h > 1.5 (s0 < -1) for alpha = 0.4."""
    margin = lambda s: interval_barrier(s[0], -2.0, 1.0)
    step = lambda s, a: jnp.stack([0.5 * s[0] + 0.1, 0.5 * s[1]]) + a

    def loop(alpha):
        return ClosedLoop(lambda s: 0.5 - s[0], step, margin, *BOX, alpha=alpha, policy=lambda s: jnp.zeros(2))

    assert prove(loop(1.0), budget=60).status == "PROVED"
    assert prove(loop(0.6), budget=60).status == "PROVED"
    refuted = prove(loop(0.4), budget=60)
    assert refuted.status == "REFUTED"
    cx = np.asarray(refuted.counterexamples)
    assert np.all(cx[:, 0] < -1.0)  # where h > 1.5: the decrease really is too fast there


def _discrete_loop(sign):
    """s' = s + 0.1 a with a in {-1, +1} on both coordinates; the policy's argmax moves towards 0 (sign = 1)."""
    actions = jnp.asarray([-1.0, 1.0])
    scores = lambda s: sign * jnp.stack([s[0] + s[1], -(s[0] + s[1])])
    step = lambda s, a: jnp.stack([s[0] + 0.1 * a, 0.5 * s[1]])
    h = lambda s: 0.25 - s[0] ** 2 - s[1] ** 2
    return ClosedLoop(h, step, _margin, *BOX, alpha=1.0, scores=scores, actions=actions)


def test_discrete_argmax_policy():
    """Moving s0 by 0.1 towards 0 keeps |s| <= 0.5... only if the argmax picks the right action in every box."""
    good = prove(_discrete_loop(1.0), budget=60)
    assert good.status == "PROVED", good.summary()
    bad = prove(_discrete_loop(-1.0), budget=60)
    assert bad.status == "REFUTED"
    cx = np.asarray(bad.counterexamples)
    assert np.all(0.25 - cx[:, 0] ** 2 - cx[:, 1] ** 2 >= 0)


def test_out_of_budget_is_unknown_with_the_unresolved_volume():
    result = prove(_linear_loop(0.8), budget=1e-9)
    assert result.status == "UNKNOWN" and result.unresolved_fraction == pytest.approx(1.0)


def test_bad_closed_loops_are_rejected():
    with pytest.raises(BarraxError, match="exactly one"):
        ClosedLoop(_disk, lambda s, a: s, _margin, *BOX)
    with pytest.raises(BarraxError, match="alpha"):
        ClosedLoop(_disk, lambda s, a: s, _margin, *BOX, alpha=0.0, policy=lambda s: s)
    with pytest.raises(BarraxError, match="box"):
        ClosedLoop(_disk, lambda s, a: s, _margin, (1.0, 1.0), (0.0, 2.0), policy=lambda s: s)
