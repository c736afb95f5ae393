"""The ring cross section: parametric profile, axisymmetric finite elements, twist stiffness and compliance.

docs/model.md 3.3, 3.8. The profile lives in the (r, z) half-plane: r the radius from the cylinder
axis, z axial, up from the ring body's mid-height. With the ring on the liner the land faces lie
at r = bore/2; the body's outer face is ``land_height`` further in, the inter-land groove
``inter_land_depth`` deep from the land faces between the lands, the inner side at
bore/2 - radial_width with the expander seat, a semicircle of radius ``expander_seat_radius``
centred on the inner side at mid-height. 45 deg chamfers cut the body's outer corners. The web
(behind the inter-land groove, between the groove bottom and the inner side, over the groove's
axial extent) holds the drain slots and is orthotropic (:func:`hifi_solver.structure._axisymmetric.slotted_web`):
in-plane moduli and density scaled by the solid fraction s, hoop modulus
``WEB_HOOP_FACTOR`` * s * E. A solid fraction of exactly 1 means no slots: the web is plain steel.

Twist sign convention (used by the cycle solver): the rigid twist phi [rad] turns the section
counter-clockwise in the (r, z) half-plane drawn with r to the right and z up, about its centroid
(r_c, z_c): u_r = -phi (z - z_c), u_z = phi (r - r_c). phi > 0 moves the liner side up and retracts
the upper land from the liner, so the film at a land node grows by phi * zeta, zeta = z - z_c.

Per-length quantities are per unit bore circumference (docs/model.md 3): a quantity per radian of the
axisymmetric model divided by bore/2. Interface loads and displacements use the film grids of the
cycle solver: ``numerics.land_nodes`` nodes spread uniformly across each land (edges included) and
``numerics.flank_nodes`` across each flank's radial overlap (from the inner side to
bore/2 - groove.flank_overlap_reduction). How a cycle solver uses a :class:`SectionModel`:

    f = model.node_weights * p        # nodal loads [N/m] from film pressures p [Pa] at the nodes
    u_el = model.compliance @ f       # elastic film opening [m] at every node
    moment = model.twist_arm @ f      # [N m/m] about the centroid, in the sense of phi
    h = h_r + phi * zeta + profile + u_el   (lands; flanks alike with their own rigid gap)

A load is the film pressure pushing on the face (into the ring) and a displacement is the motion
of the face into the ring, i.e. the opening of that film. The compliance carries only the local
deformation: the mean radial and axial displacements and the mean rotation (mass-weighted, about
the centroid) are held at zero by Lagrange multipliers, whose reactions are distributed like
rigid-body inertia. So the net radial load is never carried by the closed ring's hoop stiffness
(the real ring is split: the radial position is the rigid degree of freedom h_r, balanced by
R_t) and the rigid twist is the separate degree of freedom phi with stiffness ``twist_stiffness``.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hifi_solver.threads import one_thread

__all__ = [
    "DEFAULT_MESH_SIZE",
    "FACE_NAMES",
    "LAND_BOX_MARGIN",
    "MAX_COARSENING",
    "SEAT_LEVEL",
    "WEB_HOOP_FACTOR",
    "InterfaceFace",
    "RingProfile",
    "SectionFE",
    "SectionModel",
    "build_section",
    "check_model_fits",
    "default_loads",
    "default_mesh_size",
    "face_compliance",
    "face_openings",
    "reads_field",
    "rigid_mode_stiffness",
    "ring_profile",
    "section_cost",
    "section_model",
    "section_model_derivative",
    "section_triangles",
]

# Element size [m] at the lands of the default mesh: 5 P2 elements across a default 0.25 mm land.
# Half of it (10 across, the default until solver 0.3.0) moves the cycle's FMEP by at most 1.5e-4
# and its other figures by about as much as a uniform refinement or a 1e-9 change of the
# compliance does (benchmarks/bench_section.py --cycle; docs/model.md 3.8.1).
DEFAULT_MESH_SIZE = 50e-6

# What a section model costs (section_cost), measured with build_section and model_from_section
# on the default ring in a fresh process (2-core development machine, CPU time and /usr/bin/time's
# peak memory): 3 827, 13 671 and 52 249 P2 triangles at 25, 12.5 and 6.25 um in
# 0.74, 2.2 and 11.8 s and 0.14, 0.42 and 1.62 GB (0.065 GB of it the imports). Time and memory
# above the imports are fitted on the two finer meshes as powers of the triangles.
_COST_REFERENCE = (52249, 11.8, 1.62e9)  # triangles, seconds, bytes
_COST_IMPORTS = 0.065e9  # bytes
_COST_EXPONENTS = (1.25, 1.09)  # of seconds and of bytes above the imports, in the triangles


def section_triangles(case: Any, mesh_size: float | None = None) -> float:
    """About how many P2 triangles the mesh of a case's section has at ``mesh_size`` [m] (default
    :func:`default_mesh_size`), from its geometry alone
    (:func:`hifi_solver.structure._axisymmetric.triangle_estimate`)."""
    from hifi_solver.structure import _axisymmetric as axi

    profile = ring_profile(case)
    size = default_mesh_size(profile) if mesh_size is None else mesh_size
    return axi.triangle_estimate(profile.boundary(), size, refine=profile.land_boxes(),
                                 levels=_coarsening_levels(profile, size), arc_level=SEAT_LEVEL)  # fmt: skip


def section_cost(case: Any, mesh_size: float | None = None) -> Any:
    """The estimated :class:`hifi_solver.cost.Cost` of a case's section model at ``mesh_size`` [m]
    (default :func:`default_mesh_size`), from the triangles its mesh would have (:func:`section_triangles`)."""
    from hifi_solver.cost import Cost

    size = default_mesh_size(ring_profile(case)) if mesh_size is None else mesh_size
    triangles = section_triangles(case, size)
    reference, seconds, memory = _COST_REFERENCE
    ratio = triangles / reference
    return Cost(seconds * ratio ** _COST_EXPONENTS[0],
                _COST_IMPORTS + (memory - _COST_IMPORTS) * ratio ** _COST_EXPONENTS[1],
                f"a section mesh of about {triangles:.2g} triangles (size {size:g} m)")  # fmt: skip


# The finest mesh reaches this fraction of a land's size (the larger of its width and height)
# beyond the land and its foot (RingProfile.land_boxes).
LAND_BOX_MARGIN = 0.5

# Away from the lands the element size doubles up to this many times.
MAX_COARSENING = 2

# ... but at most this many times on the expander seat, whose chords cut off area: at the default
# mesh, 1.1e-3 of the default section's with the seat on the coarsest level, 3.2e-4 on the first.
SEAT_LEVEL = 1

# Hoop modulus of the slotted web as a fraction of s * E. The slots cut the hoop: what is left
# of the hoop path is bending of the bridges between the slots, a small fraction of the solid's
# stretching stiffness. 1e-2 is our assumption, not a measurement; it hardly matters as long as
# it is far below 1: cutting it to 1e-3 changes K_phi by about 1e-4 (tests/hifi_solver/structure/test_section.py).
WEB_HOOP_FACTOR = 1e-2

# Gauss-Legendre points per piece of the face integrals: the integrand (film hat times P2 trace
# times r) is a cubic on each piece between film nodes and element vertices, exact with 2.
_FACE_GAUSS = np.polynomial.legendre.leggauss(3)


# -- the profile ---------------------------------------------------------------------------


@dataclass(frozen=True)
class InterfaceFace:
    """A straight face carrying a film: its film nodes and the direction of the film opening.

    ``coordinate`` is "z" for a land face (at r = ``position``) or "r" for a flank (at
    z = ``position``); ``nodes`` [m] are the film nodes along it, increasing; ``normal`` is the
    outward normal's sign along r (lands, +1) or z (upper flank +1, lower flank -1).
    """

    name: str
    coordinate: str
    position: float
    nodes: np.ndarray
    normal: float


@dataclass(frozen=True)
class RingProfile:
    """The dimensions of the cross section [m], derived from a case (see the module docstring)."""

    face_radius: float  # land faces, bore/2
    outer_face_radius: float  # body's outer face between and beyond the lands
    groove_bottom_radius: float  # bottom of the inter-land groove = outer side of the web
    inner_radius: float  # inner side
    half_height: float
    upper_land: tuple[float, float]  # (bottom, top) edge z
    lower_land: tuple[float, float]
    seat_radius: float
    chamfer: float
    flank_outer_radius: float  # outer end of the flank overlap

    def boundary(self) -> list[Any]:
        """The outline, counter-clockwise, as Line and Arc segments (material on the left)."""
        from hifi_solver.structure._axisymmetric import Arc, Line

        ri, rw, rf, rb = self.inner_radius, self.groove_bottom_radius, self.outer_face_radius, self.face_radius
        h2, c, a = self.half_height, self.chamfer, self.seat_radius
        (l0, l1), (u0, u1) = self.lower_land, self.upper_land
        outer = [(ri, -h2), (rf - c, -h2), (rf, -h2 + c), (rf, l0), (rb, l0), (rb, l1), (rw, l1), (rw, u0)]
        outer += [(rb, u0), (rb, u1), (rf, u1), (rf, h2 - c), (rf - c, h2), (ri, h2)]
        outer += [(ri, z) for z in sorted((u0, l1), reverse=True) if a < z < h2] + [(ri, a)]
        segments: list[Any] = []
        for start, end in itertools.pairwise(outer):
            if start != end:
                segments.append(Line(start, end))
        cuts = [(ri, a)] + [self._seat_point(z) for z in (u0, l1) if -a < z < a] + [(ri, -a)]
        for start, end in itertools.pairwise(cuts):
            segments.append(Arc((ri, 0.0), start, end, clockwise=True))
        inner = [(ri, -a)] + [(ri, z) for z in sorted((u0, l1), reverse=True) if -h2 < z < -a] + [(ri, -h2)]
        segments += [Line(s, e) for s, e in itertools.pairwise(inner)]
        return segments

    def interfaces(self) -> list[Any]:
        """The web's material boundaries: the lines z = lower land top and z = upper land bottom."""
        from hifi_solver.structure._axisymmetric import Line

        return [
            Line(self._seat_point(z), (self.groove_bottom_radius, z)) for z in (self.lower_land[1], self.upper_land[0])
        ]

    def _seat_point(self, z: float) -> tuple[float, float]:
        """The inner boundary's point at height z: on the seat for |z| < seat radius."""
        a = self.seat_radius
        return (self.inner_radius + math.sqrt(a * a - z * z), z) if abs(z) < a else (self.inner_radius, z)

    def land_boxes(self) -> list[tuple[float, float, float, float]]:
        """Boxes (r_lo, z_lo, r_hi, z_hi) [m] around each land and its foot, where the mesh is finest:
        LAND_BOX_MARGIN of the larger of the land's width and height beyond the land on each side."""
        boxes = []
        for bottom, top in (self.lower_land, self.upper_land):
            margin = LAND_BOX_MARGIN * max(top - bottom, self.face_radius - self.outer_face_radius)
            boxes.append((self.outer_face_radius - margin, bottom - margin, self.face_radius, top + margin))
        return boxes

    def in_web(self, r: np.ndarray, z: np.ndarray) -> np.ndarray:
        """True where (r, z) [m] lies in the web (the drain slot region)."""
        return (r < self.groove_bottom_radius) & (z > self.lower_land[1]) & (z < self.upper_land[0])

    def smallest_feature(self, *, near_lands: bool) -> tuple[str, float]:
        """The smallest dimension a mesh must resolve [m], with its name: at the lands or elsewhere."""
        features = {
            "upper land width": self.upper_land[1] - self.upper_land[0],
            "lower land width": self.lower_land[1] - self.lower_land[0],
            "land height": self.face_radius - self.outer_face_radius,
        }
        if not near_lands:
            features = {
                "gap between the lands": self.upper_land[0] - self.lower_land[1],
                "web behind the seat": self.groove_bottom_radius - self.inner_radius - self.seat_radius,
            }
        name = min(features, key=features.get)
        return name, features[name]


def ring_profile(case: Any) -> RingProfile:
    """The cross-section dimensions of a case's ring (its fields are validated by the case)."""
    ring = case.ring
    rb = case.engine.bore / 2
    flank_outer = rb - case.groove.flank_overlap_reduction
    flat_end = rb - ring.land_height - ring.chamfer
    if flank_outer > flat_end:
        raise ValueError(
            f"groove.flank_overlap_reduction = {case.groove.flank_overlap_reduction!r} is not allowed: the flank "
            f"overlap would reach past the ring's flat side (r = {flat_end:g} m); it must be at least "
            f"ring.land_height + ring.chamfer = {ring.land_height + ring.chamfer:g} m"
        )

    def land(name: str, width: float) -> tuple[float, float]:
        centre = ring.land_centre(name)
        return (centre - width / 2, centre + width / 2)

    return RingProfile(
        face_radius=rb,
        outer_face_radius=rb - ring.land_height,
        groove_bottom_radius=rb - ring.inter_land_depth,
        inner_radius=rb - ring.radial_width,
        half_height=ring.height / 2,
        upper_land=land("upper", ring.land_width_upper),
        lower_land=land("lower", ring.land_width_lower),
        seat_radius=ring.expander_seat_radius,
        chamfer=ring.chamfer,
        flank_outer_radius=flank_outer,
    )


def default_mesh_size(profile: RingProfile) -> float:
    """The element size [m] at the lands when none is given: DEFAULT_MESH_SIZE, or half the
    profile's smallest feature where that is smaller (two elements across it, the least a mesh
    may have), so that a ring with a land narrower than 0.1 mm still has a section model."""
    return min(DEFAULT_MESH_SIZE, _smallest_feature(profile)[1] / 2)


def _smallest_feature(profile: RingProfile) -> tuple[str, float]:
    """The smallest dimension of the profile anywhere [m], with its name."""
    return min(profile.smallest_feature(near_lands=True), profile.smallest_feature(near_lands=False),
               key=lambda feature: feature[1])  # fmt: skip


# The film faces, in the SectionModel's node order.
FACE_NAMES = ("upper_land", "lower_land", "upper_flank", "lower_flank")


def interface_faces(profile: RingProfile, land_nodes: int, flank_nodes: int) -> tuple[InterfaceFace, ...]:
    """The four film faces in the SectionModel's node order: upper land, lower land, upper flank, lower flank."""
    flank = np.linspace(profile.inner_radius, profile.flank_outer_radius, flank_nodes)
    return (
        InterfaceFace("upper_land", "z", profile.face_radius, np.linspace(*profile.upper_land, land_nodes), 1.0),
        InterfaceFace("lower_land", "z", profile.face_radius, np.linspace(*profile.lower_land, land_nodes), 1.0),
        InterfaceFace("upper_flank", "r", profile.half_height, flank, 1.0),
        InterfaceFace("lower_flank", "r", -profile.half_height, flank, -1.0),
    )


# -- the finite element model of one section -------------------------------------------------


@dataclass(frozen=True, eq=False)
class SectionFE:
    """The meshed section: FE model, centroid and the rigid-mode functionals (per radian).

    ``rigid_rows`` (3, n_dofs): rows r . u giving int rho (mode . u) r dA for the modes radial
    translation, axial translation and rotation about the centroid (in the phi sense); for the
    modes themselves these are the generalised masses ``rigid_masses`` (3,) [kg per radian,
    kg m^2 per radian]. ``faces``: the film faces; ``face_trace`` (n_dofs, n_nodes) and
    ``face_moments`` (n_nodes,) define the loads (see :func:`_face_trace`); ``constrained``: the
    factorised stiffness bordered by the three rigid-mode constraints.
    """

    fe: Any
    profile: RingProfile | None
    face_radius: float
    centroid: tuple[float, float]
    rigid_rows: np.ndarray
    rigid_masses: np.ndarray
    faces: tuple[InterfaceFace, ...]
    face_trace: Any
    face_moments: np.ndarray
    constrained: Any

    @functools.cached_property
    def mesh_morph(self) -> Any:
        """The mesh ready to move onto other profiles of the outline it was made for
        (hifi_solver.structure._axisymmetric.MeshMorph): the sections :func:`build_section` moves
        from this one as their ``reference``, one per field of a tangent, share its work."""
        from hifi_solver.structure import _axisymmetric as axi

        if self.profile is None:
            raise ValueError("a section without its profile cannot be moved onto another profile")
        mesh = self.fe.mesh
        return axi.MeshMorph.of(mesh.p, mesh.t, [*self.profile.boundary(), *self.profile.interfaces()])

    def solve_free(self, loads: np.ndarray) -> np.ndarray:
        """Displacements (n_dofs, k) under loads (n_dofs, k) [N per radian] with the rigid means held at zero.

        The reactions of the three constraints are body forces distributed like rigid-body
        inertia (density times the mode), so a load with a net force or moment is balanced the
        way the ring's own inertia and the expander would balance it, never by the hoop.
        """
        return self.constrained.solve(loads)[0]

    def vertex_displacement(self, u: np.ndarray) -> np.ndarray:
        """(u_r, u_z) [m] at the mesh vertices, shape (2, n_vertices), from a DOF vector."""
        return u[self.fe.basis.nodal_dofs]


# A solve by a reference's factors (_Constrained) corrects until the last correction is below
# REFERENCE_TOLERANCE of the solution, the error of the iterate before it: each correction
# multiplies the error by P_0^-1 (P - P_0), which at a step of 1e-5 of a field took the error from
# 1e-5 to 1e-7 then 1e-10 on most designs (the round-off floor is 1e-10), but shrank it 5-fold a
# correction where a land edge nears the seat, so that a fixed two corrections left 8 % of the
# section's change there. A reference whose corrections do not get there in MAX_CORRECTIONS is
# refused (a section too far from it, ~1e-1 a correction at 5 % of a land width).
REFERENCE_TOLERANCE = 1e-9
MAX_CORRECTIONS = 8
# _Constrained.inverse_block's energy estimate corrects until its error, relative to the change of
# the section, is estimated below this: 3e-5, near the section forward difference's own first-order
# error at SECTION_RELATIVE_STEP (~1e-5, hifi_solver.dynamics.tangent), which it is there for, and below
# the round-off of refactorising the moved section that the tests compare it with (up to ~8e-5
# of the change near the seat).
ENERGY_TOLERANCE = 3e-5


class _Constrained:
    """The system K u + B^T lam = f, B u = g (B: the rigid-mode rows), by one sparse Cholesky-like factorisation.

    K is singular only in the axial translation m_z (u_z = 1), so K with one u_z DOF pinned, P, is
    symmetric positive definite: SuperLU factorises it in symmetric mode without pivoting, with a
    minimum degree ordering of its pattern, which fills half as much as the unsymmetric factorisation
    of the bordered matrix [[K, B^T], [B, 0]] and takes a third of its time. Writing u = v + alpha m_z
    with v zero at the pinned DOF j, the rows of K other than j give v = P^-1 Z (f - B^T lam) (Z: row
    j set to zero), and row j is the solvability condition b . lam = m_z . f with b = B m_z (m_z^T K = 0).
    With B u = g this leaves a 4 x 4 system in (lam, alpha) per right-hand side.

    With a ``reference`` (the system of a section on the same mesh topology and pinned DOF, a small
    move away) P is not factorised: P^-1 r is the reference's P_0^-1 r plus one correction
    P_0^-1 (r - P P_0^-1 r), whose error is (P_0^-1 (P - P_0))^2 P^-1 r, second order in their
    difference, corrected again until the last correction is below REFERENCE_TOLERANCE (the
    border's columns B^T, and any load a caller solves); the land compliance's block takes
    :meth:`inverse_block`'s energy estimate instead.
    """

    def __init__(self, stiffness: Any, rows: np.ndarray, axial: np.ndarray, pinned: int,
                 reference: _Constrained | None = None) -> None:  # fmt: skip
        from scipy import sparse
        from scipy.sparse.linalg import splu

        n = stiffness.shape[0]
        pinned_matrix = sparse.csc_matrix(stiffness, copy=True)  # row and column ``pinned`` cleared but the diagonal
        entry_column = np.repeat(np.arange(n), np.diff(pinned_matrix.indptr))
        entry_row = pinned_matrix.indices
        pinned_matrix.data[((entry_row == pinned) | (entry_column == pinned)) & (entry_row != entry_column)] = 0.0
        pinned_matrix.eliminate_zeros()
        if reference is None:
            self.lu = splu(pinned_matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                           options={"SymmetricMode": True})  # fmt: skip
        elif reference.reference is not None:
            raise ValueError("reference: a system solved by another's factors is not allowed as a reference: expected "
                             "a section with a factorisation of its own")  # fmt: skip
        elif reference.n != n or reference.pinned != pinned:
            raise ValueError(f"reference: a system of {reference.n} DOFs pinned at {reference.pinned} is not allowed "
                             f"for one of {n} pinned at {pinned}: expected the same mesh topology")  # fmt: skip
        self.reference, self.matrix, self.stiffness = reference, pinned_matrix, stiffness
        self.n, self.k, self.pinned = n, rows.shape[0], pinned
        # (u, lam) of the unit loads of the DOFs of :meth:`inverse_block`, for the systems that
        # take this one as their reference: the faces' unit loads are the same for all of them.
        self._unit_solutions: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        self.rows, self.axial = rows, axial
        with one_thread():  # as in solve(): the bits must not depend on the thread count
            # With a reference, ``contraction`` is the largest ratio of successive corrections of
            # the border's solve: the size of P_0^-1 (P - P_0) as the corrections see it, from
            # this solve alone, so that inverse_block's corrections do not depend on other solves.
            self.border, self.contraction = self._pinned_solve(rows.T)  # P^-1 Z B^T, (n, k)
        b = rows @ axial
        self.schur = np.block([[-rows @ self.border, b[:, None]], [b[None, :], np.zeros((1, 1))]])

    def _pinned_solve(self, rhs: np.ndarray) -> tuple[np.ndarray, float]:
        """(P^-1 Z rhs, the largest ratio of successive corrections: 0 without a reference)."""
        rhs = np.array(rhs, dtype=float, order="F")
        rhs[self.pinned] = 0.0
        if self.reference is None:
            return self.lu.solve(rhs), 0.0
        solution = self.reference.lu.solve(rhs)
        previous, contraction = math.nan, 0.0
        for _ in range(MAX_CORRECTIONS):
            correction = self.reference.lu.solve(np.asfortranarray(rhs - self.matrix @ solution))
            solution += correction
            last = np.max(np.abs(correction)) / max(np.max(np.abs(solution)), 1e-300)
            if previous > 0:  # the first correction is the change itself, the next ones its errors
                contraction = max(contraction, last / previous)
            previous = last
            if last <= REFERENCE_TOLERANCE:
                return solution, contraction
        raise ValueError(f"reference: its factors do not solve this section (the last of {MAX_CORRECTIONS} corrections "
                         f"{last:.2g} of the solution, allowed {REFERENCE_TOLERANCE:g}): expected a section a small "
                         "step away")  # fmt: skip

    def inverse_block(self, dofs: np.ndarray, corrections: int | None = None) -> np.ndarray:
        """(A^-1)_DD (d, d): the displacements at the DOFs ``dofs`` (d,) under unit loads R at them,
        the rigid means held at zero (A = [[K, B^T], [B, 0]], symmetric).

        With a reference, not by solves to REFERENCE_TOLERANCE: from the reference's solutions x_0
        of R, j corrections x_j = x_{j-1} + d_j, d_j = -A_0^-1 (A - A_0) d_{j-1} (d_0 = x_0), and
        the energy estimate R^T x_j + x_j^T R - x_j^T A x_j, whose error is (x - x_j)^T A (x - x_j)
        exactly (A symmetric, not definite: the error's sign is not known), quadratic in x_j's
        error, so ~ c^(4j) with c the corrections' contraction (``contraction``, the border's: ~1e-2
        a step of 1e-5 of a field away, up to 0.47 where a land edge nears the seat). j is the least
        with 0.1 c^(4j) below ENERGY_TOLERANCE, or ``corrections`` (>= 1): a bound fitted to the
        errors measured near the seat (land spacing, c = 0.47: 3.2e-3 and 8e-5 of the change for
        j = 1 and 2 against 5e-3 and 2.5e-4; from j = 3 the round-off of refactorising, 1.7e-5,
        that the comparison carries; tests/hifi_solver/structure/test_section.py prints them), elsewhere at that
        round-off from j = 1. So one solve on most designs and three near the seat, where solving
        the moved section's loads to REFERENCE_TOLERANCE took two to eight.
        """
        if self.reference is None:
            return self._unit_loads_solved(dofs)[0][dofs]
        if corrections is not None and not (isinstance(corrections, int) and 1 <= corrections <= MAX_CORRECTIONS):
            raise ValueError(
                f"corrections = {corrections!r} is not allowed: expected an integer in [1, {MAX_CORRECTIONS}]"
            )
        if corrections is None:
            corrections = 1
            while 0.1 * self.contraction ** (4 * corrections) > ENERGY_TOLERANCE and corrections < MAX_CORRECTIONS:
                corrections += 1
        u, lam = (np.array(x) for x in self.reference._unit_loads_solved(dofs))
        d_u, d_lam = u.copy(), lam.copy()
        d_stiffness = self.stiffness - self.reference.stiffness
        d_rows = self.rows - self.reference.rows
        with one_thread():
            for _ in range(corrections):
                d_u, d_lam = self.reference.solve(d_stiffness @ d_u + d_rows.T @ d_lam, d_rows @ d_u)
                d_u, d_lam = -d_u, -d_lam
                u += d_u
                lam += d_lam
            constrained = self.rows @ u
            energy = u.T @ (self.stiffness @ u) + constrained.T @ lam + lam.T @ constrained
            block = u[dofs] + u[dofs].T - energy
        return 0.5 * (block + block.T)

    def _unit_loads_solved(self, dofs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u (n, d), lam (k, d)) of unit loads at ``dofs``, rigid means zero; kept by ``dofs``."""
        key = np.ascontiguousarray(dofs, dtype=np.int64).tobytes()
        if key not in self._unit_solutions:
            loads = np.zeros((self.n, len(dofs)))
            loads[dofs, np.arange(len(dofs))] = 1.0
            self._unit_solutions[key] = self.solve(loads)
        return self._unit_solutions[key]

    def solve(self, loads: np.ndarray, means: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(u, lam) for loads f (n,) or (n, m) and imposed rows B u = means (k,) or (k, m), default 0."""
        # One BLAS thread: SuperLU's many-column solve and the products below call BLAS, whose
        # threads on a busy machine (other solver processes) run many times slower, and whose
        # thread count would otherwise change the last bits of the result.
        f = np.asarray(loads, dtype=float).reshape(self.n, -1)
        g = np.zeros((self.k, f.shape[1])) if means is None else np.asarray(means, dtype=float).reshape(self.k, -1)
        with one_thread():
            loaded = self._pinned_solve(f)[0] if f.any() else np.zeros_like(f)  # P^-1 Z f (none for no load)
            small = np.linalg.solve(self.schur, np.vstack((g - self.rows @ loaded, self.axial @ f)))
            lam, alpha = small[: self.k], small[self.k :]
            u = loaded - self.border @ lam + self.axial[:, None] * alpha
        return u.reshape(np.shape(loads)), lam.reshape((self.k, *np.shape(loads)[1:]))


def _coarsening_levels(profile: RingProfile, mesh_size: float) -> int:
    """How often the mesh doubles its size away from the lands: up to MAX_COARSENING, as far as the
    other features (the gap between the lands, the web behind the seat) keep two elements across."""
    _, elsewhere = profile.smallest_feature(near_lands=False)
    return max(0, min(MAX_COARSENING, math.floor(math.log2(elsewhere / 2 / mesh_size))))


def build_section(
    case: Any,
    *,
    mesh_size: float | None = None,
    hoop_factor: float = WEB_HOOP_FACTOR,
    refinements: int = 0,
    mesh_of: Any = None,
    reference: SectionFE | None = None,
) -> SectionFE:
    """Mesh and assemble the cross section of a case's ring (see the module docstring).

    ``mesh_size`` [m]: the element size at the lands (up to 2^MAX_COARSENING times larger away
    from them), default :func:`default_mesh_size`; at least two elements must fit across every
    feature. ``hoop_factor`` [-]: the slotted web's hoop modulus over s * E.
    ``refinements``: uniform refinements of that mesh, each halving every element, for
    convergence studies on one fixed discrete geometry (the seat keeps the first mesh's chords).
    ``mesh_of``: another case whose ring's mesh (its size and refinements as given) is moved onto
    this case's profile (:func:`hifi_solver.structure._axisymmetric.morph_mesh`) instead of a mesh of its
    own: the sections of neighbouring designs on one mesh, smooth in the design where a new mesh
    each would jump by its discretisation error (:func:`section_model_derivative`).
    ``reference``: a section built by this function (without ``mesh_of``), whose mesh is moved
    onto this case's profile as ``mesh_of`` would, and whose factorised stiffness solves this one's
    to first order in their difference (:class:`_Constrained`'s ``reference``): for sections a small
    step of a field away, whose change is then exact to first order (hifi_solver.dynamics.tangent), for a
    solve where a factorisation of their own would cost more than the whole rest of the section.
    Raises ValueError, before meshing, for sizes the profile cannot be meshed with.
    """
    if reference is not None:
        if mesh_of is not None or reference.profile is None:
            raise ValueError("reference is not allowed with mesh_of, or from a section without its profile")
        return _moved_section(case, reference, hoop_factor)
    profile = ring_profile(case)
    source = profile if mesh_of is None else ring_profile(mesh_of)
    name, smallest = _smallest_feature(source)
    if mesh_size is None:
        mesh_size = default_mesh_size(source)
    # 1e-9: a land of exactly twice the mesh size, computed from its edges, is admitted
    if not (isinstance(mesh_size, (int, float)) and 0 < mesh_size <= smallest / 2 * (1 + 1e-9)):
        raise ValueError(
            f"mesh_size = {mesh_size!r} is not allowed: expected > 0 m and at most half the {name} ({smallest / 2:g} m)"
        )
    levels = _coarsening_levels(source, mesh_size)
    if not (isinstance(refinements, int) and 0 <= refinements <= 4):
        raise ValueError(f"refinements = {refinements!r} is not allowed: expected an integer in [0, 4]")
    if not 0 < hoop_factor <= 1:
        raise ValueError(f"hoop_factor = {hoop_factor!r} is not allowed: expected in (0, 1]")
    from hifi_solver.structure import _axisymmetric as axi

    nodes, triangles = axi.mesh_profile(source.boundary(), source.interfaces(), mesh_size,
                                        refine=source.land_boxes(), levels=levels, arc_level=SEAT_LEVEL)  # fmt: skip
    if refinements:
        nodes, triangles = axi.refine_mesh(nodes, triangles, refinements)
    if mesh_of is not None:
        nodes = axi.morph_mesh(nodes, triangles, [*source.boundary(), *source.interfaces()],
                               [*profile.boundary(), *profile.interfaces()])  # fmt: skip
    return _section_on(case, profile, nodes, triangles, hoop_factor)


def _section_on(case: Any, profile: RingProfile, nodes: np.ndarray, triangles: np.ndarray, hoop_factor: float,
                reference: Any = None) -> SectionFE:  # fmt: skip
    """:func:`build_section`'s section of ``case`` (its ``profile``) on the mesh of ``nodes`` (2, n)
    [m] and ``triangles`` (3, m), its stiffness solved by ``reference``'s factors if given."""
    from hifi_solver.structure import _axisymmetric as axi

    ring = case.ring
    steel = axi.isotropic(ring.elastic_modulus, ring.poisson_ratio, ring.density)
    materials = [steel]
    centroids = nodes[:, triangles].mean(axis=1)
    material = np.zeros(triangles.shape[1], dtype=int)
    if ring.web_solid_fraction < 1.0:
        web = axi.slotted_web(
            ring.elastic_modulus, ring.poisson_ratio, ring.density, ring.web_solid_fraction, hoop_factor
        )
        materials.append(web)
        material[profile.in_web(*centroids)] = 1
    fe = axi.build_fe(nodes, triangles, materials, material)
    faces = interface_faces(profile, case.numerics.land_nodes, case.numerics.flank_nodes)
    return assemble_section(fe, faces, face_radius=profile.face_radius, profile=profile, reference=reference)


def _moved_section(case: Any, reference: SectionFE, hoop_factor: float) -> SectionFE:
    """:func:`build_section` with ``reference``: its mesh moved onto the case's profile, its factors reused."""
    profile = ring_profile(case)
    nodes = reference.mesh_morph.onto([*profile.boundary(), *profile.interfaces()])
    return _section_on(case, profile, nodes, reference.fe.mesh.t, hoop_factor, reference.constrained)


def assemble_section(
    fe: Any,
    faces: tuple[InterfaceFace, ...] = (),
    *,
    face_radius: float,
    profile: RingProfile | None = None,
    reference: _Constrained | None = None,
) -> SectionFE:
    """Centroid, rigid-mode functionals and face traces of an assembled FE model (any profile).

    ``face_radius`` [m]: the radius at which per-length quantities are taken (bore/2 for a ring);
    ``reference``: the constrained stiffness of a section on the same mesh topology, whose factors
    solve this one's to first order in their difference (:class:`_Constrained`).
    """
    mass = fe.integrate(lambda r, z: np.ones_like(r))
    rc = fe.integrate(lambda r, z: r) / mass
    zc = fe.integrate(lambda r, z: z) / mass
    modes = (
        (lambda r, z: np.ones_like(r), lambda r, z: np.zeros_like(r)),
        (lambda r, z: np.zeros_like(r), lambda r, z: np.ones_like(r)),
        (lambda r, z: -(z - zc), lambda r, z: r - rc),
    )
    rows = np.array([fe.load(fr, fz) for fr, fz in modes])
    masses = np.array([rows[k] @ fe.interpolate(*modes[k]) for k in range(3)])
    trace, moments = _face_trace(fe, faces, (rc, zc)) if faces else (None, np.zeros(0))
    axial = fe.interpolate(*modes[1])
    constrained = _Constrained(fe.stiffness, rows, axial, pinned=int(fe.basis.nodal_dofs[1, 0]), reference=reference)
    return SectionFE(fe, profile, face_radius, (rc, zc), rows, masses, faces, trace, moments, constrained)


def _face_trace(fe: Any, faces: tuple[InterfaceFace, ...], centroid: tuple[float, float]) -> tuple[Any, np.ndarray]:
    """The matrix S (n_dofs, n_nodes), S[a, j] = int phi_j (opening of shape a) r ds, and the twist arms.

    phi_j are the film grid's hat functions; the opening of a displacement is its component
    along the face's inward normal. For film pressures p at the nodes the FE load vector is
    S @ p [N per radian] and S.T @ u are the hat-weighted openings.
    """
    from scipy import sparse

    mesh, basis = fe.mesh, fe.basis
    facets = mesh.boundary_facets()
    ends = mesh.p[:, mesh.facets[:, facets]]  # (2, 2, n_boundary_facets)
    rows, cols, vals, arms = [], [], [], []
    offset = 0
    gauss_x, gauss_w = _FACE_GAUSS
    for face in faces:
        along, across = (1, 0) if face.coordinate == "z" else (0, 1)
        tol = 1e-9 * abs(face.position)
        on = np.all(np.abs(ends[across] - face.position) < tol, axis=0)
        s_ends = ends[along][:, on]  # (2, k)
        lo, hi = s_ends.min(axis=0), s_ends.max(axis=0)
        keep = (hi > face.nodes[0]) & (lo < face.nodes[-1])
        face_facets = facets[on][keep]
        lo, hi, s_a = lo[keep], hi[keep], s_ends[0][keep]
        order = np.argsort(lo)
        face_facets, lo, hi, s_a = face_facets[order], lo[order], hi[order], s_a[order]
        if len(face_facets) == 0 or lo[0] > face.nodes[0] + tol or hi[-1] < face.nodes[-1] - tol:
            raise RuntimeError(f"the mesh does not cover the {face.name} face")
        breaks = np.unique(np.concatenate((face.nodes, lo, hi)))
        breaks = breaks[(breaks >= face.nodes[0]) & (breaks <= face.nodes[-1])]
        left, right = breaks[:-1], breaks[1:]
        s = ((left + right)[:, None] + (right - left)[:, None] * gauss_x[None, :]) / 2
        weight = ((right - left)[:, None] / 2 * gauss_w[None, :]).ravel()
        s = s.ravel()
        which = np.clip(np.searchsorted(lo, s, side="right") - 1, 0, len(lo) - 1)
        t = (s - s_a[which]) / np.where(s_a[which] == lo[which], hi[which] - lo[which], lo[which] - hi[which])
        shapes = np.array([(1 - t) * (1 - 2 * t), t * (2 * t - 1), 4 * t * (1 - t)])
        component = 0 if face.coordinate == "z" else 1
        vertex = mesh.facets[:, face_facets[which]]
        dofs = np.array([basis.nodal_dofs[component, vertex[0]], basis.nodal_dofs[component, vertex[1]]])
        dofs = np.vstack((dofs, basis.facet_dofs[component, face_facets[which]]))
        spacing = face.nodes[1] - face.nodes[0]
        j = np.clip(((s - face.nodes[0]) // spacing).astype(int), 0, len(face.nodes) - 2)
        xi = (s - face.nodes[j]) / spacing
        radius = np.full_like(s, face.position) if face.coordinate == "z" else s
        opening = -face.normal * weight * radius
        for hat, node in ((1 - xi, j), (xi, j + 1)):
            for k in range(3):
                rows.append(dofs[k])
                cols.append(node + offset)
                vals.append(opening * hat * shapes[k])
        if face.coordinate == "z":
            arms.append(face.nodes - centroid[1])
        else:
            arms.append(-face.normal * (face.nodes - centroid[0]))
        offset += len(face.nodes)
    trace = sparse.csc_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(basis.N, offset)
    )
    return trace, np.concatenate(arms)


def rigid_mode_stiffness(section: SectionFE, mode: int) -> float:
    """Stiffness of one rigid mode under its own inertia-like load, the section free in its plane.

    mode 0: radial translation [N/m per m], mode 2: twist about the centroid K_phi
    [N m/m per rad]; per unit bore circumference. The load is rho * mode (zero net force for
    the twist, the centroid being the centre of mass) and the response is its mass-weighted
    mean, work-conjugate to the load. Only the mean axial displacement is held (the one
    zero-energy mode). Mode 1 (axial translation) has no stiffness and is refused.
    """
    if mode not in (0, 2):
        raise ValueError(f"mode = {mode!r} is not allowed: expected 0 (radial) or 2 (twist)")
    other = 2 - mode
    # Impose the mode's mean (B_mode u = 1) and free the other in-plane mode by cancelling its
    # multiplier; what is left, -lam_mode * rows[mode], is the load that produced it.
    zero = np.zeros(section.fe.basis.N)
    _, lam_mode = section.constrained.solve(zero, np.eye(3)[mode])
    _, lam_other = section.constrained.solve(zero, np.eye(3)[other])
    lam = lam_mode - lam_mode[other] / lam_other[other] * lam_other
    return float(-lam[mode] * section.rigid_masses[mode] ** 2 / section.face_radius)


def default_loads(section: SectionFE, expander_load: float) -> np.ndarray:
    """FE load vector [N per radian] of the ring at rest on the liner: R_t [N/m] in, R_t out.

    The expander pushes with R_t per unit bore circumference on the seat, with the pressure
    p0 cos(theta) of a cylinder in a conforming groove (theta from the radial direction, so the
    seat's ends are not pried apart); the two lands carry R_t / 2 each as uniform film
    pressures. Net radial force zero.
    """
    if section.profile is None or not expander_load > 0:
        raise ValueError(f"expander_load = {expander_load!r} is not allowed: expected > 0 N/m on a ring section")
    from hifi_solver.structure import _axisymmetric as axi

    profile, fe = section.profile, section.fe
    mesh = fe.mesh
    facets = mesh.boundary_facets()
    ends = mesh.p[:, mesh.facets[:, facets]]
    distance = np.hypot(ends[0] - profile.inner_radius, ends[1])
    on_seat = np.all(np.abs(distance - profile.seat_radius) < 1e-9 * profile.seat_radius, axis=0)

    def contact(r, z, nr, nz):
        cosine = np.clip((r - profile.inner_radius) / profile.seat_radius, 0.0, 1.0)
        return -cosine * nr, -cosine * nz  # pressure into the material, along the inward normal

    seat = axi.traction_load(fe, facets[on_seat], contact)
    radial = fe.interpolate(lambda r, z: np.ones_like(r), lambda r, z: np.zeros_like(r))
    seat *= expander_load / (radial @ seat / section.face_radius)
    pressure = np.zeros(section.face_trace.shape[1])
    start = 0
    for face in section.faces:
        if face.coordinate == "z":
            width = face.nodes[-1] - face.nodes[0]
            pressure[start : start + len(face.nodes)] = expander_load / 2 / width
        start += len(face.nodes)
    return seat + section.face_trace @ pressure


def face_openings(section: SectionFE, u: np.ndarray) -> np.ndarray:
    """Film openings [m] at every face node (hat-weighted means), node order of the SectionModel."""
    return np.asarray(section.face_trace.T @ u).ravel() / _hat_masses(section)


# -- the model the cycle solver uses ---------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SectionModel:
    """The ring's structural model, per unit bore circumference (see the module docstring for its use).

    Scalars: ``area`` [m^2] (geometric, of the profile), ``centroid_radius`` and
    ``centroid_axial`` [m] (centre of mass of the section, density- and r-weighted; axial above
    mid-height; the cycle solver's zeta is measured from it), ``mass_per_length`` [kg/m],
    ``polar_inertia_per_length`` [kg m] about the centroid, ``twist_stiffness`` K_phi
    [N m/m per rad] (applied couple, section free to deform in its plane), ``mesh_size`` [m].

    Film nodes, in this order along every node array: upper land (``land_upper_z``, increasing
    z), lower land (``land_lower_z``), upper flank and lower flank (both at ``flank_radius``,
    increasing r); all positions [m], axial ones above mid-height. Node arrays (n,):
    ``node_weights`` [m] (f = weights * p gives the nodal loads per unit bore circumference;
    w_j = int phi_j r ds / (bore/2): the trapezoid weights on lands, on flanks the trapezoid
    weights times r_j / (bore/2), with the two end nodes' r_j a third of the spacing further
    onto the flank), ``twist_arm`` [m] (film opening per unit twist = moment about the centroid
    per unit load: zeta on lands, -(r - r_c) on the upper flank, r - r_c on the lower).
    ``compliance`` (n_land, n_land) [m per N/m], over the land nodes (upper then lower; the
    cycle solver takes the flank faces rigid): C[i, j] is the opening at node i (mean of the
    opening over node i's hat function) under a unit load [N/m] at node j (spread as node j's hat
    function); symmetric, local deformation only.
    """

    mesh_size: float
    area: float
    centroid_radius: float
    centroid_axial: float
    mass_per_length: float
    polar_inertia_per_length: float
    twist_stiffness: float
    land_upper_z: np.ndarray
    land_lower_z: np.ndarray
    flank_radius: np.ndarray
    node_weights: np.ndarray
    twist_arm: np.ndarray
    compliance: np.ndarray

    def __post_init__(self) -> None:
        # Shared between the cycle solver's threads and steps, and cached: never to be edited.
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                frozen = np.array(value, dtype=float)
                frozen.setflags(write=False)
                object.__setattr__(self, f.name, frozen)

    def block(self, name: str) -> slice:
        """Index range of "upper_land", "lower_land", "upper_flank" or "lower_flank" in the node arrays."""
        sizes = {
            "upper_land": len(self.land_upper_z),
            "lower_land": len(self.land_lower_z),
            "upper_flank": len(self.flank_radius),
            "lower_flank": len(self.flank_radius),
        }
        if name not in sizes:
            raise ValueError(f"name = {name!r} is not allowed: expected one of {', '.join(sizes)}")
        start = 0
        for key, size in sizes.items():
            if key == name:
                return slice(start, start + size)
            start += size
        raise AssertionError("unreachable")

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> SectionModel:
        values = {}
        for f in dataclasses.fields(cls):
            value = arrays[f.name]
            values[f.name] = float(value) if value.ndim == 0 else value
        return cls(**values)


def model_from_section(section: SectionFE, mesh_size: float) -> SectionModel:
    """Compute a SectionModel from an assembled section (the work behind :func:`section_model`)."""
    fe = section.fe
    rb = section.face_radius
    hat_masses = _hat_masses(section)
    # A unit load [N/m] at node j is the pressure phi_j / w_j with w_j = int phi_j r ds / rb.
    weights = hat_masses / rb
    compliance = face_compliance(section, ("upper_land", "lower_land"))
    faces = {face.name: face for face in section.faces}
    return SectionModel(
        mesh_size=float(mesh_size),
        area=fe.integrate(lambda r, z: 1.0 / r, weight_density=False),
        centroid_radius=section.centroid[0],
        centroid_axial=section.centroid[1],
        mass_per_length=float(section.rigid_masses[0] / rb),
        polar_inertia_per_length=float(section.rigid_masses[2] / rb),
        twist_stiffness=rigid_mode_stiffness(section, 2),
        land_upper_z=faces["upper_land"].nodes,
        land_lower_z=faces["lower_land"].nodes,
        flank_radius=faces["upper_flank"].nodes,
        node_weights=weights,
        twist_arm=section.face_moments,
        compliance=np.asarray(compliance),
    )


def face_compliance(section: SectionFE, names: Sequence[str] = FACE_NAMES) -> np.ndarray:
    """The compliance [m per N/m] among the film nodes of the named faces, in the order given.

    C[i, j] is the opening at node i (the mean over its hat function) under a unit load [N/m] at
    node j (spread as its hat), the rigid means held at zero (see :class:`SectionModel`, whose
    ``compliance`` is that of the two lands; the flanks' blocks are here for whoever needs them,
    the cycle solver taking the flank faces rigid). The loads act only through the FE DOFs on
    the faces (on a land, the normal component of its P2 nodes: 21 at the default mesh, for 81
    film nodes), so S^T K^-1 S = S_D^T (K^-1)_DD S_D needs one solve per face DOF, not one per
    film node (a section moved from a reference takes (K^-1)_DD from the reference's solutions
    by :meth:`_Constrained.inverse_block`'s energy estimate).
    """
    offsets = np.cumsum([0] + [len(face.nodes) for face in section.faces])
    index = {face.name: k for k, face in enumerate(section.faces)}
    unknown = [name for name in names if name not in index]
    if unknown or not names:
        raise ValueError(f"names = {tuple(names)!r} is not allowed: expected faces among {', '.join(index)}")
    columns = np.concatenate([np.arange(offsets[index[name]], offsets[index[name] + 1]) for name in names])
    hat_masses = _hat_masses(section)[columns]
    trace = section.face_trace[:, columns].tocsc()
    face_dofs = np.unique(trace.indices)
    inverse = section.constrained.inverse_block(face_dofs)  # (K^-1)_DD under the rigid-mean constraints
    face_trace = trace[face_dofs].toarray()
    return section.face_radius * (face_trace.T @ inverse @ face_trace) / np.outer(hat_masses, hat_masses)


def _hat_masses(section: SectionFE) -> np.ndarray:
    """int phi_j r ds [m^2] of every film node's hat function (n_nodes,), SectionModel's node order:
    the openings S^T u of a unit opening on every face."""
    return np.asarray(section.face_trace.T @ _unit_opening(section)).ravel()


def _unit_opening(section: SectionFE) -> np.ndarray:
    """A DOF vector whose opening is 1 on every face: u_r = -1 on lands, u_z = -normal on flanks.

    Lands and flanks meet no common vertex, so one vector serves all faces: u_r = -1 and
    u_z = -sign(z) (the flanks are at z = +-half height).
    """
    return section.fe.interpolate(lambda r, z: -np.ones_like(r), lambda r, z: -np.sign(z))


def check_model_fits(case: Any, model: Any) -> None:
    """Raise ValueError unless ``model`` is a SectionModel on the case's film grids: the same land
    and flank node positions (1e-9 relative: both are linspaces of the same edges, equal to
    round-off) and arrays of their sizes. A model of another ring or node count would be read
    node for node against the wrong film."""
    if not isinstance(model, SectionModel):
        raise ValueError(
            f"section = {type(model).__name__} is not allowed: expected a SectionModel (hifi_solver.structure.section)"
        )
    faces = interface_faces(ring_profile(case), case.numerics.land_nodes, case.numerics.flank_nodes)
    for face, nodes in zip(faces, (model.land_upper_z, model.land_lower_z, model.flank_radius, model.flank_radius),
                           strict=True):  # fmt: skip
        if nodes.shape != face.nodes.shape or not np.allclose(nodes, face.nodes, rtol=1e-9, atol=0.0):
            raise ValueError(f"section: its {face.name} nodes ({nodes.size} from {nodes[0]:g} to {nodes[-1]:g} m) "
                             f"are not the case's ({face.nodes.size} from {face.nodes[0]:g} to {face.nodes[-1]:g} m); "
                             "expected a section model of this ring, numerics.land_nodes and flank_nodes")  # fmt: skip
    lands = model.land_upper_z.size + model.land_lower_z.size
    total = lands + 2 * model.flank_radius.size
    if model.compliance.shape != (lands, lands) or model.node_weights.shape != (total,) or \
            model.twist_arm.shape != (total,):  # fmt: skip
        raise ValueError(f"section: compliance {model.compliance.shape}, node_weights {model.node_weights.shape} and "
                         f"twist_arm {model.twist_arm.shape} are not allowed: expected ({lands}, {lands}), ({total},) "
                         f"and ({total},)")  # fmt: skip


# Ring fields that no section model reads, so not part of its cache key: those the cycle solver
# reads in place of the section model's (ring.section_properties), the lands' film profile and
# the expander's load and mass. A sweep of the expander load or of the land openings builds one
# section model (tests/hifi_solver/structure/test_section.py checks that a change of each leaves the model as it is).
_NOT_SECTION = ("twist_stiffness", "twist_inertia", "land_opening_upper", "land_opening_lower", "expander_load",
                "expander_mass")  # fmt: skip


def reads_field(path: str) -> bool:
    """Whether a section model depends on the case field at ``path`` (the fields of its cache key)."""
    section, _, name = path.partition(".")
    return (section == "ring" and name not in _NOT_SECTION) or path in ("engine.bore", "groove.flank_overlap_reduction")


def section_model_derivative(case: Any, path: str, *, relative_step: float = 1e-3,
                             mesh_size: float | None = None) -> dict[str, np.ndarray]:  # fmt: skip
    """The derivative of every array of the case's SectionModel (:meth:`SectionModel.to_arrays`'s
    names but ``mesh_size``) with respect to the case field ``path`` [array unit per field unit].

    Central differences of the sections at x +- h (x the field's value, h = ``relative_step``
    times |x|, or times the ring height for a length at 0, such as a centred land offset), both
    on the case's own mesh moved onto their profiles (:func:`build_section`'s ``mesh_of``): the
    models are then smooth in x and the error is O(h^2) (tests/hifi_solver/structure/test_section.py fits the order),
    where a new mesh per design would add jumps of the discretisation error (1e-5 of K_phi, 6 %
    of the land compliance) divided by 2h. A field no section model reads has a zero derivative
    (the case's own section model, from the cache, gives its shapes). Raises ValueError for a
    field :func:`hifi_solver.field_steps.field_step` refuses, a step outside (0, 0.1] or a move
    the mesh cannot follow (:func:`hifi_solver.structure._axisymmetric.morph_mesh`).
    """
    from hifi_solver.field_steps import field_step

    if not (isinstance(relative_step, (int, float)) and 0 < relative_step <= 0.1):
        raise ValueError(f"relative_step = {relative_step!r} is not allowed: expected in (0, 0.1]")
    step, value = field_step(case, path, relative_step), case.get(path)
    names = [f.name for f in dataclasses.fields(SectionModel) if f.name != "mesh_size"]
    if not reads_field(path):
        arrays = section_model(case, mesh_size=mesh_size).to_arrays()
        return {name: np.zeros_like(arrays[name]) for name in names}
    if mesh_size is None:
        mesh_size = default_mesh_size(ring_profile(case))
    sides = []
    with one_thread():  # the bits must not depend on the thread count (the dense products)
        for sign in (1, -1):
            moved = build_section(case.replace(**{path: value + sign * step}), mesh_size=mesh_size, mesh_of=case)
            sides.append(model_from_section(moved, mesh_size).to_arrays())
    return {name: (sides[0][name] - sides[1][name]) / (2 * step) for name in names}


def section_model(case: Any, *, mesh_size: float | None = None, use_cache: bool = True) -> SectionModel:
    """The SectionModel of a case's ring, computed once per design and cached on disk.

    ``mesh_size`` [m]: the element size at the lands, default :func:`default_mesh_size`. The
    cache key holds the ring's fields, the bore, the flank overlap, the film node positions, the
    mesh size and grading, the web's hoop factor and the solver version (hifi_solver/disk_cache.py).
    """
    from hifi_solver import disk_cache

    key, mesh_size = _section_key(case, mesh_size)
    if use_cache:
        stored = disk_cache.load_arrays("section", key)
        if stored is not None:
            return SectionModel.from_arrays(stored)
    model = model_from_section(build_section(case, mesh_size=mesh_size), mesh_size)
    if use_cache:
        disk_cache.store_arrays("section", key, model.to_arrays())
    return model


def section_and_model(case: Any) -> tuple[SectionFE, SectionModel]:
    """The case's assembled section (default mesh) and its SectionModel, the cached one where
    there is one (the same bits: both come from this section) and else this section's, cached:
    for the tangent, which moves the section (hifi_solver.dynamics.tangent), one section for both."""
    from hifi_solver import disk_cache

    key, mesh_size = _section_key(case, None)
    section = build_section(case, mesh_size=mesh_size)
    stored = disk_cache.load_arrays("section", key)
    if stored is not None:
        return section, SectionModel.from_arrays(stored)
    model = model_from_section(section, mesh_size)
    disk_cache.store_arrays("section", key, model.to_arrays())
    return section, model


def _section_key(case: Any, mesh_size: float | None) -> tuple[str, float]:
    """The section cache's key of a case's SectionModel at ``mesh_size`` (None: the default), and that size."""
    from hifi_solver import disk_cache
    from hifi_solver.structure import _axisymmetric as axi

    profile = ring_profile(case)
    if mesh_size is None:
        mesh_size = default_mesh_size(profile)
    faces = interface_faces(profile, case.numerics.land_nodes, case.numerics.flank_nodes)
    key = disk_cache.cache_key(
        "section",
        [face.nodes for face in faces],
        ring={name: value for name, value in dataclasses.asdict(case.ring).items() if name not in _NOT_SECTION},
        bore=case.engine.bore,
        flank_overlap_reduction=case.groove.flank_overlap_reduction,
        mesh_size=mesh_size,
        grading=[MAX_COARSENING, SEAT_LEVEL, axi.LEVEL_WIDTH, LAND_BOX_MARGIN],  # the mesh's, beside its size
        hoop_factor=WEB_HOOP_FACTOR,
        compliance="lands",  # entries before the land-only compliance held the flank blocks too
    )
    return key, mesh_size
