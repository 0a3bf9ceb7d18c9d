"""A user's own system, registered three ways (Python, a package's entry point, an import path), and runs of it that
record how it was made (issue 45, item 1)."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import my_system  # tests/envs/my_system.py, on the path as this directory's module
import pytest

import barrax
from barrax import BarraxError
from barrax.envs import registry
from barrax.runs import record
from barrax.svf.online import SvfConfig

HERE = Path(__file__).parent
FILE = HERE / "my_system.py"
FILE_ID = f"{FILE}:make"
TINY_SVF = ["--starts", "default", "--dqn.total-steps", "200", "--dqn.learning-starts", "100", "--dqn.chunk-steps", "200"]
TINY_SVF += ["--dqn.buffer-size", "200", "--dqn.batch-size", "16", "--dqn.hidden", "8", "--eval-episodes", "1"]
TINY_SVF += ["--coverage-samples", "50", "--sweep-fractions", "0.5"]


@pytest.fixture(autouse=True)
def clean_registry(monkeypatch):
    """Each test registers into an empty table (the shipped systems' cache is kept: it holds compiled closures)."""
    monkeypatch.setattr(registry, "_REGISTERED", {})
    monkeypatch.setattr(registry, "_CACHE", dict(registry._CACHE))
    registry._entry_points.cache_clear()
    yield
    registry._entry_points.cache_clear()


def fresh_python(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_register_then_make_and_a_config_naming_it_validates():
    barrax.envs.register("my-rail", my_system.make)
    env = barrax.make("my-rail")
    assert env.id == "rail" and barrax.make("my-rail") is env  # called once
    assert barrax.envs.make_jax("my-rail") is env and "my-rail" in barrax.envs.env_ids()
    SvfConfig(env="my-rail", starts="default").validate()
    row = next(r for r in barrax.envs.summaries() if r["id"] == "my-rail")
    assert row["kind"] == "JAX; python my_system:make"
    assert record("svf", SvfConfig(env="my-rail"), 0)["env_source"] == "python my_system:make"
    assert record("svf", SvfConfig(), 0)["env_source"] == "shipped"
    barrax.envs.register("lambda-rail", lambda: my_system.make())
    assert registry.source("lambda-rail") == "python"  # not importable: nothing to name


def test_register_overwrite_rules():
    with pytest.raises(BarraxError, match="'cartpole-balance' is a shipped system; pass overwrite=True"):
        barrax.envs.register("cartpole-balance", my_system.make)
    barrax.envs.register("my-rail", my_system.make)
    with pytest.raises(BarraxError, match="'my-rail' is already registered"):
        barrax.envs.register("my-rail", my_system.make)
    first = barrax.make("my-rail")
    barrax.envs.register("my-rail", my_system.make, overwrite=True)
    assert barrax.make("my-rail") is not first  # the cached system is replaced
    with pytest.raises(BarraxError, match="must be a non-empty string without ':'"):
        barrax.envs.register("a:b", my_system.make)
    with pytest.raises(BarraxError, match="must be a zero-argument callable, got 3"):
        barrax.envs.register("three", 3)  # pyright: ignore[reportArgumentType]
    barrax.envs.register("answer", my_system.not_a_system)  # lazy: the factory runs at make
    with pytest.raises(BarraxError, match="env 'answer': its factory returned int 42, not a barrax SafeEnv"):
        barrax.make("answer")


def test_unknown_id_names_the_known_ones_and_the_import_path():
    with pytest.raises(BarraxError, match="unknown env 'nope'; allowed: .*cartpole-balance.*; or an import path module:factory"):
        barrax.make("nope")


def test_import_path_by_module_and_by_file(tmp_path, monkeypatch):
    shutil.copy(FILE, tmp_path / "rail_mod.py")
    monkeypatch.syspath_prepend(str(tmp_path))
    by_module = barrax.make("rail_mod:make")
    assert by_module.id == "rail" and barrax.make("rail_mod:make") is by_module
    by_file = barrax.make(FILE_ID)
    assert by_file.id == "rail" and barrax.make(FILE_ID) is by_file
    assert type(by_file).__module__ == type(barrax.make(f"{FILE}:make")).__module__  # one stable module per file
    SvfConfig(env=FILE_ID, starts="default").validate()
    assert record("svf", SvfConfig(env=FILE_ID), 0)["env_source"] == f"import path {FILE.resolve()}:make"


def test_entry_point_found_lazily_and_listed(tmp_path, monkeypatch):
    (tmp_path / "rail_pkg").mkdir()
    (tmp_path / "rail_pkg" / "__init__.py").write_text("from my_system import make\n")
    info = tmp_path / "rail_pkg-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: rail-pkg\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[barrax.envs]\nrail-ep = rail_pkg:make\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry._entry_points.cache_clear()
    assert "rail-ep" in barrax.envs.env_ids() and "rail_pkg" not in sys.modules  # listed without loading
    assert barrax.make("rail-ep").id == "rail"
    assert registry.source("rail-ep") == "entry point rail_pkg:make"
    row = next(r for r in barrax.envs.summaries() if r["id"] == "rail-ep")
    assert row["kind"] == "JAX; entry point rail_pkg:make"
    with pytest.raises(BarraxError, match="'rail-ep' is an entry point of barrax.envs"):
        barrax.envs.register("rail-ep", my_system.make)


BAD = [
    ("nope-no-colon", "unknown env 'nope-no-colon'; allowed: "),
    ("no_such_module_xyz:make", "env 'no_such_module_xyz:make': module 'no_such_module_xyz' not found"),
    (f"{FILE}:nope", f"env '{FILE}:nope': '{FILE}' has no attribute 'nope'"),
    (f"{HERE}/missing.py:make", f"file '{HERE}/missing.py' not found"),
    (f"{FILE}:broken", "its factory raised RuntimeError: the rail is bent"),
    (f"{FILE}:not_a_system", "its factory returned int 42"),
    (f"{FILE}:", "an import path is module:attr or path/to/file.py:attr"),
]


@pytest.mark.parametrize(("env", "message"), BAD, ids=[m.split(":")[0][:30] for _, m in BAD])
def test_bad_import_path_is_one_error_line_exit_2_and_nothing_written(cli, tmp_path, env, message):
    out = tmp_path / "run"
    proc = cli("train", "svf", "--env", env, "--out", str(out), *TINY_SVF, check=False)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], proc.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_cli_run_on_a_file_system_loads_in_a_fresh_process_and_a_python_only_id_says_what_to_register(cli, tmp_path):
    out = tmp_path / "rail"
    proc = cli("train", "svf", "--env", FILE_ID, "--out", str(out), *TINY_SVF)
    assert proc.returncode == 0 and (out / "report.md").is_file()
    rec = json.loads((out / "config.json").read_text())
    assert rec["config"]["env"] == FILE_ID and rec["env_source"] == f"import path {FILE.resolve()}:make"
    code = f"import barrax; r = barrax.load({str(out)!r}); print(r.env_id, float(r.certificate([0.0, 0.0])))"
    fresh = fresh_python(code, tmp_path)
    assert fresh.returncode == 0 and fresh.stdout.startswith(FILE_ID), fresh.stderr

    # the same run as if made by a relative file path in another directory: the error names the file it was made with
    relative = tmp_path / "relative"
    shutil.copytree(out, relative)
    rec["config"]["env"] = "my_system.py:make"
    (relative / "config.json").write_text(json.dumps(rec))
    fresh = fresh_python(f"import barrax; barrax.load({str(relative)!r})", tmp_path)
    last = fresh.stderr.strip().splitlines()[-1]
    assert fresh.returncode == 1 and f"file 'my_system.py' not found from {tmp_path}" in last, last
    assert f"the run was made with {FILE.resolve()}:make" in last

    # the same run as if made from an id registered in Python only
    python_only = tmp_path / "python-only"
    shutil.copytree(out, python_only)
    rec["config"]["env"], rec["env_source"] = "my-rail", "python my_system:make"
    (python_only / "config.json").write_text(json.dumps(rec))
    fresh = fresh_python(f"import barrax; barrax.load({str(python_only)!r})", tmp_path)
    last = fresh.stderr.strip().splitlines()[-1]
    assert fresh.returncode == 1 and last.startswith("barrax._errors.BarraxError: env 'my-rail' is not registered"), last
    assert "register my_system.make" in last and "barrax.envs.register('my-rail', ...) before barrax.load" in last
    assert "import path (module:factory)" in last
    # registered first, it loads
    code = f"import sys; sys.path.insert(0, {str(HERE)!r}); import barrax, my_system; "
    code += f"barrax.envs.register('my-rail', my_system.make); print(barrax.load({str(python_only)!r}).env_id)"
    fresh = fresh_python(code, tmp_path)
    assert fresh.returncode == 0 and fresh.stdout.strip() == "my-rail", fresh.stderr


def test_the_docs_snippet_runs(tmp_path):
    """The Python snippet of docs/systems.md, "Your own system: registering it", as a user's script."""
    doc = (HERE.parents[1] / "docs" / "systems.md").read_text()
    section = doc[doc.index("## Your own system: registering it") :]
    snippet = section[section.index("```python\n") + len("```python\n") :]
    (tmp_path / "rail.py").write_text(snippet[: snippet.index("```")])
    proc = subprocess.run([sys.executable, "rail.py"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.startswith("["), proc.stderr
