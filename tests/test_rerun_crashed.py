"""`tests/rerun_crashed.py`: a test that crashed its xdist worker is rerun once; any other failure never is."""

import subprocess
import sys

import pytest
import rerun_crashed  # tests/ is on sys.path (pytest's rootdir-relative imports)

CRASHES_ONCE = """
import os, signal
from pathlib import Path

def test_ok():
    pass

def test_crashes_the_first_time():
    flag = Path(__file__).with_name("crashed-once")
    if not flag.exists():
        flag.touch()
        os.kill(os.getpid(), signal.SIGSEGV)
"""


def _run(tmp_path, body):
    (tmp_path / "test_demo.py").write_text(body)
    report = tmp_path / "report.xml"
    cmd = [sys.executable, "-m", "pytest", "-n", "1", "-q", "-p", "no:cacheprovider", f"--junitxml={report}", "."]
    first = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True)
    return first.returncode, report


def test_a_real_worker_crash_is_found_and_rerun_once(tmp_path, monkeypatch):
    rc, report = _run(tmp_path, CRASHES_ONCE)
    assert rc != 0
    assert rerun_crashed.failures(str(report)) == (["test_demo.py::test_crashes_the_first_time"], [])
    monkeypatch.chdir(tmp_path)
    assert rerun_crashed.main([str(report), "-q", "-p", "no:cacheprovider"]) == 0


def test_a_test_that_fails_by_itself_is_never_rerun(tmp_path, monkeypatch):
    rc, report = _run(tmp_path, CRASHES_ONCE + "\ndef test_fails():\n    assert 1 == 2\n")
    assert rc != 0
    crashed, failed = rerun_crashed.failures(str(report))
    assert crashed == ["test_demo.py::test_crashes_the_first_time"] and failed == ["test_demo::test_fails"]
    monkeypatch.setattr(subprocess, "call", lambda *a, **k: pytest.fail("reran despite a real failure"))
    assert rerun_crashed.main([str(report)]) == 1


def test_a_missing_report_is_a_failure(tmp_path, capsys):
    assert rerun_crashed.main([str(tmp_path / "none.xml")]) == 1
    assert "no readable test report" in capsys.readouterr().out
