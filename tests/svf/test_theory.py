"""Theorem IV.2 ranges, on cases checked by hand."""

import pytest

from barrax import BarraxError
from barrax.svf import admissible_range, default_threshold


def test_hand_checked_case_gamma_099_h10_eps10():
    # gamma^10 = 0.904382; (1 - gamma^10)/(1 - gamma) = 9.56179; so R in (19.56179, 90], alpha_min(50) = 20/60
    r = admissible_range(0.99, 10, 10.0)
    assert r.r_low == pytest.approx(19.56179, abs=1e-4)
    assert r.r_high == pytest.approx(90.0)
    assert r.alpha_min(50.0) == pytest.approx(1 / 3)
    assert r.alpha_min(90.0) == pytest.approx(1.0)  # R at its upper end needs alpha = 1
    assert r.contains(default_threshold(0.99)) and not r.contains(19.5) and r.contains(90.0) and not r.contains(90.01)


def test_hand_checked_case_gamma_09_h1_eps0():
    # exact V*: R in ((1 - 0.9)/0.1, 10] = (1, 10], alpha_min = 0 for every R
    r = admissible_range(0.9, 1, 0.0)
    assert (r.r_low, r.r_high) == (pytest.approx(1.0), pytest.approx(10.0))
    assert r.alpha_min(5.0) == 0.0


def test_epsilon_bound_and_errors():
    # epsilon must be < gamma^H / (2 (1 - gamma)) = 0.5^1 / (2 * 0.5) = 0.5
    admissible_range(0.5, 1, 0.49)
    with pytest.raises(BarraxError, match="epsilon=0.5"):
        admissible_range(0.5, 1, 0.5)
    with pytest.raises(BarraxError, match="gamma"):
        admissible_range(1.0, 10, 0.1)
    with pytest.raises(BarraxError, match="outside the admissible range"):
        admissible_range(0.99, 10, 10.0).alpha_min(10.0)


def test_default_threshold_is_half_the_max_value():
    assert default_threshold(0.99) == pytest.approx(50.0)
    assert default_threshold(0.9, 0.3) == pytest.approx(3.0)
