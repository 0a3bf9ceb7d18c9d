"""crabs-fig2 / crabs-fig3 end to end on a tiny budget: every variant trains, counts, reports and loads."""

import dataclasses
import json

import jax
import numpy as np
import pytest

import barrax
from barrax._errors import BarraxError
from barrax.crabs import cotrain
from barrax.experiments import crabs_fig2, crabs_fig3

pytestmark = pytest.mark.xdist_group("crabs-tiny")


@pytest.fixture(scope="module")
def fig2(crabs_tiny):
    return crabs_tiny[0]


def test_fig2_has_every_variant_counted_and_loadable(fig2):
    res = json.loads((fig2 / "results.json").read_text())["results"]
    assert {r["variant"] for r in res.values()} == {"crabs", "sac", "handcrafted"}
    for slug, r in res.items():
        run = barrax.load(fig2 / "runs" / slug)
        assert run.config.variant == r["variant"]
        rows = run.metrics
        # the curve's last point is the run's final count: every phase's real steps, evaluation included
        phases = ("init_steps", "eval_steps", "explore_steps", "explore_uniform_steps")
        assert sum(row.get(k, 0) for row in rows for k in phases) == r["real_steps"] == r["curve"][-1]["real_steps"]
        assert r["unsafe_episodes"] == rows[-1]["violations"]
        assert len(r["curve"]) == 3  # 2 epochs + the final evaluation
    # the handcrafted certificate is never trained: every epoch keeps h(s) = 1 - log 2 - B_safe(s)
    hand = barrax.load(fig2 / "runs" / "pendulum-upright-handcrafted-seed0")
    s = hand.env.spec.sample_box(jax.random.key(0), 64)
    expected = 1 - np.log(2) - np.asarray(jax.vmap(hand.env.spec.margin)(s))
    for h in hand.history:
        np.testing.assert_allclose(np.asarray(jax.vmap(h)(s)), expected, atol=1e-5)
    report = (fig2 / "report.md").read_text()
    assert "fig2.png" in report and "fig3-pendulum-upright.png" in report
    assert (fig2 / "figures" / "fig2.png").stat().st_size > 0
    assert (fig2 / "figures" / "fig3-pendulum-upright.png").stat().st_size > 0
    rows = crabs_fig2.summary_rows(fig2)
    assert len(rows) == 3 and len(rows[0]) == len(crabs_fig2.HEADERS)


def test_cell_selection_and_errors(tmp_path):
    assert crabs_fig2._cells(["sac"]) == [(t, "sac") for t in crabs_fig2.TASKS]
    assert crabs_fig2._cells(["cartpole-move/crabs"]) == [("cartpole-move", "crabs")]
    assert len(crabs_fig2._cells([])) == 12
    with pytest.raises(BarraxError, match="bogus"):
        crabs_fig2.run("quick", tmp_path / "a", only=["bogus"])
    with pytest.raises(BarraxError, match="preset"):
        crabs_fig2.run("huge", tmp_path / "b")
    with pytest.raises(BarraxError, match="task"):
        crabs_fig3.run("quick", tmp_path / "c", only=["sac"])
    with pytest.raises(BarraxError, match="variant"):
        dataclasses.replace(cotrain.preset("quick"), variant="ppo").validate()
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
