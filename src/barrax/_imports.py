"""Objects named by import path, `module:attr` or `path/to/file.py:attr` (the way uvicorn takes `module:app`).

Systems (`barrax.envs.make`), CRABS' safe controllers and the soft barrier's nominal policies accept them, so a
user's own code plugs in by name and a run's config re-creates it in a fresh process.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from pathlib import Path

from ._errors import BarraxError

IMPORT_PATH = "an import path module:attr or path/to/file.py:attr"


def is_import_path(name: str) -> bool:
    """Whether `name` is an import path (it holds a ':')."""
    return ":" in name


def is_file_target(target: str) -> bool:
    """Whether the module part of an import path names a Python file (`path/to/file.py`) rather than a module."""
    return target.endswith(".py") or "/" in target or "\\" in target


def _file_module(path: str, name: str, what: str):
    """The module of the Python file `path` (outside any package), under a stable name derived from its path."""
    file = Path(path).expanduser()
    if not file.is_file():
        raise BarraxError(f"{what} {name!r}: file {path!r} not found (from {Path.cwd()})")
    resolved = file.resolve()
    module_name = f"barrax_env_{resolved.stem}_{hashlib.sha1(str(resolved).encode()).hexdigest()[:10]}"
    if module_name in sys.modules:
        return sys.modules[module_name]
    spec = importlib.util.spec_from_file_location(module_name, resolved)
    if spec is None or spec.loader is None:
        raise BarraxError(f"{what} {name!r}: cannot import {path!r} as a Python file")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module  # before running it, so that its dataclasses and pickles find it
    try:
        spec.loader.exec_module(module)
    except Exception as e:
        del sys.modules[module_name]
        raise BarraxError(f"{what} {name!r}: importing {path!r} raised {type(e).__name__}: {e}") from e
    return module


def _module(target: str, name: str, what: str):
    if is_file_target(target):
        return _file_module(target, name, what)
    try:
        return importlib.import_module(target)
    except ModuleNotFoundError as e:
        raise BarraxError(f"{what} {name!r}: module {e.name or target!r} not found") from e
    except Exception as e:
        raise BarraxError(f"{what} {name!r}: importing {target!r} raised {type(e).__name__}: {e}") from e


def import_callable(name: str, what: str):
    """The callable that the import path `name` names; `what` (e.g. "env", "controller") prefixes every error.

    Raises:
        BarraxError: `name` is not `module:attr` or `file.py:attr`, the module or file does not import, it has no
            such attribute, or the attribute is not callable.
    """
    target, _, attr = name.rpartition(":")
    if not target or not attr:
        raise BarraxError(f"{what} {name!r}: an import path is module:attr or path/to/file.py:attr")
    obj = _module(target, name, what)
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise BarraxError(f"{what} {name!r}: {target!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise BarraxError(f"{what} {name!r}: {target}:{attr} is not callable (a {type(obj).__name__})")
    return obj
