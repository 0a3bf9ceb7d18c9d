"""The layout's rules: method code reads a system only through its spec (no shipped env module imported in svf/,
crabs/, soft_barrier/, verify/), and no module imports another package's private names (barrax's own private root
modules, `_errors`, `_config` and the like, serve every package)."""

import ast
import re
from pathlib import Path

import barrax

SRC = Path(__file__).resolve().parents[1] / "src" / "barrax"
GENERIC_ENV_MODULES = ("__init__", "check", "controllers", "discretised", "function", "gym_episodes", "registry")
ENV_MODULES = sorted(p.stem for p in (SRC / "envs").glob("*.py") if p.stem not in GENERIC_ENV_MODULES)
# where systems may be named: the systems themselves, the tuning tables, the papers' experiments, the CLI's help
NAMING_ALLOWED = ("envs", "tuning", "experiments", "cli.py")


def _sources(*packages):
    for package in packages:
        yield from sorted((SRC / package).rglob("*.py"))


def test_method_code_imports_no_shipped_system_module():
    pattern = re.compile(rf"from \.\.envs\.({'|'.join(ENV_MODULES)}) import|from \.\.envs import .*\b({'|'.join(ENV_MODULES)})\b")
    offenders = [
        f"{p.relative_to(SRC)}:{i}"
        for p in _sources("svf", "crabs", "soft_barrier", "verify")
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert offenders == []


def _string_literals(tree: ast.Module):
    """(line, value) of every string constant that is not a docstring."""
    docstrings = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list):
            docstrings |= {id(n.value) for n in body if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)}
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            yield node.lineno, node.value


def test_no_method_code_names_a_shipped_system():
    """Per-system settings live in `barrax.tuning`; method code reads them by id, so a user's system is never second
    class (an id, or an id with a suffix such as `rocket-pd`, in a string literal outside docstrings is flagged)."""
    ids = barrax.envs.env_ids()
    named = re.compile(rf"^({'|'.join(map(re.escape, ids))})(-|$)")
    offenders = [
        f"{p.relative_to(SRC)}:{line} {value!r}"
        for p in sorted(SRC.rglob("*.py"))
        if p.relative_to(SRC).parts[0] not in NAMING_ALLOWED
        for line, value in _string_literals(ast.parse(p.read_text()))
        if named.match(value)
    ]
    assert offenders == []


def test_no_module_imports_another_packages_private_names():
    imports = re.compile(r"^\s*from (\.+)([\w.]*) import (.+)$")
    offenders = []
    for p in SRC.rglob("*.py"):
        for i, line in enumerate(p.read_text().splitlines(), 1):
            m = imports.match(line)
            if not m or m.group(1) == ".":  # the same package may share its private names
                continue
            names = [n.strip().split(" as ")[0] for n in m.group(3).strip("()").split(",")]
            # barrax's own private root modules (_errors, _config, ...) serve every package; another package's do not
            parts = [part for part in m.group(2).split(".") if part]
            private_module = any(part.startswith("_") for part in parts[1:])
            if private_module or any(n.startswith("_") and not n.startswith("__") for n in names):
                offenders.append(f"{p.relative_to(SRC)}:{i}: {line.strip()}")
    assert offenders == []
