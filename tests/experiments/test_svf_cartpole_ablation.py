"""The ablation experiment end to end on a tiny budget: every setting trained, evaluated, reported, loadable."""

from dataclasses import replace

import barrax
from barrax import svf
from barrax.experiments import svf_cartpole_ablation as exp


def test_every_setting_sets_its_bounding_supervision_starts_and_heads():
    base = svf.preset("quick")
    for label, (bounded, supervised, starts, heads) in exp.SETTINGS.items():
        cfg = exp.setting_config(base, label)
        assert (cfg.dqn.bounded, cfg.supervised, cfg.starts) == (bounded, supervised, starts), label
        assert cfg.dqn.heads == (heads or base.dqn.heads), label
        assert replace(cfg, supervised=base.supervised, starts=base.starts, dqn=base.dqn) == base  # nothing else


# two settings (unbounded and bounded + supervised) keep the end-to-end test short; the mapping of every label is
# checked above
ONLY = ("MLP", "SIGMOID_SUP")


def test_tiny_ablation_writes_report_figures_and_runs(tmp_path, monkeypatch):
    monkeypatch.setenv("BARRAX_CACHE", str(tmp_path / "cache"))
    base = svf.preset("quick")
    base = replace(
        base,
        eval_episodes=4,
        coverage_samples=500,
        sweep_fractions=(0.5, 0.9),
        dqn=replace(base.dqn, total_steps=6_000, learning_starts=1_000, chunk_steps=3_000),
    )
    calls = []
    out = exp.run(
        "quick",
        tmp_path / "ablation",
        seeds=2,
        base=base,
        progress=lambda *a: calls.append(a),
        kernel_grid=(9, 9, 9, 9),
        only=ONLY,
    )
    report = (out / "report.md").read_text()
    for label in ONLY:
        assert f"| {label} |" in report
        for seed in (0, 1):
            run = barrax.load(out / "runs" / f"{label}-seed{seed}")
            bounded, supervised, starts, heads = exp.SETTINGS[label]
            assert (run.config.dqn.bounded, run.config.supervised, run.config.starts) == (bounded, supervised, starts)
            assert run.config.dqn.heads == (heads or 2)
    for fig in ("fig4_threshold_sweep", "fig5_state_coverage", "fig6_filtered_length", "fig7_certificate_slices", "training"):
        assert (out / "figures" / f"{fig}.png").stat().st_size > 10_000
    assert "R = 0.9/(1 - gamma)" in report and "Deviations" in report
    assert {c[0] for c in calls} == set(ONLY)
    assert len(exp.summary_rows(out)) == len(ONLY)
    # Every certificate is scored against the cart-pole kernel; the scores are what `compare` gives for it.
    assert "viability kernel of `cartpole-balance`" in report and "soundness" in report
    import json

    from barrax.verify import kernel as kern

    scores = json.loads((out / "results.json").read_text())["kernel"]["scores"]
    assert set(scores) == {f"{label}-seed{s}" for label in ONLY for s in (0, 1)}
    k = kern.viability_kernel("cartpole-balance", (9, 9, 9, 9))
    run = barrax.load(out / "runs" / "SIGMOID_SUP-seed0")
    expected = kern.compare(k, run.certificate)
    assert scores["SIGMOID_SUP-seed0"]["soundness"] == expected["soundness"]
    assert scores["SIGMOID_SUP-seed0"]["coverage"] == expected["coverage"]
    assert (out / "figures" / "kernel_cartpole-balance_SIGMOID_SUP-seed0.png").stat().st_size > 10_000
