"""The tables of a measured scan from patches of it, with their statistical error (docs/model.md 3.6).

Why patches: a scan is made periodic by mirroring (:mod:`hifi_solver.surface.topography`), which gives
four times its pixels, and the cell problems cost about N^1.45 in the N pixels of the cell (the
sparse factorisation of the flow problem; the FFT contact about N^0.95). The 768 x 576 confocal
scan plu-1.plu mirrors to 1536 x 1152 = 27 times the default 256 x 256 liner, whose tables take
about a minute: the whole scan would take hours. The homogenised coefficients are area averages
over a cell large against the roughness; a patch large against the correlation length is such a
cell, and the mean over several patches estimates the same coefficients with an error that the
spread between patches measures.

The layout (:func:`patch_layout`): square patches of ``PATCH_PIXELS`` = 128 scan pixels a side
(fewer along a side of the scan shorter than that), each mirrored to a periodic cell of 256 x 256,
the resolution at which the default tables were validated and timed; the scan holds
``n_x // 128`` by ``n_y // 128`` non-overlapping tiles, of which at most ``MAX_PATCHES`` = 4 are
solved, on an evenly spread sub-grid of them (deterministic: the layout depends only on the scan's
shape). Four patches keep plu-1.plu to a few minutes on one core; a scan of at most 128 pixels a
side is one patch, the whole scan, and gives the tables the whole mirrored scan gave before.

Homogenisation wants the patch large against the correlation length: :func:`correlation_length`
gives Sal (ISO 25178-2: the shortest lag at which the areal autocorrelation falls to 0.2), and
:func:`scan_warnings` says when a patch is under ``MIN_PATCH_CORRELATIONS`` = 3 Sal across (its
mirrored cell then has under 6 correlation lengths a side, and the patch's own height
distribution differs visibly from the scan's) or the scan under ``MIN_SCAN_CORRELATIONS`` = 10 Sal
or ``MIN_SCAN_PIXELS`` = 64 pixels a side.

Every patch is solved at the same separations from the scan's mean plane: a patch of mean height m
(above the scan's mean plane) is solved at d - m from its own, so the waviness between patches is
kept, as the whole scan would keep it (the elastic interaction between patches, on scales above
the patch, is what is left out). Each column of the tables is the mean over the patches: exact for
the area averages (P_c, the area and plastic fractions, h_T) of equal patches; for the
conductances (a11, a22) and the Couette and shear factors of a mosaic of patches the arithmetic
mean is the first term of the effective value, off by about the variance over the mean (below
the mean's standard error once the relative spread is under 1 / sqrt(n)). The statistical error
stated is the standard error of the mean, s / sqrt(n) with s the sample standard deviation over
the n patches.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hifi_solver.surface.tables import SurfaceTables, surface_tables
from hifi_solver.surface.topography import periodic_mirror

__all__ = [
    "MAX_PATCHES",
    "PATCH_PIXELS",
    "PatchLayout",
    "PatchedTables",
    "correlation_length",
    "patch_layout",
    "patched_surface_tables",
    "scan_warnings",
]

# Scan pixels per side of a patch: mirrored, a 256 x 256 cell, the default table resolution.
PATCH_PIXELS = 128
# Patches solved at most: ~1 min each for the liner tables and its groove contact on one core.
MAX_PATCHES = 4
# Warnings (module docstring): correlation lengths across a patch and a scan, pixels across a scan.
MIN_PATCH_CORRELATIONS = 3.0
MIN_SCAN_CORRELATIONS = 10.0
MIN_SCAN_PIXELS = 64
# ISO 25178-2's threshold of the autocorrelation for Sal.
_SAL_LEVEL = 0.2


@dataclass(frozen=True)
class PatchLayout:
    """Where the patches lie on a scan of ``scan_shape`` pixels.

    ``patch_shape`` scan pixels (p_x, p_y) of each patch; ``origins`` their first pixels (i_x,
    i_y); ``tiles`` how many non-overlapping patches the scan holds (``len(origins)`` of them are
    used).
    """

    scan_shape: tuple[int, int]
    patch_shape: tuple[int, int]
    origins: tuple[tuple[int, int], ...]
    tiles: int

    @property
    def count(self) -> int:
        return len(self.origins)

    @property
    def is_whole_scan(self) -> bool:
        return self.count == 1 and self.patch_shape == self.scan_shape


def _spread(total: int, patch: int, count: int) -> list[int]:
    """``count`` origins of patches of ``patch`` pixels, evenly over ``total`` pixels, first and last at the ends."""
    if count == 1:
        return [(total - patch) // 2]
    return [round(k * (total - patch) / (count - 1)) for k in range(count)]


def patch_layout(
    scan_shape: tuple[int, int], *, patch_pixels: int = PATCH_PIXELS, max_patches: int = MAX_PATCHES
) -> PatchLayout:
    """The patches of a scan (module docstring): at most ``max_patches`` of ``patch_pixels`` a side."""
    if not (isinstance(patch_pixels, int) and patch_pixels >= 8):
        raise ValueError(f"patch_pixels = {patch_pixels!r} is not allowed: an integer >= 8")
    if not (isinstance(max_patches, int) and max_patches >= 1):
        raise ValueError(f"max_patches = {max_patches!r} is not allowed: an integer >= 1")
    shape = tuple(int(n) for n in scan_shape)
    patch = tuple(min(patch_pixels, n) for n in shape)
    fit = tuple(n // p for n, p in zip(shape, patch, strict=True))
    # The largest sub-grid of the tiles within max_patches, the most even share of each side on a tie.
    grid = max(
        ((cx, cy) for cx in range(1, fit[0] + 1) for cy in range(1, fit[1] + 1) if cx * cy <= max_patches),
        key=lambda c: (c[0] * c[1], -abs(c[0] / fit[0] - c[1] / fit[1]), c[0]),
    )
    xs, ys = (_spread(n, p, c) for n, p, c in zip(shape, patch, grid, strict=True))
    origins = tuple((x, y) for x in xs for y in ys)
    return PatchLayout(shape, patch, origins, fit[0] * fit[1])  # type: ignore[arg-type]


def correlation_length(heights: ArrayLike, pixel_size: tuple[float, float]) -> float:
    """Sal [m] of a (non-periodic) scan: the shortest lag where its areal autocorrelation is <= 0.2.

    ISO 25178-2's autocorrelation length, over lags up to half the scan in each direction (the
    zero-padded, biased estimate); ``inf`` if the autocorrelation stays above 0.2 there (a scan
    hardly longer than its features).
    """
    h = np.asarray(heights, dtype=float)
    h = h - h.mean()
    nx, ny = h.shape
    power = np.abs(np.fft.rfft2(h, s=(2 * nx, 2 * ny))) ** 2
    acf = np.fft.irfft2(power, s=(2 * nx, 2 * ny))
    if acf[0, 0] <= 0:
        return math.inf
    acf = acf / acf[0, 0]
    lag_x = np.fft.fftfreq(2 * nx, 1 / (2 * nx))[:, None]
    lag_y = np.fft.fftfreq(2 * ny, 1 / (2 * ny))[None, :]
    within = (np.abs(lag_x) <= nx // 2) & (np.abs(lag_y) <= ny // 2)
    distance = np.hypot(lag_x * pixel_size[0], lag_y * pixel_size[1])
    below = within & (acf <= _SAL_LEVEL)
    return float(distance[below].min()) if below.any() else math.inf


def scan_warnings(scan_shape: tuple[int, int], pixel_size: tuple[float, float], sal: float,
                  layout: PatchLayout) -> list[str]:  # fmt: skip
    """One line for each way the scan is too small to be statistically meaningful (module docstring)."""
    lines = []
    side = min(n * p for n, p in zip(scan_shape, pixel_size, strict=True))
    if min(scan_shape) < MIN_SCAN_PIXELS:
        lines.append(f"the scan is {scan_shape[0]} x {scan_shape[1]} pixels: under {MIN_SCAN_PIXELS} a side, "
                     "its height distribution (whose highest asperities set the contact range) is "
                     "sampled too thinly")  # fmt: skip
    if not math.isfinite(sal):
        lines.append("the scan's autocorrelation stays above 0.2 over half the scan: it holds about one "
                     "correlation length, too few for statistically meaningful tables")  # fmt: skip
        return lines
    if side < MIN_SCAN_CORRELATIONS * sal:
        lines.append(f"the scan is {side / sal:.1f} correlation lengths (Sal {sal * 1e6:.3g} um) across its shorter "
                     f"side, under {MIN_SCAN_CORRELATIONS:g}: its tables carry a large sampling error")  # fmt: skip
    patch_side = min(n * p for n, p in zip(layout.patch_shape, pixel_size, strict=True))
    if layout.count > 1 and patch_side < MIN_PATCH_CORRELATIONS * sal:
        lines.append(f"the patches are {patch_side / sal:.1f} correlation lengths (Sal {sal * 1e6:.3g} um) across, "
                     f"under {MIN_PATCH_CORRELATIONS:g}: each is a marginal homogenisation cell")  # fmt: skip
    return lines


@dataclass(frozen=True)
class PatchedTables:
    """The tables of a scan as the mean over its patches (module docstring).

    ``tables`` the mean (a :class:`hifi_solver.surface.tables.SurfaceTables`); ``standard_error`` the
    standard error of the mean of each column [its unit] (n,), None for one patch; ``layout``.
    """

    tables: object
    standard_error: dict[str, NDArray] | None
    layout: PatchLayout

    def error_summary(self, columns: tuple[str, ...] = ("pressure", "a11"), points: int = 3) -> list[dict[str, float]]:
        """At ``points`` separations across the contact range: the separation [m] and each column's
        mean and standard error of the mean (NaN for one patch)."""
        tables = self.tables
        touching = np.flatnonzero(np.asarray(tables.pressure) > 0)
        if touching.size == 0:
            return []
        entries = sorted({int(touching[round(k * (touching.size - 1) / max(points - 1, 1))]) for k in range(points)})
        summary = []
        for k in entries:
            row: dict[str, float] = {"separation": float(tables.separation[k])}
            for name in columns:
                row[name] = float(getattr(tables, name)[k])
                error = math.nan if self.standard_error is None else float(self.standard_error[name][k])
                row[f"{name}_standard_error"] = error
            summary.append(row)
        return summary


def patched_surface_tables(
    scan: ArrayLike,
    pixel_size: tuple[float, float],
    separations: ArrayLike,
    *,
    e_star: float,
    hardness: float,
    flow: bool = True,
    layout: PatchLayout | None = None,
    use_cache: bool = True,
    progress: Callable[[int], None] | None = None,
) -> PatchedTables:
    """The tables of a scan (heights [m] (n_x, n_y), not mirrored) at ``separations`` [m] from its mean plane.

    Each patch of ``layout`` (default :func:`patch_layout`) is mirrored to periodic and tabled by
    :func:`hifi_solver.surface.tables.surface_tables` (cached patch by patch) at d - m, m its mean above
    the scan's; the columns are averaged (module docstring). ``progress`` is called with the
    number of separations done, contact and flow solves counted apart.
    """
    h = np.asarray(scan, dtype=float)
    d = np.asarray(separations, dtype=float)
    layout = layout if layout is not None else patch_layout(h.shape)
    if layout.scan_shape != h.shape:
        raise ValueError(f"layout is for a {layout.scan_shape} scan, not this {h.shape} one")
    mean = h.mean()
    found = []
    for x, y in layout.origins:
        patch = h[x : x + layout.patch_shape[0], y : y + layout.patch_shape[1]]
        offset = patch.mean() - mean  # exactly 0.0 for the whole scan: its tables are the mirrored scan's
        tables = surface_tables(periodic_mirror(patch), pixel_size, d - offset, e_star=e_star, hardness=hardness,
                                flow=flow, use_cache=use_cache, progress=progress)  # fmt: skip
        found.append(tables.as_arrays())
    if len(found) == 1:
        return PatchedTables(SurfaceTables(**{**found[0], "separation": d}), None, layout)
    columns = {name: np.stack([entry[name] for entry in found]) for name in found[0] if name != "separation"}
    mean_columns = {name: values.mean(axis=0) for name, values in columns.items()}
    errors = {name: values.std(axis=0, ddof=1) / math.sqrt(len(found)) for name, values in columns.items()}
    return PatchedTables(SurfaceTables(separation=d, **mean_columns), errors, layout)
