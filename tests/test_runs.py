"""Run directories: round trip through barrax.load, atomic writes, and clear errors for missing or corrupt runs."""

import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import barrax
from barrax import BarraxError
from barrax.runs import InPlaceWriter, RunWriter, read_metrics

pytestmark = pytest.mark.xdist_group("tiny_svf_run")


@pytest.fixture
def run_copy(tiny_svf_run, tmp_path):
    src = tiny_svf_run[0]
    dst = tmp_path / "run"
    shutil.copytree(src, dst)
    return dst


def test_load_restores_certificate_policy_and_filter(tiny_svf_run):
    out, cfg, result, _ = tiny_svf_run
    run = barrax.load(out)
    assert run.env_id == "cartpole-balance" and run.method == "svf"
    obs = barrax.make("cartpole-balance").spec.sample_box(jax.random.key(0), 64)
    q = result.seed_network(0)
    expected = jnp.max(jax.vmap(q)(obs), axis=1) - cfg.threshold
    np.testing.assert_allclose(np.asarray(run.certificate(obs)), np.asarray(expected), rtol=1e-5, atol=1e-4)
    assert run.certificate(obs[0]).shape == () and run.certificate(obs.reshape(8, 8, 4)).shape == (8, 8)
    np.testing.assert_array_equal(np.asarray(run.policy(obs)), np.asarray(jnp.argmax(jax.vmap(q)(obs), axis=1)))
    action, info = run.filter(jax.random.key(0), obs[0], 1)
    assert bool(info["intervened"]) == bool(q(obs[0])[1] < cfg.threshold)
    assert len(run.metrics) == len(result.metrics) == len(read_metrics(out))
    for name in ("config.json", "metrics.jsonl", "checkpoint.eqx", "eval.json", "report.md", "figures/certificate.png"):
        assert (out / name).is_file(), name


def test_missing_and_non_run_directories(tmp_path):
    with pytest.raises(BarraxError, match="does not exist"):
        barrax.load(tmp_path / "nope")
    with pytest.raises(BarraxError, match="no config.json"):
        barrax.load(tmp_path)


def test_corrupt_config(run_copy):
    (run_copy / "config.json").write_text("{not json")
    with pytest.raises(BarraxError, match="config.json is corrupt"):
        barrax.load(run_copy)


def test_unknown_method_and_field(run_copy):
    record = json.loads((run_copy / "config.json").read_text())
    (run_copy / "config.json").write_text(json.dumps(dict(record, method="magic")))
    allowed = "cpo, crabs, crabs-pretrain, focops, ppo-lag, recovery-rl, soft-barrier, sqrl, svf, svf-offline"
    with pytest.raises(BarraxError, match=f"unknown method in config.json 'magic'; allowed: {allowed}"):
        barrax.load(run_copy)
    record["config"]["dqn"]["totl_steps"] = 3
    (run_copy / "config.json").write_text(json.dumps(record))
    with pytest.raises(BarraxError, match="unknown field.*totl_steps"):
        barrax.load(run_copy)


def test_truncated_checkpoint(run_copy):
    data = (run_copy / "checkpoint.eqx").read_bytes()
    (run_copy / "checkpoint.eqx").write_bytes(data[: len(data) // 2])
    with pytest.raises(BarraxError, match="checkpoint.eqx is corrupt"):
        barrax.load(run_copy)


def test_writer_is_all_or_nothing(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(RuntimeError):
        with RunWriter(out) as w:
            w.json("config.json", {"a": 1})
            raise RuntimeError("crash while writing")
    assert not out.exists() and list(tmp_path.iterdir()) == []
    with RunWriter(out) as w:
        w.json("config.json", {"format": 1, "method": "svf", "config": {}})  # a run record: --overwrite may replace it
        w.text("report.md", "first")
        w.commit()
    with pytest.raises(BarraxError, match="already exists"):
        RunWriter(out)
    with RunWriter(out, overwrite=True) as w:
        w.text("report.md", "second")
        w.commit()
    assert (out / "report.md").read_text() == "second" and sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_a_killed_writers_partial_directory_is_removed_by_the_next_writer_and_a_live_ones_is_not(tmp_path):
    import signal
    import subprocess
    import sys

    out = tmp_path / "run"
    script = "import sys, time; from barrax.runs import RunWriter; w = RunWriter(sys.argv[1]); w.text('a', 'x'); "
    script += "print(w.tmp, flush=True); time.sleep(120)"
    proc = subprocess.Popen([sys.executable, "-c", script, str(out)], stdout=subprocess.PIPE, text=True)
    killed = Path(proc.stdout.readline().strip())
    assert (killed / "a").read_text() == "x"
    proc.send_signal(signal.SIGTERM)  # no Python cleanup runs
    proc.wait(timeout=30)
    assert killed.is_dir()
    live = RunWriter(out)  # removes the killed writer's directory
    assert not killed.exists() and live.tmp.is_dir()
    with RunWriter(out) as w:  # a live writer's directory (this process's) is left alone
        w.text("report.md", "done")
        w.commit()
    assert live.tmp.is_dir() and (out / "report.md").read_text() == "done"
    live.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_a_run_that_appears_meanwhile_is_not_replaced_and_ours_is_kept_under_a_visible_name(tmp_path):
    import os

    out = tmp_path / "run"
    with pytest.raises(BarraxError, match=r"appeared while the run was being written; the run is kept in .*run\.unsaved-"):
        with RunWriter(out) as w:
            w.text("report.md", "ours")
            out.mkdir()
            (out / "report.md").write_text("theirs")
            w.commit()
    assert (out / "report.md").read_text() == "theirs"
    (kept,) = tmp_path.glob(f"run.unsaved-{os.getpid()}-*")  # unique: a second such commit keeps its own
    assert (kept / "report.md").read_text() == "ours"


def test_in_place_writer_adds_to_a_directory_and_keeps_it_on_a_crash(tmp_path):
    out = tmp_path / "exp"
    with InPlaceWriter(out) as w:
        w.text("runs/a/report.md", "a")
        assert w.commit() == out
    with pytest.raises(RuntimeError):
        with InPlaceWriter(out) as w:  # an existing directory is written into, not refused
            w.json("results.json", {"n": 2})
            raise RuntimeError("crash while writing")
    assert (out / "runs" / "a" / "report.md").read_text() == "a"
    assert json.loads((out / "results.json").read_text()) == {"n": 2}
    assert sorted(p.name for p in out.iterdir()) == ["results.json", "runs"]  # no temporary files left


def test_a_trained_run_whose_out_appears_during_training_is_kept_not_lost(tiny_svf_run, tmp_path):
    import os

    from barrax import svf

    cfg = tiny_svf_run[1]
    out = tmp_path / "y"

    def another_writer(i, n):  # between chunks: another process creates `out`
        if i and not out.exists():
            out.mkdir()
            (out / "theirs.txt").write_text("theirs")

    with pytest.raises(BarraxError, match=r"y appeared while the run was being written; the run is kept in .*y\.unsaved-"):
        svf.train_run(cfg, 0, out, progress=another_writer)
    assert sorted(p.name for p in out.iterdir()) == ["theirs.txt"]
    (kept,) = tmp_path.glob(f"y.unsaved-{os.getpid()}-*")
    run = barrax.load(kept)
    assert run.method == "svf" and (kept / "eval.json").is_file()


def test_checkpoints_carry_a_checksum_in_the_run_record(run_copy):
    import hashlib

    record = json.loads((run_copy / "config.json").read_text())
    sha = hashlib.sha256((run_copy / "checkpoint.eqx").read_bytes()).hexdigest()
    assert record["checksums"] == {"checkpoint.eqx": sha}
    data = bytearray((run_copy / "checkpoint.eqx").read_bytes())
    data[-5] ^= 0x01  # one bit inside the last weights: the structure still deserialises
    (run_copy / "checkpoint.eqx").write_bytes(bytes(data))
    with pytest.raises(BarraxError, match="checkpoint.eqx is corrupt: its sha256 differs"):
        barrax.load(run_copy)


def test_a_record_whose_config_lacks_fields_is_corrupt_not_defaulted(run_copy):
    record = json.loads((run_copy / "config.json").read_text())
    del record["config"]["dqn"]["gamma"]
    (run_copy / "config.json").write_text(json.dumps(record))
    with pytest.raises(BarraxError, match=r"config.dqn is corrupt: it lacks the field\(s\) gamma"):
        barrax.load(run_copy)


def test_a_committed_report_records_its_provenance_and_a_run_does_not(tmp_path, monkeypatch):
    import datetime
    import sys

    from barrax import runs

    monkeypatch.setattr(sys, "argv", ["/venv/bin/barrax", "experiment", "verify-table", "--out", "a b"])
    with RunWriter(tmp_path / "report") as w:
        w.json("results.json", {"preset": "quick", "results": {"x": 1}})
        w.text("report.md", "# r")
        w.commit()
    data = json.loads((tmp_path / "report" / "results.json").read_text())
    assert data["preset"] == "quick" and data["results"] == {"x": 1}  # the experiment's own keys are untouched
    p = data["provenance"]
    keys = {"barrax_version", "jax_version", "python", "git", "command", "hardware", "started", "finished", "wall_time_s"}
    assert set(p) == keys
    assert p["barrax_version"] == barrax.__version__ and p["jax_version"] == jax.__version__
    assert p["command"] == "barrax experiment verify-table --out 'a b'"
    assert p["git"] is None or (len(p["git"]["commit"]) == 40 and isinstance(p["git"]["dirty"], bool))
    hw = p["hardware"]
    assert set(hw) == {"machine", "cpu_model", "cpu_count", "cpus_usable", "memory_total_bytes", "jax_backend", "jax_devices"}
    assert hw["cpu_count"] >= 1 and hw["jax_backend"] == jax.default_backend() and hw["jax_devices"]
    started, finished = (datetime.datetime.fromisoformat(p[k]) for k in ("started", "finished"))
    assert started.utcoffset() == datetime.timedelta(0) and started <= finished and p["wall_time_s"] >= 0

    with InPlaceWriter(tmp_path / "resumed") as w:  # the resuming experiments' writer stamps its report too
        w.json("results.json", {"n": 1})
        w.commit()
    assert json.loads((tmp_path / "resumed" / "results.json").read_text())["provenance"]["command"].startswith("barrax ")

    with RunWriter(tmp_path / "run") as w:  # a run (no results.json) is not stamped
        w.json("config.json", {"format": 1, "method": "svf", "config": {}})
        w.commit()
    assert "provenance" not in json.loads((tmp_path / "run" / "config.json").read_text())

    from barrax import provenance

    monkeypatch.setattr(provenance, "HERE", tmp_path)  # a package outside any git checkout
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path.parent))
    assert runs.provenance(0.0, 1.5)["git"] is None and runs.provenance(0.0, 1.5)["wall_time_s"] == 1.5
