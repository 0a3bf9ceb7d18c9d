"""Theorem IV.2 of the SVF paper: the thresholds R and decay rates alpha for which h = V - R is a CBF."""

from __future__ import annotations

from dataclasses import dataclass

from .._errors import BarraxError


@dataclass(frozen=True)
class AdmissibleRange:
    """R in (r_low, r_high] makes h = V - R a CBF, with any alpha in [alpha_min(R), 1]."""

    gamma: float
    horizon: int
    epsilon: float
    r_low: float  # exclusive
    r_high: float  # inclusive

    def contains(self, r: float) -> bool:
        tol = 1e-9 * max(1.0, abs(self.r_high))  # 1/(1 - 0.99) is 99.99999999999991 in floating point
        return self.r_low < r <= self.r_high + tol

    def alpha_min(self, r: float) -> float:
        """The smallest admissible alpha for threshold `r`: 2 eps / (1/(1 - gamma) + eps - r)."""
        if not self.contains(r):
            raise BarraxError(f"threshold R={r} is outside the admissible range ({self.r_low:.6g}, {self.r_high:.6g}]")
        return min(1.0, 2 * self.epsilon / (1 / (1 - self.gamma) + self.epsilon - r))


def admissible_range(gamma: float, horizon: int, epsilon: float) -> AdmissibleRange:
    """The R and alpha ranges of Theorem IV.2 for a value function within `epsilon` of V* (sup norm).

    `horizon` is H, the uniform bound on the steps in which an irrecoverable state must fail. The theorem needs
    epsilon < gamma^H / (2 (1 - gamma)); then R in ((1 - gamma^H)/(1 - gamma) + eps, 1/(1 - gamma) - eps].
    (Remark IV.3's worked numbers, eps ~ 47, R ~ 53, alpha = 0.96, do not satisfy these formulas; we follow the
    theorem.)
    """
    if not 0 < gamma < 1:
        raise BarraxError(f"gamma must be in (0, 1), got {gamma}")
    if horizon < 1:
        raise BarraxError(f"horizon H must be >= 1, got {horizon}")
    bound = gamma**horizon / (2 * (1 - gamma))
    if not 0 <= epsilon < bound:
        raise BarraxError(f"epsilon={epsilon} must be in [0, gamma^H / (2 (1 - gamma))) = [0, {bound:.6g})")
    r_low = (1 - gamma**horizon) / (1 - gamma) + epsilon
    r_high = 1 / (1 - gamma) - epsilon
    return AdmissibleRange(gamma, horizon, epsilon, r_low, r_high)
