import numpy as np
import pytest

from hifi_solver.surface.topography import (
    material_ratio_curve,
    periodic_mirror,
    read_height_map,
    roughness_parameters,
    synthetic_liner,
)

TARGETS = {"rk": 0.6e-6, "rpk": 0.2e-6, "rvk": 1.5e-6}  # [m] the default case's


def _liner(seed=0, pixels=128, patch=0.25e-3):
    return synthetic_liner(patch_size=patch, pixels=pixels, honing_angle_deg=40.0, seed=seed, **TARGETS)


def test_iso_13565_parameters_of_a_uniform_height_distribution():
    # A linear material ratio curve from +1 to -1 um: the core line is the curve itself, so
    # Rk is the full range and there are no reduced peaks or valleys.
    heights = np.linspace(-1e-6, 1e-6, 10000).reshape(100, 100)
    found = roughness_parameters(heights)
    assert found.rk == pytest.approx(2e-6, rel=1e-3)  # the pixel sampling of the ends: 1e-4 of the range
    assert found.core_upper_limit == pytest.approx(1e-6, rel=1e-3)  # the plateau is the highest point
    assert found.rpk < 1e-9
    assert found.rvk < 1e-9
    assert found.sq == pytest.approx(2e-6 / np.sqrt(12), rel=1e-3)
    assert abs(found.ssk) < 1e-9
    assert found.sku == pytest.approx(1.8, rel=1e-3)


def test_gaussian_surface_moments(report):
    heights = np.random.default_rng(5).standard_normal((256, 256)) * 0.5e-6
    found = roughness_parameters(heights)
    report("Gaussian Rk / Sq", found.rk / found.sq)
    # Sampling error of 65536 independent pixels: Sq 0.3 %, Ssk 0.01, Sku 0.02 (one standard error).
    assert found.sq == pytest.approx(0.5e-6, rel=0.015)
    assert abs(found.ssk) < 0.05
    assert found.sku == pytest.approx(3.0, abs=0.1)


def test_synthetic_liner_lands_near_its_targets(report):
    surface = _liner()
    p = surface.parameters
    for name, target in TARGETS.items():
        report(f"synthetic 128^2 {name} / target", getattr(p, name) / target)
        # The calibration converges to far below 1 %; 5 % is the stated "near".
        assert getattr(p, name) == pytest.approx(target, rel=0.05), name
    report("synthetic Sq", p.sq, "m")
    report("synthetic Ssk", p.ssk)
    report("synthetic Sku", p.sku)
    report("synthetic realised cross-hatch angle", surface.honing_angle_deg, "deg")
    assert p.ssk < -1  # plateau honed: deep valleys, negative skew
    # The plateau sits above the mean plane (the valleys pull the mean down), the peaks above it.
    assert 0 < p.core_upper_limit < surface.heights.max()
    assert abs(surface.heights.mean()) < 1e-20


def test_synthetic_liner_is_seeded_and_periodic():
    a, b, c = _liner(seed=1, pixels=64), _liner(seed=1, pixels=64), _liner(seed=2, pixels=64)
    np.testing.assert_array_equal(a.heights, b.heights)
    assert not np.allclose(a.heights, c.heights)
    # Periodic: the jump across the patch edge is like the jump between neighbouring pixels.
    edge = np.abs(a.heights[0] - a.heights[-1]).mean()
    inside = np.abs(np.diff(a.heights, axis=0)).mean()
    assert edge < 2 * inside


def test_mirroring_keeps_the_height_distribution():
    rng = np.random.default_rng(3)
    scan = rng.standard_normal((6, 5))
    patch = periodic_mirror(scan)
    assert patch.shape == (12, 10)
    np.testing.assert_array_equal(np.sort(patch.ravel()), np.sort(np.repeat(scan.ravel(), 4)))
    np.testing.assert_array_equal(patch[0], patch[-1])  # continuous across the periodic edge


def test_read_a_scan_file(tmp_path):
    from SurfaceTopography import Topography

    rng = np.random.default_rng(4)
    scan = rng.standard_normal((20, 16)) * 0.3 + np.linspace(0, 2, 16)[None, :]  # [um], tilted
    path = tmp_path / "scan.x3p"
    Topography(scan, physical_sizes=(40.0, 32.0), unit="um").to_x3p(str(path))  # sizes in the height unit
    surface = read_height_map(path)
    assert surface.heights.shape == (40, 32)
    assert surface.scan_shape == (20, 16)
    assert surface.pixel_size == pytest.approx((2e-6, 2e-6), rel=1e-9)
    assert abs(surface.heights.mean()) < 1e-20
    tilt = np.polyfit(np.arange(16), surface.heights[:20, :16].mean(axis=0), 1)[0]
    assert abs(tilt) < 1e-9  # the plane is removed (scan heights ~1e-6 m, tilt ~1e-7 m/pixel before)
    turned = read_height_map(path, sliding_axis=1)
    assert turned.heights.shape == (32, 40)
    ratio, curve = material_ratio_curve(surface.heights)
    assert np.all(np.diff(curve) <= 0)
    assert 0 < ratio[0] < ratio[-1] < 1


def test_bad_files_and_heights_are_refused(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        read_height_map(tmp_path / "none.x3p")
    garbage = tmp_path / "garbage.sur"
    garbage.write_bytes(b"\x00\x01 not a scan")
    with pytest.raises(ValueError, match="cannot be read"):
        read_height_map(garbage)
    with pytest.raises(ValueError, match="must be > 0"):
        synthetic_liner(patch_size=0.5e-3, pixels=32, rk=-1e-6, rpk=0.2e-6, rvk=1.5e-6, honing_angle_deg=40, seed=0)
    with pytest.raises(ValueError, match="flat"):
        roughness_parameters(np.zeros((4, 4)))


def test_ascii_matrix_takes_its_pixel_size_and_unit(tmp_path):
    from hifi_solver.surface.topography import ScanMetadataMissing

    heights_um = np.random.default_rng(2).standard_normal((6, 7)) * 0.5  # 6 lines of 7 heights [um]
    path = tmp_path / "matrix.txt"
    np.savetxt(path, heights_um, fmt="%.6f")
    with pytest.raises(ScanMetadataMissing, match="pixel size") as missing:
        read_height_map(path)
    assert missing.value.field == "pixel_size"
    with pytest.raises(ScanMetadataMissing, match="unit") as missing:
        read_height_map(path, pixel_size=2e-6)
    assert missing.value.field == "unit"
    surface = read_height_map(path, pixel_size=2e-6, unit="um")
    # SurfaceTopography reads a matrix with its columns along x: 7 x 6 pixels, mirrored to 14 x 12.
    assert surface.scan_shape == (7, 6)
    assert surface.pixel_size == pytest.approx((2e-6, 2e-6), rel=1e-12)  # metres, not the height unit
    detrended = np.asarray(surface.heights[:7, :6])
    assert np.sqrt(np.mean(detrended**2)) == pytest.approx(0.5e-6, rel=0.5)  # heights in metres
    with pytest.raises(ValueError, match=r"unit = 'furlong' is not allowed"):
        read_height_map(path, pixel_size=2e-6, unit="furlong")
    with pytest.raises(ValueError, match=r"pixel_size = -1\.0 is not allowed"):
        read_height_map(path, pixel_size=-1.0, unit="um")


def test_a_size_for_a_scan_that_stores_its_own_is_refused(tmp_path):
    from SurfaceTopography import Topography

    path = tmp_path / "scan.x3p"
    Topography(np.random.default_rng(1).standard_normal((8, 8)), physical_sizes=(16.0, 16.0), unit="um").to_x3p(
        str(path)
    )
    with pytest.raises(ValueError, match="stores its own size"):
        read_height_map(path, pixel_size=1e-6)
    with pytest.raises(ValueError, match="stores its own unit"):
        read_height_map(path, unit="nm")
