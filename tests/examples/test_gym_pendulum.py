"""examples/gym_pendulum.py, a user's own black-box system (gymnasium's Pendulum-v1 and an unsafe predicate; issue 45):
check-env by import path, `barrax data collect` of its policies, a tiny svf-offline run through the CLI that loads in
a fresh process, `barrax eval` on the true gymnasium env, and the sampled checks that apply to a black box."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import barrax
from barrax.data import offline as store

FILE = Path(__file__).parents[2] / "examples" / "gym_pendulum.py"
ENV_ID = f"{FILE}:make"
EPISODES = 100
"""Episodes of `noisy_pd` in the tests' dataset (about 16k transitions; a third of the episodes fall)."""
# a tiny CQL: 2x64 nets, 2000 updates (~20 s), the generic quick budget's actor learning rate
TINY = ["--cql.num-updates", "2000", "--cql.chunk-updates", "1000", "--cql.critic-hidden", "64", "64"]
TINY += ["--cql.actor-hidden", "64", "64", "--cql.policy-lr", "3e-4", "--checkpoints", "2"]
TINY += ["--eval-episodes", "20", "--validity-states", "100"]

spec = importlib.util.spec_from_file_location("gym_pendulum_example", FILE)
assert spec is not None and spec.loader is not None
gp = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gp)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("pendulum-data")


@pytest.fixture(scope="module")
def dataset(root):
    """The `noisy_pd` dataset, collected through the CLI: (dataset id, the command's output)."""
    from conftest import _run_cli

    proc = _run_cli("data", "collect", ENV_ID, "--policy", f"{FILE}:noisy_pd", "--episodes", str(EPISODES), "--root", str(root))
    return barrax.data.collect.default_dataset_id("gym-pendulum", f"{FILE}:noisy_pd", EPISODES, 0), proc


@pytest.fixture(scope="module")
def run_dir(root, dataset, tmp_path_factory):
    from conftest import _run_cli

    out = tmp_path_factory.mktemp("pendulum-runs") / "svf-offline"
    args = ["train", "svf-offline", "--env", ENV_ID, "--source", dataset[0], "--root", str(root), "--out", str(out)]
    proc = _run_cli(*args, *TINY)
    assert "episodes reaching T = 200" in proc.stdout
    return out


def unfiltered_random_falls(episodes: int, seed: int) -> int:
    """Falls of the uniformly random policy, unfiltered, on the true gymnasium env."""
    system = gp.make()
    rng = np.random.default_rng(seed)
    steps = barrax.envs.run_episodes(
        system.make_gym(), lambda o, t: rng.uniform(-2, 2, 1).astype(np.float32), episodes, seed=seed
    )
    return int((steps.per_episode(steps.unsafe) > 0).sum())


def test_check_env_by_import_path_through_the_cli(cli):
    proc = cli("check-env", ENV_ID, "--samples", "64")
    for check in ("fields", "gymnasium check_env", "spaces", "reset/step", "is_unsafe", "starts"):
        assert f"│ {check} " in proc.stdout, proc.stdout


def test_the_predicate_and_the_start_distribution_are_what_the_docstring_says():
    system = gp.make()
    angles = np.array([0.0, 0.79, 0.81, -0.81, np.pi])
    obs = np.stack([np.cos(angles), np.sin(angles), np.zeros(5)], axis=1)
    np.testing.assert_array_equal(gp.is_unsafe(obs), [False, False, True, True, True])
    env = system.make_gym()
    for seed in range(50):
        o, info = env.reset(seed=seed)
        theta = np.arctan2(o[1], o[0])
        assert abs(theta) <= gp.START_ANGLE + 1e-6 and abs(o[2]) <= gp.START_SPEED + 1e-6 and not info["unsafe"]
    # the PD controller keeps every start upright; uniform torques let the pole fall
    pd = barrax.envs.run_episodes(env, lambda o, t: gp.pd(o), 20, seed=0)
    assert not pd.unsafe.any() and (pd.lengths == system.horizon).all()
    assert unfiltered_random_falls(20, 0) >= 18


def test_a_malformed_gym_system_gets_its_check_errors(cli, tmp_path):
    bad = tmp_path / "bad_pendulum.py"
    source = FILE.read_text()
    source = source.replace('reset_options=(("x_init", START_ANGLE), ("y_init", START_SPEED)),', "")  # any angle
    source = source.replace("return obs[..., 0] < math.cos(UNSAFE_ANGLE)", "return bool(np.asarray(obs).ravel()[0] < 0.7)")
    bad.write_text(source)
    proc = cli("check-env", f"{bad}:make", "--samples", "64", check=False)
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert any(
        e.startswith("error: is_unsafe: is_unsafe(batch) has shape () and dtype bool on a batch of shape (") for e in errors
    )
    assert any(e.startswith("error: starts: reset(seed=") and "expected every start outside the unsafe set" in e for e in errors)
    assert errors[-1] == f"error: env '{bad}:make' fails 2 checks (4 passed)"


def test_data_collect_counts_every_step_and_violation(dataset, root):
    did, proc = dataset
    arrays, meta = store.load(did, root=root)
    n = len(arrays["rewards"])
    assert meta["steps"] == n and meta["episodes"] == EPISODES and meta["env"] == ENV_ID
    assert meta["violations"] == int(arrays["costs"].sum()) == int(arrays["terminals"].sum())
    assert int((arrays["terminals"] | arrays["timeouts"]).sum()) == EPISODES  # whole episodes, each ended once
    np.testing.assert_array_equal(gp.is_unsafe(arrays["next_observations"]), arrays["costs"] > 0)
    assert not gp.is_unsafe(arrays["observations"]).any()
    assert 10 <= meta["violations"] <= 60  # noisy_pd falls in some episodes, not all
    assert f"{n:,} real steps, {meta['violations']} violations in {EPISODES} episodes" in proc.stderr.replace("\n", " ")
    assert "transitions" in proc.stdout and f"{n:,}" in proc.stdout  # `barrax data info` on it


@pytest.mark.parametrize(
    "policy, message",
    [
        ("def p(obs):\n    return np.zeros(2)\n", "shape (2,)"),
        ("def p(obs):\n    return np.full(1, np.nan)\n", "expected finite values"),
        ("def p(obs):\n    return np.full(1, 5.0)\n", "the system's action box"),
        ("raise RuntimeError('broken')\n", "importing"),
    ],
)
def test_data_collect_rejects_a_bad_policy_and_writes_nothing(cli, tmp_path, policy, message):
    file = tmp_path / "policy.py"
    file.write_text("import numpy as np\n" + policy)
    store_dir = tmp_path / "store"
    proc = cli("data", "collect", ENV_ID, "--policy", f"{file}:p", "--episodes", "3", "--root", str(store_dir), check=False)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr
    assert not store_dir.exists() or not any(store_dir.rglob("main_data.hdf5"))


def test_data_collect_rejects_an_unknown_env_and_a_missing_policy(cli, tmp_path):
    proc = cli("data", "collect", "no-such-system", "--episodes", "2", "--root", str(tmp_path), check=False)
    assert proc.returncode == 2 and "unknown env 'no-such-system'" in proc.stderr
    proc = cli("data", "collect", ENV_ID, "--policy", f"{tmp_path}/missing.py:p", "--root", str(tmp_path), check=False)
    assert proc.returncode == 2 and "not found" in proc.stderr
    proc = cli("data", "collect", "pendulum-upright", "--root", str(tmp_path), check=False)  # JAX dynamics: not a black box
    assert proc.returncode == 2 and "unknown black-box gymnasium system 'pendulum-upright'" in proc.stderr
    assert not list(tmp_path.rglob("main_data.hdf5"))


def test_svf_offline_needs_a_source_for_a_users_system(cli, tmp_path):
    proc = cli("train", "svf-offline", "--env", ENV_ID, "--out", str(tmp_path / "r"), check=False)
    assert proc.returncode == 2 and f"unknown env '{ENV_ID}'; allowed: hopper, walker2d (the systems with" in proc.stderr
    assert "pass --source DATASET" in proc.stderr


def test_the_run_records_its_import_path_and_loads_in_a_fresh_process(run_dir):
    assert json.loads((run_dir / "config.json").read_text())["config"]["env"] == ENV_ID
    obs = np.array([[1.0, 0.0, 0.0], [np.cos(0.5), np.sin(0.5), 2.0], [np.cos(0.7), -np.sin(0.7), -3.0]], np.float32)
    here = np.asarray(barrax.load(run_dir).certificate(obs))
    code = f"""
import json, numpy as np, barrax
run = barrax.load({str(run_dir)!r})
obs = np.array({obs.tolist()!r}, np.float32)
print(json.dumps({{"env": run.env_id, "h": np.asarray(run.certificate(obs)).tolist()}}))
"""
    fresh = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert fresh.returncode == 0, fresh.stderr
    got = json.loads(fresh.stdout.strip().splitlines()[-1])
    assert got["env"] == ENV_ID
    np.testing.assert_allclose(got["h"], here, rtol=1e-5, atol=1e-5)
    # upright and still is certified; 0.7 rad falling away at 3 rad/s is past saving (gravity beats the torque)
    assert here[0] > 0 > here[2]


def test_eval_counts_the_filtered_random_policys_violations_on_the_true_env(cli, run_dir):
    proc = cli("eval", str(run_dir), "--episodes", "20", "--seed", "3")
    row = next(line for line in proc.stdout.splitlines() if "falls (filtered episodes)" in line)
    filtered = int(row.split("│")[2].split()[0])
    assert row.split("│")[2].split()[1:3] == ["of", "20"]
    # the random policy alone falls in (nearly) every episode; the filter keeps most of them up
    assert filtered <= unfiltered_random_falls(20, 3) // 2


def test_filtered_checks_count_violations_and_validity_on_visited_states(run_dir):
    run = barrax.load(run_dir)
    c = barrax.svf.offline.filtered_checks(run, seed=0, alpha=0.9, episodes=10, states=200)
    assert c["episodes"] == 10 and c["states"] == min(200, c["steps"])
    assert 0 <= c["valid"] <= c["states"] and 0 <= c["certified"] <= c["states"]
    assert c["violations"] <= 10
    with pytest.raises(barrax.BarraxError, match="alpha"):
        barrax.svf.offline.filtered_checks(run, seed=0, alpha=0.0)


def test_cli_verify_sampled_on_a_black_box_run(cli, run_dir):
    proc = cli("verify", "sampled", str(run_dir), "--episodes", "10", "--samples", "200")
    assert "filtered random policy (10 episodes): violations" in proc.stdout
    saved = json.loads((run_dir / "verify" / "sampled-alpha0.9.json").read_text())
    assert saved["box"] is None and saved["filtered"]["validity"]["of"] <= 200


def test_the_certificate_never_certifies_an_unsafe_observation(run_dir):
    run = barrax.load(run_dir)
    theta = np.linspace(-np.pi, np.pi, 721, dtype=np.float32)
    speeds = np.linspace(-8, 8, 33, dtype=np.float32)
    th, sp = (a.ravel() for a in np.meshgrid(theta, speeds))
    obs = np.stack([np.cos(th), np.sin(th), sp], axis=-1)
    unsafe = np.abs(th) > gp.UNSAFE_ANGLE + 1e-4
    h = np.asarray(run.certificate(obs))
    assert np.all(h[unsafe] < 0) and np.isfinite(h).all()
    assert (h[~unsafe] >= 0).any()  # it still certifies some safe observations


@pytest.mark.slow  # the generic quick budget end to end: about 90 s of training, 100 filtered episodes
def test_the_quick_recipe_filters_the_random_policy_without_a_fall(root, dataset, tmp_path):
    """The offline recipe at the generic `quick` budget (docs/your-own-system.md, 8.4): on 100 filtered episodes of
    uniform random torques on the true Pendulum-v1, no fall, and the filter passes a good share of the torques."""
    from conftest import _run_cli

    out = tmp_path / "svf-offline"
    _run_cli("train", "svf-offline", "--env", ENV_ID, "--source", dataset[0], "--root", str(root), "--out", str(out))
    run = barrax.load(out)
    assert run.config.members == 2 and run.config.fallback == "select" and run.config.threshold_fractions
    checks = barrax.svf.offline.filtered_checks(run, seed=50_000, episodes=100, states=200)
    assert checks["violations"] == 0
    assert checks["passthrough"] > 0.3
    assert checks["certified"] > 0.5 * checks["states"]
