"""The registry of safe systems: `make(env_id)`, `register` and the table behind `barrax envs`.

A system id is one of (in this order):

- a shipped id (`barrax envs`);
- an id registered in this process with `register(env_id, factory)`;
- an id of the entry-point group `barrax.envs` of an installed package
  (`[project.entry-points."barrax.envs"] my-robot = "my_pkg.robot:make"`), loaded only when asked for or listed;
- an import path, `my_pkg.robot:make` or `path/to/file.py:make`, the way uvicorn takes `module:app`: the module (or
  the file, outside any package) is imported and the factory called. The id itself is then the recipe, so a run
  whose config names it re-creates its system in a fresh process.

A factory takes no arguments and returns a `SafeEnv` or a `GymSystem`; `make` calls it once per id.
"""

from __future__ import annotations

import functools
import importlib
import importlib.metadata
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path

from .._errors import BarraxError, unknown
from .._imports import import_callable, is_file_target, is_import_path
from ._base import SafeEnv
from .cartpole import make_cartpole_balance
from .cartpole_sde import make_cartpole_sde
from .inverted_pendulum import make_inverted_pendulum, make_inverted_pendulum_mujoco
from .mujoco import HOPPER, WALKER2D, GymSystem
from .pendulum import make_pendulum
from .rocket import make_rocket
from .sde2d import make_sde2d
from .uav import make_uav

Factory = Callable[[], "SafeEnv | GymSystem"]
ENTRY_POINT_GROUP = "barrax.envs"
IMPORT_PATH = "an import path module:factory or path/to/file.py:factory"

_REGISTRY: dict[str, Factory] = {  # the shipped systems
    "cartpole-balance": lambda: make_cartpole_balance(diverse=False),
    "cartpole-balance-diverse": lambda: make_cartpole_balance(diverse=True),
    "cartpole-move": lambda: make_inverted_pendulum("move"),
    "cartpole-swing": lambda: make_inverted_pendulum("swing"),
    "pendulum-upright": lambda: make_pendulum("upright"),
    "pendulum-tilt": lambda: make_pendulum("tilt"),
    "sde2d": make_sde2d,
    "cartpole-sde": make_cartpole_sde,
    "rocket": make_rocket,
    "uav": make_uav,
    "hopper": lambda: HOPPER,
    "walker2d": lambda: WALKER2D,
    "cartpole-move-mujoco": lambda: make_inverted_pendulum_mujoco("move"),
    "cartpole-swing-mujoco": lambda: make_inverted_pendulum_mujoco("swing"),
}
_REGISTERED: dict[str, Factory] = {}  # `register`ed in this process
_CACHE: dict[str, SafeEnv | GymSystem] = {}


@functools.cache
def _entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    """The installed packages' `barrax.envs` entry points by id (read from their metadata; none is loaded)."""
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def env_ids() -> list[str]:
    """Every system id known without importing anything: shipped, registered, then the packages' entry points."""
    ids = list(_REGISTRY) + [i for i in _REGISTERED if i not in _REGISTRY]
    return ids + [i for i in _entry_points() if i not in ids]


def _known(env_id: str) -> bool:
    return env_id in _REGISTRY or env_id in _REGISTERED or env_id in _entry_points()


def register(env_id: str, factory: Factory, *, overwrite: bool = False) -> None:
    """Register the system `env_id`: `barrax.make(env_id)` then calls `factory()` (once; no arguments) for a `SafeEnv`
    or a `GymSystem`, and every config naming `env_id` accepts it. Nothing is called or imported here.

    Only this process knows the id: to `barrax.load` a run of it in another process, register it there first, or
    name the system by import path (`module:factory`) or in a package's `barrax.envs` entry points instead.

    Raises:
        BarraxError: `env_id` is not a non-empty string without ':' (an id with ':' is an import path), `factory` is
            not callable, or `env_id` is already shipped, registered or an entry point and `overwrite` is False.
    """
    if not isinstance(env_id, str) or not env_id or ":" in env_id or env_id != env_id.strip():
        raise BarraxError(f"env id {env_id!r} must be a non-empty string without ':' (an id with ':' is an import path)")
    if not callable(factory):
        raise BarraxError(f"register({env_id!r}, ...): the factory must be a zero-argument callable, got {factory!r}")
    if _known(env_id) and not overwrite:
        where = "a shipped system" if env_id in _REGISTRY else "already registered"
        where = f"an entry point of {ENTRY_POINT_GROUP}" if env_id not in _REGISTRY and env_id not in _REGISTERED else where
        raise BarraxError(f"env {env_id!r} is {where}; pass overwrite=True to replace it, or choose another id")
    _REGISTERED[env_id] = factory
    _CACHE.pop(env_id, None)


def unregister(env_id: str) -> None:
    """Forget an id `register`ed in this process (shipped ids and entry points stay)."""
    if env_id not in _REGISTERED:
        raise unknown("registered env", env_id, _REGISTERED)
    del _REGISTERED[env_id]
    _CACHE.pop(env_id, None)


def _factory(env_id: str) -> Callable[[], object]:
    if env_id in _REGISTERED:
        return _REGISTERED[env_id]
    if env_id in _REGISTRY:
        return _REGISTRY[env_id]
    if env_id in _entry_points():
        ep = _entry_points()[env_id]
        try:
            return ep.load()
        except Exception as e:
            raise BarraxError(f"env {env_id!r}: loading entry point {ep.value!r} raised {type(e).__name__}: {e}") from e
    if is_import_path(env_id):
        return import_callable(env_id, "env")
    raise BarraxError(f"{unknown('env', env_id, env_ids())}; or {IMPORT_PATH}")


def make(env_id: str) -> SafeEnv | GymSystem:
    """The safe system `env_id` (shipped, `register`ed, an entry point, or an import path `module:factory`): a
    functional JAX `SafeEnv`, or a black-box `GymSystem`.

    The same object is returned for the same id, so jitted functions that close over it compile once.
    """
    if env_id not in _CACHE:
        factory = _factory(env_id)
        try:
            env = factory()
        except BarraxError:
            raise
        except Exception as e:
            raise BarraxError(f"env {env_id!r}: its factory raised {type(e).__name__}: {e}") from e
        if not isinstance(env, SafeEnv | GymSystem):
            raise BarraxError(
                f"env {env_id!r}: its factory returned {type(env).__name__} {env!r:.80}, not a barrax SafeEnv or GymSystem"
            )
        if env_id in _REGISTERED or env_id not in _REGISTRY:  # a user's system: the cheap checks, once (shipped: tests)
            from .check import check_made

            check_made(env_id, env)
        _CACHE[env_id] = env
    return _CACHE[env_id]


def _listed(kind: type) -> list[str]:
    """The ids whose system is a `kind` (loading them; ids that fail to load are left out)."""
    ids = []
    for i in env_ids():
        try:
            if isinstance(make(i), kind):
                ids.append(i)
        except BarraxError:
            pass
    return ids


def make_jax(env_id: str) -> SafeEnv:
    """Like `make`, but only for systems with JAX dynamics."""
    env = make(env_id)
    if not isinstance(env, SafeEnv):
        raise unknown("JAX env (this needs known dynamics)", env_id, _listed(SafeEnv))
    return env


def make_gym_system(env_id: str) -> GymSystem:
    """Like `make`, but only for black-box gymnasium (MuJoCo) systems."""
    env = make(env_id)
    if not isinstance(env, GymSystem):
        raise unknown("black-box gymnasium system", env_id, _listed(GymSystem))
    return env


def source(env_id: str) -> str:
    """How the system `env_id` is made, as a run records it: `shipped`, `entry point VALUE`, `import path`, or
    `python MODULE:QUALNAME` for an id `register`ed in this process (`python` alone when its factory is not
    importable, e.g. a lambda or a function of `__main__`)."""
    if env_id in _REGISTERED:
        ref = importable(_REGISTERED[env_id])
        return f"python {ref}" if ref else "python"
    if env_id in _REGISTRY:
        return "shipped"
    if env_id in _entry_points():
        return f"entry point {_entry_points()[env_id].value}"
    if is_import_path(env_id):
        target, _, attr = env_id.rpartition(":")
        file = Path(target).expanduser()
        return f"import path {file.resolve()}:{attr}" if is_file_target(target) and file.is_file() else "import path"
    return "unknown"


def importable(obj) -> str | None:
    """`module:qualname` of `obj` if importing it gives back `obj` (no lambda, local or `__main__` object), else None."""
    module, qualname = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
    if not module or not qualname or module == "__main__" or "<" in qualname or module not in sys.modules:
        return None
    found = sys.modules[module]
    for part in qualname.split("."):
        found = getattr(found, part, None)
    return f"{module}:{qualname}" if found is obj else None


def check_recipe(env_id: str, recorded: str | None = None) -> None:
    """Before a run of `env_id` is restored: a `BarraxError` saying what to import or register if this process cannot
    make `env_id` (an id registered with `register` only in the process that made the run, or a relative file path
    from another directory). `recorded` is the run's `env_source`."""
    if is_import_path(env_id):
        target = env_id.rpartition(":")[0]
        made = (recorded or "").removeprefix("import path ")
        if is_file_target(target) and not Path(target).expanduser().is_file() and made != env_id and ":" in made:
            raise BarraxError(
                f"env {env_id!r}: file {target!r} not found from {Path.cwd()}; the run was made with {made}: run from "
                f"the directory it was made in, or name the system by an absolute path or a module"
            )
        return
    if _known(env_id):
        return
    hint = ""
    if recorded and recorded.startswith("python ") and ":" in recorded:
        module, _, qualname = recorded.removeprefix("python ").partition(":")
        hint = f" (the run was made with {module}:{qualname}: import {module} and register {module}.{qualname})"
    raise BarraxError(
        f"env {env_id!r} is not registered in this process{hint}: call barrax.envs.register({env_id!r}, ...) before "
        f"barrax.load, or name it by import path (module:factory) or in a package's {ENTRY_POINT_GROUP!r} entry points"
    )


def summaries() -> list[dict[str, str]]:
    """One row per system for `barrax envs`; the kind of a system not shipped names its `source` (an entry point that
    fails to load gets a row saying why)."""
    rows = []
    for i in env_ids():
        try:
            row = dict(make(i).summary(), id=i)
        except BarraxError as e:
            row = {"id": i, "kind": f"cannot be made: {e}"}
        if source(i) != "shipped":
            row["kind"] = f"{row['kind']}; {source(i)}"
        rows.append(row)
    headers = dict.fromkeys(h for r in rows for h in r)
    return [{h: r.get(h, "") for h in headers} for r in rows]
