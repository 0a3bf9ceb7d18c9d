"""How good a certificate is: sampled validity and coverage, ground-truth viability kernels, formal proofs."""

from .bounds import Bound, bounds, interval
from .prove import ClosedLoop, ProofResult, prove, prove_run, refute
from .sampled import coverage, sampled_checks, valid_states, validity, wilson

__all__ = [
    "Bound",
    "ClosedLoop",
    "ProofResult",
    "bounds",
    "coverage",
    "interval",
    "prove",
    "prove_run",
    "refute",
    "sampled_checks",
    "valid_states",
    "validity",
    "wilson",
]
