"""Algorithm 1 (soft_barrier.train) and soft-barrier runs: the quick preset on sde2d is safe with a valid, useful
bound, certifies S_0 and filters (`slow`); on a tiny run: counting, compile once, run save/load round trip; bad
input."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import barrax
from barrax import BarraxError
from barrax.envs.controllers import rocket_pd
from barrax.soft_barrier import train as sbt
from barrax.soft_barrier import trained


def _train_counting_traces(cfg):
    jax.clear_caches()  # another test in this process may have compiled the same bodies: count this run's traces
    before = list(sbt._TRACES)
    result = sbt.train(cfg, seed=0)
    return result, sbt._TRACES[len(before) :]


@pytest.fixture(scope="module")
def quick():
    """The quick preset on sde2d (minutes): its stated quality, checked by the `slow` tests."""
    return _train_counting_traces(sbt.preset("quick", "sde2d"))


@pytest.fixture(scope="module")
def tiny(sde2d_tiny):
    """A tiny run (the shared `sde2d_tiny` overrides): the loop's mechanics, which hold at any budget."""
    return _train_counting_traces(sbt.preset("quick", "sde2d", **sde2d_tiny))


@pytest.mark.slow
def test_quick_preset_on_sde2d_is_safe_and_its_bound_is_valid_and_useful(quick):
    result, _ = quick
    e = result.evaluation
    print({k: v for k, v in e.items() if isinstance(v, float)})
    assert e["eval_episodes"] == 500
    assert e["safe_rate"] >= 0.999
    assert 0.0 <= e["bound"] <= e["safe_rate"]  # the bound never exceeds the measured safe rate
    # Remark 2 at level c (1 - max B / c, the paper's reading) says something (the paper: 97.6 %) ...
    assert e["bound_no_slack"] >= 0.9
    # ... and the reported bound adds the sampled per-step supermartingale slacks: lower, and still above the
    # paper's 97.6 % here (seed 0: 0.984)
    assert 0.95 <= e["bound"] <= e["bound_no_slack"] <= 1 - e["bound_b_max"] + 1e-9  # dividing by c < 1 only lowers it
    assert 0 <= e["bound_slack_total"] <= 100 * max(e["bound_slack"], 0.0) + 1e-9
    assert 0 < e["delta"] < 0.3  # common random numbers: the model's pathwise error, not the noise
    assert e["eta_star"] <= 1.0 and e["eta_b_init_max"] < 0.05
    assert -100 < e["return_mean"] < -40  # the paper: -67.3 (4.9)


@pytest.mark.xdist_group("sde2d-tiny")
def test_every_real_step_and_unsafe_trajectory_is_counted(tiny):
    result, _ = tiny
    c, e, rows = result.config, result.evaluation, result.metrics
    assert [r["iteration"] for r in rows] == list(range(1, c.iterations + 1))
    assert rows[-1]["real_episodes"] == c.iterations * c.real_episodes
    assert all(a["real_steps"] < b["real_steps"] for a, b in zip(rows, rows[1:]))
    # the initial gain K = (-1, -1) enters the unsafe box: training counts those trajectories
    assert rows[0]["unsafe_trajectories"] >= 1 and rows[0]["train_unsafe_rate"] > 0.5
    extra = c.final_episodes + c.bound_trajectories + c.eval_episodes
    assert e["real_episodes"] == rows[-1]["real_episodes"] + extra
    assert e["real_steps"] >= rows[-1]["real_steps"] + c.bound_trajectories * 100 + e["eval_episodes"]
    assert e["unsafe_trajectories"] >= rows[-1]["unsafe_trajectories"] + e["eval_unsafe"]


@pytest.mark.xdist_group("sde2d-tiny")
def test_the_loop_compiles_once_across_iterations(tiny):
    _, traces = tiny
    assert traces.count("iteration") == 1  # Algorithm 1's whole iteration, vmapped over seeds (here one)
    assert traces.count("policy_update") == 1
    assert traces.count("diagnostics") == 1


@pytest.mark.xdist_group("sde2d-tiny")
def test_run_round_trip(tiny, tmp_path):
    result, _ = tiny
    run = trained.save(tmp_path / "run", result, seed=0)
    loaded = barrax.load(tmp_path / "run")
    assert loaded.method == "soft-barrier" and loaded.env_id == "sde2d"
    s = jax.vmap(loaded.env.spec.sample_initial)(jax.random.split(jax.random.key(1), 64))
    np.testing.assert_allclose(loaded.policy(s), run.policy(s), rtol=1e-6)
    np.testing.assert_allclose(loaded.policy(s), jax.vmap(result.policy)(s), rtol=1e-6)
    level = min(max(result.evaluation["bound"], 1e-6), 1 - 1e-6)  # the bound clipped into (0, 1)
    assert loaded.p == pytest.approx(level)
    h = 1.0 - jax.vmap(result.bound_barrier)(s) - level
    np.testing.assert_allclose(loaded.certificate(s), h, rtol=1e-5, atol=1e-6)
    other = trained.load(tmp_path / "run", p=0.5)
    np.testing.assert_allclose(other.certificate(s), h + level - 0.5, rtol=1e-5, atol=1e-6)
    with pytest.raises(BarraxError, match=r"level p must be a number in \(0, 1\), got 1.5"):
        loaded.with_level(1.5)
    for name in ("config.json", "metrics.jsonl", "eval.json", "checkpoint.eqx", "report.md", "figures/trajectories.png"):
        assert (tmp_path / "run" / name).is_file(), name
    assert "Soft barrier (Algorithm 1) on sde2d" in (tmp_path / "run" / "report.md").read_text()
    with pytest.raises(BarraxError, match="already exists"):
        trained.save(tmp_path / "run", result, seed=0)


@pytest.mark.slow
def test_quick_run_certifies_s0_and_its_filter_replaces_an_unsafe_push(quick, tmp_path):
    result, _ = quick
    trained.save(tmp_path / "run", result, seed=0)
    loaded = barrax.load(tmp_path / "run")
    s = jax.vmap(loaded.env.spec.sample_initial)(jax.random.split(jax.random.key(1), 64))
    assert bool(jnp.all(loaded.certificate(s) >= 0))  # S_0 is certified at the run's own level
    deep = jnp.asarray([[-0.5, 1.45]])  # the middle of the unsafe box
    assert float(loaded.certificate(deep)[0]) < 0
    # filter: keep a nominal action whose predicted next state is certified, replace one that is not
    a, info = loaded.filter(jax.random.key(0), s[0], loaded.policy(s[0]))
    assert not bool(info["intervened"]) and np.allclose(a, loaded.policy(s[0]))
    near = jnp.asarray([-0.5, 1.1])  # just below the box, heading up under a large push
    a, info = loaded.filter(jax.random.key(0), near, jnp.asarray([5.0]))
    assert bool(info["intervened"]) and np.allclose(a, loaded.policy(near))


def test_lambda_zero_is_a_supported_setting():
    cfg = sbt.preset("quick", "sde2d", lam=0.0)
    assert cfg.lam == 0.0
    env = barrax.envs.make_jax("sde2d")
    pol = sbt.init_policy(jax.random.key(0), env)
    model = barrax.models.neural_sde.init(jax.random.key(1), 2, 1, cfg.model)
    B = barrax.soft_barrier.init(jax.random.key(2), env.spec, cfg.barrier)
    one = dataclasses.replace(cfg, policy_steps=2, policy_rollouts=4)
    opt = sbt.init_policy_optimizer(pol, one)
    new, _, terms = sbt.policy_update(pol, opt, sbt.transition(model), B, env, jax.random.key(3), one)
    assert np.all(np.isfinite(np.asarray(terms["policy_loss"])))
    np.testing.assert_allclose(terms["policy_loss"], -terms["j_hat"] / env.spec.horizon, rtol=1e-6)
    assert not np.allclose(new.gain, pol.gain)  # J_hat alone moves the policy


def test_eta_takes_the_max_or_the_mean_over_the_rollouts():
    env = barrax.envs.make_jax("sde2d")
    cfg = sbt.preset("quick", "sde2d", policy_rollouts=8)
    pol = sbt.init_policy(jax.random.key(0), env)
    model = sbt.transition(barrax.models.neural_sde.init(jax.random.key(1), 2, 1, cfg.model))
    B = barrax.soft_barrier.init(jax.random.key(2), env.spec, cfg.barrier)
    eta = {}
    for over in ("max", "mean"):
        c = dataclasses.replace(cfg, eta_over=over)
        eta[over] = float(sbt._policy_objective(pol, model, B, env, jax.random.key(3), c)[1]["eta"])
    assert eta["max"] > eta["mean"] > 0  # same rollouts (same key): the max over 8 exceeds their mean
    one = dataclasses.replace(cfg, policy_rollouts=1)
    same = [
        float(sbt._policy_objective(pol, model, B, env, jax.random.key(3), dataclasses.replace(one, eta_over=o))[1]["eta"])
        for o in ("max", "mean")
    ]
    assert same[0] == same[1]


def test_initial_policies_are_the_codes_gains_and_the_pd_controllers():
    sde = sbt.init_policy(jax.random.key(0), barrax.envs.make_jax("sde2d"))
    np.testing.assert_allclose(sde(jnp.asarray([1.0, 2.0])), [-3.0])
    rocket = barrax.envs.make_jax("rocket")
    pol = sbt.init_policy(jax.random.key(0), rocket)
    s = rocket.reset(jax.random.key(0)).s
    np.testing.assert_allclose(pol(s), jnp.clip(rocket_pd(s), -20, 20), rtol=1e-6)  # zero MLP residual


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"env": "nope"}, "unknown env 'nope'; allowed: cartpole-balance"),
        ({"name": "huge"}, "unknown soft-barrier preset 'huge'; allowed: paper, quick, standard"),
        ({"lam": -1.0}, "bad soft-barrier config value lam=-1.0; allowed: a finite number >= 0"),
        ({"gamma": 0.0}, "bad soft-barrier config value gamma=0.0; allowed: a number in (0, 1]"),
        ({"iterations": 0}, "bad soft-barrier config value iterations=0; allowed: an integer >= 1"),
        ({"policy_activation": "gelu"}, "bad soft-barrier config value policy_activation='gelu'"),
        ({"loop_margin": -0.1}, "bad soft-barrier config value loop_margin=-0.1; allowed: a finite number >= 0"),
        ({"eta_over": "median"}, "bad soft-barrier config value eta_over='median'; allowed: max, mean"),
        ({"itterations": 3}, "bad soft-barrier config override"),
    ],
)
def test_bad_config_values_raise_barrax_errors_naming_them(kwargs, message):
    kwargs = dict(kwargs)
    name, env = kwargs.pop("name", "quick"), kwargs.pop("env", "sde2d")
    with pytest.raises(BarraxError) as err:
        sbt.preset(name, env, **kwargs)
    assert message in str(err.value)


def test_model_dt_must_be_the_systems():
    cfg = sbt.preset("quick", "sde2d")
    bad = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dt=0.1))
    with pytest.raises(BarraxError, match=r"model.dt=0.1; allowed: 0.06 \(sde2d's dt\)"):
        bad.validate()
    with pytest.raises(BarraxError, match="needs a continuous action box; cartpole-balance has Discrete"):
        sbt.SoftBarrierConfig(env="cartpole-balance").validate()
    with pytest.raises(BarraxError, match="needs a stochastic system .*; pendulum-upright is deterministic"):
        sbt.SoftBarrierConfig(env="pendulum-upright").validate()


def test_cli_rejects_an_unknown_env_and_preset_in_one_line(cli):
    for args, message in (
        (["--env", "nope"], "unknown env 'nope'; allowed: cartpole-balance"),
        (["--preset", "huge"], "unknown preset 'huge'; allowed: paper, quick, standard"),
    ):
        proc = cli("train", "soft-barrier", *args, check=False)
        assert proc.returncode == 2
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], proc.stderr
