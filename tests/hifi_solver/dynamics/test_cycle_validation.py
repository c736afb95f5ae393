"""Slow validations of the cycle solver on the default case (run by `make validate`)."""

import pytest

from hifi_solver import default_case, simulate_cycle

pytestmark = pytest.mark.slow


def test_grid_and_step_independence(report):
    """FMEP and mean MOFT change by less than 1 % with twice the film nodes and half the step.

    Half the step: the largest step halved and the local error tolerance divided by 8 (BDF2's
    local error goes as dt^3).
    """
    base = default_case()
    numerics = base.numerics
    fine = base.replace(**{
        "numerics.land_nodes": 2 * numerics.land_nodes - 1,
        "numerics.flank_nodes": 2 * numerics.flank_nodes - 1,
        "numerics.max_step_deg": numerics.max_step_deg / 2,
        "numerics.step_tolerance": numerics.step_tolerance / 8,
    })  # fmt: skip
    coarse_result, fine_result = simulate_cycle(base), simulate_cycle(fine)
    assert coarse_result.converged, coarse_result.reason
    assert fine_result.converged, fine_result.reason
    coarse, refined = coarse_result.summary(), fine_result.summary()
    for key in ("fmep_total", "fmep_viscous", "moft_mean_upper", "moft_mean_lower", "oil_left_downstroke"):
        change = refined[key] / coarse[key] - 1
        report(f"grid and step refinement: change of {key}", change)
        assert abs(change) < 0.01, key
