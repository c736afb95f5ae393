"""The rough-surface tables' resolution (issue 17, item 2): where their separations lie, the closed
pixels of their gap fields, and (slow) that doubling the default count leaves the default case's
FMEP and MOFT within 0.05 % (validation/surface_table_convergence.py prints the whole study)."""

from __future__ import annotations

import numpy as np
import pytest

from hifi_solver import default_case
from hifi_solver.surface.contact import solve_contact
from hifi_solver.surface.tables import table_separations
from hifi_solver.surface.topography import synthetic_liner
from tests.support import script


def _liner(pixels: int = 64):
    surface = synthetic_liner(patch_size=pixels * 2e-6, pixels=pixels, rk=0.6e-6, rpk=0.2e-6, rvk=1.5e-6,
                              honing_angle_deg=40.0, seed=0)  # fmt: skip
    return surface.heights - surface.heights.mean(), surface.pixel_size


def test_pressed_pixels_have_no_gap(report):
    heights, pixel = _liner()
    solution, _ = solve_contact(heights, pixel, 0.3e-6, e_star=80.9e9, hardness=3e9)
    pressed = solution.pressure > 0
    report("contact area at 0.3 um, 64 x 64 liner", float(pressed.mean()))
    assert pressed.mean() > 0.05  # a real contact state, so the check below means something
    # Exactly zero: the solver leaves pressed pixels pm-sized gaps, and the flow factors count
    # any gap > 0 as an open film (s_c at MIN_FILM thickness).
    assert np.all(solution.gap[pressed] == 0)
    assert np.all(solution.gap[~pressed] >= 0)


@pytest.mark.parametrize("count", [8, 16, 64, 400])
def test_separations_are_dense_toward_the_highest_asperity_and_geometric_above(count):
    heights, _ = _liner(128)
    d = table_separations(heights, count)
    top, sq = heights.max(), np.sqrt(np.mean(heights**2))
    assert d.size == count
    assert np.all(np.diff(d) > 0)
    assert d[0] == pytest.approx(max(np.quantile(heights, 0.7), 0.1 * sq), rel=1e-12)
    assert d[-1] == pytest.approx(top + 3 * sq, rel=1e-12)
    below = d[d < top]
    assert below.size == round(0.6 * count)
    assert np.any(d == top)  # one entry where contact ends (P_c = 0)
    if count >= 16:
        # Density 1 + 2u: the steps shrink toward the top, the last (onto the top) to 1/3 of the
        # first in the limit of many entries; each step spans a finite u, so with the 10 entries
        # of count 16 the ratio is 0.399.
        steps = np.diff(d[: below.size + 1])
        assert np.all(np.diff(steps) < 0)
        assert 1 / 3 < steps[-1] / steps[0] < 0.41
    # Above the top: one ratio between consecutive separations (round-off of the ratios: 1e-12).
    ratios = d[below.size + 1 :] / d[below.size : -1]
    assert np.ptp(ratios) < 1e-12


def test_a_surface_without_a_contact_range_is_refused():
    heights = np.zeros((32, 32))
    heights[0, 0] = -100e-6  # one deep pit: the plateau lies 0.1 um above the mean plane, below 0.1 Sq (0.3 um)
    with pytest.raises(ValueError, match="highest asperity"):
        table_separations(heights, 16)


@pytest.mark.slow
def test_doubling_the_default_table_moves_fmep_and_moft_by_under_005_percent(report):
    study_script = script("validation/surface_table_convergence.py")
    count = default_case().surface.separations
    study = study_script.convergence([count, 2 * count])  # in the session's fresh cache: real builds
    for n in (count, 2 * count):
        for name in ("liner", "groove"):
            report(f"{n} separations: {name} tables build", study["runs"][str(n)][f"{name}_tables_s"], "s")
    changes = study["change_percent"][f"{count}->{2 * count}"]
    for label in ("default", "tight"):
        for name, change in changes[label].items():
            report(f"{count} -> {2 * count} separations, {label} tolerances: {name}", change, "%")
    # The bound, on the tight-tolerance solves: the MOFT minima are step samples, and at
    # the default step tolerance a redrawn step grid moves them by some 0.01 % by itself (with
    # the geometric tables before issue 17, 80 -> 160 moved moft_min_upper by -0.023 % at the
    # default tolerances, -0.0003 % at the tight ones); the tight solves leave the tables' part.
    for name in ("fmep_total", "fmep_boundary", "moft_min_upper", "moft_min_lower"):
        assert abs(changes["tight"][name]) < 0.05, name
