"""The device benchmarks run end to end at tiny settings and print a row per device with positive times (no timing
assertions: benchmarks are measurements)."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jax

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def run(script: str, *args: str, env: dict[str, str] | None = None) -> str:
    proc = subprocess.run([sys.executable, str(BENCHMARKS / script), *args], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def expected_devices() -> list[str]:
    """What the scripts run on by default: the default platform's first device, and the CPU if that is another."""
    first = jax.devices()[0]
    names = [f"{first.platform}:{first.id}"]
    return names if first.platform == "cpu" else [*names, "cpu:0"]


def test_devices_trains_svf_once_per_device_and_its_arrays_stay_there(tmp_path):
    out = tmp_path / "devices.json"
    text = run("devices.py", "--budget", "tiny", "--methods", "svf", "--out", str(out))
    devices = expected_devices()
    # method, device, kind (may hold spaces), wall s, CPU time s, speed-up vs CPU, arrays on: read from both ends
    rows = [line.split() for line in text.splitlines() if line.startswith("svf ")]
    assert [r[1] for r in rows] == devices
    for r in rows:
        wall, cpu = float(r[-4]), float(r[-3])
        assert wall > 0 and cpu > 0
        assert r[-1] == r[1]  # every array of the returned run is on the device it was trained on
    assert [r[-2] for r in rows if r[1].startswith("cpu:")] == ["1.00x"]
    record = json.loads(out.read_text())
    assert record["budget"] == "tiny" and [r["device"] for r in record["rows"]] == devices
    cpu_rows = [r for r in record["rows"] if r["device"].startswith("cpu:")]
    assert cpu_rows and cpu_rows[0]["speedup"] == 1.0  # the CPU is its own reference


def test_cql_update_times_the_update_on_each_device_with_the_ratio_to_the_cpu():
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = {**os.environ, "XLA_FLAGS": flags.strip()}
    tiny = ["--updates", "3", "--repeats", "1", "--matmul-repeats", "1", "--no-variants", "--hidden", "32", "32"]
    text = run("cql_update.py", *tiny, "--batch-size", "32", "--devices", "cpu:0", "cpu:1", env=env)
    table = text.split("CQL update per device")[1].splitlines()[2:]
    rows = [re.split(r"\s{2,}|\s(?=cpu:)", line.strip()) for line in table if line.strip()]
    assert [r[1] for r in rows] == ["cpu:0", "cpu:1"]
    ms = [float(r[2]) for r in rows]
    assert all(m > 0 for m in ms)
    assert rows[0][3] == "1.00x"
    assert abs(float(rows[1][3].rstrip("x")) - ms[0] / ms[1]) < 0.01 * ms[0] / ms[1] + 0.005
    assert len(re.findall(r"updates/s", text)) == 2  # one update table per device
