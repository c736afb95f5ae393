"""What building a case's surface tables will cost, estimated before anything is computed.

The model is calibrated on one core of the 2-core development machine (process time, numpy on
one thread), on crops of the confocal scan plu-1.plu mirrored to periodic cells of N pixels and
on the default synthetic liner, all at the default 80 table separations:
- a contact solve (FFT constrained conjugate gradient) takes CONTACT_SECONDS per separation on
  a 256 x 256 cell, times (N / 256^2)^0.95 below and ^1.81 above that size (measured 3.4, 12.7 and
  39.3 s for 128^2, 256^2 and 512^2: the iterations grow with the cell);
- a flow solve (sparse LU of three cell problems) FLOW_SECONDS, times (N / 256^2)^1.45 (5.3, 39.6
  and 74.1 s at 20 separations for 512^2);
- memory: the interpreter and libraries (BASE_BYTES), two fields of 8 bytes per pixel per
  separation (the deformed gaps the contact curve keeps for the flow factors, and its working
  copies) and the LU factor, LU_BYTES per N log2 N (740 MB resident at 512^2, 20 separations);
- the synthetic generator: the cross-hatch lattice search evaluates (patch / valley spacing)^2
  directions at LATTICE_SECONDS each, and each of the at most 2 patch / spacing valleys costs
  VALLEY_SECONDS per pixel. This is what made `--patch-size 1e3` run for ever: 1e7 valleys and
  1e14 lattice candidates on any grid, whereas the tables' cost depends only on the pixels and
  the separations.
The estimate is meant to tell minutes from hours (it is within a factor of about 2 of the
measurements it was fitted to), not to time a run.
"""

from __future__ import annotations

import math
from typing import Any

from hifi_solver.cost import Cost, duration

__all__ = ["table_cost"]

CELL = 256 * 256
CONTACT_SECONDS = 0.20  # per separation at 256^2: 0.159 on plu crops, 0.25 on the default synthetic liner
FLOW_SECONDS = 0.50
BASE_BYTES = 250e6
LU_BYTES = 104.0
LATTICE_SECONDS = 0.8e-6
VALLEY_SECONDS = 5e-8
SPACING = 100e-6  # [m] valley_spacing of hifi_solver.surface.topography.synthetic_liner


def _cell_seconds(pixels: int, separations: int, flow: bool) -> float:
    ratio = pixels / CELL
    contact = CONTACT_SECONDS * ratio ** (0.95 if ratio < 1 else 1.81)
    return separations * (contact + (FLOW_SECONDS * ratio**1.45 if flow else 0.0))


def _cell_bytes(pixels: int, separations: int) -> float:
    return 16.0 * separations * pixels + LU_BYTES * pixels * math.log2(max(pixels, 2))


def table_cost(case: Any, *, scan_shape: tuple[int, int] | None = None, groove: bool = True) -> Cost:
    """The cost of generating a case's surface and building its liner tables (and, with ``groove``, the
    groove contact's), for a file surface from its ``scan_shape`` (pixels, before mirroring)."""
    from hifi_solver.surface.patches import patch_layout

    surface = case.surface
    n = surface.separations
    if surface.kind == "smooth":
        return Cost(0.0, 0.0, "a smooth liner")
    seconds = 0.0
    if surface.kind == "synthetic":
        cells, pixels = 1, surface.pixels**2
        ratio = surface.patch_size / SPACING
        seconds += LATTICE_SECONDS * max(ratio, 1.0) ** 2 + VALLEY_SECONDS * pixels * 2 * max(ratio, 1.0)
        what = f"a {surface.pixels} x {surface.pixels} synthetic liner of {surface.patch_size:g} m"
        if seconds > 60:  # the generator's cost grows with the patch over the valley spacing, not with the pixels
            what += f" (its ~{2 * ratio:.2g} honing valleys alone {duration(seconds)})"
    else:
        if scan_shape is None:
            raise ValueError("scan_shape is needed for a file surface")
        layout = patch_layout(scan_shape)
        cells, pixels = layout.count, 4 * layout.patch_shape[0] * layout.patch_shape[1]
        side = f"{2 * layout.patch_shape[0]} x {2 * layout.patch_shape[1]}"
        what = (
            f"{cells} patch{'es' if cells > 1 else ''} of {side} (mirrored) of a {scan_shape[0]} x {scan_shape[1]} scan"
        )
    seconds += cells * (_cell_seconds(pixels, n, flow=True) + (_cell_seconds(pixels, n, flow=False) if groove else 0))
    memory = BASE_BYTES + _cell_bytes(pixels, n)
    return Cost(seconds, memory, f"{what}, {n} separations")
