"""The layout's rules: method code reads a system only through its spec (no shipped env module imported in svf/,
crabs/, soft_barrier/, verify/), and no module imports another package's private names (barrax's own private root
modules, `_errors`, `_config` and the like, serve every package)."""

import re
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "barrax"
ENV_MODULES = sorted(p.stem for p in (SRC / "envs").glob("*.py") if p.stem not in ("__init__",))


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
