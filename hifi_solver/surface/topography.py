"""Liner topographies: measured height maps, synthetic plateau-honed surfaces, ISO 13565-2 parameters.

Conventions (docs/model.md 3.6): heights [m] are indexed ``[i_x, i_y]`` with x the sliding (axial)
direction along axis 0 and y the circumferential direction; the mean plane is at zero, so the
gap against a flat at mean separation d is ``d - heights``; every surface is periodic on its
patch (the FFT contact solver and the homogenisation cell problems need that).

A measured file is made periodic by mirroring: the scan is reflected about its far edges into a
patch of twice its size in each direction, ``[[h, h[:, ::-1]], [h[::-1], h[::-1, ::-1]]]``. A
mirrored patch is continuous across its periodic boundary and keeps the height distribution
(so Sq, Rk, Rpk, Rvk) of the scan exactly; a window would flatten the edges and a plain crop
would leave a step. The price is four times the pixels and a mirror symmetry in the valley
directions (a cross-hatch stays a cross-hatch).

The synthetic liner (docs/model.md 3.10) is a fine Gaussian plateau with a peak-tail stretch plus
Gaussian-profile honing valleys in two cross-hatch families; the plateau amplitude, the peak
stretch and the valley depth are calibrated by fixed-point iteration so that Rk, Rpk and Rvk land
near the targets. The valley directions are lattice directions of the patch (so the valleys are
periodic); the realised cross-hatch angle is the one closest to the target among them.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "MeasuredSurface",
    "RoughnessParameters",
    "ScanMetadataMissing",
    "SyntheticSurface",
    "material_ratio_curve",
    "periodic_mirror",
    "read_height_map",
    "roughness_parameters",
    "synthetic_liner",
    "validate_heights",
]

# Share of the material ratio curve that the ISO 13565-2 equivalent straight line spans.
_CORE_WINDOW = 0.40


def validate_heights(
    heights: ArrayLike, pixel_size: float | tuple[float, float]
) -> tuple[NDArray, tuple[float, float]]:
    """Checked heights (2D float array [m]) and pixel size (dx, dy) [m]; raises ValueError naming the bad input."""
    array = np.asarray(heights, dtype=float)
    if array.ndim != 2 or min(array.shape) < 2:
        raise ValueError(f"heights has shape {array.shape}: a 2D height map [i_x, i_y] of at least 2 x 2 is needed")
    if not np.all(np.isfinite(array)):
        bad = int(np.count_nonzero(~np.isfinite(array)))
        raise ValueError(f"heights has {bad} non-finite values (NaN or inf): every pixel needs a finite height")
    sizes = (pixel_size, pixel_size) if np.isscalar(pixel_size) else tuple(pixel_size)
    if len(sizes) != 2 or not all(
        isinstance(s, (int, float, np.floating)) and math.isfinite(s) and s > 0 for s in sizes
    ):
        raise ValueError(f"pixel_size = {pixel_size!r} is not allowed: a positive length [m] or a pair (dx, dy)")
    return array, (float(sizes[0]), float(sizes[1]))


# -- roughness parameters ---------------------------------------------------------------------------


@dataclass(frozen=True)
class RoughnessParameters:
    """Areal roughness of one surface [m, except the dimensionless ssk, sku and ratios].

    ``sq`` rms height, ``ssk`` skewness, ``sku`` kurtosis (3 for a Gaussian); ``rk``, ``rpk``,
    ``rvk`` the ISO 13565-2 core depth, reduced peak height and reduced valley depth, ``mr1``,
    ``mr2`` [-] the material ratios bounding the core; ``core_upper_limit`` the height of the core
    profile's upper limit (where the equivalent straight line meets ratio 0) above the mean plane:
    the plateau's top, above which only the Rpk peaks stand.
    """

    sq: float
    ssk: float
    sku: float
    rk: float
    rpk: float
    rvk: float
    mr1: float
    mr2: float
    core_upper_limit: float

    def as_dict(self) -> dict[str, float]:
        return {name: float(getattr(self, name)) for name in self.__dataclass_fields__}


def material_ratio_curve(heights: ArrayLike) -> tuple[NDArray, NDArray]:
    """The material (bearing area) ratio curve: (ratio [-] in (0, 1), height [m]), heights decreasing.

    Each pixel is one sample at ratio (k + 1/2) / n: the share of the area above that height.
    """
    z = np.sort(np.asarray(heights, dtype=float).ravel())[::-1]
    ratio = (np.arange(z.size) + 0.5) / z.size
    return ratio, z


def roughness_parameters(heights: ArrayLike) -> RoughnessParameters:
    """Sq, Ssk, Sku and the ISO 13565-2 parameters Rk, Rpk, Rvk, Mr1, Mr2 of a height map [m].

    ISO 13565-2 on the areal material ratio curve: the equivalent straight line is the secant of
    the curve over 40 % of the ratio with the smallest gradient; it meets ratio 0 and 1 at the
    heights c0 and c1, Rk = c0 - c1; Mr1 (Mr2) is the ratio where the curve crosses c0 (c1); Rpk
    (Rvk) is the height of the triangle over [0, Mr1] ([Mr2, 1]) with the area of the peaks above
    c0 (valleys below c1).
    """
    z = np.asarray(heights, dtype=float)
    centred = z - z.mean()
    sq = float(np.sqrt(np.mean(centred**2)))
    if sq == 0.0:
        raise ValueError("heights are all equal: a flat surface has no roughness parameters")
    ssk = float(np.mean(centred**3) / sq**3)
    sku = float(np.mean(centred**4) / sq**4)
    ratio, curve = material_ratio_curve(centred)
    n = curve.size
    window = max(1, round(_CORE_WINDOW * n))
    drops = curve[: n - window] - curve[window:]  # height fall over each 40 % window, >= 0
    start = int(np.argmin(drops))
    slope = (curve[start + window] - curve[start]) / (ratio[start + window] - ratio[start])
    c0 = curve[start] - slope * ratio[start]
    c1 = c0 + slope
    mr1 = float(np.mean(curve > c0))
    mr2 = float(np.mean(curve > c1))
    step = 1.0 / n
    peak_area = float(np.sum(np.clip(curve - c0, 0.0, None)) * step)
    valley_area = float(np.sum(np.clip(c1 - curve, 0.0, None)) * step)
    rpk = 2 * peak_area / mr1 if mr1 > 0 else 0.0
    rvk = 2 * valley_area / (1 - mr2) if mr2 < 1 else 0.0
    return RoughnessParameters(sq, ssk, sku, float(c0 - c1), rpk, rvk, mr1, mr2, float(c0))


# -- measured surfaces ------------------------------------------------------------------------------


@dataclass(frozen=True)
class MeasuredSurface:
    """A scan read from a file and made periodic.

    ``heights`` [m], shape (2 n_x, 2 n_y) after mirroring, mean zero; ``pixel_size`` (dx, dy) [m];
    ``scan_shape`` the pixels of the scan itself; ``source`` the file and what was done to it.
    """

    heights: NDArray
    pixel_size: tuple[float, float]
    scan_shape: tuple[int, int]
    source: str


def periodic_mirror(heights: ArrayLike) -> NDArray:
    """The periodic patch of twice the size in each direction made of the map and its reflections."""
    h = np.asarray(heights, dtype=float)
    top = np.concatenate([h, h[:, ::-1]], axis=1)
    return np.concatenate([top, top[::-1, :]], axis=0)


class ScanMetadataMissing(ValueError):
    """A scan file lacks what its format does not store (``field``: "pixel_size" or "unit")."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def _check_read_arguments(
    path: Path, *, sliding_axis: int, detrend: str, pixel_size: float | None, physical_sizes: tuple[float, float] | None
) -> None:
    """Raises ValueError for a missing file or a bad argument of :func:`read_height_map`."""
    if not path.is_file():
        raise ValueError(f"surface file {str(path)!r} does not exist")
    if sliding_axis not in (0, 1):
        raise ValueError(f"sliding_axis = {sliding_axis!r} is not allowed: 0 or 1")
    if detrend not in ("center", "height", "curvature"):
        raise ValueError(f"detrend = {detrend!r} is not allowed: one of 'center', 'height', 'curvature'")
    if pixel_size is not None and not (isinstance(pixel_size, (int, float)) and math.isfinite(pixel_size)
                                       and pixel_size > 0):  # fmt: skip
        raise ValueError(f"pixel_size = {pixel_size!r} is not allowed: a positive length [m]")
    if pixel_size is not None and physical_sizes is not None:
        raise ValueError("give pixel_size or physical_sizes, not both")


def _check_scan_metadata(
    path: Path,
    channel: Any,
    *,
    physical_sizes: tuple[float, float] | None,
    pixel_size: float | None,
    unit: str | None,
) -> tuple[float, ...] | None:
    """The scan's physical sizes [m] to give the reader (None: the file's own), checked against what it stores.

    Raises ValueError for a line scan or a size or unit given for a file that stores its own,
    ScanMetadataMissing for one the file lacks and the caller did not give.
    """
    if channel.dim != 2:
        raise ValueError(f"surface file {str(path)!r} holds a line scan, not a 2D height map")
    stored_sizes = channel.physical_sizes is not None and all(s is not None for s in channel.physical_sizes)
    if pixel_size is not None:
        physical_sizes = tuple(float(n) * pixel_size for n in channel.nb_grid_pts)
    if stored_sizes and physical_sizes is not None:
        raise ValueError(f"surface file {str(path)!r} stores its own size ({channel.physical_sizes[0]:g} x "
                         f"{channel.physical_sizes[1]:g} {channel.unit}): leave the pixel size out")  # fmt: skip
    if not stored_sizes and physical_sizes is None:
        raise ScanMetadataMissing("pixel_size", f"surface file {str(path)!r} does not store its pixel size "
                                  "(e.g. a plain matrix of heights): give pixel_size [m]")  # fmt: skip
    if channel.unit is not None and unit is not None:
        raise ValueError(f"surface file {str(path)!r} stores its own unit ({channel.unit!r}): leave the unit out")
    if channel.unit is None and unit is None:
        raise ScanMetadataMissing("unit", f"surface file {str(path)!r} does not say the unit of its heights: "
                                  "give unit (e.g. 'um')")  # fmt: skip
    return physical_sizes


def _reader_options(channel: Any, physical_sizes: tuple[float, ...] | None, unit: str | None) -> dict[str, Any]:
    """SurfaceTopography.read_topography's ``unit`` and ``physical_sizes`` (from metres) for what the file lacks."""
    from SurfaceTopography.Support.UnitConversion import get_unit_conversion_factor

    options: dict[str, Any] = {}
    if unit is not None:
        try:
            per_metre = get_unit_conversion_factor("m", unit)
        except Exception:  # an unknown unit name
            raise ValueError(f"unit = {unit!r} is not allowed: a length unit such as 'm', 'mm', 'um', 'nm'") from None
        options["unit"] = unit
    if physical_sizes is not None:
        # SurfaceTopography takes the lateral sizes in the unit of the heights (or the file's).
        scale = per_metre if unit is not None else get_unit_conversion_factor("m", channel.unit)
        options["physical_sizes"] = tuple(float(s) * scale for s in physical_sizes)
    return options


def _oriented_heights(
    path: Path, topography: Any, *, detrend: str, sliding_axis: int
) -> tuple[NDArray, tuple[float, float]]:
    """The read scan's detrended heights [m], sliding direction along axis 0, and its pixel size (dx, dy) [m].

    Raises ValueError for a line scan, undefined (NaN) pixels or heights that fail
    :func:`validate_heights`, ScanMetadataMissing if the reader found no height unit.
    """
    if topography.dim != 2:
        raise ValueError(f"surface file {str(path)!r} holds a line scan, not a 2D height map")
    if topography.has_undefined_data:
        raise ValueError(f"surface file {str(path)!r} has undefined (NaN) pixels: fill or crop them first")
    if topography.unit is None:
        raise ScanMetadataMissing("unit", f"surface file {str(path)!r} does not say the unit of its heights: "
                                  "give unit (e.g. 'um')")  # fmt: skip
    topography = topography.to_unit("m").detrend(detrend)
    heights = np.asarray(topography.heights(), dtype=float)
    pixel = tuple(float(s) for s in topography.pixel_size)
    if sliding_axis == 1:
        heights, pixel = heights.T, pixel[::-1]
    try:
        return validate_heights(heights, pixel)
    except ValueError as error:
        raise ValueError(f"surface file {str(path)!r}: {error}") from None


def read_height_map(
    path: str | os.PathLike[str],
    *,
    sliding_axis: int = 0,
    detrend: str = "height",
    physical_sizes: tuple[float, float] | None = None,
    pixel_size: float | None = None,
    unit: str | None = None,
) -> MeasuredSurface:
    """Read a height map in any format SurfaceTopography reads (x3p, sur, opd, di, plux, ASCII matrix, ...).

    Heights and sizes are converted to metres, detrended (``detrend``: SurfaceTopography's
    "height" removes the mean plane, "curvature" also a quadratic form of the liner bore),
    oriented so that the sliding direction (the scan's ``sliding_axis``) is axis 0, and made
    periodic by mirroring (module docstring). Formats that do not store the lateral size or the
    height unit (a plain ASCII matrix of heights, read by SurfaceTopography with its columns along
    x) need ``pixel_size`` [m] (square pixels; or ``physical_sizes`` [m] of the whole scan) and
    ``unit`` (of the heights, e.g. "um"). Raises ScanMetadataMissing (a ValueError) naming what
    such a file lacks, ValueError for a missing or unreadable file, a file without 2D data or
    with undefined (NaN) pixels, or a size or unit given for a file that stores its own.
    """
    import SurfaceTopography

    path = Path(path)
    _check_read_arguments(
        path, sliding_axis=sliding_axis, detrend=detrend, pixel_size=pixel_size, physical_sizes=physical_sizes
    )
    unreadable = (f"surface file {str(path)!r} cannot be read as a topography ({{}}); "
                  "expected a scan format SurfaceTopography reads")  # fmt: skip
    try:
        channel = SurfaceTopography.open_topography(str(path)).default_channel
    except Exception as error:  # the readers raise many kinds; all mean "not a readable scan"
        # The reader's own message is left out: it may quote the file's contents.
        raise ValueError(unreadable.format(type(error).__name__)) from None
    sizes = _check_scan_metadata(path, channel, physical_sizes=physical_sizes, pixel_size=pixel_size, unit=unit)
    options = _reader_options(channel, sizes, unit)
    try:
        topography = SurfaceTopography.read_topography(str(path), **options)
    except Exception as error:
        raise ValueError(unreadable.format(type(error).__name__)) from None
    heights, pixel = _oriented_heights(path, topography, detrend=detrend, sliding_axis=sliding_axis)
    periodic = periodic_mirror(heights)
    return MeasuredSurface(
        heights=periodic - periodic.mean(),
        pixel_size=pixel,
        scan_shape=heights.shape,
        source=f"{path} (detrend {detrend!r}, sliding axis {sliding_axis}, mirrored to periodic)",
    )


# -- synthetic plateau-honed liner ---------------------------------------------------------------------


@dataclass(frozen=True)
class SyntheticSurface:
    """A synthetic plateau-honed liner: ``heights`` [m] (n, n), mean zero, ``pixel_size`` [m].

    ``honing_angle_deg`` is the realised included cross-hatch angle (the lattice direction
    closest to the target), ``parameters`` its roughness.
    """

    heights: NDArray
    pixel_size: tuple[float, float]
    honing_angle_deg: float
    parameters: RoughnessParameters


def _lattice_direction(half_angle: float, max_norm: float) -> tuple[int, int]:
    """Coprime (a, b), a^2 + b^2 <= max_norm^2, with atan(b / a) closest to half_angle [rad]."""
    best: tuple[float, int, int] = (math.inf, 1, 0)
    limit = max(1, int(max_norm))
    for a in range(limit + 1):
        for b in range(limit + 1):
            if (a, b) == (0, 0) or math.gcd(a, b) != 1 or a * a + b * b > max(max_norm, 1.0) ** 2:
                continue
            error = abs(math.atan2(b, a) - half_angle)
            if error < best[0] - 1e-12:
                best = (error, a, b)
    return best[1], best[2]


def _gaussian_field(rng: np.random.Generator, shape: tuple[int, int], correlation: float, pixel: float) -> NDArray:
    """Periodic Gaussian random field of unit rms with a Gaussian autocorrelation of length ``correlation`` [m]."""
    noise = rng.standard_normal(shape)
    kx = np.fft.fftfreq(shape[0], d=pixel)[:, None]
    ky = np.fft.rfftfreq(shape[1], d=pixel)[None, :]
    # Gaussian spectrum of a Gaussian autocorrelation exp(-r^2 / correlation^2).
    spectrum = np.exp(-((np.pi * correlation) ** 2) * (kx**2 + ky**2) / 2)
    field = np.fft.irfft2(np.fft.rfft2(noise) * spectrum, s=shape)
    field -= field.mean()
    return field / field.std()


def _stretch_peaks(field: NDArray, stretch: float, knee: float) -> NDArray:
    """Multiply the heights above ``knee`` (in rms units) by ``stretch``: a heavier or lighter peak tail."""
    return np.where(field > knee, knee + (field - knee) * stretch, field)


def synthetic_liner(
    *,
    patch_size: float,
    pixels: int,
    rk: float,
    rpk: float,
    rvk: float,
    honing_angle_deg: float,
    seed: int,
    plateau_correlation: float = 8e-6,
    valley_width: float = 5e-6,
    valley_spacing: float = 100e-6,
    iterations: int = 12,
) -> SyntheticSurface:
    """A periodic synthetic plateau-honed liner on a square patch, seeded.

    Plateau: a Gaussian random field (correlation length ``plateau_correlation`` [m]) whose
    heights above the core (0.6 rms) are stretched to set Rpk. Valleys: two families of straight
    Gaussian-profile grooves at +-half the included ``honing_angle_deg`` to the circumferential
    direction (axis 1), each family a few grooves per lattice period about ``valley_spacing``
    [m] apart, with random positions, exponentially distributed depths and widths around
    ``valley_width`` [m]. The plateau rms, the peak stretch and the valley depth scale are
    calibrated together by ``iterations`` fixed-point steps (each one multiplies a scale by
    target / measured) so that Rk, Rpk and Rvk land near their targets [m]; the result reports
    what it reached. Raises ValueError for a patch too small for the pixels, or targets <= 0.
    """
    for name, value in (("patch_size", patch_size), ("rk", rk), ("rpk", rpk), ("rvk", rvk)):
        if not value > 0:
            raise ValueError(f"{name} = {value!r} is not allowed: must be > 0 [m]")
    if not (isinstance(pixels, int) and pixels >= 16):
        raise ValueError(f"pixels = {pixels!r} is not allowed: an integer >= 16")
    if not 0 < honing_angle_deg < 180:
        raise ValueError(f"honing_angle_deg = {honing_angle_deg!r} is not allowed: in (0, 180) deg")
    rng = np.random.default_rng(seed)
    pixel = patch_size / pixels
    shape = (pixels, pixels)
    plateau = _gaussian_field(rng, shape, plateau_correlation, pixel)

    # Valleys: lattice directions keep them periodic; s = (a i_x -+ b i_y) / n is a coordinate
    # normal to a family, periodic with period 1, i.e. a normal distance patch / |(a, b)|.
    half = math.radians(honing_angle_deg) / 2
    a, b = _lattice_direction(math.pi / 2 - half, patch_size / valley_spacing)
    # (a, b) is the valley direction measured from the x axis; the normal is (b, -a) / |(a, b)|.
    period = patch_size / math.hypot(a, b)
    ix, iy = np.meshgrid(np.arange(pixels), np.arange(pixels), indexing="ij")
    valleys = np.zeros(shape)
    per_family = max(1, round(period / valley_spacing))
    for sign in (1, -1):
        normal_coordinate = (b * ix - sign * a * iy) / pixels
        for _ in range(per_family):
            offset = rng.uniform()
            depth = rng.exponential()
            width = valley_width * rng.uniform(0.5, 1.5)
            distance = ((normal_coordinate - offset + 0.5) % 1.0 - 0.5) * period
            valleys += depth * np.exp(-((distance / width) ** 2))
    realised_deg = math.degrees(2 * (math.pi / 2 - math.atan2(b, a)))

    amplitude, stretch, depth_scale = rk / 2.5, 1.0, rvk
    for _ in range(iterations):
        heights = amplitude * _stretch_peaks(plateau, stretch, 0.6) - depth_scale * valleys
        found = roughness_parameters(heights)
        amplitude *= rk / found.rk
        stretch *= rpk / max(found.rpk, 1e-3 * rpk)
        depth_scale *= rvk / max(found.rvk, 1e-3 * rvk)
    heights = amplitude * _stretch_peaks(plateau, stretch, 0.6) - depth_scale * valleys
    heights -= heights.mean()
    return SyntheticSurface(heights, (pixel, pixel), realised_deg, roughness_parameters(heights))
