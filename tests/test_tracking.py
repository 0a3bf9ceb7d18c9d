"""TensorBoard logging of a training run: `barrax.tracking` and `barrax train ... --log tensorboard`."""

import json
import struct
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from barrax import tracking
from barrax._errors import BarraxError
from barrax.checkpoints import Checkpointing, Interval
from barrax.loop import run_chunks


def read_events(logdir: Path) -> list:
    """Every event of the event files in `logdir`, files in name order (TensorBoard's), each a TFRecord stream."""
    from tensorboardX.proto.event_pb2 import Event

    events = []
    for path in sorted(Path(logdir).glob("events.out.tfevents.*")):
        data, i = path.read_bytes(), 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i : i + 8])
            events.append(Event.FromString(data[i + 12 : i + 12 + n]))  # length, its crc, the record, its crc
            i += 12 + n + 4
    return events


def shown(logdir: Path) -> dict[str, list[tuple[int, float]]]:
    """The `(step, value)` series per tag that TensorBoard shows: a `SessionLog.START` drops the events read before it
    at its step and later (TensorBoard's event accumulator, `_CheckForRestartAndMaybePurge`)."""
    series: dict[str, list[tuple[int, float]]] = {}
    for e in read_events(logdir):
        if e.HasField("session_log") and e.session_log.status == e.session_log.START:
            series = {tag: [(s, v) for s, v in points if s < e.step] for tag, points in series.items()}
        for value in e.summary.value:
            series.setdefault(value.tag, []).append((e.step, value.simple_value))
    return series


def test_a_rows_numeric_scalars_are_its_tags_one_per_seed_of_a_vmapped_array():
    row = {
        "loss": np.float32(1.5),
        "per_seed": np.array([1.0, 2.0]),
        "one_seed": np.array([3.0]),
        "count": 7,
        "flag": np.bool_(True),
        "nested": {"a": 4.0},
        "name": "x",
        "grid": np.zeros((2, 2)),
        "items": [1, 2],
    }
    assert tracking.scalars(row) == [
        ("loss", 1.5),
        ("per_seed/0", 1.0),
        ("per_seed/1", 2.0),
        ("one_seed", 3.0),
        ("count", 7.0),
        ("flag", 1.0),
        ("nested/a", 4.0),
    ]


def test_log_takes_jsonl_and_tensorboard_and_refuses_anything_else():
    assert tracking.kinds(["jsonl"]) == ("jsonl",)
    assert tracking.kinds(["tensorboard", "jsonl,tensorboard"]) == ("tensorboard", "jsonl")
    for bad in (["wandb"], ["jsonl,"], []):
        with pytest.raises(BarraxError, match="allowed: jsonl, tensorboard"):
            tracking.kinds(bad)


def test_without_tensorboardx_the_error_names_the_extra(tmp_path, monkeypatch):
    for name in [m for m in sys.modules if m == "tensorboardX" or m.startswith("tensorboardX.")] + ["tensorboardX"]:
        monkeypatch.setitem(sys.modules, name, None)  # `import tensorboardX` raises ImportError
    with pytest.raises(BarraxError, match=r'pip install "barrax\[tensorboard\]"'):
        with tracking.active(tmp_path, ["tensorboard"]):
            pass
    with tracking.active(tmp_path, ["jsonl"]):  # nothing extra: no tensorboardX needed
        tracking.log_chunk(1, {"loss": 1.0})
    assert list(tmp_path.iterdir()) == []


def test_each_chunk_is_on_disk_when_logged_and_the_file_is_closed_on_ctrl_c(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with tracking.active(tmp_path, ["tensorboard"]):
            tracking.log_chunk(1, {"loss": 0.5})
            assert shown(tmp_path) == {"loss": [(1, 0.5)]}  # before the block ends: what a SIGKILL would leave
            raise KeyboardInterrupt
    tracking.log_chunk(2, {"loss": 0.25})  # nothing is active any more
    assert shown(tmp_path) == {"loss": [(1, 0.5)]}


def _toy(fail_at: int | None, offset: float):
    """A loop step whose chunk `i` reports `loss` = state + offset and a per-seed array; it raises at chunk `fail_at`
    (a crash after the chunks since the last checkpoint were logged)."""

    def step(state, i):
        if i == fail_at:
            raise RuntimeError("crash")
        return state + 1, {"loss": state + offset, "seeds": jnp.stack([state, -state])}

    return step


def test_a_resumed_loop_shows_one_value_per_chunk_the_resumed_ones_after_its_checkpoint(tmp_path):
    spec = Checkpointing(tmp_path / "training", Interval(chunks=3))
    logdir = spec.directory / "tensorboard"
    state = jnp.float32(0.0)
    with tracking.active(logdir, ["tensorboard"]), pytest.raises(RuntimeError):
        run_chunks(_toy(fail_at=4, offset=100.0), state, 6, checkpoints=spec)  # chunks 1-4 logged, 3 checkpointed
    assert [s for s, _ in shown(logdir)["loss"]] == [1, 2, 3, 4]
    with tracking.active(logdir, ["tensorboard"]):
        run_chunks(_toy(fail_at=None, offset=0.0), state, 6, checkpoints=Checkpointing(spec.directory, spec.every, resume=True))
    series = shown(logdir)
    assert series["loss"] == [(1, 100.0), (2, 101.0), (3, 102.0), (4, 3.0), (5, 4.0), (6, 5.0)]
    assert series["seeds/1"] == [(s, -float(s - 1)) for s in range(1, 7)]
    raw = [(e.step, v.simple_value) for e in read_events(logdir) for v in e.summary.value if v.tag == "loss"]
    assert (4, 103.0) in raw  # the killed process's chunk 4 is in its file; the restart marker hides it


def test_only_the_checkpointed_loop_of_a_run_is_logged(tmp_path):
    with tracking.active(tmp_path, ["tensorboard"]):
        run_chunks(_toy(None, 0.0), jnp.float32(0.0), 3)  # e.g. a learner's inner loop: its chunks restart at 1
    assert read_events(tmp_path) == []


def test_a_bad_log_value_is_refused_before_training(cli, tmp_path):
    proc = cli("train", "svf", "--out", str(tmp_path / "r"), "--log", "wandb", check=False)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "'wandb'" in lines[0] and "allowed: jsonl, tensorboard" in lines[0]
    assert not (tmp_path / "r").exists()


@pytest.mark.xdist_group("tiny_svf_run")
def test_a_tiny_svf_run_logs_its_metrics_as_tensorboard_events_in_the_run(cli, tmp_path):
    out = tmp_path / "tiny"
    # the `tiny_svf_run` fixture's config (and its worker): its programs come from the jit and compilation caches
    args = ["train", "svf", "--out", str(out), "--dqn.total-steps", "6000", "--dqn.learning-starts", "1000"]
    args += ["--dqn.chunk-steps", "3000", "--eval-episodes", "4", "--coverage-samples", "500", "--log", "tensorboard"]
    cli(*args)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    series = shown(out / "training" / "tensorboard")
    assert len(rows) == 2 and set(series) == set(rows[0]) - {"seed", "step"}
    for tag, points in series.items():  # chunk i's event at step i holds metrics.jsonl's row i (as float32)
        assert points == [(i, float(np.float32(r[tag]))) for i, r in enumerate(rows, 1)], tag
