"""`tlocr surface`: the rough-surface tables of a liner (contact curve, flow factors) as CSV and PNG."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from pipelines.cli.common import (
    EXIT_OK,
    UsageError,
    add_allow_large,
    add_case_options,
    handler,
    load_case,
    output_dir,
    refuse_large,
)


def _case_for(args: argparse.Namespace) -> Any:
    """The case with the command's surface options applied."""
    case = load_case(args.options["case"], args.set, preset=args.preset)
    changes: dict[str, Any] = {}
    if args.file is not None:
        changes.update({"surface.kind": "file", "surface.file": str(Path(args.file).resolve())})
    else:
        changes["surface.kind"] = "synthetic"
        for option, path in (("seed", "seed"), ("pixels", "pixels"), ("patch_size", "patch_size"), ("rk", "rk"),
                             ("rpk", "rpk"), ("rvk", "rvk"), ("honing_angle", "honing_angle_deg")):  # fmt: skip
            value = getattr(args, option)
            if value is not None:
                changes[f"surface.{path}"] = value
    if args.separations is not None:
        changes["surface.separations"] = args.separations
    try:
        return case.replace(**changes)
    except ValueError as error:
        raise UsageError(str(error)) from None


# Options that only a scan file takes: (option, case_surface argument).
_SCAN_OPTIONS = (("--pixel-size", "pixel_size"), ("--unit", "unit"))


def _log(line: str) -> None:
    print(f"tlocr surface: {line}", file=sys.stderr, flush=True)


def _read_surface(case: Any, read_options: dict[str, Any]) -> tuple[Any, tuple[float, float]]:
    """The case's heights and pixel size, a scan's missing size or unit named by its option."""
    from hifi_solver.surface.mixed import case_surface
    from hifi_solver.surface.topography import ScanMetadataMissing

    try:
        return case_surface(case, **read_options)
    except ScanMetadataMissing as error:
        option = {name: flag for flag, name in _SCAN_OPTIONS}[error.field]
        example = "1.66e-6 (metres per pixel)" if error.field == "pixel_size" else "um (of the heights)"
        raise UsageError(f"--file {case.surface.file}: the file does not store its {error.field.replace('_', ' ')}; "
                         f"give {option}, e.g. {option} {example}") from None  # fmt: skip
    except ValueError as error:  # a missing or unreadable scan is the user's input
        raise UsageError(str(error)) from None


def _check_cost(cost: Any, allow_large: bool) -> None:
    """Refuse (UsageError) a build estimated at over an hour or half the memory, unless allowed; log a long one."""
    refuse_large(cost, allow_large, "reduce --pixels, --patch-size or --separations")
    if cost.seconds > 10:
        _log(f"building the tables may take {cost.describe()} (unless cached)")


def write_surface_report(
    case: Any, out: Path, *, read_options: dict[str, Any] | None = None, allow_large: bool = False
) -> dict[str, Any]:
    """Compute (or load) the tables of the case's liner surface; write CSV and PNGs into ``out``; return a summary.

    ``read_options`` (pixel_size [m], unit) for a scan format that does not store them. The cost
    is estimated before anything is computed (the scan itself is read first) and a build over an
    hour or half the memory is refused unless ``allow_large``; progress and warnings go to stderr.
    """
    from hifi_solver.progress import progress_reporter
    from hifi_solver.surface.mixed import liner_tables, table_layout, table_work
    from hifi_solver.surface.patches import correlation_length, scan_warnings
    from hifi_solver.surface.topography import roughness_parameters

    heights, pixel, sample = _costed_surface(case, read_options or {}, allow_large)
    sal = correlation_length(sample, pixel)
    layout = table_layout(case, heights)
    warnings = scan_warnings(sample.shape, pixel, sal, layout)
    for line in warnings:
        _log(f"warning: {line}")
    with progress_reporter(table_work(case, heights, groove=False), "surface tables") as advance:
        patched = liner_tables(case, progress=advance, surface=(heights, pixel))
    tables = patched.tables
    errors = patched.error_summary()
    if patched.standard_error is not None:
        _log_standard_error(errors, layout)
    roughness = roughness_parameters(heights)
    out.mkdir(parents=True, exist_ok=True)
    written = [
        _write_tables_csv(tables, out),
        _plot_topography(heights, pixel, roughness, out),
        _plot_material_ratio(heights, roughness, out),
        _plot_contact_pressure(tables, out),
        _plot_flow_factors(tables, out),
    ]
    return {
        "roughness": roughness.as_dict(),
        "separations": int(tables.separation.size),
        "correlation_length": sal,
        "patches": {
            "count": layout.count,
            "tiles": layout.tiles,
            "patch_pixels": list(layout.patch_shape),
            "origins": [list(origin) for origin in layout.origins],
        },
        "standard_error": errors if patched.standard_error is not None else None,
        "warnings": warnings,
        "files": written,
    }


def _costed_surface(case: Any, read_options: dict[str, Any], allow_large: bool) -> tuple[Any, tuple[float, float], Any]:
    """The case's heights, pixel size and the sample its statistics are taken on (the scan, when it
    has one), each build's cost checked before it is paid."""
    from hifi_solver.surface.mixed import scan_of
    from hifi_solver.surface.table_cost import table_cost

    if case.surface.kind == "synthetic":  # generating the surface is work too: estimate first
        _check_cost(table_cost(case, groove=False), allow_large)
    heights, pixel = _read_surface(case, read_options)
    scan = scan_of(case, heights)
    if scan is not None:
        _check_cost(table_cost(case, scan_shape=scan.shape, groove=False), allow_large)
    return heights, pixel, heights if scan is None else scan


def _log_standard_error(errors: list[dict[str, float]], layout: Any) -> None:
    """Log the standard error of tables averaged over several patches of a scan."""
    stated = "; ".join(f"d {row['separation'] * 1e6:.4g} um: P_c {_relative(row, 'pressure')}, "
                       f"a11 {_relative(row, 'a11')}" for row in errors)  # fmt: skip
    _log(f"tables are the mean of {layout.count} patches of {layout.tiles} in the scan; "
         f"standard error of the mean: {stated}")  # fmt: skip


def _write_tables_csv(tables: Any, out: Path) -> str:
    """Write the tables as ``surface_tables.csv``, one column per table; return its path."""
    import numpy as np

    from hifi_solver.files import write_atomic

    columns = tables.as_arrays()
    header = ",".join(f"{name}" for name in columns)
    rows = np.column_stack(list(columns.values()))
    lines = [header] + [",".join(f"{value:.10g}" for value in row) for row in rows]
    return str(write_atomic(out / "surface_tables.csv", "\n".join(lines) + "\n"))


def _plot_topography(heights: Any, pixel: tuple[float, float], roughness: Any, out: Path) -> str:
    """Plot the height map as ``topography.png``; return its path."""
    from pipelines.plotting import figure, save_png

    fig, ax = figure(figsize=(6, 5))
    extent = (0, heights.shape[1] * pixel[1] * 1e3, heights.shape[0] * pixel[0] * 1e3, 0)
    image = ax.imshow(heights * 1e6, extent=extent, cmap="viridis")
    fig.colorbar(image, ax=ax, label="height [um]")
    ax.set_xlabel("circumferential y [mm]")
    ax.set_ylabel("axial (sliding) x [mm]")
    ax.set_title(f"liner topography, Sq = {roughness.sq * 1e6:.2f} um")
    return str(save_png(fig, out / "topography.png"))


def _plot_material_ratio(heights: Any, roughness: Any, out: Path) -> str:
    """Plot the material ratio (Abbott-Firestone) curve as ``material_ratio.png``; return its path."""
    from hifi_solver.surface.topography import material_ratio_curve
    from pipelines.plotting import figure, save_png

    ratio, curve = material_ratio_curve(heights)
    fig, ax = figure(figsize=(6, 4))
    ax.plot(100 * ratio, curve * 1e6, "k-")
    ax.set_xlabel("material ratio [%]")
    ax.set_ylabel("height [um]")
    ax.set_title(f"Rk {roughness.rk * 1e6:.2f}, Rpk {roughness.rpk * 1e6:.2f}, Rvk {roughness.rvk * 1e6:.2f} um")
    ax.grid(True, alpha=0.3)
    return str(save_png(fig, out / "material_ratio.png"))


def _plot_contact_pressure(tables: Any, out: Path) -> str:
    """Plot the contact curve as ``contact_pressure.png``; return its path."""
    from pipelines.plotting import figure, save_png

    touching = tables.pressure > 0  # a log axis: the separations without contact have none to show
    fig, ax = figure(figsize=(6, 4))
    ax.semilogy(tables.separation[touching] * 1e6, tables.pressure[touching], "o-")
    ax.set_xlabel("mean separation [um]")
    ax.set_ylabel("mean asperity contact pressure [Pa]")
    ax.set_title("contact curve (the paper's Fig. 2)")
    ax.grid(True, which="both", alpha=0.3)
    return str(save_png(fig, out / "contact_pressure.png"))


def _plot_flow_factors(tables: Any, out: Path) -> str:
    """Plot each flow and shear factor over its smooth limit as ``flow_factors.png``; return its path."""
    from pipelines.plotting import figure, save_png

    d = tables.separation
    fig, ax = figure(figsize=(6, 4))
    factors = (
        (tables.a11, d**3, "a11 / h^3"),
        (tables.a22, d**3, "a22 / h^3"),
        (tables.b12, d, "b12 / h"),
        (tables.mean_gap, d, "h_T / h"),
        (2 * tables.mean_gap - tables.b12, d, "(2 h_T - b12) / h"),
        (tables.shear_p, d / 2, "s_p / (h/2)"),
        (tables.shear_c, 1 / d, "s_c / (1/h)"),
    )
    for values, smooth, label in factors:
        ax.semilogy(d * 1e6, values / smooth, label=label)
    ax.axhline(1.0, color="0.6", lw=0.8)
    ax.set_xlabel("mean separation [um]")
    ax.set_ylabel("flow factor over its smooth limit [-]")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    return str(save_png(fig, out / "flow_factors.png"))


def _relative(row: dict[str, float], name: str) -> str:
    """A column's standard error as a share of its mean, e.g. '3.1 %'."""
    value, error = row[name], row[f"{name}_standard_error"]
    return f"{100 * error / value:.2g} %" if value else f"{error:.3g}"


def _surface(args: argparse.Namespace) -> int:
    if (args.file is None) == (not args.synthetic):
        raise UsageError("give exactly one of --file SCAN and --synthetic")
    read_options = {name: getattr(args, name) for _, name in _SCAN_OPTIONS if getattr(args, name) is not None}
    if args.synthetic and read_options:
        flags = ", ".join(flag for flag, name in _SCAN_OPTIONS if name in read_options)
        raise UsageError(f"{flags}: only for --file SCAN (a synthetic liner has its --pixels and --patch-size)")
    if args.pixel_size is not None and not (math.isfinite(args.pixel_size) and args.pixel_size > 0):
        raise UsageError(f"--pixel-size {args.pixel_size!r} is not allowed: a positive length in metres, e.g. 1.66e-6")
    case = _case_for(args)
    summary = write_surface_report(case, output_dir(args.options["out"]), read_options=read_options,
                                   allow_large=args.allow_large)  # fmt: skip
    print(json.dumps(summary, indent=2))
    return EXIT_OK


def register(commands: argparse._SubParsersAction) -> None:
    """Add `tlocr surface` to the command parsers."""
    surface = commands.add_parser(
        "surface",
        help="contact curve and flow factors of a liner surface: CSV tables and PNG plots",
        description="Compute (or load from the cache) the mixed-lubrication tables of a measured scan or a "
        "synthetic plateau-honed liner and plot them. Materials come from the case.",
    )
    source = surface.add_mutually_exclusive_group()
    source.add_argument("--file", metavar="SCAN", help="height map in any format SurfaceTopography reads")
    source.add_argument("--synthetic", action="store_true", help="a synthetic plateau-honed liner")
    surface.add_argument("--seed", type=int, help="seed of the synthetic surface (default the case's)")
    surface.add_argument("--pixels", type=int, help="grid points per side of the synthetic patch")
    surface.add_argument("--patch-size", dest="patch_size", type=float, help="side of the synthetic patch [m]")
    surface.add_argument("--rk", type=float, help="target core depth Rk [m]")
    surface.add_argument("--rpk", type=float, help="target reduced peak height Rpk [m]")
    surface.add_argument("--rvk", type=float, help="target reduced valley depth Rvk [m]")
    surface.add_argument("--honing-angle", dest="honing_angle", type=float, help="included cross-hatch angle [deg]")
    surface.add_argument("--separations", type=int, help="table entries (default the case's)")
    surface.add_argument(
        "--pixel-size",
        dest="pixel_size",
        type=float,
        metavar="METRES",
        help="pixel size of a scan whose format does not store it (a plain matrix of heights) [m]",
    )
    surface.add_argument("--unit", help="unit of the heights of a scan whose format does not store it, e.g. um or nm")
    add_allow_large(surface, "build the tables")
    add_case_options(surface, what="the materials")
    surface.add_argument("--out", help="output directory (env TLOCR_OUT; default results/surface)")
    handler(surface, _surface, case=None, out="results/surface")
