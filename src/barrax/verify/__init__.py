"""How good a certificate is: sampled validity and coverage (ground truth and proofs come later)."""

from .sampled import coverage, valid_states, validity

__all__ = ["coverage", "valid_states", "validity"]
