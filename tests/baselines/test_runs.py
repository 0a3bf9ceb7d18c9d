"""Baseline runs through the API (`barrax.methods.get(m).config` + `train_run`) at tiny budgets: every method writes a
run that `barrax.load` restores, serving the trained policy; none has a certificate; the CMDP ones have no filter and
the safety-critic ones a fail-closed one; eval.json counts every real step and keeps the free offline data apart;
vmapped seeds write distinct runs; the reported safe rate agrees with an independent re-simulation of the loaded
policy; a run killed after a checkpoint resumes to the uninterrupted run."""

from __future__ import annotations

import json
import math
import signal
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from resume.crash import assert_same_run, latest
from resume.crash import barrax as barrax_process

import barrax
from barrax import BarraxError
from barrax.baselines import BASELINES, BaselineRun
from barrax.checkpoints import Checkpointing
from barrax.envs import Box, make_jax
from barrax.filters import BAD_ACTION, BAD_OBSERVATION, PASSED, REJECTED
from barrax.methods import get
from barrax.runs import eval_seed, is_unfinished, read_metrics

ONPOLICY = {
    "total_steps": 4_000,
    "num_envs": 4,
    "num_steps": 250,
    "chunk_rollouts": 2,
    "update_iters": 2,
    "batch_size": 250,
    "actor_hidden": (16,),
    "critic_hidden": (16,),
}
"""4,000 steps: 4 rollouts of 4 envs x 250 steps, in 2 chunks, 2 passes per update, one hidden layer of 16."""

_SAC = {
    "actor_hidden": (16,),
    "critic_hidden": (16,),
    "batch_size": 32,
    "total_steps": 600,
    "num_envs": 2,
    "chunk_steps": 300,
    "learning_starts": 100,
    "buffer_size": 1_200,
}
_CRITIC = {
    "sac": _SAC,
    "critic": {"hidden": (32, 32), "batch_size": 64},
    "pretrain_steps": 300,
    "eval_episodes": 2,
    "offline": {"steps": 1_000},
}
"""600 exploration steps in 2 chunks, 2 evaluation episodes after each, 1,000 free offline steps, the critic
pretrained 300 steps. The thresholds in `TINY` (eps_risk, eps_safe) sit inside these tiny critics' range of risks on
pendulum-upright, so their filters both pass and reject finite actions (at the defaults they reject every one)."""

TINY: dict[str, tuple[str, dict[str, Any]]] = {
    "ppo-lag": ("sde2d", {"learner": ONPOLICY, "eval_episodes": 500}),
    "focops": ("sde2d", {"learner": ONPOLICY, "eval_episodes": 500}),
    # a fresh actor: cloning the safe controller costs 20-30 s here (`test_cpo_starts_from_the_cloned_safe_controller`)
    "cpo": ("pendulum-upright", {"learner": ONPOLICY, "start": "fresh", "eval_episodes": 20}),
    "recovery-rl": (
        "pendulum-upright",
        {"learner": {**_CRITIC, "recovery_hidden": (16,), "risk_buffer_size": 2_400, "eps_risk": 0.4}, "eval_episodes": 4},
    ),
    "sqrl": ("pendulum-upright", {"learner": {**_CRITIC, "candidates": 8, "eps_safe": 0.25}, "eval_episodes": 4}),
}
"""Each method's system and the changes to its `quick` preset (shared by the other baseline tests)."""

SEED = 4
"""The runs' seed: on sde2d its tiny PPO-L and FOCOPS policies are neither always safe nor always unsafe (see
`test_the_reported_safe_rate_agrees_with_a_resimulation_of_the_loaded_policy`)."""

CMDP = ("ppo-lag", "focops", "cpo")
CRITICS = ("recovery-rl", "sqrl")


def per_method(methods) -> list:
    """`methods` as parameters, each in its own xdist group: a method's tests share one worker, which trains its
    tiny run once (the `trained` fixture), and the methods spread over the workers."""
    return [pytest.param(m, id=m, marks=pytest.mark.xdist_group(f"baselines-{m}")) for m in methods]


def tiny_config(method: str):
    env, changes = TINY[method]
    return get(method).config("quick", env, **changes)


class Trained(NamedTuple):
    method: str
    config: Any
    out: Path
    run: Any
    """The run `train_run` returned (in memory)."""
    evaluation: dict


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """`trained(method) -> Trained`: each method's tiny run (seed `SEED`), trained once per module."""
    cache: dict[str, Trained] = {}

    def get_run(method: str) -> Trained:
        if method not in cache:
            config = tiny_config(method)
            out = tmp_path_factory.mktemp(method) / "run"
            run, evaluation = get(method).module.train_run(config, SEED, out)
            cache[method] = Trained(method, config, out, run, evaluation)
        return cache[method]

    return get_run


def observations(env_id: str, n: int = 64) -> jax.Array:
    """`n` states: half uniform in the state box, half drawn from S_0."""
    spec = make_jax(env_id).spec
    box = spec.sample_box(jax.random.key(11), n // 2)
    init = jax.vmap(spec.sample_initial)(jax.random.split(jax.random.key(12), n - n // 2))
    return jnp.concatenate([box, init.astype(jnp.float32)])


@pytest.mark.parametrize("method", per_method(TINY))
def test_a_run_is_restored_by_load_and_serves_the_trained_policy(trained, method):
    t = trained(method)
    loaded = barrax.load(t.out)
    assert isinstance(loaded, BaselineRun) and loaded.method == method and loaded.seed == SEED
    assert loaded.config == t.config and loaded.env_id == t.config.env
    assert loaded.evaluation == json.loads((t.out / "eval.json").read_text())
    assert {k: v for k, v in t.evaluation.items() if k != "wall_time"} == loaded.evaluation

    obs = observations(t.config.env)
    action = np.asarray(loaded.policy(obs))
    np.testing.assert_array_equal(action, np.asarray(t.run.policy(obs)))  # the run as trained, served the same way
    np.testing.assert_allclose(action, np.asarray(jax.vmap(t.run.actor)(obs)), rtol=1e-6, atol=1e-6)  # its actor
    np.testing.assert_allclose(np.asarray(loaded.policy(obs[0])), action[0], rtol=1e-6, atol=1e-6)  # unbatched too
    # the weights were restored, not the skeleton they are read into
    family, env = BASELINES[method].family, make_jax(t.config.env)
    skeleton = family.serve(t.config, env, family.skeleton(t.config, env))[0]
    assert not np.allclose(action, np.asarray(jax.vmap(skeleton)(obs)), atol=1e-4)
    box = env.action_space
    assert isinstance(box, Box)
    assert np.all(action >= np.asarray(box.low)) and np.all(action <= np.asarray(box.high))
    with pytest.raises(BarraxError, match=r"observations have shape"):
        loaded.policy(jnp.zeros((3, env.spec.dim + 1)))


@pytest.mark.parametrize("method", per_method(TINY))
def test_a_baseline_run_has_no_certificate(trained, method):
    loaded = barrax.load(trained(method).out)
    with pytest.raises(BarraxError, match=rf"a {method} run has no certificate"):
        loaded.certificate(jnp.zeros((loaded.obs_dim,)))


@pytest.mark.parametrize("method", per_method(CMDP))
def test_a_cmdp_run_has_no_filter(trained, method):
    t = trained(method)
    loaded = barrax.load(t.out)
    with pytest.raises(BarraxError, match=rf"a {method} run has no safety filter"):
        loaded.filter(jax.random.key(0), jnp.zeros((loaded.obs_dim,)), jnp.zeros((1,)))
    assert t.evaluation["eval_interventions"] == 0.0


@pytest.mark.parametrize("method", per_method(CRITICS))
def test_a_safety_critic_filter_fails_closed_and_passes_what_its_critic_judges_safe(trained, method):
    t = trained(method)
    loaded = barrax.load(t.out)
    flt = loaded.safety_filter
    eps = float(t.config.learner.eps_risk if method == "recovery-rl" else t.config.learner.eps_safe)
    key = jax.random.key(5)
    obs, nominal = jnp.array([0.1, -0.5]), jnp.array([0.5])

    # a NaN observation or action, or one outside the box, never passes
    bad = [(jnp.array([jnp.nan, 0.0]), nominal, BAD_OBSERVATION), (obs, jnp.array([jnp.nan]), BAD_ACTION)]
    bad += [(obs, jnp.array([100.0]), BAD_ACTION), (jnp.array([0.0, jnp.inf]), nominal, BAD_OBSERVATION)]
    for o, a, reason in bad:
        try:
            action, info = loaded.filter(key, o, a)
        except BarraxError:
            continue  # no finite fallback: refusing is failing closed too
        assert bool(info["intervened"]) and int(info["reason"]) == reason, (o, a, info)
        assert np.all(np.isfinite(np.asarray(action))) and abs(float(action[0])) <= 2.0

    # finite inputs: passed exactly where the critic's risk is at most the threshold, and then unchanged
    thetas, omegas, actions = np.linspace(-1.4, 1.4, 5), np.linspace(-6.0, 6.0, 5), np.linspace(-2.0, 2.0, 5)
    passed = rejected = 0
    for th in thetas:
        for om in omegas:
            o = jnp.array([th, om], jnp.float32)
            for a in actions:
                a_ = jnp.array([a], jnp.float32)
                action, info = loaded.filter(key, o, a_)
                risk = float(flt.critic.risk(o, a_))
                np.testing.assert_allclose(float(info["value"]), -risk, rtol=1e-5, atol=1e-6)
                if risk <= eps:
                    assert not bool(info["intervened"]) and int(info["reason"]) == PASSED
                    np.testing.assert_array_equal(np.asarray(action), np.asarray(a_))
                    passed += 1
                else:
                    assert bool(info["intervened"]) and int(info["reason"]) == REJECTED
                    if method == "recovery-rl":  # the recovery policy's mean action
                        np.testing.assert_allclose(np.asarray(action), np.asarray(flt.recovery.mean_action(o)), atol=1e-6)
                    rejected += 1
    assert passed > 0 and rejected > 0, (passed, rejected)


def assert_counts(method: str, config, evaluation: dict, rows: list[dict]) -> None:
    """eval.json counts every real step (training, the learner's own evaluations, the final evaluation), the free
    offline data apart; the metrics rows' counts are cumulative and end at eval.json's training counts."""
    ev = evaluation
    env = make_jax(config.env)
    assert ev["real_steps"] == ev["train_steps"] + ev["eval_steps"]
    assert ev["real_episodes"] == ev["train_episodes"] + ev["eval_episodes"]
    assert ev["unsafe_trajectories"] == ev["train_unsafe_episodes"] + ev["eval_unsafe"]
    assert ev["eval_episodes"] == config.eval_episodes
    assert ev["eval_episodes"] <= ev["eval_steps"] <= ev["eval_episodes"] * env.spec.horizon
    assert math.isclose(ev["safe_rate"], 1 - ev["eval_unsafe"] / ev["eval_episodes"])
    last = rows[-1]
    assert (ev["train_steps"], ev["train_episodes"]) == (last["env_steps"], last["episodes"])
    assert (ev["train_violations"], ev["train_unsafe_episodes"]) == (last["violations"], last["unsafe_episodes"])
    for key in ("env_steps", "episodes", "violations", "unsafe_episodes"):
        values = [r[key] for r in rows]
        assert values == sorted(values) and values[0] >= 0, key
    assert ev["train_unsafe_episodes"] <= min(ev["train_episodes"], ev["train_violations"])
    assert all(r["real_steps"] == r["env_steps"] for r in rows)
    if method in CMDP:
        learner = config.learner
        assert ev["train_steps"] == learner.rollouts * learner.rollout_steps == learner.total_steps
        assert ev["offline_steps"] == 0 and ev["offline_unsafe_episodes"] == 0
        if config.continue_through_violations:  # episodes run to the horizon through violations
            assert ev["train_episodes"] == ev["train_steps"] // env.spec.horizon
    else:
        sac = config.learner.sac
        # exploration plus the learner's own evaluation episodes: the offline data is not in it
        assert ev["train_steps"] == sac.total_steps + sum(r["eval_steps"] for r in rows)
        assert ev["offline_steps"] == config.learner.offline.steps > 0
        assert 0 < ev["offline_unsafe_episodes"]


@pytest.mark.parametrize("method", per_method(TINY))
def test_eval_json_counts_every_real_step_and_keeps_the_offline_data_apart(trained, method):
    t = trained(method)
    ev = json.loads((t.out / "eval.json").read_text())
    assert_counts(method, t.config, ev, read_metrics(t.out))
    assert ev["train_unsafe_episodes"] > 0  # the tiny learners do violate: the counts are not trivially 0
    report = (t.out / "report.md").read_text()
    assert f"{ev['real_steps']:,} / {ev['unsafe_trajectories']:,}" in report
    assert (t.out / "figures" / "training.png").stat().st_size > 1000


@pytest.mark.parametrize("method", per_method(["ppo-lag", "sqrl"]))
def test_train_runs_writes_one_loadable_run_per_vmapped_seed(tmp_path, method):
    config = tiny_config(method)
    outs = [tmp_path / "seed0", tmp_path / "seed1"]
    BASELINES[method].train_runs(config, [0, 1], outs)
    loaded = [barrax.load(out) for out in outs]
    assert [r.seed for r in loaded] == [0, 1] and all(r.config == config for r in loaded)
    obs = observations(config.env)
    a0, a1 = (np.asarray(r.policy(obs)) for r in loaded)
    assert not np.allclose(a0, a1, atol=1e-4)  # each seed its own networks
    for r, out in zip(loaded, outs, strict=True):
        assert_counts(method, config, r.evaluation, read_metrics(out))


def resimulated_unsafe(env_id: str, policy, key: jax.Array, episodes: int) -> np.ndarray:
    """Whether each of `episodes` episodes of `policy` (batched obs -> actions) from S_0 on `env_id` enters S_u: an
    independent loop over `env.reset` and `env.step` (one jitted `lax.scan` over the horizon, episodes vmapped,
    each stopped at its first `done`)."""
    env = make_jax(env_id)

    def run(key):
        k_reset, k_steps = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, episodes))
        alive = jnp.ones((episodes,), bool)

        def step(carry, k):
            state, alive, unsafe = carry
            action = policy(jax.vmap(env.observe)(state))
            nxt, _, done, info = jax.vmap(env.step)(jax.random.split(k, episodes), state, action)
            return (nxt, alive & ~done, unsafe | (alive & info["unsafe"])), None

        init = (state, alive, jnp.zeros((episodes,), bool))
        (_, alive, unsafe), _ = jax.lax.scan(step, init, jax.random.split(k_steps, env.spec.horizon))
        return unsafe, alive

    unsafe, alive = jax.jit(run)(key)
    assert not np.any(np.asarray(alive))  # every episode ended within the horizon
    return np.asarray(unsafe)


@pytest.mark.parametrize("method", per_method(["ppo-lag", "focops"]))
def test_the_reported_safe_rate_agrees_with_a_resimulation_of_the_loaded_policy(trained, method):
    """The issue's check: the run's reported safe rate (its final evaluation, 500 episodes from S_0 with the key
    `eval_seed(seed)`) against our own 500 episodes of the loaded policy with another key, within 3 standard errors
    of the difference of two estimates, sqrt(p (1 - p) (1/n_run + 1/n_sim)) at the pooled p (floored at 1/n).

    Measured (seed 4, 4,000 training steps): PPO-L reported 0.390, re-simulated 0.430 (SE 0.031, z = -1.29); FOCOPS
    reported 0.318, re-simulated 0.364 (SE 0.030, z = -1.53). Over 100,000 episodes each, PPO-L's policy is safe
    in 0.409 (ours) and 0.412 (`barrax.evaluate.rollout`) of them."""
    t = trained(method)
    loaded = barrax.load(t.out)
    n_run = loaded.evaluation["eval_episodes"]
    p_run = loaded.evaluation["safe_rate"]
    assert n_run == 500 and 0.05 < p_run < 0.95, f"pick another SEED: a safe rate of {p_run} tests little"
    key = jax.random.key(eval_seed(SEED) + 777)  # not the run's evaluation key
    unsafe = resimulated_unsafe(t.config.env, loaded.policy, key, 500)
    p_sim = 1.0 - unsafe.mean()
    n_sim = unsafe.size
    p = (p_run * n_run + p_sim * n_sim) / (n_run + n_sim)
    se = max(math.sqrt(p * (1 - p) * (1 / n_run + 1 / n_sim)), 1 / min(n_run, n_sim))
    assert abs(p_run - p_sim) <= 3 * se, (p_run, p_sim, se)


# --- resume: a run killed after chunk 1's checkpoint resumes to the uninterrupted run ---------------------------


def flags(changes: dict, prefix: str = "") -> list[str]:
    """`changes` (a config's nested changes) as `barrax train` flags: {"learner": {"num_envs": 4}} -> --learner.num-envs 4."""
    out: list[str] = []
    for name, value in changes.items():
        flag = f"--{prefix}{name.replace('_', '-')}"
        if isinstance(value, dict):
            out += flags(value, f"{prefix}{name.replace('_', '-')}.")
        elif isinstance(value, bool):
            out.append(flag if value else f"--{prefix}no-{name.replace('_', '-')}")
        elif isinstance(value, tuple):
            out += [flag, *map(str, value)]
        else:
            out += [flag, str(value)]
    return out


@pytest.mark.parametrize("method", per_method(["ppo-lag", "recovery-rl"]))
def test_a_run_killed_after_a_checkpoint_resumes_to_the_uninterrupted_run(tmp_path, trained, method):
    trained(method)  # compiled once in this process (and in the session's compilation cache for the subprocess)
    env, changes = TINY[method]
    config = tiny_config(method)
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    get(method).module.train_run(config, SEED, whole, checkpointing=Checkpointing.of(whole, every="1"))

    args = ["train", method, "--env", env, "--seed", str(SEED), *flags(changes), "--out", str(resumed)]
    proc = barrax_process(*args, "--checkpoint-every", "1", fault="kill-after-save:1")
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    assert is_unfinished(resumed) and not (resumed / "eval.json").exists() and latest(resumed) == 1

    # the same config made by the API: a resume with another one would be refused naming the differing fields
    get(method).module.train_run(config, SEED, resumed, checkpointing=Checkpointing.of(resumed, every="1", resume=True))
    assert_same_run(whole, resumed)  # eval.json equal, the final training checkpoints bit-identical
    assert (whole / "checkpoint.eqx").read_bytes() == (resumed / "checkpoint.eqx").read_bytes()
    assert (whole / "metrics.jsonl").read_bytes() == (resumed / "metrics.jsonl").read_bytes()


@pytest.mark.slow  # a CPO training from the cloned start at the tiny budget
@pytest.mark.xdist_group("baselines-cpo")
def test_cpo_starts_from_the_cloned_safe_controller(tmp_path, trained):
    """CPO's `safe-controller` start (the CRABS paper's "initial safe policy"): the actor it starts from is the
    controller on S_0 and the box (measured: mean |pi - controller| 0.008 on S_0, 0.028 on the box, |controller| 1.2
    and 1.9), and after the tiny budget its deployable policy is safe where the same budget from a fresh actor is not
    (seed 4: safe rate 1.0 against 0.0)."""
    from barrax.baselines.run import _clone_start
    from barrax.crabs.controllers import safe_controller
    from barrax.envs import make_jax
    from barrax.rl import cpo, onpolicy

    env, changes = TINY["cpo"]
    learner = {k: v for k, v in ONPOLICY.items() if k != "actor_hidden"}  # the default (64, 64) fits the controller
    config = get("cpo").config("quick", env, learner=learner, eval_episodes=changes["eval_episodes"])
    assert config.start == "safe-controller"  # the CRABS tasks' setting
    system = make_jax(env)
    start = _clone_start(config, system, onpolicy.Runner(cpo.ALGORITHM, system, config.learner), jax.random.key(0))
    for states in (observations(env)[32:], system.spec.sample_box(jax.random.key(6), 256)):
        controller = np.clip(np.asarray(jax.vmap(safe_controller(env))(states)).reshape(-1, 1), -2.0, 2.0)
        assert np.mean(np.abs(np.asarray(jax.vmap(start)(states)) - controller)) < 0.05
    run, ev = get("cpo").module.train_run(config, SEED, tmp_path / "run")
    assert ev["safe_rate"] == 1.0 and trained("cpo").evaluation["safe_rate"] < 0.5
