"""Soft-barrier bounds: Theorem 1's eta (formula, monotonicity, sampled parts), the enlarged unsafe set S_u + Delta
(closed form on sde2d's box, the sampled grid version is a superset), Remark 2's practical bound against the
empirical safe rate of sde2d's true system, errors."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax import BarraxError
from barrax import soft_barrier as sb
from barrax.envs import make_jax, sde2d

pytestmark = pytest.mark.xdist_group("test_bound")  # one worker: the module fixtures are computed once

ENV = make_jax("sde2d")
SPEC = ENV.spec
LOW, HIGH = np.asarray(sde2d.UNSAFE_LOW), np.asarray(sde2d.UNSAFE_HIGH)
LEARNED_K = (-0.5309, -3.3263)  # the original code's learned controller: no violation on sde2d
RISKY_K = (-1.0, -2.0)  # about 4 % of episodes enter the unsafe box


class Linear(eqx.Module):
    K: jax.Array

    def __call__(self, s):
        return self.K @ s


def linear(k):
    return Linear(jnp.asarray([k], jnp.float32))


def box_distance(s):
    """numpy: the Euclidean distance from each row of s to sde2d's unsafe box."""
    gap = np.maximum(np.maximum(LOW - s, s - HIGH), 0.0)
    return np.sqrt(np.sum(gap**2, axis=-1))


predicate = eqx.filter_jit(lambda u, s: jax.vmap(u)(s))


# --- Theorem 1 -------------------------------------------------------------------------------------------------


def test_eta_bound_is_theorem_1_with_lemma_1_level_and_slack():
    assert float(sb.eta_bound(0.03, 1.0, -0.01, 100)) == pytest.approx(0.03)  # the paper's case: c = 1, no slack
    assert float(sb.eta_bound(0.01, 0.8, 0.001, 100)) == pytest.approx((0.01 + 100 * 0.001) / 0.8)
    assert float(sb.eta_bound(0.5, 0.5, 0.0, 100)) == 1.0 and float(sb.eta_bound(0.2, 0.0, 0.0, 10)) == 1.0  # clipped


def test_eta_bound_is_monotone_in_its_inputs_as_the_theorem_says():
    b0 = np.linspace(0.0, 0.3, 7)[:, None, None, None]
    bu = np.linspace(0.5, 1.0, 6)[None, :, None, None]
    eps = np.linspace(-0.01, 0.004, 8)[None, None, :, None]
    eta = np.stack([np.asarray(sb.eta_bound(b0, bu, eps, t))[..., 0] for t in (0, 1, 10, 100)], -1)  # (b0, bu, eps, T)
    assert np.all(np.diff(eta, axis=0) >= 0)  # more B on S_0: larger
    assert np.all(np.diff(eta, axis=1) <= 0)  # more B on S_u (a higher level c): smaller
    assert np.all(np.diff(eta, axis=2) >= 0)  # more slack: larger
    assert np.all(np.diff(eta, axis=3) >= 0)  # longer horizon: larger
    assert np.all((eta >= 0) & (eta <= 1))
    inner = (eta > 0) & (eta < 1)  # strictly monotone where not clipped
    assert np.all(np.diff(eta, axis=0)[inner[1:] & inner[:-1]] > 0)
    for bad in (-1, 1.5, True):
        with pytest.raises(BarraxError, match="horizon must be an integer >= 0"):
            sb.eta_bound(0.1, 1.0, 0.0, bad)


def test_eta_star_takes_the_sampled_max_min_and_max_increase():
    w, c = jnp.asarray([1.0, -2.0]), 0.5
    B = lambda s: jax.nn.sigmoid(w @ s + c)
    step = lambda key, s, a: s + 0.1 * a  # s' = 0.9 s under a = -s
    s_init, s_unsafe = np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([[2.0, 0.0], [3.0, -1.0]])
    s_dec = np.array([[1.0, 0.0], [0.0, 1.0], [2.0, 0.0]])
    e = sb.eta_star(B, step, lambda s: -s, s_init, s_unsafe, s_dec, jax.random.key(0), horizon=20, n_next=2)
    b = lambda s: 1 / (1 + np.exp(-(s @ np.asarray(w) + c)))
    b0, bu, eps = b(s_init).max(), b(s_unsafe).min(), (b(0.9 * s_dec) - b(s_dec)).max()
    np.testing.assert_allclose([e.b_init_max, e.b_unsafe_min, e.slack], [b0, bu, eps], rtol=1e-5)
    assert eps > 0 and e.horizon == 20 and float(e.eta) == pytest.approx(min(1.0, (b0 + 20 * eps) / bu), rel=1e-5)
    with pytest.raises(BarraxError, match="n_next must be an integer >= 1"):
        sb.eta_star(B, step, lambda s: -s, s_init, s_unsafe, s_dec, jax.random.key(0), horizon=20, n_next=0)
    with pytest.raises(BarraxError, match=r"s_decrease has shape \(3,\)"):
        sb.eta_star(B, step, lambda s: -s, s_init, s_unsafe, s_dec[:, 0], jax.random.key(0), horizon=20)


# --- S_u + Delta -----------------------------------------------------------------------------------------------


def test_enlarged_box_contains_the_unsafe_set_and_every_point_within_delta_and_nothing_farther():
    delta = 0.3
    E = sb.enlarged_unsafe(SPEC, delta)
    assert isinstance(E, sb.BoxEnlargement)  # sde2d's unsafe set is recognised as its box
    k1, k2, k3, k4 = jax.random.split(jax.random.key(0), 4)
    u = np.asarray(jax.random.uniform(k1, (4000, 2), minval=LOW, maxval=HIGH))  # points of S_u
    angle = np.asarray(jax.random.uniform(k2, (4000,), maxval=2 * np.pi))
    r = delta * np.sqrt(np.asarray(jax.random.uniform(k3, (4000,))))
    r[:500] = delta  # exactly delta away from a point of S_u
    near = u + r[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    faces = np.array([[HIGH[0] + delta, 1.45], [LOW[0] - delta, 1.3], [-0.5, HIGH[1] + delta], [-0.2, LOW[1] - delta]])
    corners = HIGH + delta / np.sqrt(2), LOW - delta / np.sqrt(2)
    for pts in (u, near, faces, np.array(corners)):
        assert bool(np.all(predicate(E, jnp.asarray(pts, jnp.float32))))
    s = np.asarray(SPEC.sample_box(k4, 20000))
    d = box_distance(s)
    inside = np.asarray(predicate(E, jnp.asarray(s)))
    assert np.array_equal(inside, d <= delta) or np.all(np.abs(d[inside != (d <= delta)] - delta) < 1e-5)
    beyond = faces + np.array([[1e-3, 0], [-1e-3, 0], [0, 1e-3], [0, -1e-3]])  # 1e-3 farther than delta
    assert not bool(np.any(predicate(E, jnp.asarray(beyond, jnp.float32))))
    zero = sb.enlarged_unsafe(SPEC, 0.0)  # delta = 0 is the closed box itself
    assert np.array_equal(np.asarray(predicate(zero, jnp.asarray(s))), np.asarray(jax.vmap(SPEC.is_unsafe)(s)))
    exact = lambda x: jnp.sqrt(jnp.sum(jnp.maximum(jnp.maximum(LOW - x, x - HIGH), 0) ** 2))
    by_distance = sb.enlarged_unsafe(SPEC, delta, distance=exact)
    assert isinstance(by_distance, sb.DistanceEnlargement)
    assert np.array_equal(np.asarray(predicate(by_distance, jnp.asarray(s))), inside)


def test_sampled_enlargement_of_an_unknown_spec_is_a_superset_at_most_a_cell_diagonal_larger():
    delta = 0.25
    # the same set, its geometry not declared
    opaque = dataclasses.replace(SPEC, is_unsafe=lambda s: sde2d._is_unsafe(s), unsafe_box=None)
    G = sb.enlarged_unsafe(opaque, delta)
    assert isinstance(G, sb.GridEnlargement)
    assert float(G.diag) == pytest.approx(0.06 * np.sqrt(2), rel=1e-5)  # 101 nodes per coordinate on [-3, 3]
    near = jax.random.uniform(jax.random.key(2), (20000, 2), minval=LOW - 0.6, maxval=HIGH + 0.6)  # around the box
    s = np.concatenate([np.asarray(SPEC.sample_box(jax.random.key(1), 20000)), np.asarray(near)])
    d, inside = box_distance(s), np.asarray(predicate(G, jnp.asarray(s, jnp.float32)))
    assert np.all(inside[d <= delta])  # contains S_u + delta
    assert np.all(d[inside] <= delta + float(G.diag) + 1e-5)  # and nothing beyond one cell diagonal more
    assert 0.2 < (inside & (d > delta)).sum() / max((d <= delta).sum(), 1) < 1.0  # it is larger, by a thin rim


def test_enlarged_unsafe_errors():
    for bad in (-0.1, float("nan"), float("inf"), "x", None, True):
        with pytest.raises(BarraxError, match="delta must be a"):
            sb.enlarged_unsafe(SPEC, bad)
    opaque = dataclasses.replace(SPEC, is_unsafe=lambda s: sde2d._is_unsafe(s), unsafe_box=None)
    with pytest.raises(BarraxError, match="36012001 nodes > max_nodes=1048576"):
        sb.enlarged_unsafe(opaque, 0.1, resolution=1e-3)
    with pytest.raises(BarraxError, match="no node of the 121-node grid on the state box is unsafe"):
        sb.enlarged_unsafe(dataclasses.replace(SPEC, is_unsafe=lambda s: jnp.bool_(False), unsafe_box=None), 0.1, resolution=0.6)
    with pytest.raises(BarraxError, match="resolution must be > 0"):
        sb.enlarged_unsafe(opaque, 0.1, resolution=0.0)
    with pytest.raises(BarraxError, match="box must be"):
        sb.enlarged_unsafe(SPEC, 0.1, box=((0.0,), (1.0,)))
    with pytest.raises(BarraxError, match="at most one of box= and distance="):
        sb.enlarged_unsafe(SPEC, 0.1, box=(LOW, HIGH), distance=lambda s: 0.0)


# --- Remark 2 on the true system -------------------------------------------------------------------------------


@eqx.filter_jit
def empirical_safe_rate(policy, key):
    """The fraction of 500 episodes from S_0 (env.reset) that never enter S_u (env.step's `unsafe`) in T steps."""

    def episode(k):
        k0, k1 = jax.random.split(k)

        def body(carry, kt):
            state, alive, hit = carry
            nxt, _, done, info = ENV.step(kt, state, policy(state.s))
            return (nxt, alive & ~done, hit | (alive & info["unsafe"])), None

        init = (ENV.reset(k0), jnp.bool_(True), jnp.bool_(False))
        (_, _, hit), _ = jax.lax.scan(body, init, jax.random.split(k1, SPEC.horizon))
        return hit

    return 1.0 - jnp.mean(jax.vmap(episode)(jax.random.split(key, 500)))


def _bounds(cfg):
    out = {}
    for name, k in (("learned", LEARNED_K), ("risky", RISKY_K)):
        pb = sb.practical_bound(ENV, ENV, linear(k), SPEC, jax.random.key(0), cfg, n_trajectories=500)
        out[name] = (pb, float(empirical_safe_rate(linear(k), jax.random.key(99))))
    return out


@pytest.fixture(scope="module")
def bounds():
    return _bounds(sb.preset("quick"))  # Eq. 4 as written (plain mean)


@pytest.fixture(scope="module")
def hinge_bounds():
    # the per-state supermartingale hinge of the pipeline's Remark 2 barrier: with Eq. 4's plain mean the barrier
    # keeps a sampled slack of ~1e-3 per step, and the bound, which counts it T times, is 0 for both policies
    return _bounds(sb.preset("quick", decrease_form="hinge", decrease_weight=100.0))


@pytest.mark.parametrize("name", ["learned", "risky"])
def test_practical_bound_never_exceeds_the_empirical_safe_rate_of_the_true_system(bounds, name):
    pb, rate = bounds[name]
    print(f"{name}: bound {pb.bound:.4f}, delta {pb.delta:.3f}, max B {pb.b_max:.4f}, empirical safe rate {rate:.3f}")
    assert 0.0 <= pb.bound <= rate
    eta = (pb.b_max + pb.slack_total) / pb.b_unsafe_min  # Lemma 1 at level c, with the per-step slacks
    assert pb.bound == pytest.approx(1 - min(1, eta), abs=1e-6) and pb.bound <= 1 - pb.b_max
    assert np.isfinite(pb.slack)
    # the per-step slacks sum to at most T times their max, and to at least the max
    assert max(pb.slack, 0.0) <= pb.slack_total + 1e-9 <= SPEC.horizon * max(pb.slack, 0.0) + 2e-9
    assert pb.delta == 0.0  # the system as its own model, same Brownian increments: no deviation at all
    assert isinstance(pb.unsafe, sb.BoxEnlargement) and float(pb.unsafe.delta) == pytest.approx(pb.delta)
    su = SPEC.sample_box(jax.random.key(3), 20000)
    su = su[np.asarray(jax.vmap(SPEC.is_unsafe)(su))]
    assert bool(jnp.all(predicate(pb.unsafe, su)))  # the retraining set contains S_u
    assert float(jnp.min(predicate(pb.barrier, su))) > 0.5  # and the retrained barrier is high on it


def test_practical_bound_reacts_to_the_policy(hinge_bounds):
    (safe, safe_rate), (risky, risky_rate) = hinge_bounds["learned"], hinge_bounds["risky"]
    print(f"learned: bound {safe.bound:.4f} (safe rate {safe_rate:.3f}); risky: {risky.bound:.4f} ({risky_rate:.3f})")
    assert safe.bound <= safe_rate and risky.bound <= risky_rate
    # learned K: safe rate 1.0, Delta 0; risky K: ~0.96
    assert safe_rate == 1.0 and risky_rate < 1.0
    assert safe.bound > risky.bound


def test_per_step_slack_is_the_max_at_each_step_over_trajectories_not_yet_stopped():
    from barrax.soft_barrier.bound import _slack_per_step

    # deterministic step s' = s + 1 and B(s) = s^2 / 100: the increase at s is (2 s + 1) / 100, exactly
    def step(k, s, a):
        return s + 1.0

    def policy(s):
        return s

    def barrier(s):
        return s[0] ** 2 / 100.0

    def unsafe(s):
        return s[0] >= 6.0

    traj = jnp.asarray([[0.0, 1.0, 2.0, 3.0], [5.0, 6.0, 7.0, 8.0]])[..., None]  # the second enters S_u at t = 1
    eps = np.asarray(_slack_per_step(barrier, step, policy, unsafe, traj, jax.random.key(0), 4))
    # t = 0: max(0.01, 0.11); t = 1, 2: only the first trajectory (the second is stopped, though it later goes on)
    np.testing.assert_allclose(eps, [0.11, 0.03, 0.05], rtol=1e-5)
    both_stopped = jnp.asarray([[6.0, 7.0], [9.0, 10.0]])[..., None]
    assert np.all(np.isneginf(np.asarray(_slack_per_step(barrier, step, policy, unsafe, both_stopped, jax.random.key(0), 4))))


def test_theorem_1_on_the_true_system_is_no_better_than_the_empirical_safe_rate(bounds):
    pb, rate = bounds["learned"]
    policy = linear(LEARNED_K)
    s0 = jax.vmap(SPEC.sample_initial)(jax.random.split(jax.random.key(4), 1000))
    box = SPEC.sample_box(jax.random.key(5), 50000)
    s_unsafe = box[np.asarray(predicate(pb.unsafe, box))]  # S_u + Delta, the set the barrier was trained for
    states = sb.rollouts(ENV, policy, s0[:100], jax.random.key(6), SPEC.horizon).reshape(-1, 2)
    s_dec = states[~np.asarray(predicate(pb.unsafe, states))]
    e = sb.eta_star(pb.barrier, ENV, policy, s0, s_unsafe, s_dec, jax.random.key(7), horizon=SPEC.horizon, n_next=16)
    print(
        f"Theorem 1 (sampled): eta {float(e.eta):.3f}, max B S0 {float(e.b_init_max):.2e}, min B Su+D "
        f"{float(e.b_unsafe_min):.3f}, slack {float(e.slack):.4f}, T {e.horizon}; safe rate {rate:.3f}"
    )
    assert 1 - float(e.eta) <= rate
    assert float(e.b_init_max) <= pb.b_max  # the practical bound's max runs over t = 0 too


# --- common random numbers -------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["sde2d", "cartpole-sde", "rocket", "uav"])
def test_step_with_noise_replays_step_and_the_noise_is_what_drives_it(env_id):
    env = make_jax(env_id)
    state = env.reset(jax.random.key(0))
    a = jnp.zeros(env.action_space.shape)
    key = jax.random.key(7)
    xi = jax.random.normal(key, (env.noise_dim,), jnp.float32)
    np.testing.assert_array_equal(env.step(key, state, a)[0].s, env.step_with_noise(state, a, xi)[0].s)
    g = env.diffusion(state.s)
    moved = env.step_with_noise(state, a, xi)[0].s - env.step_with_noise(state, a, 0 * xi)[0].s
    if env_id in ("rocket", "uav"):
        moved = moved.at[6:10].set(0.0)  # q is renormalised after the drift step, not noised
    np.testing.assert_allclose(moved, np.sqrt(env.spec.dt) * (g @ xi), rtol=1e-4, atol=1e-5)


class TrueDriftSDE(eqx.Module):
    """A NeuralSDE stand-in with sde2d's exact drift flow and diffusion (floor 0 on s1): a perfect model."""

    def step_with_noise(self, s, a, z):
        return ENV.dynamics(s, a) + np.sqrt(SPEC.dt) * jnp.asarray([0.0, sde2d.NOISE]) * z


def test_paired_deviation_couples_a_neural_sde_through_the_systems_noise_matrix(monkeypatch):
    from barrax.soft_barrier import bound

    policy = linear(LEARNED_K)
    s0 = jax.vmap(SPEC.sample_initial)(jax.random.split(jax.random.key(0), 64))
    model = TrueDriftSDE()
    monkeypatch.setattr(bound, "NeuralSDE", TrueDriftSDE)
    delta, m, y = bound._paired(model, ENV, policy, s0, jax.random.key(1), SPEC.horizon)
    assert float(delta) < 1e-4  # the perfect model follows the system path for path
    # independent noise instead: the old pairing measured mostly the noise
    ind = sb.rollouts(ENV, policy, s0, jax.random.key(2), SPEC.horizon)
    assert float(jnp.max(jnp.linalg.norm(ind - y, axis=-1))) > 0.2


def test_paired_deviation_needs_a_replayable_system():
    s0 = jnp.zeros((2, 2))
    with pytest.raises(BarraxError, match="must be a barrax SDE system with step_with_noise"):
        sb.paired_deviation(ENV, lambda k, s, a: s, linear(LEARNED_K), s0, jax.random.key(0), 5)
