"""`barrax.envs.check_env` and `barrax check-env` (issue 45, item 5): the shipped JAX systems and the example system
pass; deliberately broken systems fail with a message naming the field and the sample."""

import math
from dataclasses import dataclass, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import barrax
from barrax import BarraxError
from barrax.envs import Box, Discrete, EnvCheckError, GymSystem, SafeEnv, SafetySpec, check_env, interval_barrier, registry

HERE = Path(__file__).parent
FILE_ID = f"{HERE / 'my_system.py'}:make"
SAMPLES = 32
JAX_IDS = [i for i in registry._REGISTRY if isinstance(barrax.make(i), SafeEnv)]


@pytest.fixture(autouse=True)
def clean_registry(monkeypatch):
    monkeypatch.setattr(registry, "_REGISTERED", {})
    monkeypatch.setattr(registry, "_CACHE", dict(registry._CACHE))


@dataclass(frozen=True)
class Slider(SafeEnv):
    """A point on a line, pushed left or right; unsafe beyond |x| > 1."""

    def dynamics(self, s, a):
        return jnp.stack([s[0] + 0.1 * s[1], s[1] + 0.1 * jnp.where(a == 1, 1.0, -1.0)])

    def reward(self, s, a, s_next):
        return jnp.float32(1.0)


def slider_spec(**changes) -> SafetySpec:
    spec = SafetySpec(
        state_names=("x", "v"),
        is_unsafe=lambda s: jnp.abs(s[0]) > 1.0,
        margin=lambda s: interval_barrier(s[0], -1.0, 1.0),
        sample_initial=lambda key: jax.random.uniform(key, (2,), jnp.float32, -0.2, 0.2),
        box_low=(-1.5, -2.0),
        box_high=(1.5, 2.0),
        horizon=50,
        dt=0.1,
        initial_set="x, v in [-0.2, 0.2]",
        unsafe_set="|x| > 1",
        unsafe_coords=(0,),
    )
    return replace(spec, **changes)


def slider(cls: type[SafeEnv] = Slider, **spec_changes) -> SafeEnv:
    return cls("slider", slider_spec(**spec_changes), Discrete(2), Box((-math.inf,) * 2, (math.inf,) * 2), "1 per step")


def failures(env, **kwargs) -> list[str]:
    with pytest.raises(EnvCheckError) as e:
        check_env(env, samples=SAMPLES, **kwargs)
    assert isinstance(e.value, BarraxError) and str(e.value).startswith("env 'slider' fails")
    return e.value.failures


def e_of(env) -> EnvCheckError:
    with pytest.raises(EnvCheckError) as e:
        check_env(env, samples=SAMPLES)
    return e.value


@pytest.mark.parametrize("env_id", JAX_IDS)
def test_every_shipped_jax_system_passes(env_id):
    passed = check_env(env_id, samples=SAMPLES)
    assert {p.split(":")[0] for p in passed} >= {"spec", "reset", "step", "dynamics jit", "sample_initial", "margin"}


def test_the_example_system_passes_by_import_path_and_cheaply():
    assert len(check_env(FILE_ID, samples=SAMPLES)) == 11
    assert [p.split(":")[0] for p in check_env(FILE_ID, cheap=True)] == ["spec", "reset", "observe", "step"]


class WrongStateDtype(Slider):
    def reset(self, key):
        state = super().reset(key)
        return state._replace(s=state.s.astype(jnp.float16))


class WrongShape(Slider):
    def dynamics(self, s, a):
        return jnp.concatenate([super().dynamics(s, a), jnp.zeros(1)])


class NotJittable(Slider):
    def dynamics(self, s, a):
        if s[0] > 0:  # Python control flow on a traced value
            return super().dynamics(s, a)
        return s


class NanOnPartOfTheBox(Slider):
    def dynamics(self, s, a):
        return jnp.where(s[0] > 1.2, jnp.nan, super().dynamics(s, a))


def test_a_wrong_state_dtype_names_reset_s():
    fails = failures(slider(WrongStateDtype))
    assert any("reset(key).s is a float16 array of shape (2,); expected a float32 array" in f for f in fails), fails
    assert failures(slider(WrongStateDtype), cheap=True)


def test_a_wrong_shape_from_dynamics_names_dynamics_and_the_sample():
    fails = failures(slider(WrongShape))
    assert any(f.startswith("dynamics jit: dynamics(s, a) is a float32 array of shape (3,) at sample 0") for f in fails)
    assert any("expected a float32 array of shape (2,)" in f for f in fails), fails


def test_non_jittable_dynamics_is_reported_with_its_sample():
    fails = failures(slider(NotJittable))
    jit = [f for f in fails if f.startswith("dynamics jit:")]
    assert jit and "jax.jit(dynamics)(s, a) raised TracerBoolConversionError at sample 0 of 32: s = (x=" in jit[0], fails
    assert any(f.startswith("dynamics vmap:") for f in fails)


def test_nan_on_part_of_the_box_names_the_state():
    fails = failures(slider(NanOnPartOfTheBox))
    assert len(fails) == 1 and fails[0].startswith("dynamics finite: dynamics(s, a) is [nan, nan] at sample "), fails
    assert "expected finite values on the whole state box" in fails[0]
    x = float(fails[0].split("s = (x=")[1].split(",")[0])
    assert x > 1.2


def test_an_initial_set_reaching_into_the_unsafe_set():
    draw = lambda key: jax.random.uniform(key, (2,), jnp.float32, -1.4, 1.4)  # noqa: E731
    fails = failures(slider(sample_initial=draw))
    assert len(fails) == 1 and fails[0].startswith("sample_initial: spec.sample_initial draw "), fails
    assert "where is_unsafe is True" in fails[0] and "expected the initial set outside the unsafe set" in fails[0]
    outside = lambda key: jnp.array([0.0, 3.0], jnp.float32)  # noqa: E731
    assert "outside the box in v (3 not in [-2, 2]" in failures(slider(sample_initial=outside))[0]


def test_a_margin_above_one_on_a_safe_state():
    fails = failures(slider(margin=lambda s: interval_barrier(s[0], -0.5, 0.5)))
    assert len(fails) == 1 and fails[0].startswith("margin: spec.margin(s) = "), fails
    assert "> 1 on a safe state (is_unsafe False) at box sample" in fails[0] and "expected <= 1 on safe states" in fails[0]
    x = float(fails[0].split("s = (x=")[1].split(",")[0])
    assert 0.5 < abs(x) <= 1.0


def test_inconsistent_spec_lengths_name_the_field_and_stop():
    fails = failures(slider(box_low=(-1.5, -2.0, 0.0), horizon=0, unsafe_coords=(2,)))
    assert fails[0] == "spec: spec.box_low has length 3; expected dim = len(state_names) = 2 (x, v)"
    assert "spec: spec.horizon is 0; expected an integer >= 1 (steps)" in fails
    assert any(f.startswith("spec: spec.unsafe_coords is (2,)") for f in fails)
    assert "(the other checks need a consistent spec and spaces: not run)" in str(e_of(slider(horizon=0)))
    assert failures(slider(box_low=(-1.5, 2.0)))[0].startswith("spec: spec.box_low[1] = 2 >= spec.box_high[1] = 2 (v)")


def test_make_runs_the_cheap_check_on_a_users_system_only_and_check_env_reports_everything():
    barrax.envs.register("bad-slider", lambda: slider(WrongStateDtype))
    with pytest.raises(EnvCheckError, match=r"env 'bad-slider' fails 1 check:\n- reset: reset\(key\)\.s is a float16"):
        barrax.make("bad-slider")
    assert "bad-slider" not in registry._CACHE
    with pytest.raises(EnvCheckError) as e:
        check_env("bad-slider", samples=SAMPLES)  # every check, not make's cheap ones
    assert len(e.value.failures) == 1 and len(e.value.passed) == 10 and "for every check" not in str(e.value)
    barrax.envs.register("slider", lambda: slider())
    assert isinstance(barrax.make("slider"), Slider)


def test_samples_must_be_positive():
    with pytest.raises(BarraxError, match="samples must be an integer >= 1"):
        check_env(slider(), samples=0)


def test_a_gym_system_runs_gymnasiums_checks_and_the_wrapped_env():
    hanging = lambda o: np.asarray(o)[..., 0] < 0.0  # noqa: E731
    pendulum = GymSystem(
        "pend", "Pendulum-v1", hanging, 20, 0.05, 3, 1, "cos < 0", action_high=2.0, reset_options=(("x_init", 1.0),)
    )
    passed = check_env(pendulum, samples=8)
    assert [p.split(":")[0] for p in passed] == ["fields", "gymnasium check_env", "spaces", "reset/step", "is_unsafe", "starts"]
    with pytest.raises(EnvCheckError) as e:
        check_env(replace(pendulum, obs_dim=4, action_high=3.0), samples=8)
    fails = e.value.failures
    assert "spaces: obs_dim is 4; Pendulum-v1's observation space has shape (3,)" in fails
    assert any(f.startswith("spaces: action_high is 3;") for f in fails)
    assert any(f.startswith("reset/step: the observation has shape (3,) at reset(seed=0)") for f in fails)


def test_cli_check_env_exit_0_with_a_table_and_2_with_one_error_line_per_failure(cli, tmp_path):
    ok = cli("check-env", FILE_ID, "--samples", "16")
    assert ok.returncode == 0 and "margin" in ok.stdout and "sample_initial" in ok.stdout
    bad = tmp_path / "bad.py"
    bad.write_text((HERE / "my_system.py").read_text().replace("-0.2, 0.2)", "-1.4, 1.4)"))
    result = cli("check-env", f"{bad}:make", "--samples", "16", check=False)
    assert result.returncode == 2
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 2 and errors[0].startswith("error: sample_initial: spec.sample_initial draw "), errors
    assert errors[1] == f"error: env '{bad}:make' fails 1 check (10 passed)"
    assert cli("check-env", "no-such-env", check=False).returncode == 2
    assert "check-env" in cli("--help").stdout


def test_a_gym_systems_predicate_must_give_one_bool_per_observation_and_its_starts_must_be_safe():
    upright = lambda o: np.asarray(o)[..., 0] < 0.0  # noqa: E731
    pendulum = GymSystem("pend", "Pendulum-v1", upright, 20, 0.05, 3, 1, "cos < 0", action_high=2.0)
    starts = "starts: reset(seed="  # Pendulum-v1 starts at any angle: some starts hang down (cos < 0)
    fails = _failures(pendulum)
    assert len(fails) == 1 and fails[0].startswith(starts) and "expected every start outside the unsafe set" in fails[0]
    near = replace(pendulum, reset_options=(("x_init", 0.5),), state_names=("cos", "sin", "speed"))
    assert "starts" in [p.split(":")[0] for p in check_env(near, samples=8)]
    fails = _failures(replace(near, is_unsafe=lambda o: bool(np.asarray(o).ravel()[0] < 0.0)))
    assert fails == [f for f in fails if f.startswith("is_unsafe: is_unsafe(batch) has shape () and dtype bool on a batch")]
    assert len(fails) == 1
    fails = _failures(replace(near, state_names=("cos", "sin")))
    assert fails == ["fields: state_names has 2 names (cos, sin); expected () or obs_dim = 3"]


def _failures(system) -> list[str]:
    with pytest.raises(EnvCheckError) as e:
        check_env(system, samples=8)
    return e.value.failures
