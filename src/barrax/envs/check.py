"""Checking a user's system, in the spirit of gymnasium's `check_env`: `check_env(env_or_id)` runs every check and
raises one `EnvCheckError` (a `BarraxError`) listing each failure, naming the field or method, the sample and what
was expected; `barrax check-env ENV` prints the same.

For a `SafeEnv` (JAX dynamics): the spec's consistency, the shapes and dtypes of `reset`, `observe` and `step`, the
action space's samples, `dynamics` jittable, vmappable and finite on the state box, the initial set inside the box and
outside the unsafe set, and `margin > 1` exactly on unsafe states. For a `GymSystem` (a black box): its fields,
gymnasium's own `check_env` on the raw env, barrax's wrapped env's `reset`/`step` against the spaces (float
observations of shape (obs_dim,), finite, `info["unsafe"]` a bool), `is_unsafe` giving one bool per observation
(a bool for one, (N,) bools for a batch (N, obs_dim)) that agrees with `info["unsafe"]`, and the starts of
`STARTS` seeded resets outside the unsafe set.

`cheap=True` runs the subset that needs no compilation (the spec, and `reset`/`observe`/`step` shapes and dtypes by
`jax.eval_shape`): `barrax.make` runs it the first time it makes a system that is not shipped.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import BarraxError
from ._base import EnvState, SafeEnv, SafetySpec
from ._spaces import Box, Discrete
from .mujoco import GymSystem

LOOP_SAMPLES = 4
"""How many samples the Python loop recomputes to compare with jit and vmap."""
STARTS = 32
"""At most how many seeded resets of a `GymSystem` are checked to start outside the unsafe set (fewer if `samples`
is smaller): resets are cheap, and a start distribution that is unsafe once in 32 draws is a bug worth seeing."""
RTOL, ATOL = 1e-4, 1e-5
_FULL_CHECK = {"running": False}  # set while `check_env` makes an id: `make`'s cheap check then leaves it to us


class EnvCheckError(BarraxError):
    """A system failed `check_env`: `failures` lists each failure, `passed` the checks that passed."""

    def __init__(self, env_id: str, failures: list[str], passed: list[str], notes: list[str] | None = None):
        self.env_id, self.failures, self.passed, self.notes = env_id, failures, passed, list(notes or [])
        n = len(failures)
        lines = [f"env {env_id!r} fails {n} check{'s' * (n != 1)}:", *(f"- {f}" for f in failures), *self.notes]
        super().__init__("\n".join(lines))


def check_env(
    env_or_id: SafeEnv | GymSystem | str, *, samples: int = 256, key: jax.Array | None = None, cheap: bool = False
) -> list[str]:
    """Check a safe system: a `SafeEnv`, a `GymSystem`, or an id `barrax.make` accepts (an import path included).

    Args:
        env_or_id: the system, or its id.
        samples: how many box states, actions and initial draws the sampled checks use (and, for a `GymSystem`,
            at most how many steps it takes).
        key: the PRNG key of the samples (default `jax.random.key(0)`).
        cheap: only the checks that compile nothing (the spec, and one `reset`/`observe`/`step`'s shapes and dtypes).

    Returns:
        The checks passed, one `"name: what was checked"` line each.

    Raises:
        EnvCheckError: a `BarraxError` listing every failure (`.failures`), each naming the field or method, the sample
            and what was expected.
        BarraxError: `env_or_id` cannot be made, or `samples < 1`.
    """
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise BarraxError(f"check_env: samples must be an integer >= 1, got {samples!r}")
    env = _make(env_or_id) if isinstance(env_or_id, str) else env_or_id
    key = jax.random.key(0) if key is None else key
    if isinstance(env, SafeEnv):
        report = _Report()
        _check_safe_env(report, _Ctx(env, key, samples), cheap)
    elif isinstance(env, GymSystem):
        report = _Report()
        _check_gym_system(report, env, samples, cheap)
    else:
        raise BarraxError(f"check_env: expected a barrax SafeEnv, GymSystem or env id, got {type(env).__name__}")
    if report.failed:
        raise EnvCheckError(env_or_id if isinstance(env_or_id, str) else env.id, report.failed, report.passed, report.notes)
    return report.passed


def check_made(env_id: str, env: SafeEnv | GymSystem) -> None:
    """The cheap check `barrax.make` runs the first time it makes a system that is not shipped (unless `check_env` is
    making it, to run every check)."""
    if _FULL_CHECK["running"]:
        return
    try:
        check_env(env, cheap=True)
    except EnvCheckError as e:
        notes = [*e.notes, f"(run `barrax check-env {env_id}` for every check)"]
        raise EnvCheckError(env_id, e.failures, e.passed, notes) from None


def _make(env_id: str) -> SafeEnv | GymSystem:
    from .registry import make

    before, _FULL_CHECK["running"] = _FULL_CHECK["running"], True
    try:
        return make(env_id)
    finally:
        _FULL_CHECK["running"] = before


# --- the runner -------------------------------------------------------------------------------------------------


@dataclass
class _Report:
    passed: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def run(self, name: str, check: Callable[[list[str]], str]) -> bool:
        """Run `check(fails)`: it appends its failures to `fails` and returns what it checked. An exception is a
        failure of the check."""
        fails: list[str] = []
        try:
            what = check(fails)
        except Exception as e:
            fails.append(f"raised {type(e).__name__}: {_first_line(e)}")
            what = ""
        self.failed += [f"{name}: {f}" for f in fails]
        if not fails:
            self.passed.append(f"{name}: {what}")
        return not fails


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return (text.splitlines() or [""])[0][:300]


def _fmt(x: Any) -> str:
    a = np.asarray(x)
    if a.ndim == 0:
        return f"{a.item():.6g}" if a.dtype.kind == "f" else str(a.item())
    return np.array2string(a, precision=5, separator=", ", max_line_width=10_000, threshold=20)


def _state(spec: SafetySpec, s: Any) -> str:
    """A state as `(x=0.1, v=-0.2)`, or a plain vector when the names do not fit."""
    a = np.asarray(s)
    if a.ndim == 1 and len(a) == len(spec.state_names):
        return "(" + ", ".join(f"{n}={v:.5g}" for n, v in zip(spec.state_names, a.tolist())) + ")"
    return _fmt(a)


def _array(fails: list[str], name: str, x: Any, shape: tuple[int, ...], dtype: Any, at: str = "") -> None:
    """`x` (an array or a `jax.ShapeDtypeStruct`) has `shape` and `dtype`; a failure naming `name` otherwise."""
    expected = f"expected a {jnp.dtype(dtype).name} array of shape {shape}"
    if not hasattr(x, "shape") or not hasattr(x, "dtype"):
        fails.append(f"{name} is a {type(x).__name__} {x!r:.60}{at}; {expected}")
        return
    got = f"a {jnp.dtype(x.dtype).name} array of shape {tuple(x.shape)}"
    if tuple(x.shape) != shape or jnp.dtype(x.dtype) != jnp.dtype(dtype):
        fails.append(f"{name} is {got}{at}; {expected}")


# --- SafeEnv ------------------------------------------------------------------------------------------------------


@dataclass
class _Ctx:
    """A `SafeEnv` and its samples: `samples` box states, actions and keys (made when first asked for)."""

    env: SafeEnv
    key: jax.Array
    samples: int

    @cached_property
    def keys(self) -> jax.Array:
        return jax.random.split(self.key, 5)

    @cached_property
    def states(self) -> jax.Array:
        return self.env.spec.sample_box(self.keys[0], self.samples)

    @cached_property
    def actions(self) -> jax.Array:
        return jax.vmap(self.env.action_space.sample)(jax.random.split(self.keys[1], self.samples))

    @cached_property
    def step_keys(self) -> jax.Array:
        return jax.random.split(self.keys[2], self.samples)

    @cached_property
    def next_states(self) -> jax.Array:
        """`dynamics` under jit and vmap on the box states and actions."""
        return jax.jit(jax.vmap(self.env.dynamics))(self.states, self.actions)

    def at(self, i: int) -> str:
        return f" at sample {i} of {self.samples}: s = {_state(self.env.spec, self.states[i])}, a = {_fmt(self.actions[i])}"


def _check_safe_env(report: _Report, ctx: _Ctx, cheap: bool) -> None:
    env = ctx.env
    if not report.run("spec", lambda f: _spec(env, f)):
        report.notes.append("(the other checks need a consistent spec and spaces: not run)")
        return
    shapes = jax.eval_shape if cheap else (lambda fn, *args: fn(*args))
    report.run("reset", lambda f: _reset(env, shapes(env.reset, ctx.keys[3]), f))
    report.run("observe", lambda f: _observe(env, shapes(env.observe, _start(env)), f))
    report.run("step", lambda f: _step(env, shapes(env.step, ctx.keys[4], _start(env), env.action_space.default()), f))
    if cheap:
        return
    report.run("is_unsafe", lambda f: _is_unsafe(ctx, f))
    report.run("action_space", lambda f: _actions(ctx, f))
    report.run("dynamics jit", lambda f: _dynamics_jit(ctx, f))
    report.run("dynamics vmap", lambda f: _dynamics_vmap(ctx, f))
    report.run("dynamics finite", lambda f: _dynamics_finite(ctx, f))
    report.run("sample_initial", lambda f: _initial(ctx, f))
    report.run("margin", lambda f: _margin(ctx, f))


def _start(env: SafeEnv) -> EnvState:
    """A state at the box's centre, at step 0."""
    low, high = np.asarray(env.spec.box_low, np.float32), np.asarray(env.spec.box_high, np.float32)
    return EnvState(jnp.asarray((low + high) / 2), jnp.zeros((), jnp.int32))


def _real(x: Any) -> bool:
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(x, bool)


def _spec(env: SafeEnv, fails: list[str]) -> str:
    spec = env.spec
    if not isinstance(spec, SafetySpec):
        fails.append(f"env.spec is a {type(spec).__name__}; expected a barrax SafetySpec")
        return ""
    names = spec.state_names
    if not isinstance(names, tuple | list) or not names or not all(isinstance(n, str) for n in names):
        fails.append(f"spec.state_names is {names!r:.80}; expected a non-empty tuple of strings")
        return ""
    dim = len(names)
    for field_name in ("box_low", "box_high"):
        v = getattr(spec, field_name)
        if not isinstance(v, tuple | list) or len(v) != dim:
            n = len(v) if isinstance(v, tuple | list) else type(v).__name__
            fails.append(f"spec.{field_name} has length {n}; expected dim = len(state_names) = {dim} ({', '.join(names)})")
        elif not all(_real(x) and math.isfinite(x) for x in v):
            fails.append(f"spec.{field_name} is {tuple(v)}; expected {dim} finite numbers")
    if not fails:
        for i, (lo, hi) in enumerate(zip(spec.box_low, spec.box_high)):
            if not lo < hi:
                fails.append(f"spec.box_low[{i}] = {lo:g} >= spec.box_high[{i}] = {hi:g} ({names[i]}); expected low < high")
    if spec.state_units and len(spec.state_units) != dim:
        fails.append(f"spec.state_units has length {len(spec.state_units)}; expected () or dim = {dim}")
    if not isinstance(spec.horizon, int | np.integer) or isinstance(spec.horizon, bool) or spec.horizon < 1:
        fails.append(f"spec.horizon is {spec.horizon!r}; expected an integer >= 1 (steps)")
    if not _real(spec.dt) or not math.isfinite(spec.dt) or spec.dt <= 0:
        fails.append(f"spec.dt is {spec.dt!r}; expected a finite number > 0 (seconds per step)")
    if spec.unsafe_coords is not None:
        coords = spec.unsafe_coords
        bad = [c for c in coords if not isinstance(c, int | np.integer) or isinstance(c, bool) or not 0 <= c < dim]
        if bad or len(set(coords)) != len(coords) or not coords:
            fails.append(f"spec.unsafe_coords is {coords!r}; expected distinct coordinates in 0 .. {dim - 1}")
    if spec.unsafe_box is not None:
        ub = spec.unsafe_box
        if not isinstance(ub, tuple | list) or len(ub) != 2 or any(not isinstance(b, tuple | list) or len(b) != dim for b in ub):
            fails.append(f"spec.unsafe_box is {ub!r:.80}; expected (low, high), two tuples of length dim = {dim}")
        elif any(not lo <= hi for lo, hi in zip(*ub)):
            fails.append(f"spec.unsafe_box is {ub!r:.120}; expected low <= high in every coordinate")
    for fn in ("is_unsafe", "margin", "sample_initial"):
        if not callable(getattr(spec, fn)):
            fails.append(f"spec.{fn} is {getattr(spec, fn)!r:.60}; expected a function of the state")
    if spec.unsafe_distance is not None and not callable(spec.unsafe_distance):
        fails.append(f"spec.unsafe_distance is {spec.unsafe_distance!r:.60}; expected None or a function of the state")
    fails += _spaces(env)
    return f"dim {dim} ({', '.join(names)}), box, horizon {spec.horizon}, dt {spec.dt:g}, unsafe set fields, spaces"


def _spaces(env: SafeEnv) -> list[str]:
    fails = []
    a, o = env.action_space, env.observation_space
    if isinstance(a, Discrete):
        if not isinstance(a.n, int | np.integer) or a.n < 1:
            fails.append(f"action_space is Discrete({a.n!r}); expected n >= 1")
    elif isinstance(a, Box):
        if len(a.low) != len(a.high) or not a.low or any(not lo <= hi for lo, hi in zip(a.low, a.high)):
            fails.append(f"action_space is {a!r:.120}; expected low and high of one length >= 1, low <= high")
    else:
        fails.append(f"action_space is a {type(a).__name__}; expected barrax.envs.Discrete or barrax.envs.Box")
    if not isinstance(o, Box):
        fails.append(f"observation_space is a {type(o).__name__}; expected barrax.envs.Box")
    elif len(o.low) != len(o.high) or any(not lo <= hi for lo, hi in zip(o.low, o.high)):
        fails.append(f"observation_space is {o!r:.120}; expected low and high of one length, low <= high")
    return fails


def _reset(env: SafeEnv, state: Any, fails: list[str]) -> str:
    dim = env.spec.dim
    if not isinstance(state, EnvState):
        fails.append(f"reset(key) returned a {type(state).__name__}; expected a barrax EnvState(s, t)")
        return ""
    _array(fails, "reset(key).s", state.s, (dim,), jnp.float32)
    _array(fails, "reset(key).t", state.t, (), jnp.int32)
    return f"EnvState with s float32 ({dim},), t int32 ()"


def _observe(env: SafeEnv, obs: Any, fails: list[str]) -> str:
    _array(fails, "observe(state)", obs, env.observation_space.shape, jnp.float32)
    return f"float32 {env.observation_space.shape}, the observation space's shape"


def _step(env: SafeEnv, out: Any, fails: list[str]) -> str:
    if not isinstance(out, tuple) or len(out) != 4:
        fails.append(f"step(key, state, action) returned {type(out).__name__}; expected (next_state, reward, done, info)")
        return ""
    state, reward, done, info = out
    _reset(env, state, sub := [])
    fails += [f.replace("reset(key)", "step(...) next_state") for f in sub]
    _array(fails, "step(...) reward", reward, (), jnp.float32)
    _array(fails, "step(...) done", done, (), jnp.bool_)
    if not isinstance(info, dict):
        fails.append(f"step(...) info is a {type(info).__name__}; expected a dict with unsafe, cost, terminated, truncated")
        return ""
    for k, dtype in (("unsafe", jnp.bool_), ("cost", jnp.float32), ("terminated", jnp.bool_), ("truncated", jnp.bool_)):
        if k not in info:
            fails.append(
                f"step(...) info has no {k!r} (keys: {', '.join(map(str, info))}); expected unsafe, cost, terminated, truncated"
            )
        else:
            _array(fails, f"step(...) info[{k!r}]", info[k], (), dtype)
    return "next EnvState, reward float32 (), done bool (), info unsafe/cost/terminated/truncated"


def _is_unsafe(ctx: _Ctx, fails: list[str]) -> str:
    spec = ctx.env.spec
    s = ctx.states[0]
    _array(fails, "spec.is_unsafe(s)", jax.eval_shape(spec.is_unsafe, s), (), jnp.bool_, f" at s = {_state(spec, s)}")
    m = jax.eval_shape(spec.margin, s)
    if not hasattr(m, "shape") or tuple(m.shape) != () or not jnp.issubdtype(m.dtype, jnp.floating):
        fails.append(f"spec.margin(s) is {m!r:.80} at s = {_state(spec, s)}; expected a float scalar")
    return "a bool scalar (and margin a float scalar)"


def _actions(ctx: _Ctx, fails: list[str]) -> str:
    env, a = ctx.env, ctx.actions
    inside = np.asarray(jax.vmap(env.action_space.contains)(a))
    if not inside.all():
        i = int(np.argmin(inside))
        fails.append(f"action_space.sample drew a = {_fmt(a[i])} (sample {i}), which action_space.contains rejects")
    start = EnvState(ctx.states, jnp.zeros((ctx.samples,), jnp.int32))
    _, reward, _, _ = jax.jit(jax.vmap(env.step))(ctx.step_keys, start, a)
    bad = ~np.isfinite(np.asarray(reward))
    if bad.any():
        i = int(np.argmax(bad))
        fails.append(f"step(...) reward is {_fmt(reward[i])}{ctx.at(i)} ({int(bad.sum())} such); expected finite")
    return f"{ctx.samples} sampled actions of {env.action_space.describe()} stepped (jit, vmap) from box states"


def _dynamics_jit(ctx: _Ctx, fails: list[str]) -> str:
    dim = ctx.env.spec.dim
    try:
        out = jax.jit(ctx.env.dynamics)(ctx.states[0], ctx.actions[0])
    except Exception as e:
        fails.append(
            f"jax.jit(dynamics)(s, a) raised {type(e).__name__}{ctx.at(0)}: {_first_line(e)}; expected a function of "
            "traced arrays (jnp.where or lax.cond, not Python if/while on a value)"
        )
        return ""
    _array(fails, "dynamics(s, a)", out, (dim,), jnp.float32, ctx.at(0))
    return f"jax.jit(dynamics)(s, a) is float32 ({dim},)"


def _dynamics_vmap(ctx: _Ctx, fails: list[str]) -> str:
    n, dim = ctx.samples, ctx.env.spec.dim
    try:
        batch = ctx.next_states
    except Exception as e:
        fails.append(f"jax.jit(jax.vmap(dynamics)) over {n} box states and actions raised {type(e).__name__}: {_first_line(e)}")
        return ""
    if tuple(batch.shape) != (n, dim):
        fails.append(f"jax.vmap(dynamics) over {n} states has shape {tuple(batch.shape)}; expected ({n}, {dim})")
        return ""
    for i in range(min(LOOP_SAMPLES, n)):
        one = np.asarray(ctx.env.dynamics(ctx.states[i], ctx.actions[i]))
        if one.shape != (dim,) or not np.allclose(np.asarray(batch[i]), one, rtol=RTOL, atol=ATOL, equal_nan=True):
            fails.append(
                f"jit and vmap give {_fmt(batch[i])}, a Python call gives {_fmt(one)}{ctx.at(i)}; expected the same "
                f"(rtol {RTOL:g}, atol {ATOL:g})"
            )
            break
    return f"jit(vmap(dynamics)) on {n} box states equals a Python loop on {min(LOOP_SAMPLES, n)}"


def _dynamics_finite(ctx: _Ctx, fails: list[str]) -> str:
    batch = np.asarray(ctx.next_states)
    bad = ~np.isfinite(batch).all(axis=-1)
    if bad.any():
        i = int(np.argmax(bad))
        fails.append(
            f"dynamics(s, a) is {_fmt(batch[i])}{ctx.at(i)} ({int(bad.sum())} of {ctx.samples} box states); expected "
            "finite values on the whole state box"
        )
    return f"finite on {ctx.samples} box states"


def _initial(ctx: _Ctx, fails: list[str]) -> str:
    spec, n = ctx.env.spec, ctx.samples
    draws = jax.jit(jax.vmap(spec.sample_initial))(jax.random.split(ctx.keys[3], n))
    if tuple(draws.shape) != (n, spec.dim):
        fails.append(f"spec.sample_initial(key) has shape {tuple(draws.shape[1:])}; expected ({spec.dim},)")
        return ""
    x = np.asarray(draws, np.float32)
    low, high = np.asarray(spec.box_low, np.float32), np.asarray(spec.box_high, np.float32)
    outside = ~((x >= low) & (x <= high)).all(axis=-1)
    if outside.any():
        i = int(np.argmax(outside))
        j = int(np.argmax(~((x[i] >= low) & (x[i] <= high))))
        fails.append(
            f"spec.sample_initial draw {i} of {n} is s = {_state(spec, x[i])}, outside the box in {spec.state_names[j]} "
            f"({x[i, j]:.5g} not in [{low[j]:g}, {high[j]:g}]; {int(outside.sum())} such); expected inside the box"
        )
    unsafe = np.asarray(jax.jit(jax.vmap(spec.is_unsafe))(draws))
    if unsafe.any():
        i = int(np.argmax(unsafe))
        fails.append(
            f"spec.sample_initial draw {i} of {n} is s = {_state(spec, x[i])}, where is_unsafe is True "
            f"({int(unsafe.sum())} such); expected the initial set outside the unsafe set"
        )
    return f"{n} draws inside the box and outside the unsafe set"


def _margin(ctx: _Ctx, fails: list[str]) -> str:
    spec, n = ctx.env.spec, ctx.samples
    m = np.asarray(jax.jit(jax.vmap(spec.margin))(ctx.states))
    u = np.asarray(jax.jit(jax.vmap(spec.is_unsafe))(ctx.states), bool)
    for bad, what, expected in (
        (~np.isfinite(m), "not finite", "finite"),
        (u & ~(m > 1), "<= 1 on an unsafe state (is_unsafe True)", "> 1 exactly on unsafe states"),
        (~u & (m > 1), "> 1 on a safe state (is_unsafe False)", "<= 1 on safe states"),
    ):
        if bad.any():
            i = int(np.argmax(bad))
            fails.append(
                f"spec.margin(s) = {m[i]:.6g} is {what} at box sample {i} of {n}: s = {_state(spec, ctx.states[i])} "
                f"({int(bad.sum())} such); expected {expected}"
            )
    return f"> 1 exactly on the unsafe ones of {n} box states ({int(u.sum())} unsafe)"


# --- GymSystem ----------------------------------------------------------------------------------------------------


def _check_gym_system(report: _Report, env: GymSystem, samples: int, cheap: bool) -> None:
    if not report.run("fields", lambda f: _gym_fields(env, f)):
        report.notes.append("(the other checks need consistent fields: not run)")
        return
    if cheap:
        return
    seen: list[tuple[np.ndarray, bool, str]] = []  # (observation, info["unsafe"], where) of every reset and step
    report.run("gymnasium check_env", lambda f: _gymnasium_check(env))
    report.run("spaces", lambda f: _gym_spaces(env, f))
    report.run("reset/step", lambda f: _gym_steps(env, samples, f, seen))
    report.run("is_unsafe", lambda f: _gym_predicate(env, seen, f))
    report.run("starts", lambda f: _gym_starts(env, min(samples, STARTS), f))


def _gym_fields(env: GymSystem, fails: list[str]) -> str:
    for name in ("horizon", "obs_dim", "action_dim"):
        v = getattr(env, name)
        if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < 1:
            fails.append(f"{name} is {v!r}; expected an integer >= 1")
    for name in ("dt", "action_high"):
        v = getattr(env, name)
        if not _real(v) or not math.isfinite(v) or v <= 0:
            fails.append(f"{name} is {v!r}; expected a finite number > 0")
    if not callable(env.is_unsafe):
        fails.append(f"is_unsafe is {env.is_unsafe!r:.60}; expected a function of the observation")
    names = env.state_names
    if not isinstance(names, tuple | list) or not all(isinstance(n, str) for n in names):
        fails.append(f"state_names is {names!r:.80}; expected () or a tuple of obs_dim = {env.obs_dim} strings")
    elif names and isinstance(env.obs_dim, int) and len(names) != env.obs_dim:
        fails.append(f"state_names has {len(names)} names ({', '.join(names)}); expected () or obs_dim = {env.obs_dim}")
    for name in ("gym_kwargs", "reset_options"):
        pairs = getattr(env, name)
        if not isinstance(pairs, tuple | list) or not all(isinstance(p, tuple | list) and len(p) == 2 for p in pairs):
            fails.append(f"{name} is {pairs!r:.80}; expected a tuple of (name, value) pairs")
    return f"horizon {env.horizon}, dt {env.dt:g}, {env.obs_dim} observations, {env.action_dim} actions"


@contextlib.contextmanager
def _gym(env: GymSystem) -> Iterator[Any]:
    g = env.make_gym()
    try:
        yield g
    finally:
        g.close()


def _gymnasium_check(env: GymSystem) -> str:
    from gymnasium.utils.env_checker import check_env as gymnasium_check_env

    with _gym(env) as g, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gymnasium_check_env(g.unwrapped, skip_render_check=True, skip_close_check=True)
    return f"gymnasium.utils.env_checker.check_env on {env.gym_id} passed ({len(caught)} warnings)"


def _gym_spaces(env: GymSystem, fails: list[str]) -> str:
    with _gym(env) as g:
        obs_space, act_space = g.observation_space, g.action_space
    if tuple(obs_space.shape or ()) != (env.obs_dim,):
        fails.append(f"obs_dim is {env.obs_dim}; {env.gym_id}'s observation space has shape {obs_space.shape}")
    if tuple(act_space.shape or ()) != (env.action_dim,):
        fails.append(f"action_dim is {env.action_dim}; {env.gym_id}'s action space has shape {act_space.shape}")
    elif hasattr(act_space, "low") and (
        np.any(np.asarray(act_space.low) > -env.action_high) or np.any(np.asarray(act_space.high) < env.action_high)
    ):
        fails.append(
            f"action_high is {env.action_high:g}; {env.gym_id}'s action space is [{_fmt(act_space.low)}, "
            f"{_fmt(act_space.high)}], expected to contain [-action_high, action_high]^{env.action_dim}"
        )
    return f"observations ({env.obs_dim},), actions ({env.action_dim},) within {env.gym_id}'s spaces"


def _gym_steps(env: GymSystem, samples: int, fails: list[str], seen: list) -> str:
    rng = np.random.default_rng(0)
    steps = min(samples, 2 * env.horizon)
    with _gym(env) as g:
        obs, info = g.reset(seed=0)
        _gym_obs(env, obs, info, "reset(seed=0)", fails, seen)
        for t in range(steps):
            if fails:
                break
            action = rng.uniform(-env.action_high, env.action_high, env.action_dim).astype(np.float32)
            obs, reward, terminated, truncated, info = g.step(action)
            at = f"step {t} (action {_fmt(action)})"
            _gym_obs(env, obs, info, at, fails, seen)
            if not np.isscalar(reward) or not np.isfinite(float(reward)):  # pyright: ignore[reportArgumentType]
                fails.append(f"reward is {reward!r:.40} at {at}; expected a finite number")
            for name, flag in (("terminated", terminated), ("truncated", truncated)):
                if not isinstance(flag, bool | np.bool_):
                    fails.append(f"{name} is {flag!r:.40} at {at}; expected a bool")
            if terminated or truncated:
                obs, info = g.reset()
                _gym_obs(env, obs, info, f"reset after step {t}", fails, seen)
    return f"reset and {steps} steps: float observations ({env.obs_dim},) finite, info['unsafe'] a bool"


def _gym_obs(env: GymSystem, obs: Any, info: Any, at: str, fails: list[str], seen: list) -> None:
    a = np.asarray(obs)
    if a.shape != (env.obs_dim,):
        fails.append(f"the observation has shape {a.shape} at {at}; expected ({env.obs_dim},) (obs_dim)")
    elif a.dtype.kind != "f":
        fails.append(f"the observation has dtype {a.dtype} at {at}; expected floats (float32 or float64)")
    elif not np.isfinite(a).all():
        fails.append(f"the observation is {_gym_state(env, a)} at {at}; expected finite values")
    if not isinstance(info, dict) or "unsafe" not in info:
        fails.append(f"info has no 'unsafe' at {at}; expected the SafetyWrapper's bool")
    elif not isinstance(info["unsafe"], bool | np.bool_):
        fails.append(f"info['unsafe'] is {info['unsafe']!r:.40} at {at}; expected a bool")
    elif a.shape == (env.obs_dim,):
        seen.append((a, bool(info["unsafe"]), at))


def _gym_state(env: GymSystem, obs: np.ndarray) -> str:
    """An observation as `(cos_theta=1, ...)` with the system's names, or a plain vector."""
    names = env.spec.state_names
    if obs.ndim == 1 and len(obs) == len(names):
        return "(" + ", ".join(f"{n}={v:.5g}" for n, v in zip(names, obs.tolist())) + ")"
    return _fmt(obs)


def _gym_predicate(env: GymSystem, seen: list, fails: list[str]) -> str:
    """`is_unsafe` on one observation is a bool, on the batch of every observation seen (N,) bools, the same ones."""
    if not seen:
        fails.append("no observation to test it on (reset/step failed); expected reset and step to work first")
        return ""
    batch = np.stack([o for o, _, _ in seen])
    one = np.asarray(env.is_unsafe(batch[0]))
    if one.shape != () or one.dtype.kind not in "bi":
        fails.append(f"is_unsafe(obs) is {one!r:.60} (shape {one.shape}, dtype {one.dtype}) at {seen[0][2]}; expected one bool")
    out = np.asarray(env.is_unsafe(batch))
    if out.shape != (len(batch),) or out.dtype.kind not in "bi":
        fails.append(
            f"is_unsafe(batch) has shape {out.shape} and dtype {out.dtype} on a batch of shape {batch.shape}; expected "
            f"({len(batch)},) bools, one per observation"
        )
        return ""
    info = np.asarray([u for _, u, _ in seen])
    differ = np.flatnonzero(out.astype(bool) != info)
    if len(differ):
        i = int(differ[0])
        fails.append(
            f"is_unsafe(batch)[{i}] is {bool(out[i])} but info['unsafe'] was {bool(info[i])} at {seen[i][2]} "
            f"(obs {_gym_state(env, batch[i])}; {len(differ)} such); expected the batch to agree with one by one"
        )
    return f"a bool per observation on {len(batch)} observations ({int(out.astype(bool).sum())} unsafe), as info['unsafe']"


def _gym_starts(env: GymSystem, n: int, fails: list[str]) -> str:
    """`n` seeded resets start outside the unsafe set."""
    unsafe = []
    with _gym(env) as g:
        for seed in range(n):
            obs, info = g.reset(seed=seed)
            if bool(info.get("unsafe", False)) or bool(np.asarray(env.is_unsafe(np.asarray(obs))).any()):
                unsafe.append((seed, np.asarray(obs)))
    if unsafe:
        seed, obs = unsafe[0]
        fails.append(
            f"reset(seed={seed}) starts at obs {_gym_state(env, obs)}, where is_unsafe is True ({len(unsafe)} of {n} "
            f"seeds; reset options {dict(env.reset_options) or 'none'}); expected every start outside the unsafe set"
        )
    return f"{n} seeded resets start outside the unsafe set"
