"""Probe one offline SVF cell: Q of the data's actions against their Monte-Carlo values over training, and the
filter's length and passthrough over thresholds, on the real MuJoCo system (the measurements behind
docs/notes/svf-offline.md's "Issue 48" section).

    python scripts/svf_offline_probe.py ENV KIND VARIANT [UPDATES] [MEMBERS] [FIELD=VALUE ...]

VARIANT names the CQL changes to the `quick` preset's learner: `paper` (none: one critic, no calibration),
`mc` (mc_lower_bound), `mccal` (mc_lower_bound and calibrated). Seeds 0-2 are trained vmapped; each seed's member-0
actor alone and its filter at R = f / (1 - gamma) are run for 10 episodes. FIELD=VALUE sets a CQL field on top
(a bool, int or float, e.g. `bounded=False cql_alpha=3`).
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace

import numpy as np

from barrax.svf import offline

FRACTIONS = (0.5, 0.8, 0.9, 0.95, 0.97, 0.98, 0.99)
CAL_KEYS = ("q", "mc", "q_minus_mc_falls", "q_minus_mc_truncated")


def main(env: str, kind: str, variant: str, updates: int = 2000, members: int = 1, **fields) -> None:
    cfg = offline.preset("quick", env, kind, "cql")
    learner = replace(
        cfg.cql,
        mc_lower_bound=variant in ("mc", "mccal"),
        calibrated=variant == "mccal",
        num_updates=updates,
        chunk_updates=updates // 10,
        **fields,
    )
    alone = {"fallback": "actor", "fallback_learners": (), "threshold_fractions": ()}  # the CQL actor, every f evaluated
    cfg = replace(cfg, cql=learner, checkpoints=5, members=members, **alone)
    start = time.perf_counter()
    res = offline.train(cfg, [0, 1, 2])
    took = time.perf_counter() - start
    print(f"{env}-{kind} {variant} {fields}: {updates} updates x {members} member(s), 3 seeds: {took:.0f} s")
    sample = offline.calibration_sample(cfg)
    for j in range(len(res.checkpoints)):
        cal = [offline.calibration(res.checkpoint(i, j)[1], sample) for i in range(3)]
        mean = {k: float(np.mean([c[k] for c in cal])) for k in CAL_KEYS}
        print(f"  update {res.checkpoint(0, j)[0]}: " + ", ".join(f"{k} {v:.1f}" for k, v in mean.items()))
    for i in range(3):
        critic = res.critic(i)
        alone = offline.evaluate_actor(cfg, critic, 7000 + i, episodes=10)
        row = [f"seed {i}: actor alone {alone['length_mean']:.0f}"]
        for f in FRACTIONS:
            ev = offline.evaluate(cfg, critic, 8000 + i, episodes=10, threshold_fraction=f, validity_states=0)["filtered"]
            row.append(f"{f:g}: {ev['length_mean']:.0f} ({ev['passthrough']:.3f})")
        print("  " + " | ".join(row))


def _value(text: str):
    if text in ("True", "False"):
        return text == "True"
    return int(text) if text.isdigit() else float(text)


if __name__ == "__main__":
    numbers = [a for a in sys.argv[4:6] if "=" not in a]
    fields = dict(a.split("=", 1) for a in sys.argv[4:] if "=" in a)
    main(sys.argv[1], sys.argv[2], sys.argv[3], *map(int, numbers), **{k: _value(v) for k, v in fields.items()})
