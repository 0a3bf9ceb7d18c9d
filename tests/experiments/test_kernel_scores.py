"""The experiments' ground-truth section: the kernel grid per system, and a vacuous score said to be one."""

from barrax.experiments import _kernel_scores


def _result(fraction: float) -> dict:
    score = {"n_kernel": 0, "n_certified": 5, "soundness": 0.0, "coverage": 1.0, "n_false_safe": 5}
    return {
        "env_id": "cartpole-move",
        "grid": [21, 21, 21, 21],
        "kernel_fraction": fraction,
        "converged": True,
        "converged_time": 45.5,
        "scheme": "discrete",
        "scores": {"h": score},
        "figures": {},
    }


def test_cartpole_move_is_scored_on_the_grid_where_its_kernel_is_not_eroded_away():
    assert _kernel_scores.kernel_grid("cartpole-move", "quick") == (31, 31, 31, 31)
    assert _kernel_scores.kernel_grid("cartpole-balance", "quick") == (21, 21, 21, 21)
    assert _kernel_scores.kernel_grid("pendulum-upright", "paper") == (201, 201)


def test_an_empty_kernel_makes_the_section_say_its_scores_are_vacuous():
    assert "kernel is empty on this grid" in _kernel_scores.section(_result(0.0))
    assert "kernel is empty" not in _kernel_scores.section(_result(0.143))
