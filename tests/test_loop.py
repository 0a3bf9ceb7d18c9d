"""The chunked training driver: chunks in order, metrics on the host, check -> hook -> progress, and a failed check
stops training with the check's own error."""

import jax.numpy as jnp
import numpy as np
import pytest

from barrax import BarraxError
from barrax.loop import run_chunks


def test_chunks_run_in_order_and_each_calls_check_then_hook_then_progress():
    calls = []

    def step(state, i):
        calls.append(("step", i, state))
        return state + 1, {"loss": jnp.asarray(0.5 * i), "n": jnp.arange(2) + i}

    def check(i, m):
        assert isinstance(m["loss"], np.ndarray) and isinstance(m["n"], np.ndarray)  # on the host
        calls.append(("check", i, float(m["loss"])))

    state, rows = run_chunks(
        step,
        10,
        3,
        check=check,
        on_chunk=lambda done, st, m: calls.append(("hook", done, st)),
        progress=lambda done, total: calls.append(("progress", done, total)),
    )
    assert state == 13
    assert calls == [
        *[("step", 0, 10), ("check", 0, 0.0), ("hook", 1, 11), ("progress", 1, 3)],
        *[("step", 1, 11), ("check", 1, 0.5), ("hook", 2, 12), ("progress", 2, 3)],
        *[("step", 2, 12), ("check", 2, 1.0), ("hook", 3, 13), ("progress", 3, 3)],
    ]
    assert [float(r["loss"]) for r in rows] == [0.0, 0.5, 1.0]
    assert all(type(r["n"]) is np.ndarray for r in rows)
    np.testing.assert_array_equal(rows[2]["n"], [2, 3])


def test_a_failed_check_stops_before_the_hook_progress_and_later_chunks():
    calls = []

    def check(i, m):
        if not np.isfinite(m["loss"]):
            raise BarraxError(f"diverged at chunk {i}: loss {m['loss']}")

    def step(state, i):
        calls.append(("step", i))
        return state, {"loss": jnp.asarray(jnp.nan if i == 1 else 1.0)}

    with pytest.raises(BarraxError, match=r"^diverged at chunk 1: loss nan$"):
        run_chunks(
            step,
            0,
            5,
            check=check,
            on_chunk=lambda done, st, m: calls.append(("hook", done)),
            progress=lambda done, total: calls.append(("progress", done)),
        )
    assert calls == [("step", 0), ("hook", 1), ("progress", 1), ("step", 1)]


def test_no_chunks_and_no_hooks():
    assert run_chunks(lambda s, i: (s, {}), "state", 0) == ("state", [])
    state, rows = run_chunks(lambda s, i: (s * 2, {"i": i}), 1, 4)
    assert state == 16 and [int(r["i"]) for r in rows] == [0, 1, 2, 3]
