"""`tlocr surface`: the rough-surface tables of a liner (contact curve, flow factors) as CSV and PNG."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from pipelines.cli._common import EXIT_OK, UsageError, add_case_options, handler, load_case


def _case_for(args: argparse.Namespace) -> Any:
    """The case with the command's surface options applied."""
    case = load_case(args.options["case"], args.set)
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


def write_surface_report(case: Any, out: Path) -> dict[str, Any]:
    """Compute (or load) the tables of the case's liner surface; write CSV and PNGs into ``out``; return a summary."""
    import numpy as np

    from hifi_solver.files import write_atomic
    from hifi_solver.mixed import case_surface, liner_composite_modulus, surface_tables, table_separations
    from hifi_solver.topography import material_ratio_curve, roughness_parameters
    from pipelines._figures import figure, save_png

    try:
        heights, pixel = case_surface(case)
    except ValueError as error:  # a missing or unreadable scan is the user's input
        raise UsageError(str(error)) from None
    separations = table_separations(heights, case.surface.separations)
    e_star = liner_composite_modulus(case)
    tables = surface_tables(heights, pixel, separations, e_star=e_star, hardness=case.liner.hardness)
    roughness = roughness_parameters(heights)
    out.mkdir(parents=True, exist_ok=True)
    columns = tables.as_arrays()
    header = ",".join(f"{name}" for name in columns)
    rows = np.column_stack(list(columns.values()))
    lines = [header] + [",".join(f"{value:.10g}" for value in row) for row in rows]
    table_path = write_atomic(out / "surface_tables.csv", "\n".join(lines) + "\n")
    written = [str(table_path)]

    fig, ax = figure(figsize=(6, 5))
    extent = (0, heights.shape[1] * pixel[1] * 1e3, heights.shape[0] * pixel[0] * 1e3, 0)
    image = ax.imshow(heights * 1e6, extent=extent, cmap="viridis")
    fig.colorbar(image, ax=ax, label="height [um]")
    ax.set_xlabel("circumferential y [mm]")
    ax.set_ylabel("axial (sliding) x [mm]")
    ax.set_title(f"liner topography, Sq = {roughness.sq * 1e6:.2f} um")
    written.append(str(save_png(fig, out / "topography.png")))

    ratio, curve = material_ratio_curve(heights)
    fig, ax = figure(figsize=(6, 4))
    ax.plot(100 * ratio, curve * 1e6, "k-")
    ax.set_xlabel("material ratio [%]")
    ax.set_ylabel("height [um]")
    ax.set_title(f"Rk {roughness.rk * 1e6:.2f}, Rpk {roughness.rpk * 1e6:.2f}, Rvk {roughness.rvk * 1e6:.2f} um")
    ax.grid(True, alpha=0.3)
    written.append(str(save_png(fig, out / "material_ratio.png")))

    touching = tables.pressure > 0
    fig, ax = figure(figsize=(6, 4))
    ax.semilogy(tables.separation[touching] * 1e6, tables.pressure[touching], "o-")
    ax.set_xlabel("mean separation [um]")
    ax.set_ylabel("mean asperity contact pressure [Pa]")
    ax.set_title("contact curve (the paper's Fig. 2)")
    ax.grid(True, which="both", alpha=0.3)
    written.append(str(save_png(fig, out / "contact_pressure.png")))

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
    written.append(str(save_png(fig, out / "flow_factors.png")))
    return {"roughness": roughness.as_dict(), "separations": int(d.size), "files": written}


def _surface(args: argparse.Namespace) -> int:
    if (args.file is None) == (not args.synthetic):
        raise UsageError("give exactly one of --file SCAN and --synthetic")
    case = _case_for(args)
    summary = write_surface_report(case, Path(args.options["out"]))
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
    add_case_options(surface, what="the materials")
    surface.add_argument("--out", help="output directory (env TLOCR_OUT; default results/surface)")
    handler(surface, _surface, case=None, out="results/surface")
