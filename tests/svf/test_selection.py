"""The selection rules of an offline SVF filter's fallback actor and threshold (`svf.selection`)."""

import pytest

from barrax import BarraxError
from barrax.svf import selection


def row(f, length, passthrough, violations):
    return {"threshold_fraction": f, "length_mean": length, "passthrough": passthrough, "violations": violations}


def test_the_smallest_fraction_without_a_fall_is_chosen_among_those_that_pass_something():
    rows = [row(0.5, 300, 0.4, 8), row(0.8, 1000, 0.05, 0), row(0.9, 1000, 0.01, 0), row(0.95, 1000, 0.0, 0)]
    assert selection.choose_threshold(rows) == 1
    assert selection.choose_threshold(rows[::-1]) == 2  # the order of the candidates does not matter


def test_a_filter_that_passes_nothing_is_chosen_only_when_nothing_else_is_on_offer():
    # 0.95 is safe but passes nothing (its fallback alone): the longest-lasting live filter is taken instead
    rows = [row(0.5, 300, 0.4, 8), row(0.8, 700, 0.05, 3), row(0.95, 1000, 0.0, 0)]
    assert selection.choose_threshold(rows) == 1
    assert selection.choose_threshold([row(0.9, 600, 0.0, 2), row(0.95, 800, 0.0, 1)]) == 1


def test_among_equally_long_filters_with_falls_the_smaller_fraction_wins():
    rows = [row(0.9, 900, 0.01, 1), row(0.7, 900, 0.1, 1), row(0.5, 400, 0.3, 5)]
    assert selection.choose_threshold(rows) == 1


def test_the_actor_lasting_longest_alone_is_chosen_ties_by_return():
    rows = [{"length_mean": 900, "return_mean": 3000}, {"length_mean": 1000, "return_mean": 10}]
    assert selection.choose_actor(rows) == 1
    rows.append({"length_mean": 1000, "return_mean": 20})
    assert selection.choose_actor(rows) == 2


def test_no_candidate_is_an_error():
    with pytest.raises(BarraxError, match="no candidate threshold"):
        selection.choose_threshold([])
    with pytest.raises(BarraxError, match="no candidate actor"):
        selection.choose_actor([])
