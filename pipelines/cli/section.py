"""`tlocr section`: the ring cross section's structural properties, with plots of its mesh and deformation."""

from __future__ import annotations

import argparse
import json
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

# Printed properties: SectionModel field, label, unit.
PROPERTIES = (
    ("area", "area", "m2"),
    ("centroid_radius", "centroid radius", "m"),
    ("centroid_axial", "centroid above mid-height", "m"),
    ("mass_per_length", "mass per unit bore circumference", "kg/m"),
    ("polar_inertia_per_length", "polar inertia per unit bore circumference", "kg m"),
    ("twist_stiffness", "twist stiffness K_phi", "N m/m/rad"),
)

# The deformed shape is drawn with its largest displacement at this fraction of the ring height.
EXAGGERATED_FRACTION = 0.08


def section_report(case: Any, mesh_size: float | None) -> tuple[dict[str, float], Any, Any]:
    """The printed properties, the section FE model and its displacement [m] under the default loads."""
    import numpy as np

    from hifi_solver.structure import section as sec

    size = sec.DEFAULT_MESH_SIZE if mesh_size is None else mesh_size
    try:
        fe_section = sec.build_section(case, mesh_size=size)
    except ValueError as error:
        raise UsageError(str(error)) from None
    model = sec.model_from_section(fe_section, size)
    u = fe_section.solve_free(sec.default_loads(fe_section, case.ring.expander_load))
    openings = sec.face_openings(fe_section, u)
    values = {name: float(getattr(model, name)) for name, _, _ in PROPERTIES}
    lands = {"upper_land": model.land_upper_z, "lower_land": model.land_lower_z}
    for name, z in lands.items():
        block = openings[model.block(name)]
        values[f"{name}_mean_opening"] = float(np.mean(block))
        values[f"{name}_tilt"] = float(np.polyfit(z, block, 1)[0])  # d(opening)/dz [rad]
    land_diagonal = np.diag(model.compliance)[: 2 * len(model.land_upper_z)]
    values["land_compliance_min"] = float(land_diagonal.min())
    values["land_compliance_max"] = float(land_diagonal.max())
    values["mesh_size"] = float(size)
    values["elements"] = float(fe_section.fe.mesh.t.shape[1])
    values["dofs"] = float(fe_section.fe.basis.N)
    return values, fe_section, u


def write_plots(fe_section: Any, u: Any, out: Path) -> list[Path]:
    """The mesh (web shaded) and the exaggerated deformed shape under the default loads, as PNGs."""
    import numpy as np

    from pipelines.plotting import figure, save_png

    out.mkdir(parents=True, exist_ok=True)
    mesh = fe_section.fe.mesh
    mm = 1e3
    r, z = mesh.p * mm
    written = []

    fig, ax = figure(figsize=(6, 7))
    web = fe_section.fe.material > 0
    ax.tripcolor(r, z, mesh.t.T, facecolors=np.where(web, 0.35, 0.0), cmap="Greys", vmin=0, vmax=1, alpha=0.6)
    ax.triplot(r, z, mesh.t.T, color="k", lw=0.25)
    rc, zc = fe_section.centroid
    ax.plot(rc * mm, zc * mm, "r+", ms=12, label="centroid")
    ax.set_aspect("equal")
    ax.set_xlabel("r [mm]")
    ax.set_ylabel("z above mid-height [mm]")
    ax.set_title(f"section mesh: {mesh.t.shape[1]} P2 triangles (web shaded)")
    ax.legend(loc="lower left")
    written.append(save_png(fig, out / "section_mesh.png"))

    displacement = fe_section.vertex_displacement(u)
    largest = float(np.max(np.hypot(*displacement)))
    height = 2 * fe_section.profile.half_height
    scale = EXAGGERATED_FRACTION * height / largest if largest > 0 else 1.0
    fig, ax = figure(figsize=(6, 7))
    ax.triplot(r, z, mesh.t.T, color="0.75", lw=0.25)
    moved = (mesh.p + scale * displacement) * mm
    colour = ax.tripcolor(*moved, mesh.t.T, np.hypot(*displacement) * 1e9, shading="gouraud", cmap="viridis")
    fig.colorbar(colour, ax=ax, label="|u| [nm]")
    ax.set_aspect("equal")
    ax.set_xlabel("r [mm]")
    ax.set_ylabel("z above mid-height [mm]")
    ax.set_title(f"default loads (R_t on the seat and the lands), x{scale:.3g}")
    written.append(save_png(fig, out / "section_deformed.png"))
    return written


def _section(args: argparse.Namespace) -> int:
    options = args.options
    mesh_size = options["mesh_size"]  # a float: from TLOCR_MESH_SIZE or a config file converted or refused
    if mesh_size is not None and not mesh_size > 0:
        raise UsageError(f"--mesh-size {mesh_size!r}: expected a size > 0 m")
    out = output_dir(options["out"])
    case = load_case(options["case"], args.set, preset=args.preset)
    from hifi_solver.structure.section import section_cost

    refuse_large(section_cost(case, mesh_size), args.allow_large, "give a larger --mesh-size or a smaller ring")
    values, fe_section, u = section_report(case, mesh_size)
    paths = write_plots(fe_section, u, out)
    if args.json:
        print(json.dumps({**values, "plots": [str(p) for p in paths]}))
        return EXIT_OK
    for name, label, unit in PROPERTIES:
        print(f"{label:44s} {values[name]:.6g} {unit}")
    for name in ("upper_land", "lower_land"):
        print(f"{name.replace('_', ' ') + ' mean opening under R_t':44s} {values[name + '_mean_opening']:.4g} m")
        print(f"{name.replace('_', ' ') + ' tilt under R_t':44s} {values[name + '_tilt']:.4g} rad")
    low, high = values["land_compliance_min"], values["land_compliance_max"]
    print(f"{'land compliance (diagonal)':44s} {low:.4g} .. {high:.4g} m2/N")
    elements, dofs = int(values["elements"]), int(values["dofs"])
    print(f"{'mesh':44s} {elements} elements, {dofs} dofs, size {values['mesh_size']:g} m")
    for path in paths:
        print(path)
    return EXIT_OK


def register(commands: argparse._SubParsersAction) -> None:
    """Add `tlocr section` to the command parsers."""
    section = commands.add_parser(
        "section",
        help="the ring cross section: mass, centroid, twist stiffness, land compliance; PNG plots",
        description="Mesh the case's ring cross section, print its structural properties and write PNG plots "
        "of the mesh and of the deformed shape (exaggerated) under the default loads: the expander load R_t "
        "on the seat, carried by the two lands.",
    )
    add_case_options(section, what="the ring")
    section.add_argument("--out", metavar="DIR", help="directory for the PNG plots (env TLOCR_OUT); required")
    section.add_argument(
        "--mesh-size", type=float, metavar="M", help="element size at the lands [m] (default: the section model's)"
    )
    section.add_argument("--json", action="store_true", help="print the properties as one JSON object")
    add_allow_large(section, "mesh the section")
    handler(section, _section, case=None, out=None, mesh_size=None)
