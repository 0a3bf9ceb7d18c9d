"""Methods on the examples' user systems at tiny budgets (issue 45, item 3): CRABS with an LQR of the user's dynamics
on the continuous double integrator, the soft barrier with its generic settings on the noisy point, each trained
through the CLI by import path and `barrax.load`ed in a fresh process."""

import json
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).parents[2] / "examples"
DOUBLE_INTEGRATOR = f"{EXAMPLES / 'double_integrator.py'}:make_continuous"
NOISY_POINT = f"{EXAMPLES / 'noisy_point.py'}:make"

LOAD_AND_FILTER = """
import sys, jax, jax.numpy as jnp, barrax
run = barrax.load(sys.argv[1])
env = barrax.make(run.env_id)
s = env.reset(jax.random.key(0)).s
a, info = run.filter(jax.random.key(1), s, jnp.full(env.action_space.shape, jnp.nan))  # a NaN nominal is replaced
print(run.env_id == sys.argv[2], bool(info["intervened"]), bool(env.action_space.contains(a)))
"""


def _loads_in_a_fresh_process(out, env_id):
    proc = subprocess.run([sys.executable, "-c", LOAD_AND_FILTER, str(out), env_id], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["True", "True", "True"]


def test_crabs_with_an_lqr_trains_on_a_users_system_without_a_violation(cli, tmp_path):
    out = tmp_path / "crabs"
    tiny = ["--epochs", "1", "--init-episodes", "8", "--bc-steps", "300", "--model-init-steps", "300"]
    tiny += ["--pretrain-iters", "200", "--label-steps", "200", "--label-samples", "2000", "--label-horizon", "50"]
    tiny += ["--barrier.max-iters", "200", "--barrier.burn-in", "100", "--mala.chains", "200", "--sac-updates", "200"]
    tiny += ["--q-warmup", "200", "--eval-episodes", "2"]
    cli("train", "crabs", "--env", DOUBLE_INTEGRATOR, "--controller", "lqr", *tiny, "--out", str(out))
    record = json.loads((out / "config.json").read_text())
    assert record["config"]["controller"] == "lqr" and record["config"]["env"] == DOUBLE_INTEGRATOR
    last = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()][-1]
    assert last["violations"] == 0 and last["real_steps"] >= 8 * 200  # every real step counted, none unsafe
    _loads_in_a_fresh_process(out, DOUBLE_INTEGRATOR)


def test_soft_barrier_with_generic_settings_trains_on_a_users_stochastic_system(cli, tmp_path):
    out = tmp_path / "soft"
    tiny = ["--iterations", "2", "--real-episodes", "4", "--policy-steps", "2", "--policy-rollouts", "8"]
    tiny += ["--final-episodes", "4", "--final-model-steps", "50", "--bound-trajectories", "20", "--eval-episodes", "20"]
    tiny += ["--model.steps", "20", "--barrier.steps", "10", "--barrier.rollouts", "4"]
    tiny += ["--bound-barrier.steps", "20", "--bound-barrier.rollouts", "4"]
    cli("train", "soft-barrier", "--env", NOISY_POINT, *tiny, "--out", str(out))
    config = json.loads((out / "config.json").read_text())["config"]
    assert (config["lam"], config["loop_margin"], config["model"]["diffusion_floor"]) == (3.0, 0.1, 1e-2)  # generic
    evaluation = json.loads((out / "eval.json").read_text())
    assert evaluation["eval_episodes"] == 20 and 0 <= evaluation["safe_rate"] <= 1
    _loads_in_a_fresh_process(out, NOISY_POINT)
    sampled = cli("verify", "sampled", str(out), "--samples", "2000", "--episodes", "10").stdout
    assert "filtered random policy (10 episodes): violations" in sampled
    assert list((out / "verify").glob("sampled-alpha*.json"))
