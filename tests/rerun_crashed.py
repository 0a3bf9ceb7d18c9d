"""Rerun, once and in a fresh process, the tests whose pytest-xdist worker crashed, when those crashes were the
run's only failures.

`make test` calls this after a failed run. A crash is a native fault that kills the worker, such as the
intermittent segfault inside XLA's CPU compiler seen twice in CI, each time on a different test that passed when
run again. A test that fails by itself (an assertion, an exception, a collection error) is never rerun: the exit
status is 1. Otherwise it is the rerun's status, so a crashed test must still pass.

    python tests/rerun_crashed.py REPORT.xml [PYTEST ARGS...]
"""

import re
import subprocess
import sys
import xml.etree.ElementTree as ET

CRASH = re.compile(r"worker '[^']+' crashed while running '([^']+)'")


def failures(report: str) -> tuple[list[str], list[str]]:
    """(crashed node ids, other failures) of a JUnit XML report written by `pytest --junitxml`."""
    crashed, failed = [], []
    for case in ET.parse(report).getroot().iter("testcase"):
        for bad in case.findall("failure") + case.findall("error"):
            m = CRASH.search(f"{bad.get('message') or ''} {bad.text or ''}")
            if m:
                crashed.append(m.group(1))
            else:
                failed.append(f"{case.get('classname')}::{case.get('name')}")
    return list(dict.fromkeys(crashed)), failed


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__)
        return 2
    report, pytest_args = argv[0], argv[1:]
    try:
        crashed, failed = failures(report)
    except (OSError, ET.ParseError) as e:
        print(f"rerun_crashed: no readable test report {report!r} ({e}); not rerunning anything")
        return 1
    if failed or not crashed:
        print(f"rerun_crashed: {len(failed)} test(s) failed by themselves, {len(crashed)} crashed; not rerunning")
        return 1
    print(f"rerun_crashed: only worker crashes failed; rerunning these {len(crashed)} test(s) once: {crashed}")
    return subprocess.call([sys.executable, "-m", "pytest", *pytest_args, *crashed])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
