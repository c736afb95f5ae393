"""Tables of a scan from patches of it: the layout, the averaging and its stated error, the warnings, the cost."""

import io
import math

import numpy as np
import pytest

from hifi_solver import default_case
from hifi_solver.surface.mixed import liner_composite_modulus
from hifi_solver.surface.patches import (
    correlation_length,
    patch_layout,
    patched_surface_tables,
    scan_warnings,
)
from hifi_solver.surface.table_cost import table_cost
from hifi_solver.surface.tables import surface_tables, table_separations, table_steps
from hifi_solver.surface.topography import _gaussian_field, periodic_mirror, synthetic_liner

CASE = default_case()
MATERIAL = {"e_star": liner_composite_modulus(CASE), "hardness": CASE.liner.hardness}


def _scan(pixels, seed=3):
    """A non-periodic stand-in for a measured scan [m]: a crop of a larger synthetic liner, mean zero."""
    liner = synthetic_liner(patch_size=2 * pixels * 2e-6, pixels=2 * pixels, rk=0.6e-6, rpk=0.2e-6, rvk=1.5e-6,
                            honing_angle_deg=40.0, seed=seed)  # fmt: skip
    scan = liner.heights[:pixels, :pixels]
    return scan - scan.mean()


def test_layout_spreads_at_most_max_patches_over_the_scan():
    plu = patch_layout((768, 576))  # plu-1.plu: 6 x 4 tiles of 128
    assert plu.tiles == 24
    assert plu.count == 4
    assert plu.patch_shape == (128, 128)
    assert plu.origins == ((0, 0), (0, 448), (640, 0), (640, 448))  # the corners: patches far apart
    small = patch_layout((100, 60))
    assert small.is_whole_scan
    assert small.origins == ((0, 0),)
    narrow = patch_layout((600, 90), max_patches=3)
    assert narrow.patch_shape == (128, 90)
    assert narrow.count == 3
    assert [x for x, _ in narrow.origins] == [0, 236, 472]  # non-overlapping, evenly spread
    with pytest.raises(ValueError, match="max_patches = 0 is not allowed"):
        patch_layout((256, 256), max_patches=0)


def test_a_scan_that_is_one_patch_gives_the_tables_of_the_whole_mirrored_scan():
    scan = _scan(24)
    mirrored = periodic_mirror(scan)
    mirrored = mirrored - mirrored.mean()  # as read_height_map stores it
    separations = table_separations(mirrored, 8)
    before = surface_tables(mirrored, 2e-6, separations, **MATERIAL, use_cache=False)
    patched = patched_surface_tables(mirrored[:24, :24], (2e-6, 2e-6), separations, **MATERIAL, use_cache=False)
    assert patched.layout.is_whole_scan
    assert patched.standard_error is None
    for name, values in before.as_arrays().items():
        assert np.asarray(getattr(patched.tables, name)).tobytes() == values.tobytes(), name


@pytest.mark.slow  # a statistical validation: 20 patch solves of a 64^2 scan, about 21 s
def test_patch_mean_and_its_standard_error(report):
    # A homogeneous rough surface (Gaussian, correlation length 6 um = 3 pixels): 16-pixel patches are
    # 5 correlation lengths across, large against the roughness as the patches must be (a honed liner's
    # 100 um valley spacing would need far larger ones).
    scan = 0.3e-6 * _gaussian_field(np.random.default_rng(7), (64, 64), correlation=6e-6, pixel=2e-6)
    separations = table_separations(periodic_mirror(scan), 8)
    steps = []
    errors = {}
    for count in (16, 4):  # the 4 corner patches are among the 16, so they come from the cache
        layout = patch_layout(scan.shape, patch_pixels=16, max_patches=count)
        patched = patched_surface_tables(scan, (2e-6, 2e-6), separations, **MATERIAL, layout=layout,
                                         progress=steps.append)  # fmt: skip
        assert patched.layout.count == count
        tables = patched.tables
        assert np.all(np.diff(tables.pressure) <= 0)
        assert np.all(np.diff(tables.a11) >= 0)
        summary = patched.error_summary()
        assert summary
        assert all(row["pressure_standard_error"] > 0 for row in summary)
        # P_c in the heaviest contact; a11 mid-table, where every patch's film percolates (near 30 %
        # bearing area a11 hangs on whether a 32 um patch percolates at all, and its error shrinks slowly).
        errors[count] = {name: patched.standard_error[name][k] / getattr(tables, name)[k]
                         for name, k in (("pressure", 0), ("a11", 4))}  # fmt: skip
        for name, value in errors[count].items():
            report(f"{count} patches of 16^2: relative SEM of {name}", float(value))
    assert sum(steps) == 20 * table_steps(8)  # every solve of every patch reported (cached ones at once)
    # Four times the patches: the standard error of the mean about halves (1 / sqrt(n), within sampling).
    for name in ("pressure", "a11"):
        assert 0.2 < errors[16][name] / errors[4][name] < 0.9, name


def test_correlation_length_is_iso_sal():
    # A Gaussian autocorrelation exp(-r^2 / c^2) falls to 0.2 at r = c sqrt(ln 5).
    field = _gaussian_field(np.random.default_rng(0), (256, 256), correlation=8e-6, pixel=1e-6)
    assert correlation_length(field, (1e-6, 1e-6)) == pytest.approx(8e-6 * math.sqrt(math.log(5)), rel=0.15)


def test_warnings_for_scans_too_small_to_mean_much():
    layout = patch_layout((768, 576))
    assert scan_warnings((768, 576), (1.66e-6, 1.66e-6), 40e-6, layout) == []
    few_pixels = scan_warnings((48, 48), (2e-6, 2e-6), 6e-6, patch_layout((48, 48)))
    assert len(few_pixels) == 1
    assert "under 64 a side" in few_pixels[0]
    few_lengths = scan_warnings((200, 200), (1e-6, 1e-6), 40e-6, patch_layout((200, 200)))
    assert len(few_lengths) == 1
    assert "5.0 correlation lengths" in few_lengths[0]
    small_patches = scan_warnings((768, 576), (1.66e-6, 1.66e-6), 90e-6, layout)
    assert any("patches are 2.4 correlation lengths" in line for line in small_patches)


def test_cost_estimate_tells_minutes_from_hours():
    default = table_cost(CASE)
    assert 40 < default.seconds < 150
    assert not default.too_large(memory_limit=8e9)
    plu = table_cost(CASE.replace(**{"surface.kind": "file", "surface.file": "scan.plu"}), scan_shape=(768, 576))
    assert plu.seconds < 600
    assert "4 patches of 256 x 256" in plu.what
    huge_patch = table_cost(CASE.replace(**{"surface.patch_size": 1e3}))
    assert huge_patch.too_large()
    assert "honing valleys" in huge_patch.describe()
    fine = table_cost(CASE.replace(**{"surface.pixels": 2048}))
    assert fine.too_large(memory_limit=math.inf)
    assert fine.memory > 5e9


def test_progress_off_a_terminal_is_plain_lines(monkeypatch):
    from hifi_solver import progress as _progress

    monkeypatch.setattr(_progress, "QUIET_SECONDS", 0.0)
    stream = io.StringIO()
    with _progress.progress_reporter(40, "surface tables", stream=stream) as advance:
        for _ in range(40):
            advance(1)
    text = stream.getvalue()
    assert "\r" not in text
    assert "\x1b" not in text
    lines = text.splitlines()
    assert 8 <= len(lines) <= 11
    assert lines[-1].startswith("surface tables: 40/40 solves done in")
    quiet = io.StringIO()
    monkeypatch.setattr(_progress, "QUIET_SECONDS", 60.0)
    with _progress.progress_reporter(40, "surface tables", stream=quiet) as advance:
        advance(40)
    assert quiet.getvalue() == ""  # quick work shows nothing
