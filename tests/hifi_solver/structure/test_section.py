"""The ring cross section: exactness, analytic references, convergence and the SectionModel contract."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import skfem
from skfem import condense, solve

from hifi_solver import default_case, reference
from hifi_solver.structure import _axisymmetric as axi
from hifi_solver.structure import section as sec

E, NU, RHO = 200e9, 0.3, 7850.0
STEEL = axi.isotropic(E, NU, RHO)

# The energy error of the P2 elements is limited by the 270 deg re-entrant corners (land feet,
# groove bottom): Williams' exponent lambda = 0.5445 gives h^(2 lambda) asymptotically; a smooth
# solution would converge as h^(2 p) = h^4. A fitted order must lie in between.
CORNER_ORDER = 2 * 0.5445
SMOOTH_ORDER = 4.0


def rectangle(r0: float, r1: float, z0: float, z1: float) -> list:
    return [
        axi.Line((r0, z0), (r1, z0)),
        axi.Line((r1, z0), (r1, z1)),
        axi.Line((r1, z1), (r0, z1)),
        axi.Line((r0, z1), (r0, z0)),
    ]


def solid(r0: float, r1: float, z0: float, z1: float, size: float) -> axi.ElasticFE:
    nodes, triangles = axi.mesh_profile(rectangle(r0, r1, z0, z1), [], size)
    return axi.build_fe(nodes, triangles, [STEEL], np.zeros(triangles.shape[1], dtype=int))


@pytest.fixture(scope="module")
def default_section() -> sec.SectionFE:
    return sec.build_section(default_case())


@pytest.fixture(scope="module")
def default_model(default_section) -> sec.SectionModel:
    return sec.model_from_section(default_section, sec.DEFAULT_MESH_SIZE)


# -- exactness --------------------------------------------------------------------------------


def test_linear_displacement_fields_are_reproduced_on_the_ring_mesh(report):
    case = default_case().replace(**{"ring.web_solid_fraction": 1.0})  # one material: constant stress
    fe = sec.build_section(case, mesh_size=50e-6).fe
    a, c = 1.0e-3, -2.0e-3
    d = np.array(STEEL.elasticity)
    stress = d @ np.array([a, c, a, 0.0])  # [rr, zz, tt, rz]; rr = tt, so div sigma = 0
    inner_radius = default_case().engine.bore / 2 - default_case().ring.radial_width
    mesh = fe.mesh
    fixed = mesh.facets_satisfying(lambda x: np.isclose(x[0], inner_radius, rtol=0, atol=1e-12))
    loaded = np.setdiff1d(mesh.boundary_facets(), fixed)
    load = axi.traction_load(fe, loaded, lambda r, z, nr, nz: (stress[0] * nr, stress[1] * nz))
    exact = fe.interpolate(lambda r, z: a * r, lambda r, z: c * z)
    dofs = fe.basis.get_dofs(fixed).all()
    u = solve(*condense(fe.stiffness, load, x=exact, D=dofs))
    error = np.max(np.abs(u - exact)) / np.max(np.abs(exact))
    report("linear field (u_r = a r, u_z = c z) max relative error", error)
    # Round-off of a sparse direct solve at a condition number ~1e6 lands near 1e-13; 1e-10 is the bar.
    assert error < 1e-10


def test_axial_translation_carries_no_energy(default_section, report):
    fe = default_section.fe
    translation = fe.interpolate(lambda r, z: np.zeros_like(r), lambda r, z: np.ones_like(r))
    energy = translation @ fe.stiffness @ translation
    scale = translation @ abs(fe.stiffness) @ translation  # the size of the terms that must cancel
    report("axial translation energy / sum of |terms|", abs(energy) / scale)
    # Exact cancellation up to round-off: ~1e-16 per term, accumulated over ~1e6 terms.
    assert abs(energy) < 1e-12 * scale


# -- analytic references ------------------------------------------------------------------


def test_lame_cylinder_converges_at_element_degree_plus_one(report):
    a, b, pressure = 0.010, 0.020, 1e8
    height = (b - a) / 2
    sizes, errors = [], []
    for n in (4, 8, 16, 32):
        size = (b - a) / n
        fe = solid(a, b, 0.0, height, size)
        mesh = fe.mesh
        inner = mesh.facets_satisfying(lambda x: np.isclose(x[0], a))
        load = axi.traction_load(fe, inner, lambda r, z, nr, nz: (-pressure * nr, 0.0 * nz))
        ends = mesh.facets_satisfying(lambda x: np.isclose(x[1], 0.0) | np.isclose(x[1], height))
        u = solve(*condense(fe.stiffness, load, D=fe.basis.get_dofs(ends).all("u^2")))
        fine = skfem.Basis(mesh, fe.basis.elem, intorder=8)
        uh = np.asarray(fine.interpolate(u))
        r, _ = fine.mapping.F(fine.X)
        exact = reference.lame_cylinder_radial_displacement(
            r, inner_radius=a, outer_radius=b, pressure=pressure, elastic_modulus=E, poisson_ratio=NU
        )
        error = np.sqrt(np.sum(((uh[0] - exact) ** 2 + uh[1] ** 2) * r * fine.dx) / np.sum(exact**2 * r * fine.dx))
        sizes.append(size)
        errors.append(error)
    order = np.polyfit(np.log(sizes), np.log(errors), 1)[0]
    report("Lamé cylinder L2 displacement error, finest", errors[-1])
    report("Lamé cylinder fitted order (P2: expected 3)", order)
    # Unstructured, non-nested meshes scatter the error by some 10 % per level: +-0.25 on the order.
    assert abs(order - 3.0) < 0.25


@pytest.mark.parametrize("face_radius", [0.0325, 0.065, 0.13])
def test_solid_rectangle_twist_and_radial_stiffness_match_thin_ring_theory(face_radius, report):
    width, height = 2.8e-3, 4.0e-3
    fe = solid(face_radius - width, face_radius, -height / 2, height / 2, 0.2e-3)
    section = sec.assemble_section(fe, face_radius=face_radius)
    rc = section.centroid[0]
    to_centroid = face_radius / rc  # per unit bore circumference -> per unit centroid circumference
    twist = sec.rigid_mode_stiffness(section, 2) * to_centroid
    radial = sec.rigid_mode_stiffness(section, 0) * to_centroid
    twist_theory = reference.thin_ring_twist_stiffness(
        elastic_modulus=E, second_moment=width * height**3 / 12, centroid_radius=rc
    )
    radial_theory = reference.thin_ring_radial_stiffness(elastic_modulus=E, area=width * height, radius=rc)
    report(f"K_phi / (E I / R_c^2) - 1 at R = {face_radius} m", twist / twist_theory - 1)
    report(f"k_radial / (E A / R^2) - 1 at R = {face_radius} m", radial / radial_theory - 1)
    # Thin-ring theory drops terms of order (width / R_c)^2 ~ 1e-3 at the smallest radius; the bar is 1 %.
    assert abs(twist / twist_theory - 1) < 0.01
    assert abs(radial / radial_theory - 1) < 0.01
    # An imposed rigid rotation also stores in-plane strain energy: (1 - nu) / ((1 + nu) (1 - 2 nu)) more.
    rigid = fe.interpolate(lambda r, z: -(z - section.centroid[1]), lambda r, z: r - rc)
    imposed = rigid @ fe.stiffness @ rigid / rc
    constrained = (1 - NU) / ((1 + NU) * (1 - 2 * NU))
    report(f"imposed rotation / free twist stiffness at R = {face_radius} m", imposed / twist)
    assert abs(imposed / twist / constrained - 1) < 0.01  # same thin-ring approximation as above


def test_twist_stiffness_falls_as_the_centroid_radius_squared(report):
    width, height = 2.8e-3, 4.0e-3
    radii, stiffness = [], []
    for face_radius in (0.0325, 0.065, 0.13, 0.26):
        fe = solid(face_radius - width, face_radius, -height / 2, height / 2, 0.2e-3)
        section = sec.assemble_section(fe, face_radius=face_radius)
        radii.append(section.centroid[0])
        stiffness.append(sec.rigid_mode_stiffness(section, 2) * face_radius / section.centroid[0])
    slope = np.polyfit(np.log(radii), np.log(stiffness), 1)[0]
    report("d log K_phi / d log R_c (expected -2)", slope)
    # The thin-ring corrections of order (width / R_c)^2 < 1e-2 bend the line by less than 0.01.
    assert abs(slope + 2) < 0.01


def test_thin_radial_flange_matches_timoshenko_beam(report):
    radius, length, thickness, load = 0.050, 1.0e-3, 0.1e-3, 100.0  # R / L = 50
    fe = solid(radius, radius + length, -thickness / 2, thickness / 2, thickness / 4)
    mesh = fe.mesh
    tip = mesh.facets_satisfying(lambda x: np.isclose(x[0], radius + length))
    root = mesh.facets_satisfying(lambda x: np.isclose(x[0], radius))
    force = axi.traction_load(fe, tip, lambda r, z, nr, nz: (0.0 * r, np.full_like(r, load / thickness)))
    u = solve(*condense(fe.stiffness, force, D=fe.basis.get_dofs(root).all()))
    tip_basis = skfem.FacetBasis(mesh, fe.basis.elem, facets=tip, intorder=4)
    deflection = np.sum(np.asarray(tip_basis.interpolate(u))[1] * tip_basis.dx) / np.sum(tip_basis.dx)
    theory = reference.timoshenko_cantilever_deflection(
        load=load, length=length, thickness=thickness, elastic_modulus=E, poisson_ratio=NU
    )
    report("flange tip deflection / Timoshenko - 1 (R/L = 50, L/t = 10)", deflection / theory - 1)
    # The annular plate differs from the strip by O(L / R) = 2 %, the clamp and the shear factor by ~1 %.
    assert abs(deflection / theory - 1) < 0.05


# -- convergence ----------------------------------------------------------------------------


def _nested_study(levels: int, base_size: float, report, tag: str) -> None:
    case = default_case().replace(**{"numerics.land_nodes": 11, "numerics.flank_nodes": 5})
    sizes, values = [], []
    for k in range(levels):
        model = sec.model_from_section(sec.build_section(case, mesh_size=base_size, refinements=k), base_size / 2**k)
        land = slice(0, 22)
        values.append(
            (
                model.twist_stiffness,
                np.trace(model.compliance[land, land]) / 22,
                model.compliance[5, 16],  # upper land centre on lower land centre: the relative twist
            )
        )
        sizes.append(base_size / 2**k)
    values = np.array(values)
    names = ("K_phi", "mean land compliance", "upper-lower land compliance")
    for column, name in enumerate(names):
        steps = np.abs(np.diff(values[:, column]))
        # Successive differences of nested meshes fall like h^p, whatever the limit.
        order = np.polyfit(np.log(sizes[:-1]), np.log(steps), 1)[0]
        report(f"{name}: fitted order over {levels} nested meshes ({tag})", order)
        report(f"{name}: last change relative to the value ({tag})", steps[-1] / abs(values[-1, column]))
        # At least the corner-limited rate (0.1 below for the scatter of 2-3 ratios); an energy
        # (K_phi, a diagonal compliance) cannot beat the smooth rate, a cross term may.
        assert order > CORNER_ORDER - 0.1
        if name != "upper-lower land compliance":
            assert order < SMOOTH_ORDER


def test_twist_stiffness_and_land_compliance_converge(report):
    _nested_study(3, 113e-6, report, "default")


@pytest.mark.slow
def test_twist_stiffness_and_land_compliance_converge_four_levels(report):
    _nested_study(4, 80e-6, report, "slow")


# -- the SectionModel contract ------------------------------------------------------------------


def test_compliance_is_symmetric_and_positive(default_model, report):
    c = default_model.compliance
    asymmetry = np.max(np.abs(c - c.T)) / np.max(np.abs(c))
    eigenvalues = np.linalg.eigvalsh((c + c.T) / 2)
    report("compliance asymmetry max|C - C^T| / max|C|", asymmetry)
    report("compliance smallest eigenvalue / largest", eigenvalues[0] / eigenvalues[-1])
    assert asymmetry < 1e-10  # reciprocity; round-off of one factorisation is ~1e-14
    # Positive semi-definite (the work of any load is >= 0), to round-off of the largest eigenvalue.
    assert eigenvalues[0] > -1e-12 * eigenvalues[-1]


def test_mirror_symmetric_ring_has_mirror_symmetric_compliance(default_model, report):
    # z -> -z maps the upper land (increasing z) onto the lower land reversed (the compliance
    # covers the land nodes only).
    index = np.arange(len(default_model.node_weights))
    upper, lower = index[default_model.block("upper_land")], index[default_model.block("lower_land")]
    mirror = np.concatenate((lower[::-1], upper[::-1]))
    c = default_model.compliance
    asymmetry = np.max(np.abs(c - c[np.ix_(mirror, mirror)])) / np.max(np.abs(c))
    report("compliance mirror asymmetry (the mesh is not mirror symmetric)", asymmetry)
    # The mesh's own asymmetry at the land edges' corner singularities: ~1 %, the size of the
    # last change in the nested study; a wrong face normal or node order would give ~100 %.
    assert asymmetry < 0.02


def test_twist_arm_is_the_opening_of_the_rigid_twist(default_section, default_model):
    # The sign convention: phi > 0 opens the upper land's film by phi * zeta.
    rc, zc = default_section.centroid
    phi = 1e-3
    twist = default_section.fe.interpolate(lambda r, z: -phi * (z - zc), lambda r, z: phi * (r - rc))
    masses = default_model.node_weights * default_section.face_radius
    opening = (default_section.face_trace.T @ twist) / masses
    upper = default_model.block("upper_land")
    assert np.all(opening[upper] > 0)
    assert np.all(opening[default_model.block("lower_land")] < 0)
    lower = default_model.block("lower_land")
    lands = np.r_[upper.start + 1 : upper.stop - 1, lower.start + 1 : lower.stop - 1]  # not the half hats
    # On a land (r constant) the hat-weighted mean of a linear field is its nodal value: round-off only.
    np.testing.assert_allclose(opening[lands], phi * default_model.twist_arm[lands], rtol=1e-9)
    flank = np.arange(default_model.block("upper_flank").start + 1, default_model.block("upper_flank").stop - 1)
    spacing = default_model.flank_radius[1] - default_model.flank_radius[0]
    # The r-weighting moves a flank hat's mean radius out by spacing^2 / (6 r): that much arm, times phi.
    shift = phi * spacing**2 / (6 * default_model.flank_radius[0])
    np.testing.assert_allclose(opening[flank], phi * default_model.twist_arm[flank], rtol=0, atol=1.01 * shift)
    assert np.max(np.abs(opening[flank] - phi * default_model.twist_arm[flank])) > 0.5 * shift  # and it is there


def test_compliance_keeps_the_net_radial_load_off_the_hoop(default_section, default_model, report):
    lands = np.r_[default_model.block("upper_land"), default_model.block("lower_land")]
    load = default_model.node_weights[lands] * 750.0 / (2 * 0.25e-3)  # R_t over both lands
    mean_opening = np.mean(default_model.compliance @ load)
    hoop = 750.0 / sec.rigid_mode_stiffness(default_section, 0)  # what a closed ring would add
    report("local land opening under R_t / closed-ring hoop displacement", mean_opening / hoop)
    # Without the radial constraint the mean opening would equal the hoop displacement (ratio 1).
    assert abs(mean_opening) < 0.1 * hoop


def test_web_hoop_factor_hardly_matters(report):
    case = default_case()
    stiff = sec.rigid_mode_stiffness(sec.build_section(case, mesh_size=80e-6, hoop_factor=1e-2), 2)
    soft = sec.rigid_mode_stiffness(sec.build_section(case, mesh_size=80e-6, hoop_factor=1e-3), 2)
    report("K_phi change, web hoop factor 1e-2 -> 1e-3", soft / stiff - 1)
    # The web holds ~25 % of the section's I; a tenfold softer hoop in it moves K_phi by < 1 %
    # (so the hoop factor's uncertainty is not a design-relevant one).
    assert abs(soft / stiff - 1) < 0.01


def seat_chords(section: sec.SectionFE) -> np.ndarray:
    """The mesh's boundary vertices on the expander seat circle, (2, k) sorted by z."""
    profile = section.profile
    nodes = section.fe.mesh.p[:, section.fe.mesh.boundary_nodes()]
    distance = np.hypot(nodes[0] - profile.inner_radius, nodes[1])
    on = np.abs(distance - profile.seat_radius) < 1e-9 * profile.seat_radius
    on &= nodes[0] > profile.inner_radius - 1e-12
    seat = nodes[:, on]
    return seat[:, np.argsort(seat[1])]


def test_area_mass_and_centroid_of_the_default_ring(default_section, default_model, report):
    ring = default_case().ring
    a = ring.expander_seat_radius
    gap = ring.land_spacing - (ring.land_width_upper + ring.land_width_lower) / 2
    groove = ring.inter_land_depth * gap
    steps = ring.land_height * (ring.height - ring.land_width_upper - ring.land_width_lower - gap)
    area = ring.radial_width * ring.height - groove - steps - math.pi * a**2 / 2
    seat = seat_chords(default_section)
    angles = np.arctan2(seat[1], seat[0] - default_section.profile.inner_radius)
    sag = np.sum(a**2 / 2 * (np.diff(angles) - np.sin(np.diff(angles))))  # chords cut into the seat
    report("seat chord sag / area (geometry error of the default mesh)", sag / area)
    report("area / (analytic + chord sag) - 1", default_model.area / (area + sag) - 1)
    # Straight triangles integrate the area exactly: round-off only.
    assert abs(default_model.area / (area + sag) - 1) < 1e-12
    # The seat stays on the first coarsening level (SEAT_LEVEL): chords of 100 um on its 1 mm
    # radius cut off pi h^2 / 12 = 2.6e-9 m^2, 3.2e-4 of the area; on the coarsest level (200 um)
    # four times that.
    assert np.max(np.hypot(*np.diff(seat, axis=1))) <= 2**sec.SEAT_LEVEL * sec.DEFAULT_MESH_SIZE * (1 + 1e-9)
    assert -sag / area < 4e-4
    report("centroid above mid-height (symmetric default)", default_model.centroid_axial, "m")
    report("centroid radius", default_model.centroid_radius, "m")
    report("mass per length", default_model.mass_per_length, "kg/m")
    report("polar inertia per length", default_model.polar_inertia_per_length, "kg m")
    report("twist stiffness K_phi", default_model.twist_stiffness, "N m/m/rad")
    assert abs(default_model.centroid_axial) < 1e-9 * ring.height  # the default ring is symmetric


def test_web_density_is_scaled_by_the_solid_fraction():
    case = default_case()
    slotted = sec.build_section(case, mesh_size=80e-6)
    full = sec.build_section(case.replace(**{"ring.web_solid_fraction": 1.0}), mesh_size=80e-6)
    profile = slotted.profile
    # int_web r dA between the meshed seat (its chords) and the groove bottom, from the lower
    # land's top to the upper land's bottom (both on the seat in the default ring): per chord
    # the integrand (R_w^2 - r(z)^2) / 2 is quadratic in z, so Simpson's rule is exact.
    seat = seat_chords(slotted)
    inside = (seat[1] >= profile.lower_land[1] - 1e-12) & (seat[1] <= profile.upper_land[0] + 1e-12)
    r, z = seat[:, inside]
    mid = (r[1:] + r[:-1]) / 2
    f = (profile.groove_bottom_radius**2 - np.array([r[:-1], mid, r[1:]]) ** 2) / 2
    web = np.sum(np.diff(z) / 6 * (f[0] + 4 * f[1] + f[2]))
    expected = (1 - case.ring.web_solid_fraction) * RHO * web
    difference = full.rigid_masses[0] - slotted.rigid_masses[0]
    assert abs(difference / expected - 1) < 1e-10  # same mesh, exact integrals: round-off only


def test_offset_lands_move_the_centroid(report):
    case = default_case().replace(**{"ring.land_offset": 0.3e-3})
    model = sec.model_from_section(sec.build_section(case, mesh_size=80e-6), 80e-6)
    report("centroid above mid-height, lands offset 0.3 mm up", model.centroid_axial, "m")
    # The groove and the light web move up with the lands: the centroid moves down, by about
    # (groove area + web mass deficit) * offset / area ~ 0.08 mm.
    assert -0.3e-3 < model.centroid_axial < 0
    centre = case.ring.land_centre("upper")
    half = case.ring.land_width_upper / 2
    np.testing.assert_allclose(model.land_upper_z, np.linspace(centre - half, centre + half, 81), rtol=1e-12)


def test_section_model_is_cached_by_design(tmp_path, monkeypatch):
    monkeypatch.setenv("TLOCR_CACHE_DIR", str(tmp_path))
    case = default_case().replace(**{"numerics.land_nodes": 11, "numerics.flank_nodes": 5})
    first = sec.section_model(case, mesh_size=80e-6)
    assert len(list(tmp_path.glob("section-*.npz"))) == 1
    calls = []

    def count_and_stop(*args, **kwargs):
        calls.append(1)
        raise RuntimeError("built")

    monkeypatch.setattr(sec, "build_section", count_and_stop)
    again = sec.section_model(case, mesh_size=80e-6)
    assert not calls
    np.testing.assert_array_equal(again.compliance, first.compliance)
    assert again.twist_stiffness == first.twist_stiffness
    with pytest.raises(RuntimeError, match="built"):  # a new design is a miss: it reaches the builder
        sec.section_model(case.replace(**{"ring.land_width_upper": 0.2e-3}), mesh_size=80e-6)
    assert calls == [1]


@pytest.mark.parametrize("field", sec._NOT_SECTION)
def test_the_fields_left_out_of_the_cache_key_leave_the_section_model_as_it_is(field, tmp_path, monkeypatch):
    monkeypatch.setenv("TLOCR_CACHE_DIR", str(tmp_path))
    case = default_case().replace(**{"numerics.land_nodes": 11, "numerics.flank_nodes": 5})
    value = getattr(case.ring, field)
    changed = case.replace(**{f"ring.{field}": 1.5 * value if value else 123.0})
    first = sec.section_model(case, mesh_size=80e-6)
    built = sec.section_model(changed, mesh_size=80e-6, use_cache=False)
    for name, array in first.to_arrays().items():
        np.testing.assert_array_equal(built.to_arrays()[name], array, err_msg=name)
    sec.section_model(changed, mesh_size=80e-6)
    assert len(list(tmp_path.glob("section-*.npz"))) == 1  # one entry serves both


@pytest.mark.parametrize("constant", ["MAX_COARSENING", "SEAT_LEVEL", "LEVEL_WIDTH", "LAND_BOX_MARGIN"])
def test_a_change_of_the_mesh_grading_is_a_cache_miss(constant, tmp_path, monkeypatch):
    # Otherwise a cached model of the old grading would survive a change of the mesher's constants.
    from hifi_solver.structure import _axisymmetric as axi

    monkeypatch.setenv("TLOCR_CACHE_DIR", str(tmp_path))
    case = default_case().replace(**{"numerics.land_nodes": 11, "numerics.flank_nodes": 5})
    sec.section_model(case, mesh_size=80e-6)
    module = axi if constant == "LEVEL_WIDTH" else sec
    monkeypatch.setattr(module, constant, getattr(module, constant) + 1)
    sec.section_model(case, mesh_size=80e-6)
    assert len(list(tmp_path.glob("section-*.npz"))) == 2


@pytest.mark.parametrize(
    ("changes", "named"),
    [
        ({"ring.land_spacing": 0.2e-3}, "ring.land_spacing"),  # lands overlap
        ({"ring.land_spacing": 3.9e-3}, "ring.land_spacing"),  # outside the ring height
        ({"ring.inter_land_depth": 2.8e-3}, "ring.inter_land_depth"),  # web of zero width
        ({"ring.land_width_upper": -1e-4}, "ring.land_width_upper"),
        ({"ring.radial_width": -2e-3}, "ring.radial_width"),
        ({"ring.radial_width": 0.2}, "ring.radial_width"),  # wider than the bore's radius
        ({"ring.radial_width": 0.014}, "engine.bore / 10"),  # more than any ring of that bore
        ({"ring.height": 0.05}, "ring.height"),
        ({"ring.web_solid_fraction": 0.0}, "ring.web_solid_fraction"),
        ({"ring.web_solid_fraction": 1.2}, "ring.web_solid_fraction"),
    ],
)
def test_bad_ring_geometry_is_refused_with_the_field_named(changes, named):
    with pytest.raises(ValueError, match=named):
        sec.section_model(default_case().replace(**changes), use_cache=False)


@pytest.mark.parametrize(
    ("kwargs", "case_changes", "named"),
    [
        ({"mesh_size": 0.0}, {}, "mesh_size"),
        ({"mesh_size": 0.2e-3}, {}, "mesh_size"),  # coarser than half a land
        ({"mesh_size": 40e-6, "refinements": -1}, {}, "refinements"),
        ({}, {"groove.flank_overlap_reduction": 0.1e-3}, "groove.flank_overlap_reduction"),
    ],
)
def test_bad_section_input_is_refused_before_meshing(kwargs, case_changes, named, monkeypatch):
    def no_meshing(*args, **kwargs):
        raise AssertionError("meshed before checking the input")

    monkeypatch.setattr(axi, "mesh_profile", no_meshing)
    with pytest.raises(ValueError, match=named):
        sec.build_section(default_case().replace(**case_changes), **kwargs)


# -- meshing across the design space -----------------------------------------------------------

# The ring levers of the default design space (docs/model.md 3.11) that change the section.
DESIGN_RANGES = {
    "ring.land_width_upper": (0.10e-3, 0.40e-3),
    "ring.land_width_lower": (0.10e-3, 0.40e-3),
    "ring.land_spacing": (1.2e-3, 2.6e-3),
    "ring.land_offset": (-0.3e-3, 0.3e-3),
    "ring.radial_width": (2.0e-3, 3.5e-3),
    "ring.web_solid_fraction": (0.3, 0.8),
}

# Delaunay triangles of a lattice with boundary points 0.6 to 1 spacing apart stay well shaped;
# these bounds hold with margin for every design sampled (the default mesh: 18.6 and 128 deg).
MIN_ANGLE_DEG, MAX_ANGLE_DEG = 15.0, 140.0


def mesh_angles(section: sec.SectionFE) -> np.ndarray:
    """Interior angles [deg] of every triangle, shape (3, n_triangles)."""
    p, t = section.fe.mesh.p, section.fe.mesh.t
    corners = [p[:, t[k]] for k in range(3)]
    out = []
    for k in range(3):
        u, v = corners[(k + 1) % 3] - corners[k], corners[(k + 2) % 3] - corners[k]
        cosine = np.sum(u * v, axis=0) / (np.linalg.norm(u, axis=0) * np.linalg.norm(v, axis=0))
        out.append(np.degrees(np.arccos(cosine)))
    return np.array(out)


def check_design(changes: dict, size: float) -> np.ndarray:
    case = default_case().replace(**{"numerics.land_nodes": 11, "numerics.flank_nodes": 5, **changes})
    section = sec.build_section(case, mesh_size=size)
    model = sec.model_from_section(section, size)
    c = model.compliance
    assert np.max(np.abs(c - c.T)) < 1e-10 * np.max(np.abs(c))
    assert model.twist_stiffness > 0
    return mesh_angles(section)


def test_mesh_quality_of_the_default_ring(default_section, report):
    angles = mesh_angles(default_section)
    report("default mesh smallest angle", float(angles.min()), "deg")
    report("default mesh largest angle", float(angles.max()), "deg")
    assert angles.min() > MIN_ANGLE_DEG
    assert angles.max() < MAX_ANGLE_DEG


@pytest.mark.parametrize("seed", range(4))
def test_sampled_designs_mesh_well_and_solve(seed):
    rng = np.random.default_rng(seed)
    while True:
        changes = {path: float(rng.uniform(low, high)) for path, (low, high) in DESIGN_RANGES.items()}
        try:
            default_case().replace(**changes)
            break
        except ValueError:  # lands past the ring's height: not a design
            continue
    angles = check_design(changes, 50e-6)
    assert angles.min() > MIN_ANGLE_DEG
    assert angles.max() < MAX_ANGLE_DEG


@pytest.mark.slow
def test_every_corner_of_the_design_space_meshes_well_and_solves(report):
    import itertools

    worst = [180.0, 0.0]
    for values in itertools.product(*DESIGN_RANGES.values()):
        changes = dict(zip(DESIGN_RANGES, values, strict=True))
        try:
            default_case().replace(**changes)
        except ValueError:
            continue
        angles = check_design(changes, 40e-6)
        worst = [min(worst[0], float(angles.min())), max(worst[1], float(angles.max()))]
    report("design-space corners: smallest and largest mesh angle", f"{worst[0]:.1f}, {worst[1]:.1f}", "deg")
    assert worst[0] > MIN_ANGLE_DEG
    assert worst[1] < MAX_ANGLE_DEG


def test_twist_stiffness_grows_with_material(report):
    # Removing material can only soften the section: web nearly gone < slotted web < solid web
    # < the solid bounding rectangle (Tian and Wong's rectangle with a correction factor).
    case = default_case()
    stiffness = {}
    for fraction in (0.01, 0.5, 1.0):
        changed = case.replace(**{"ring.web_solid_fraction": fraction})
        stiffness[fraction] = sec.rigid_mode_stiffness(sec.build_section(changed, mesh_size=60e-6), 2)
    face_radius = case.engine.bore / 2
    ring = case.ring
    box = solid(face_radius - ring.radial_width, face_radius, -ring.height / 2, ring.height / 2, 0.2e-3)
    rectangle = sec.rigid_mode_stiffness(sec.assemble_section(box, face_radius=face_radius), 2)
    for fraction, value in stiffness.items():
        report(f"K_phi / K_phi(solid bounding rectangle), web solid fraction {fraction}", value / rectangle)
    assert stiffness[0.01] < stiffness[0.5] < stiffness[1.0] < rectangle


def test_chamfers_cut_two_right_isosceles_corners(report):
    chamfer = 0.2e-3
    base = default_case().replace(**{"groove.flank_overlap_reduction": 0.5e-3})  # the flank stays on the flat
    plain = sec.build_section(base, mesh_size=60e-6)
    cut = sec.build_section(base.replace(**{"ring.chamfer": chamfer}), mesh_size=60e-6)

    def area(section):
        return section.fe.integrate(lambda r, z: 1.0 / r, weight_density=False)

    report("area removed by the chamfers / chamfer^2", (area(plain) - area(cut)) / chamfer**2)
    # Two 45 deg corners of legs c: c^2 in all, exact for straight triangles up to round-off.
    assert abs((area(plain) - area(cut)) / chamfer**2 - 1) < 1e-9


@pytest.mark.parametrize(
    ("changes", "mesh_size"),
    [({}, sec.DEFAULT_MESH_SIZE), ({}, 25e-6), ({"ring.radial_width": 6e-3, "ring.height": 8e-3}, 50e-6)],
)
def test_section_cost_counts_the_triangles_from_the_geometry(changes, mesh_size, report):
    case = default_case().replace(**changes)
    estimate = sec.section_triangles(case, mesh_size)
    actual = sec.build_section(case, mesh_size=mesh_size).fe.mesh.t.shape[1]
    report(f"section mesh triangles / estimate ({changes or 'default'}, size {mesh_size:g} m)", actual / estimate)
    # The lattice density counts every triangle of the graded lattice; the clearance at the
    # boundary and the coarse-fine seams drop a few percent (seen: 3 to 11 %), never add.
    assert 0.85 < actual / estimate < 1.0


def test_section_cost_grows_with_the_ring_and_the_refinement():
    default = sec.section_cost(default_case())
    large = sec.section_cost(default_case().replace(**{"ring.radial_width": 0.013, "ring.height": 0.013}))
    fine = sec.section_cost(default_case(), 2e-6)
    assert default.seconds < large.seconds < fine.seconds
    assert not default.too_large()
    assert not large.too_large(memory_limit=24e9)  # the largest ring a bore holds
    assert fine.too_large(memory_limit=24e9)


def test_the_flank_compliance_is_there_on_request(default_section, default_model, report):
    everything = sec.face_compliance(default_section)  # the four faces, the SectionModel's node order
    lands = len(default_model.land_upper_z) + len(default_model.land_lower_z)
    # The land block is the SectionModel's: the same factorisation, equal to round-off.
    np.testing.assert_allclose(everything[:lands, :lands], default_model.compliance, rtol=1e-9, atol=0)
    asymmetry = np.max(np.abs(everything - everything.T)) / np.max(np.abs(everything))
    eigenvalues = np.linalg.eigvalsh((everything + everything.T) / 2)
    report("four-face compliance asymmetry max|C - C^T| / max|C|", asymmetry)
    assert asymmetry < 1e-10  # reciprocity, as for the lands
    assert eigenvalues[0] > -1e-12 * eigenvalues[-1]
    # z -> -z swaps the flanks (both ordered by r): their blocks agree to the mesh's asymmetry.
    top, bottom = default_model.block("upper_flank"), default_model.block("lower_flank")
    upper, lower = everything[top, top], everything[bottom, bottom]
    mirror = np.max(np.abs(upper - lower)) / np.max(np.abs(upper))
    report("flank compliance mirror asymmetry (the mesh is not mirror symmetric)", mirror)
    assert mirror < 0.02  # as the lands' (test_mirror_symmetric_ring_has_mirror_symmetric_compliance)
    with pytest.raises(ValueError, match="upper_land"):
        sec.face_compliance(default_section, ("upper_groove",))


def test_a_ring_finer_than_the_default_mesh_gets_two_elements_across_its_smallest_feature():
    narrow = default_case().replace(**{"ring.land_width_upper": 0.08e-3})
    profile = sec.ring_profile(narrow)
    assert sec.default_mesh_size(profile) == pytest.approx(0.04e-3, rel=1e-12)
    assert sec.default_mesh_size(sec.ring_profile(default_case())) == sec.DEFAULT_MESH_SIZE
    model = sec.section_model(narrow, use_cache=False)
    assert model.mesh_size == pytest.approx(0.04e-3, rel=1e-12)
    with pytest.raises(ValueError, match="mesh_size"):  # an explicit size is checked, not adjusted
        sec.build_section(narrow, mesh_size=sec.DEFAULT_MESH_SIZE)


def test_simulate_cycle_runs_on_the_section_model_it_is_given():
    import dataclasses

    from hifi_solver import simulate_cycle

    case = default_case().replace(**{"numerics.land_nodes": 21, "numerics.max_cycles": 1})
    own = sec.section_model(case)
    plain = simulate_cycle(case).summary()
    given = simulate_cycle(case, section=own).summary()
    assert {k: v for k, v in given.items() if k != "wall_time"} == {k: v for k, v in plain.items() if k != "wall_time"}
    # The given model is the one the cycle reads: twice its K_phi moves the answer.
    stiffer = dataclasses.replace(own, twist_stiffness=2 * own.twist_stiffness)
    assert simulate_cycle(case, section=stiffer).summary()["fmep_total"] != plain["fmep_total"]


@pytest.mark.parametrize(
    ("other", "named"),
    [
        ({"numerics.land_nodes": 41}, "upper_land nodes"),  # another film grid
        ({"ring.land_width_upper": 0.2e-3}, "upper_land nodes"),  # another ring
        ({"numerics.flank_nodes": 11}, "upper_flank nodes"),
    ],
)
def test_simulate_cycle_refuses_a_section_model_of_another_case(other, named):
    from hifi_solver import simulate_cycle

    case = default_case().replace(**{"numerics.land_nodes": 21, "numerics.max_cycles": 1})
    foreign = sec.section_model(case.replace(**other))
    with pytest.raises(ValueError, match=named):
        simulate_cycle(case, section=foreign)
    with pytest.raises(ValueError, match="SectionModel"):
        simulate_cycle(case, section=foreign.to_arrays())


# -- sections of neighbouring designs on one mesh (build_section's mesh_of) -----------------------


def test_a_mesh_moved_onto_its_own_profile_gives_the_section_of_a_new_mesh():
    case = default_case()
    size = sec.default_mesh_size(sec.ring_profile(case))
    plain = sec.model_from_section(sec.build_section(case), size).to_arrays()
    moved = sec.model_from_section(sec.build_section(case, mesh_of=case), size).to_arrays()
    # The boundary nodes are placed again from their fractions along the segments (round-off of
    # 1e-16 of the section's size), which the factorisation amplifies to about 1e-11 (K_phi);
    # 1e-15 m absolute for the axial centroid, zero by symmetry to round-off.
    for name, value in plain.items():
        assert np.allclose(moved[name], value, rtol=1e-9, atol=max(1e-12 * np.max(np.abs(value)), 1e-15)), name
    for name in ("twist_stiffness", "compliance", "mass_per_length"):
        change = np.max(np.abs(moved[name] - plain[name])) / np.max(np.abs(plain[name]))
        print(f"the default mesh moved onto its own profile: {name} changes by {change:.2g}")


@pytest.mark.parametrize(
    ("path", "spacing", "exact"),
    [
        # the inner side with the seat moves rigidly inwards: a strip of the ring's height
        ("ring.radial_width", 0.0018, lambda ring: ring.height),
        # each edge of the upper land moves by half the change, into the groove below it and
        # into the body's flat above it; lands 2.4 mm apart, whose edges cut the inner side's
        # straight part, not the seat (a cut that slides along the seat reshapes its chords)
        ("ring.land_width_upper", 0.0024, lambda ring: (ring.inter_land_depth + ring.land_height) / 2),
    ],
)
def test_the_area_derivative_is_that_of_the_moved_outline(path, spacing, exact):
    # The moved mesh's area is linear in the field here (the outline's pieces translate or
    # stretch), so central differences are exact to the area's round-off (1e-16) over the step.
    case = default_case().replace(**{"ring.land_spacing": spacing})
    derivative = sec.section_model_derivative(case, path, relative_step=1e-3)["area"]
    print(f"d area / d {path}: {derivative:.12g} m, the outline's {exact(case.ring):.12g} m")
    assert derivative == pytest.approx(exact(case.ring), rel=1e-9)


@pytest.mark.parametrize("path", ["ring.radial_width", "ring.land_spacing", "ring.land_width_lower"])
def test_section_derivatives_converge_at_the_order_of_central_differences(path):
    # The moved sections are smooth in the field, so the central differences' error is c h^2:
    # the change between estimates at halved steps falls as h^2 (fitted order 2; 1.7 to 2.3
    # leaves room for the next term at the largest step). A new mesh per design would instead
    # add its discretisation jumps divided by h. Steps from 4 % down: below 0.5 % the change of
    # the K_phi estimate meets its round-off floor (K_phi to 1e-11 over the step, about 3e-8
    # of the derivative at 1e-3), where no order can be fitted.
    case = default_case()
    steps = [4e-2, 2e-2, 1e-2, 5e-3]
    estimates = [sec.section_model_derivative(case, path, relative_step=step) for step in steps]
    for name in ("compliance", "twist_stiffness", "polar_inertia_per_length"):
        changes = [np.max(np.abs(a[name] - b[name])) for a, b in itertools.pairwise(estimates)]
        order = np.polyfit(np.log(steps[:-1]), np.log(changes), 1)[0]
        print(f"{path} d {name}: fitted order {order:.3f}, changes {', '.join(f'{c:.3g}' for c in changes)}")
        assert 1.7 < order < 2.3, (name, changes)


def test_a_moved_mesh_is_as_good_a_discretisation_as_a_new_one():
    # Both meshes are about as far from the converged section as the default mesh is from its
    # refinement (K_phi 9.5e-6, the largest land-compliance entry 6.1e-2, docs/model.md 3.8.1),
    # so they may differ by a few times that; mass and inertia by the seat chords' 3e-4 at most.
    case = default_case()
    for path, factor in (("ring.radial_width", 1.05), ("ring.land_width_upper", 1.2), ("ring.land_spacing", 1.1)):
        other = case.replace(**{path: case.get(path) * factor})
        moved = sec.model_from_section(sec.build_section(other, mesh_of=case), 5e-5)
        new = sec.model_from_section(sec.build_section(other), 5e-5)
        changes = {name: abs(getattr(moved, name) / getattr(new, name) - 1)
                   for name in ("twist_stiffness", "mass_per_length", "polar_inertia_per_length")}  # fmt: skip
        changes["compliance"] = np.max(np.abs(moved.compliance - new.compliance)) / np.max(np.abs(new.compliance))
        print(f"{path} x {factor}: moved against new mesh", {name: f"{value:.2g}" for name, value in changes.items()})
        assert moved.twist_stiffness == pytest.approx(new.twist_stiffness, rel=5e-5), path
        assert moved.mass_per_length == pytest.approx(new.mass_per_length, rel=3e-4), path
        assert moved.polar_inertia_per_length == pytest.approx(new.polar_inertia_per_length, rel=3e-4), path
        assert np.max(np.abs(moved.compliance - new.compliance)) < 0.1 * np.max(np.abs(new.compliance)), path
        assert np.array_equal(moved.land_upper_z, new.land_upper_z)
        assert np.allclose(moved.node_weights, new.node_weights)


def _near_the_seat():
    """A design of the default space (Latin hypercube seed 7, the first) whose lower land edge
    nears the seat: a step of its land spacing stretches a short outline segment, and a
    reference's corrections shrink the error only about 5-fold each."""
    from dataset.design_space import default_design_space
    from dataset.sampling import latin_hypercube

    space = default_design_space()
    values = space.values(latin_hypercube(space.dimension, 40, seed=7))[0]
    return default_case().replace(**{path: float(value) for path, value in zip(space.paths, values, strict=True)})


@pytest.mark.parametrize(
    ("where", "path"),
    [("default", "ring.radial_width"), ("default", "ring.land_width_upper"), ("default", "ring.web_solid_fraction"),
     ("near the seat", "ring.land_spacing")],
)  # fmt: skip
def test_a_section_solved_by_a_reference_is_the_moved_section_to_its_corrections_error(where, path):
    # build_section's reference: a section's factors solve one 1e-5 of a field away, the border
    # (K_phi) corrected until the last correction is below REFERENCE_TOLERANCE (1e-9) of the
    # solution (the default design takes two or three, the error 1e-5, 1e-7, then 1e-10, the
    # round-off floor; the design near the seat seven), the land compliance by the energy estimate
    # (_Constrained.inverse_block: one correction, three near the seat, where one left 3e-3 of the
    # change). The section of its own factorisation (mesh_of) differs by that and by the round-off
    # of refactorising, 1e-11 of K_phi (above): bounds 1e-9 of each array's size and 1e-3 of its
    # change (the change 1e-5 of the size at most, so the tolerance allows 1e-4 of it; the floor,
    # a tenth of that, for an array the step leaves alone).
    case = default_case() if where == "default" else _near_the_seat()
    size = sec.default_mesh_size(sec.ring_profile(case))
    reference = sec.build_section(case)
    other = case.replace(**{path: case.get(path) * (1 + 1e-5)})
    solved = sec.model_from_section(sec.build_section(other, reference=reference), size).to_arrays()
    factorised = sec.model_from_section(sec.build_section(other, mesh_of=case), size).to_arrays()
    base = sec.model_from_section(reference, size).to_arrays()
    worst = 0.0
    for name, value in factorised.items():
        scale = max(np.max(np.abs(value)), 1e-300)
        change = max(np.max(np.abs(value - base[name])), 1e-6 * scale)
        error = np.max(np.abs(solved[name] - value))
        worst = max(worst, error / change)
        assert error <= 1e-9 * scale, name
        assert error <= 1e-3 * change, name
    # ... and the step moved the section by far more than that: the test can tell them apart.
    assert np.max(np.abs(factorised["compliance"] - base["compliance"])) > 1e-7 * np.max(np.abs(base["compliance"]))
    print(f"{where}, {path}: the section solved by the reference's factors within {worst:.2g} of its change")


def test_a_moved_sections_inverse_by_the_energy_estimate_is_fourth_order_in_the_move():
    # _Constrained.inverse_block of a section solved by a reference's factors, one correction: its
    # error is the square of the corrected solutions' error, itself second order in the move, so
    # the fitted order of its error against the section's own factorisation is 4 (4.0 measured);
    # 3.5 allows the round-off of refactorising (~1e-13 of the size, below the smallest error
    # here, ~1e-11). The steps are large for a tangent's so that the error stands above it. Left
    # to itself, inverse_block corrects more where the contraction asks for it (above).
    case = default_case()
    reference = sec.build_section(case)
    dofs = np.unique(reference.face_trace.tocsc().indices)
    steps = np.array([1e-3, 5e-4, 2.5e-4])
    errors = []
    for step in steps:
        other = case.replace(**{"ring.radial_width": case.ring.radial_width * (1 + step)})
        estimated = sec.build_section(other, reference=reference).constrained.inverse_block(dofs, corrections=1)
        factorised = sec.build_section(other, mesh_of=case).constrained.inverse_block(dofs)
        errors.append(np.max(np.abs(estimated - factorised)) / np.max(np.abs(factorised)))
    order = np.polyfit(np.log(steps), np.log(errors), 1)[0]
    assert order > 3.5, errors
    print(f"a moved section's (A^-1)_DD by the energy estimate: fitted order {order:.2f}, errors {errors}")


def test_near_the_seat_the_energy_estimate_takes_the_corrections_one_would_miss():
    # inverse_block's rule (the least j with 0.1 c^(4j) below ENERGY_TOLERANCE, 3e-5 of the change)
    # where the border's corrections contract slowest (c ~0.47, land spacing near the seat): one
    # correction leaves ~3e-3 of the change, so the rule must take more; what it takes is bounded
    # at 1e-4 of the change, above the round-off of refactorising that the comparison carries
    # (~2e-5 here, the error with six corrections). Prints each j's error beside 0.1 c^(4j).
    case = _near_the_seat()
    reference = sec.build_section(case)
    dofs = np.unique(reference.face_trace.tocsc().indices)
    other = case.replace(**{"ring.land_spacing": case.ring.land_spacing * (1 + 1e-5)})
    moved = sec.build_section(other, reference=reference).constrained
    factorised = sec.build_section(other, mesh_of=case).constrained.inverse_block(dofs)
    change = np.max(np.abs(factorised - reference.constrained.inverse_block(dofs)))

    def error(corrections=None):
        return np.max(np.abs(moved.inverse_block(dofs, corrections) - factorised)) / change

    errors = {j: error(j) for j in (1, 2, 3, 6)}
    assert errors[1] > 1e-3
    assert error() <= 1e-4
    c = moved.contraction
    print(f"near the seat, contraction {c:.3g}: error / change by corrections "
          + ", ".join(f"{j}: {e:.2g} (0.1 c^4j {0.1 * c ** (4 * j):.2g})" for j, e in errors.items())
          + f"; the rule's {error():.2g}")  # fmt: skip


def test_a_reference_too_far_away_or_of_another_mesh_is_refused():
    case = default_case()
    size = sec.default_mesh_size(sec.ring_profile(case))
    reference = sec.build_section(case)
    # A section 5 % of a land width away: the corrections no longer contract, and it is refused.
    far = case.replace(**{"ring.land_width_upper": case.ring.land_width_upper * 1.05})
    with pytest.raises(ValueError, match="do not solve this section"):
        sec.build_section(far, reference=reference)
    moved = sec.build_section(case.replace(**{"ring.radial_width": case.ring.radial_width * (1 + 1e-5)}),
                              reference=reference)  # fmt: skip
    with pytest.raises(ValueError, match="factorisation of its own"):  # it has no factors to lend
        sec.build_section(case, reference=moved)
    coarse = sec.build_section(case, mesh_size=2 * size)  # another mesh: its factors cannot serve
    with pytest.raises(ValueError, match="mesh topology"):
        sec._Constrained(reference.fe.stiffness, reference.rigid_rows, np.zeros(reference.fe.basis.N),
                         pinned=0, reference=coarse.constrained)  # fmt: skip


def test_a_mesh_refuses_a_move_it_cannot_follow():
    case = default_case()
    # The lands 2.6 mm apart leave the seat's range: the outline has other segments.
    with pytest.raises(ValueError, match="same outline"):
        sec.build_section(case.replace(**{"ring.land_spacing": 0.0026}), mesh_of=case)
    # The inner side 0.8 mm further out than the mesh's: triangles turn inside out.
    with pytest.raises(ValueError, match="inside out"):
        sec.build_section(case.replace(**{"ring.radial_width": 0.002}), mesh_of=case)


def test_a_reference_moves_its_mesh_onto_many_profiles_as_a_fresh_morph_would():
    """The tangent moves one reference's mesh onto a profile per field through the morph the
    reference keeps (SectionFE.mesh_morph: the nodes' places and the factorised Laplacian):
    each move must be that of a morph made for it alone, whatever moves came before."""
    from hifi_solver.structure import _axisymmetric as axi

    case = default_case()
    reference = sec.build_section(case)
    mesh = reference.fe.mesh
    outline = [*reference.profile.boundary(), *reference.profile.interfaces()]
    moves = []
    for path, change in (("ring.land_width_upper", 2e-5), ("ring.radial_width", -3e-5), ("ring.land_offset", 1e-5)):
        profile = sec.ring_profile(case.replace(**{path: case.get(path) + change}))
        moves.append([*profile.boundary(), *profile.interfaces()])
    shared = [reference.mesh_morph.onto(move) for move in [*moves, moves[0]]]
    assert reference.mesh_morph is reference.mesh_morph  # kept, not rebuilt
    for move, nodes in zip([*moves, moves[0]], shared, strict=True):
        assert np.array_equal(nodes, axi.morph_mesh(mesh.p, mesh.t, outline, move))
        assert np.max(np.abs(nodes - mesh.p)) > 1e-6  # it moved
    assert np.array_equal(shared[0], shared[-1])


def test_a_field_no_section_reads_has_a_zero_derivative():
    case = default_case()
    for path in ("ring.expander_load", "ring.land_opening_upper", "engine.speed_rpm", "oil.viscosity_scale"):
        assert not sec.reads_field(path)
        derivative = sec.section_model_derivative(case, path)
        assert all(not np.any(value) for value in derivative.values()), path
    assert sec.reads_field("ring.land_width_upper")
    assert sec.reads_field("engine.bore")
    with pytest.raises(ValueError, match="relative_step"):
        sec.section_model_derivative(case, "ring.radial_width", relative_step=0.5)
