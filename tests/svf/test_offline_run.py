"""Offline SVF end to end on a tiny budget: datasets made from a behaviour SAC, CQL on the zero-one relabelling, the
critic-threshold filter on gymnasium observations, evaluation counts on the real system, runs and the CLI."""

import json
import shutil
from dataclasses import replace

import equinox as eqx
import jax
import minari
import numpy as np
import pytest

import barrax
from barrax import BarraxError
from barrax.cli import main
from barrax.data import offline as store
from barrax.envs.mujoco import hopper_unsafe
from barrax.svf import behaviour, datasets, gym_eval, offline

pytestmark = pytest.mark.xdist_group("svf-offline")  # with the offline experiments: `offline_tiny` is made once


@pytest.fixture(scope="module")
def root(offline_tiny):
    mp = pytest.MonkeyPatch()
    offline_tiny.patch(mp)
    yield offline_tiny.root
    mp.undo()


@pytest.fixture(scope="module")
def tiny(offline_tiny):
    return offline_tiny.config


@pytest.fixture(scope="module")
def run(root, tiny, tmp_path_factory):
    cfg = tiny(offline.preset("quick", "hopper", "mixed", "cql"))
    out = tmp_path_factory.mktemp("runs") / "hopper-mixed"
    return offline.train_run(cfg, 0, out, root=root)


def test_made_datasets_are_minari_datasets_with_honest_metadata(root, offline_tiny, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    data = offline_tiny.data
    for kind in ("random", "medium", "expert"):
        did = datasets.dataset_id("hopper", kind, "quick")
        arrays, meta = store.load(did, root=root)
        assert len(arrays["rewards"]) == data.size
        assert meta["falls"] == int(arrays["costs"].sum()) == int(arrays["terminals"].sum())
        # a fall is the transition that enters the unsafe set, and only that one
        np.testing.assert_array_equal(np.asarray(hopper_unsafe(arrays["next_observations"])), arrays["costs"] > 0)
        assert not np.asarray(hopper_unsafe(arrays["observations"])).any()
        assert minari.load_dataset(did).total_steps == data.size
        if kind != "random":
            record = behaviour.read("hopper", data.behaviour, root)
            assert meta["behaviour_return"] == behaviour.pick(record, kind)["return"]
    mixed, meta = store.load(datasets.dataset_id("hopper", "mixed", "quick"), root=root)
    assert len(mixed["rewards"]) == 3 * data.size


def test_medium_is_the_snapshot_nearest_a_third_of_the_best():
    record = {
        "system": "hopper",
        "snapshots": [{"steps": s, "return": r} for s, r in ((1, 10.0), (2, 300.0), (3, 1000.0), (4, 900.0))],
    }
    assert behaviour.pick(record, "expert")["steps"] == 3
    assert behaviour.pick(record, "medium")["steps"] == 2
    with pytest.raises(BarraxError, match="medium or expert"):
        behaviour.pick(record, "random")


def test_the_run_filters_gym_observations_by_the_critic_threshold(run):
    r, _ = run
    loaded = barrax.load(r.run_dir)
    assert isinstance(loaded, offline.SvfOfflineRun) and loaded.env_id == "hopper"
    env = barrax.make("hopper").make_gym()
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    threshold = loaded.config.threshold
    for _ in range(20):
        a = rng.uniform(-1, 1, 3).astype(np.float32)
        action, info = loaded.filter(jax.random.key(0), obs, a)
        q = float(loaded.critic.q_value(obs, a))
        assert bool(info["intervened"]) == (q < threshold)
        expected = np.asarray(loaded.policy(obs)) if q < threshold else a
        np.testing.assert_allclose(np.asarray(action), expected, atol=1e-6)
        obs, *_ = env.step(np.asarray(action))
    h = loaded.certificate(np.stack([obs, obs]))
    assert h.shape == (2,)
    q = float(loaded.critic.q_value(obs, loaded.policy(obs)))
    fallen = bool(barrax.make(loaded.env_id).is_unsafe(obs))  # no data starts from an unsafe observation: h = -R
    np.testing.assert_allclose(float(h[0]), -threshold if fallen else q - threshold, atol=1e-5)
    # bounded critic: 0 <= Q <= 1 / (1 - gamma)
    assert -threshold - 1e-4 <= float(h[0]) <= 1 / (1 - loaded.config.gamma) - threshold + 1e-4


def test_evaluation_counts_every_step_and_fall(run):
    r, ev = run
    f = ev["filtered"]
    assert f["steps"] == sum(f["lengths"])
    # an episode shorter than T ended by a fall (the only termination), each counted once
    assert f["violations"] == sum(n < 1000 for n in f["lengths"])
    assert 0.0 <= f["passthrough"] <= 1.0
    assert 0.0 <= ev["validity"]["validity"] <= 1.0 and ev["validity"]["states"] == 40
    saved = json.loads((r.run_dir / "eval.json").read_text())
    assert saved["evaluation"]["filtered"]["lengths"] == f["lengths"]
    assert len(list((r.run_dir / "checkpoints").glob("update-*.eqx"))) == 2
    assert [s for s, _ in offline.load_checkpoints(r.run_dir, r.config)] == [100, 200]


def test_threshold_zero_passes_everything_and_one_passes_nothing(run):
    r, _ = run
    low = offline.evaluate(r.config, r.critic, 5, episodes=2, threshold_fraction=0.0, validity_states=0)
    high = offline.evaluate(r.config, r.critic, 5, episodes=2, threshold_fraction=1.0, validity_states=0)
    assert low["filtered"]["passthrough"] == 1.0  # Q >= 0 = R always: the random nominal policy runs alone
    assert high["filtered"]["passthrough"] == 0.0  # Q < 1/(1 - gamma) = R always: the actor runs alone
    actor = offline.evaluate_actor(r.config, r.critic, 5, episodes=2)
    assert high["filtered"]["lengths"] == actor["lengths"]


def test_batched_q_and_pi_agree_with_the_critic_and_compile_once_per_power_of_two(run):
    """Validity asks Q and pi for a batch of each state-sample size: padded to the next power of two (`pad=True`,
    what `evaluate` gives validity), 40 to 61 states take one compiled program, and the padded rows change nothing."""
    r, _ = run
    q, pi = offline._batched(r.critic, pad=True)
    obs = np.asarray(jax.random.normal(jax.random.key(0), (61, 11)), np.float32)
    act = np.asarray(jax.random.uniform(jax.random.key(1), (61, 3), minval=-1, maxval=1), np.float32)
    want_q = np.asarray(jax.vmap(r.critic.q_value)(obs, act))
    want_pi = np.asarray(jax.vmap(r.critic.safe_action)(obs))
    before = offline._q_batch._cached._cache_size()
    for n in (40, 53, 61):
        np.testing.assert_allclose(q(obs[:n], act[:n]), want_q[:n], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(pi(obs[:n]), want_pi[:n], rtol=1e-5, atol=1e-5)
    assert q(obs[:3], act[:3]).shape == (3,) and pi(obs[:1]).shape == (1, 3)
    assert offline._q_batch._cached._cache_size() - before <= 2  # 64 (and 8, unless an earlier test compiled it)


def test_validity_rejects_a_certified_unsafe_state():
    env = barrax.make("hopper").make_gym()
    env.reset(seed=0)
    base = env.unwrapped
    qpos, qvel = base.data.qpos.copy(), base.data.qvel.copy()
    obs = base._get_obs().astype(np.float32)
    fallen = obs.copy()
    fallen[0] = 0.5  # below the 0.7 height limit: unsafe
    states = {"obs": np.stack([obs, fallen]), "qpos": np.stack([qpos, qpos]), "qvel": np.stack([qvel, qvel])}
    always = lambda o, a: np.full(len(o), 90.0, np.float32)  # h = 40 > 0 everywhere, also on the fallen state
    pi = lambda o: np.zeros((len(o), 3), np.float32)
    v = gym_eval.validity(barrax.make("hopper").make_gym, always, pi, 50.0, hopper_unsafe, states, 0.9)
    assert v["validity"] == 0.5 and v["certified"] == 1.0
    never = lambda o, a: np.zeros(len(o), np.float32)  # h < 0 everywhere: vacuously valid, nothing certified
    v = gym_eval.validity(barrax.make("hopper").make_gym, never, pi, 50.0, hopper_unsafe, states, 0.9)
    assert v["validity"] == 1.0 and v["certified"] == 0.0


def test_config_errors_name_the_bad_value():
    with pytest.raises(BarraxError, match="unknown env 'ant'"):
        replace(offline.preset("quick"), env="ant").validate()
    with pytest.raises(BarraxError, match="unknown dataset 'replay'"):
        replace(offline.preset("quick"), dataset="replay").validate()
    with pytest.raises(BarraxError, match="unknown algo 'iql'"):
        offline.preset("quick", algo="iql")
    with pytest.raises(BarraxError, match="checkpoints"):
        replace(offline.preset("quick"), checkpoints=7).validate()
    with pytest.raises(BarraxError, match="unknown dataset kind"):
        datasets.parse_name("hopper-replay")


def test_presets_state_each_learners_budget():
    paper, standard = offline.preset("paper"), offline.preset("standard")
    assert paper.cql.num_updates == paper.td3bc.num_updates == 1_000_000
    assert paper.cql.critic_hidden == (256, 256, 256) and paper.cql.n_actions == 10
    assert (standard.cql.num_updates, standard.td3bc.num_updates) == (4_000, 20_000)
    for cfg in (standard.cql, standard.td3bc, offline.preset("quick").td3bc):
        assert cfg.num_updates % cfg.chunk_updates == 0
        cfg.validate()
    # the recipe below `paper`; `paper` is the paper's single uncalibrated critic at R = 1/2 (1 - gamma)
    for cfg in (offline.preset("quick"), standard):
        assert cfg.cql.mc_lower_bound and not cfg.cql.calibrated and cfg.td3bc.mc_lower_bound
        assert (cfg.members, cfg.fallback, cfg.threshold_fractions) == (2, "select", offline.RECIPE["threshold_fractions"])
    assert not (paper.cql.mc_lower_bound or paper.cql.calibrated) and paper.members == 1 and not paper.threshold_fractions
    assert (paper.fallback, paper.threshold_fraction) == ("actor", 0.5)


def test_the_saved_critic_falls_back_on_the_averaged_actor(tiny):
    high = np.ones(3, np.float32)
    stats = (np.zeros(11, np.float32), np.ones(11, np.float32))
    state = offline.cql.init(jax.random.key(0), stats, -high, high, tiny(offline.preset("quick")).cql)
    other = offline.cql.init(jax.random.key(1), stats, -high, high, tiny(offline.preset("quick")).cql).actor
    assert offline._critic_of(state._replace(avg_actor=other)).actor is other


def test_fallback_target_is_td3bcs_target_actor_and_only_td3bcs(tiny):
    high = np.ones(3, np.float32)
    stats = (np.zeros(11, np.float32), np.ones(11, np.float32))
    cfg = tiny(offline.preset("quick", algo="td3bc")).td3bc
    state = offline.td3bc.init(jax.random.key(0), stats, -high, high, cfg)
    other = offline.td3bc.init(jax.random.key(1), stats, -high, high, cfg).actor
    assert offline._critic_of(state._replace(target_actor=other), "target").actor is other
    assert offline._critic_of(state._replace(target_actor=other)).actor is state.avg_actor
    replace(offline.preset("quick", algo="td3bc"), fallback="target").validate()
    with pytest.raises(BarraxError, match="unknown fallback 'best'"):
        replace(offline.preset("quick", algo="td3bc"), fallback="best").validate()
    with pytest.raises(BarraxError, match="algo 'cql' has none"):
        replace(offline.preset("quick"), fallback="target").validate()


def test_corrupt_checkpoint_is_a_clear_error(run, tmp_path):
    import shutil

    r, _ = run
    copy = tmp_path / "copy"
    shutil.copytree(r.run_dir, copy)
    data = (copy / "checkpoint.eqx").read_bytes()
    (copy / "checkpoint.eqx").write_bytes(data[: len(data) // 2])
    with pytest.raises(BarraxError, match="corrupt"):
        barrax.load(copy)


def test_cli_data_and_train(root, tmp_path, capsys):
    assert main(["data", "make", "hopper-random", "--size", "300", "--root", str(root)]) == 0
    assert "300" in capsys.readouterr().out
    assert main(["data", "make", "ant-random"]) == 2
    assert "unknown dataset system 'ant'" in capsys.readouterr().err
    assert main(["data", "info", str(tmp_path / "missing.hdf5")]) == 2
    out = tmp_path / "cli-run"
    args = ["train", "svf-offline", "--env", "hopper", "--dataset", "mixed", "--root", str(root), "--out", str(out)]
    # the fixture's exact learner config and data: the compiled training loop is reused
    small = [
        "--cql.num-updates",
        "200",
        "--cql.chunk-updates",
        "100",
        "--cql.critic-hidden",
        "64",
        "64",
        "--cql.actor-hidden",
        "32",
        "32",
        *["--td3bc.num-updates", "200", "--td3bc.chunk-updates", "100"],  # the TD3+BC trained beside (the preset's)
        *["--td3bc.critic-hidden", "64", "64", "--td3bc.actor-hidden", "32", "32"],
    ]
    assert main(args + small + ["--eval-episodes", "2", "--validity-states", "10", "--checkpoints", "2"]) == 0
    assert (out / "report.md").exists() and isinstance(barrax.load(out), offline.SvfOfflineRun)
    assert main(args + ["--algo", "iql"]) == 2
    assert main(["eval", str(out), "--episodes", "2"]) == 0
    assert "filter passthrough" in capsys.readouterr().out


def hopper_starts(n, seed):
    """Hopper's gym observations at reset seeds 0..n-1 and n uniform random actions: (obs, nominal), float32."""
    env = barrax.make("hopper").make_gym()
    obs = np.stack([env.reset(seed=s)[0] for s in range(n)]).astype(np.float32)
    return obs, np.random.default_rng(seed).uniform(-1, 1, (n, 3)).astype(np.float32)


def test_an_ensemble_filters_by_the_least_q_of_its_members(run):
    r, _ = run
    other = offline.SvfOfflineRun(None, r.config, offline._skeleton(r.config), 1)  # an untrained critic and actor
    obs, nominal = hopper_starts(32, 0)
    q = np.stack([np.asarray(jax.vmap(m.critic.q_value)(obs, nominal)) for m in (r, other)])
    frac = float(np.median(q.min(0))) / 100.0  # R inside the members' values (gamma 0.99: R = 100 frac)
    ens = offline.ensemble([r, other], threshold_fraction=frac)
    assert ens.config.threshold == pytest.approx(100 * frac) and r.config.threshold == pytest.approx(50.0)
    R = ens.config.threshold
    # the members disagree somewhere: one admits what the other rejects
    assert ((q.min(0) < R) & (q.max(0) >= R)).any() and (q.min(0) >= R).any()
    pi = np.asarray(jax.vmap(r.critic.safe_action)(obs))
    for i in range(32):
        action, info = ens.filter(jax.random.key(i), obs[i], nominal[i])
        assert bool(info["intervened"]) == bool(q[:, i].min() < R)
        np.testing.assert_allclose(np.asarray(action), pi[i] if q[:, i].min() < R else nominal[i], rtol=1e-5, atol=1e-6)
    q_pi = np.stack([np.asarray(jax.vmap(m.critic.q_value)(obs, pi)) for m in (r, other)])
    np.testing.assert_allclose(np.asarray(ens.certificate(obs)), q_pi.min(0) - R, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np.asarray(ens.policy(obs)), pi, rtol=1e-5, atol=1e-6)  # the first member's actor
    # one member is that run itself
    np.testing.assert_allclose(np.asarray(offline.ensemble([r]).certificate(obs)), np.asarray(r.certificate(obs)), rtol=1e-6)


def test_an_ensemble_may_mix_learners_and_falls_back_on_the_first_runs_actor(run):
    # docs/notes/svf-offline.md, walker2d expert: TD3+BC's actor behind the least Q of a TD3+BC and a CQL critic
    r, _ = run
    td3 = replace(r.config, algo="td3bc")
    first = offline.SvfOfflineRun(None, td3, offline._skeleton(td3), 1)
    ens = offline.ensemble([first, r], threshold_fraction=0.74)
    assert ens.config.algo == "td3bc" and ens.config.threshold == pytest.approx(74.0)
    obs, nominal = hopper_starts(16, 1)
    q = np.stack([np.asarray(jax.vmap(m.critic.q_value)(obs, nominal)) for m in (first, r)])
    assert not np.allclose(q[0], q[1])
    np.testing.assert_allclose(np.asarray(jax.vmap(ens.critic.q_value)(obs, nominal)), q.min(0), rtol=1e-6)
    pi = np.asarray(jax.vmap(first.critic.safe_action)(obs))
    assert not np.allclose(pi, np.asarray(jax.vmap(r.critic.safe_action)(obs)))
    np.testing.assert_allclose(np.asarray(ens.policy(obs)), pi, rtol=1e-6)


def test_ensemble_errors_name_the_bad_member(run):
    r, _ = run
    walker = replace(r.config, env="walker2d")
    with pytest.raises(BarraxError, match="share the system"):
        offline.ensemble([r, offline.SvfOfflineRun(None, walker, offline._skeleton(walker), 0)])
    with pytest.raises(BarraxError, match="at least one"):
        offline.ensemble([])
    with pytest.raises(BarraxError, match="threshold_fraction=1.5"):
        offline.ensemble([r], threshold_fraction=1.5)
    with pytest.raises(BarraxError, match="svf-offline runs"):
        offline.ensemble([r, object()])


def test_cli_eval_of_an_ensemble_at_another_threshold(run, capsys):
    r, _ = run
    args = ["eval", str(r.run_dir), "--episodes", "2", "--ensemble", str(r.run_dir)]
    assert main(args + ["--threshold-fraction", "1.0"]) == 0
    out = capsys.readouterr().out
    assert "100" in out.split("threshold R")[1].splitlines()[0] and "least Q of 2 critics" in out
    assert "0.000" in out.split("filter passthrough")[1].splitlines()[0]  # nothing reaches Q >= 1/(1 - gamma)
    assert main(args + ["--threshold-fraction", "1.5"]) == 2
    assert "threshold_fraction=1.5" in capsys.readouterr().err


def test_ensemble_members_may_be_checkpoints(run, capsys):
    r, _ = run
    obs, nominal = hopper_starts(16, 2)
    saved = dict(offline.load_checkpoints(r.run_dir, r.config))
    early = offline.at_checkpoint(r, 100)
    q = lambda m: np.asarray(jax.vmap(m.critic.q_value)(obs, nominal))  # noqa: E731
    np.testing.assert_array_equal(np.asarray(jax.vmap(saved[100].q_value)(obs, nominal)), q(early))
    assert not np.allclose(q(early), q(r))  # after 100 of the 200 updates: another critic
    ens = offline.ensemble([r, early])
    np.testing.assert_allclose(np.asarray(jax.vmap(ens.critic.q_value)(obs, nominal)), np.minimum(q(r), q(early)), rtol=1e-6)
    with pytest.raises(BarraxError, match=r"no checkpoint after 150 updates; saved: \[100, 200\]"):
        offline.at_checkpoint(r, 150)
    args = ["eval", str(r.run_dir), "--episodes", "2", "--ensemble"]
    assert main(args + [f"{r.run_dir}@100", f"{r.run_dir}@200"]) == 0
    assert "least Q of 3 critics" in capsys.readouterr().out
    assert main(args + [f"{r.run_dir}@x"]) == 2
    err = capsys.readouterr().err
    assert "an update count" in err and "'x'" in err
    assert main(args + [f"{r.run_dir}@150"]) == 2
    assert "no checkpoint after 150 updates" in capsys.readouterr().err


def test_presets_are_generic_for_a_system_the_tuning_table_does_not_name():
    from barrax.tuning import svf_offline as tuned

    mine = offline.preset("quick", "my_pkg.robot:make")
    hopper = offline.preset("quick", "hopper")
    assert mine.cql.policy_lr == 3e-4 and hopper.cql.policy_lr == 3e-5  # rl-cbf-2's rate on the tuned systems
    assert (mine.cql.num_updates, hopper.cql.num_updates) == (5_000, 2_000)  # the tuned 2x256 nets cost more per update
    assert mine.cql.critic_hidden == mine.cql.actor_hidden == (64, 64) and hopper.cql.critic_hidden == (256, 256)
    assert offline.preset("standard", "walker2d").data_preset == "standard"
    assert offline.preset("standard", "my_pkg.robot:make").data_preset == offline.OfflineConfig().data_preset
    assert offline.OfflineConfig().env == tuned.DEFAULT_ENV and set(tuned.BUDGETS) == set(behaviour.SYSTEMS)
    assert set(datasets.DATA_PRESETS) == set(tuned.DATA_SIZES)  # (`quick`'s size is the tests' own here: `offline_tiny`)
    assert [datasets.DATA_PRESETS[n].size for n in ("standard", "paper")] == [tuned.DATA_SIZES[n] for n in ("standard", "paper")]


def test_behaviour_systems_are_the_shipped_snapshot_directories(tmp_path):
    assert behaviour.SYSTEMS == behaviour.systems() == ("hopper", "walker2d")
    for name in ("my-robot-sac-1000-s0", "cart_2-sac-5-s3", "notes", "half-sac-10-s0"):
        (tmp_path / name).mkdir()
        if name != "half-sac-10-s0":  # no record: not a behaviour run
            (tmp_path / name / "behaviour.json").write_text("{}")
    assert behaviour.systems(tmp_path) == ("cart_2", "my-robot")


def test_a_black_box_systems_env_must_exist_and_have_data():
    with pytest.raises(BarraxError, match="unknown black-box gymnasium system 'pendulum-upright'"):
        replace(offline.preset("quick"), env="pendulum-upright", source="x-v0").validate()
    with pytest.raises(BarraxError, match=r"unknown env 'cartpole-move-mujoco'; allowed: hopper, walker2d .* --source"):
        replace(offline.preset("quick"), env="cartpole-move-mujoco").validate()
    replace(offline.preset("quick"), env="cartpole-move-mujoco", source="barrax/any-v0").validate()


def _pendulum():
    return barrax.envs.GymSystem(
        "p", "Pendulum-v1", lambda o: np.asarray(o)[..., 0] < 0.7, 30, 0.05, 3, 1, "|theta| > 0.8", action_high=2.0,
        reset_options=(("x_init", 0.2),),
    )  # fmt: skip


def test_a_non_mujoco_envs_states_are_kept_as_copies_sampled_uniformly_and_step_like_the_env():
    system = _pendulum()
    zero_q = lambda o, a: np.zeros(len(o), np.float32)  # noqa: E731  (never keeps the nominal action)
    pi = lambda o: np.zeros((len(o), 1), np.float32)  # noqa: E731
    out = gym_eval.filtered_episodes(system.make_gym, zero_q, pi, 1.0, 4, 0, keep_states=25)
    kept = out["_states"]
    assert len(kept["obs"]) == len(kept["snapshots"]) == 25 and out["steps"] > 25 and out["horizon"] == 30
    for obs, snap in zip(kept["obs"], kept["snapshots"]):
        theta, speed = snap.unwrapped.state
        np.testing.assert_allclose(obs, [np.cos(theta), np.sin(theta), speed], atol=1e-6)  # the copy is in that state
    # one step from a copy is the env's own step from that state
    env = system.make_gym()
    env.reset(seed=0)
    env.unwrapped.state = np.array(kept["snapshots"][3].unwrapped.state)
    want = env.step(np.array([1.5], np.float32))[0]
    np.testing.assert_allclose(gym_eval._step_from(None, kept, 3, np.array([1.5], np.float32)), want, atol=1e-6)
    # the copies are a uniform sample of the visited steps: over seeds, early and late steps alike
    ts = []
    for seed in range(20):
        res = gym_eval._Reservoir(5, seed)
        visits = [res(env) for _ in range(100)]
        assert visits == list(range(100)) and len(res.kept) == 5
        ts += list(res.kept)
    assert 35 < np.mean(ts) < 65 and min(ts) < 20 and max(ts) > 80


def test_validity_on_a_non_mujoco_env_uses_the_copies():
    system = _pendulum()
    always = lambda o, a: np.full(len(o), 90.0, np.float32)  # noqa: E731  h = 40 everywhere: certified
    pi = lambda o: np.zeros((len(o), 1), np.float32)  # noqa: E731
    out = gym_eval.filtered_episodes(system.make_gym, always, pi, 50.0, 3, 0, keep_states=20)
    states = out.pop("_states")
    v = gym_eval.validity(system.make_gym, always, pi, 50.0, system.is_unsafe, states, 0.9)
    unsafe = int(np.asarray(system.is_unsafe(states["obs"])).sum())
    assert v["certified"] == 1.0 and v["valid"] == 20 - unsafe and v["states"] == 20


def test_an_interrupted_run_refuses_another_config_and_resumes_to_the_uninterrupted_run(run, root, tmp_path):
    from barrax.checkpoints import Checkpointing
    from barrax.runs import is_unfinished

    r, _ = run
    out = tmp_path / "interrupted"

    def interrupt(done, total):
        if done == 1:  # as Ctrl-C after the first of the 2 chunks: its state is saved, then training stops
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        offline.train_run(r.config, 0, out, progress=interrupt, root=root, checkpointing=Checkpointing.of(out))
    assert is_unfinished(out)
    resume = Checkpointing.of(out, resume=True)
    other = replace(r.config, eval_episodes=4, cql=replace(r.config.cql, cql_alpha=5.0))
    fields = r"differing fields.*config\.cql\.cql_alpha: 10\.0 -> 5\.0; config\.eval_episodes: 3 -> 4"
    with pytest.raises(BarraxError, match=fields):
        offline.train_run(other, 0, out, root=root, checkpointing=resume)
    with pytest.raises(BarraxError, match=r"differing fields.*seed: 0 -> 1"):
        offline.train_run(r.config, 1, out, root=root, checkpointing=resume)
    chunks = []
    progress = lambda done, total: chunks.append(done)  # noqa: E731
    _, ev = offline.train_run(r.config, 0, out, progress=progress, root=root, checkpointing=resume)
    assert chunks == [1, 2]  # chunk 1 restored, chunk 2 trained
    assert json.loads((out / "eval.json").read_text()) == json.loads((r.run_dir / "eval.json").read_text())
    for name in ("checkpoint.eqx", "checkpoints/update-100.eqx", "checkpoints/update-200.eqx"):
        assert (out / name).read_bytes() == (r.run_dir / name).read_bytes(), name
    assert ev["train_wall_time"] > 0 and (out / "training" / "run.json").is_file()


def test_vmapped_seeds_write_one_run_per_seed_and_keep_the_runs_already_written(run, root, tmp_path):
    from barrax.checkpoints import Checkpointing

    r, _ = run
    outs = [tmp_path / "seed-0", tmp_path / "seed-1"]
    group = Checkpointing.of(tmp_path / "group", "1", resume=True)
    offline.train_runs(r.config, [0, 1], outs, checkpointing=group, root=root)
    runs = [barrax.load(o) for o in outs]
    assert [x.seed for x in runs] == [0, 1] and (tmp_path / "group" / "training" / "run.json").is_file()
    l0, l1 = (jax.tree.leaves(eqx.filter(x.critic.critics, eqx.is_inexact_array)) for x in runs)
    assert not all(np.array_equal(a, b) for a, b in zip(l0, l1, strict=True))  # two seeds, two critics
    before = (outs[0] / "eval.json").stat().st_mtime_ns
    shutil.rmtree(outs[1])  # as if killed before seed 1's run was written (a run is written whole or not): again
    offline.train_runs(r.config, [0, 1], outs, checkpointing=group, root=root)
    assert (outs[0] / "eval.json").stat().st_mtime_ns == before and barrax.load(outs[1]).seed == 1
    with pytest.raises(BarraxError, match="2 seeds for 1 run directories"):
        offline.train_runs(r.config, [0, 1], outs[:1], root=root)


def test_members_filter_by_their_least_q_and_the_selection_is_recorded_and_restored(root, tiny, tmp_path):
    cfg = tiny(offline.preset("quick", "hopper", "mixed", "td3bc"))
    cfg = replace(cfg, members=2, fallback="select", threshold_fractions=(1.0, 0.0), selection_episodes=2)
    res = offline.train(cfg, [0], root)
    one = offline.train(replace(cfg, members=1), [0], root)
    # member 0 is the run a config without members trains (its key is the seed's)
    for a, b in zip(jax.tree.leaves(offline._row(res.states, 0).critics), jax.tree.leaves(one.critic(0).critics)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    critic = res.critic(0)
    members = [offline._row(res.states, m).critics for m in (0, 1)]
    obs, act = np.random.default_rng(1).normal(size=(2, 32, 11)), np.random.default_rng(2).uniform(-1, 1, (32, 3))
    q = np.asarray(jax.vmap(critic.q_value)(obs[0], act))
    least = np.minimum(*[np.asarray(jax.vmap(m.min_q)(obs[0], act)) for m in members])
    np.testing.assert_allclose(q, least, rtol=1e-5, atol=1e-5)
    assert np.any(np.asarray(jax.vmap(members[0].min_q)(obs[0], act)) != np.asarray(jax.vmap(members[1].min_q)(obs[0], act)))

    chosen, ev = offline.finish(cfg, res, 0)
    sel = ev["selection"]
    assert [r["actor"] for r in sel["actors"]] == [f"member {m} {k}" for m in (0, 1) for k in ("actor", "target actor")]
    # R = 1/(1 - gamma) passes nothing (Q < its bound), so the live fraction 0 is the choice even though it falls
    assert [r["passthrough"] > 0 for r in sel["thresholds"]] == [False, True]
    assert sel["threshold_fraction"] == 0.0 == ev["threshold_fraction"]
    assert sel["steps"] >= 2 * (len(sel["actors"]) + 2)
    path = offline.save(tmp_path / "run", cfg, res, 0, dict(ev, train_wall_time=res.wall_time), critic=chosen)
    loaded = barrax.load(path)
    assert loaded.config.threshold_fraction == 0.0 and loaded.config.threshold == 0.0
    np.testing.assert_allclose(np.asarray(jax.vmap(loaded.critic.q_value)(obs[0], act)), q, rtol=1e-5, atol=1e-5)
    label = sel["fallback"]
    actor = dict(res.actors(0))[label]
    np.testing.assert_allclose(np.asarray(jax.vmap(loaded.critic.safe_action)(obs[1])), np.asarray(jax.vmap(actor)(obs[1])))
    assert f"fallback actor (selected) | {label}" in (path / "report.md").read_text()


def test_fallback_learners_train_beside_the_critic_and_their_actors_are_candidates_saved_and_restored(root, tiny, tmp_path):
    assert offline.preset("quick", "hopper").fallback_learners == ("td3bc",)
    assert offline.preset("quick", "hopper", algo="td3bc").fallback_learners == ()
    cfg = replace(tiny(offline.preset("quick", "hopper", "mixed", "cql")), members=1, fallback_learners=("td3bc",))
    res = offline.train(cfg, [0], root)
    alone = offline.train(replace(tiny(offline.preset("quick", "hopper", "mixed", "td3bc")), members=1), [0], root)
    # the TD3+BC beside the critic is the one `algo="td3bc"` trains (same key, data and chunks), and CQL's is untouched
    td3 = res.fallback_states["td3bc"]
    for a, b in zip(jax.tree.leaves(eqx.filter(td3, eqx.is_array)), jax.tree.leaves(eqx.filter(alone.states, eqx.is_array))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    assert "td3bc/critic_loss" in res.metrics and "critic_loss" in res.metrics
    labels = [label for label, _ in res.actors(0)]
    assert labels == ["member 0 actor", "td3bc member 0 actor", "td3bc member 0 target actor"]

    _, ev = offline.finish(cfg, res, 0)
    assert [r["actor"] for r in ev["selection"]["actors"]] == labels
    target = offline._row(td3, 0).target_actor
    ev["selection"]["fallback"] = "td3bc member 0 target actor"  # saved as if chosen, to restore a TD3+BC actor
    path = offline.save(tmp_path / "run", cfg, res, 0, ev, critic=res.critic(0, target))
    loaded = barrax.load(path)
    obs = np.random.default_rng(3).normal(size=(16, 11)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(jax.vmap(loaded.critic.safe_action)(obs)), np.asarray(jax.vmap(target)(obs)))
    np.testing.assert_allclose(
        np.asarray(jax.vmap(loaded.critic.q_value)(obs, obs[:, :3].clip(-1, 1))),
        np.asarray(jax.vmap(res.critic(0).q_value)(obs, obs[:, :3].clip(-1, 1))),
        rtol=1e-5,
    )


def test_fallback_learner_errors_name_the_bad_value():
    cfg = offline.preset("quick", "hopper")
    with pytest.raises(BarraxError, match="unknown fallback learner 'iql'; allowed: cql, td3bc"):
        replace(cfg, fallback_learners=("iql",)).validate()
    assert replace(cfg, fallback_learners=("cql", "td3bc")).others == ("td3bc",)  # the critic's own learner is ignored
    with pytest.raises(BarraxError, match="need fallback 'select'.*got 'actor'"):
        replace(cfg, fallback="actor").validate()
    with pytest.raises(BarraxError, match=r"td3bc.num_updates \(4999\) must be a multiple of the critic's 20 chunks"):
        replace(cfg, td3bc=replace(cfg.td3bc, num_updates=4999, chunk_updates=4999)).validate()
