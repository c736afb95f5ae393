"""The ring in its groove: film geometry, loads and moments on the rigid ring (docs/model.md 3.3, 3.5, 3.8).

Frame and signs. zeta is the axial coordinate from the section centroid, up positive; r the
radius. The rigid degrees of freedom are h_r (clearance of the face reference line, the crest
of the land profiles, from the liner: positive away from the liner), z_g (axial position in the
groove: 0 on the lower flank, c_g on the upper) and phi, the twist about the centroid, positive
when the upper part of the face moves away from the liner: a material point at (dr, dzeta) from
the centroid moves by (-phi dzeta, +phi dr). So

    land gap     h(zeta) = h_r + phi zeta + profile_k(zeta) + u_el(zeta),  u_el = Phi a (the modes)
    lower flank  g_lo(r) = z_g + phi (r - R_c)
    upper flank  g_up(r) = c_g - z_g - phi (r - R_c)

and the moment conjugate to phi of a force (F_r, F_z) applied at (dr, dzeta) is
-F_r dzeta + F_z dr. A land pressure p pushes the face inward (F_r = -p per unit length), so it
contributes +p zeta; an axial force at the land face (friction) contributes F_z (R_face - R_c);
the expander, pushing outward at the seat, -R_t (zeta_seat). The pressure push of the friction
(-p dh/dzeta, an axial force on the face) takes the face arm like the shear. A flank pressure
pushes the ring axially at r: the lower flank's moment is +p (r - R_c), the upper's -p (r - R_c).

Everything is per unit bore circumference (docs/model.md 3): a flank load at radius r is weighted by
r / (bore / 2).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from hifi_solver.case import SimulationCase
from hifi_solver.film.reynolds import FilmGrid

if TYPE_CHECKING:
    from hifi_solver.structure.section import SectionModel

__all__ = ["RingGeometry", "SectionProperties", "section_properties"]


@dataclass(frozen=True)
class SectionProperties:
    """What the cycle solver needs of the cross section, per unit bore circumference.

    mass [kg/m] (the ring body; the expander is added from the case), polar_inertia [kg m] (per
    unit length, about the centroid), twist_stiffness K_phi [N m/m per rad], centroid_axial [m]
    (above the body's mid-height), centroid_radius R_c [m], face_radius [m] (the land faces),
    and the elastic land-face modes: ``mode_shapes`` (N_upper + N_lower, k) radial face
    displacements [m per unit modal amplitude] at the land nodes (upper land first) and
    ``mode_compliance`` (k,) so that u_el = mode_shapes @ a, a = mode_compliance * (mode_shapes.T
    @ f) with f the nodal land loads [N/m]; k = 0 is a rigid section.
    """

    mass: float
    polar_inertia: float
    twist_stiffness: float
    centroid_axial: float
    centroid_radius: float
    face_radius: float
    mode_shapes: NDArray = field(default_factory=lambda: np.zeros((0, 0)))
    mode_compliance: NDArray = field(default_factory=lambda: np.zeros(0))

    @property
    def modes(self) -> int:
        return int(self.mode_compliance.size)


def section_properties(case: SimulationCase, model: SectionModel | None = None, *,
                       modes: SectionProperties | None = None) -> SectionProperties:  # fmt: skip
    """The cycle solver's view of the section model (default: the case's FE model): rigid
    properties and the largest land modes.

    The land-face compliance C (symmetric) is reduced to its ``numerics.elastic_modes`` largest
    eigenpairs, C ~ V diag(lambda) V^T; the flank compliance is not used (flank faces are taken
    rigid: the flank films are 2-100 um thick, against sub-micron deformation). ``ring.twist_stiffness``
    and ``ring.twist_inertia``, where set, replace the section's K_phi and polar inertia.
    ``modes``: the properties of another case with this same model and ``numerics.elastic_modes``,
    whose modes are taken as they are (the tangent's fields that leave the section as it is).
    """
    from hifi_solver.structure.section import check_model_fits, section_model

    if model is None:
        model = section_model(case)
    else:
        check_model_fits(case, model)
    nodes = model.land_upper_z.size + model.land_lower_z.size
    if modes is not None:
        vectors, values = modes.mode_shapes, modes.mode_compliance
        keep = slice(None)
        if vectors.shape != (nodes, min(case.numerics.elastic_modes, nodes)):
            raise ValueError(f"modes: {vectors.shape[1]} mode shapes at {vectors.shape[0]} land nodes are not "
                             f"allowed: expected {min(case.numerics.elastic_modes, nodes)} at this model's "
                             f"{nodes}")  # fmt: skip
    else:
        lands = slice(0, nodes)
        compliance = model.compliance[lands, lands]
        values, vectors = np.linalg.eigh(0.5 * (compliance + compliance.T))
        keep = np.argsort(values)[::-1][: case.numerics.elastic_modes]
    ring = case.ring
    return SectionProperties(
        mass=model.mass_per_length,
        polar_inertia=model.polar_inertia_per_length if ring.twist_inertia is None else ring.twist_inertia,
        twist_stiffness=model.twist_stiffness if ring.twist_stiffness is None else ring.twist_stiffness,
        centroid_axial=model.centroid_axial,
        centroid_radius=model.centroid_radius,
        face_radius=case.engine.bore / 2,
        mode_shapes=vectors[:, keep],
        mode_compliance=values[keep],
    )


@dataclass(frozen=True)
class RingGeometry:
    """Film grids, profiles and arms of one ring design.

    zeta_upper, zeta_lower: land nodes (N,) from the centroid [m]; profile_upper/lower (N,) [m];
    flank_radius (M,) the radial nodes across the flank overlap [m], flank_weight (M,) their
    trapezoidal weights times r / (bore / 2) [m]; seat_zeta the expander seat's axial position
    from the centroid [m]; face_arm R_face - R_c [m].
    """

    zeta_upper: NDArray
    zeta_lower: NDArray
    profile_upper: NDArray
    profile_lower: NDArray
    flank_radius: NDArray
    flank_weight: NDArray
    seat_zeta: float
    face_arm: float
    centroid_radius: float
    clearance: float
    mass: float
    polar_inertia: float
    twist_stiffness: float
    expander_load: float
    section: SectionProperties

    @classmethod
    def from_case(cls, case: SimulationCase, section: SectionProperties) -> RingGeometry:
        ring, n = case.ring, case.numerics.land_nodes
        profiles, zetas = {}, {}
        for land, width, opening in (
            ("upper", ring.land_width_upper, ring.land_opening_upper),
            ("lower", ring.land_width_lower, ring.land_opening_lower),
        ):
            local = np.linspace(-width / 2, width / 2, n)
            zetas[land] = ring.land_centre(land) + local - section.centroid_axial
            profiles[land] = opening * (local / (width / 2)) ** 2
        inner = case.engine.bore / 2 - ring.radial_width
        overlap = ring.radial_width - case.groove.flank_overlap_reduction
        flank_radius = inner + np.linspace(0.0, overlap, case.numerics.flank_nodes)
        flank_weight = FilmGrid(flank_radius).volumes * flank_radius / (case.engine.bore / 2)
        return cls(
            zeta_upper=zetas["upper"],
            zeta_lower=zetas["lower"],
            profile_upper=profiles["upper"],
            profile_lower=profiles["lower"],
            flank_radius=flank_radius,
            flank_weight=flank_weight,
            seat_zeta=-section.centroid_axial,  # the seat is at the body's mid-height
            face_arm=section.face_radius - section.centroid_radius,
            centroid_radius=section.centroid_radius,
            clearance=case.groove.clearance,
            mass=section.mass + ring.expander_mass,
            polar_inertia=section.polar_inertia,
            twist_stiffness=section.twist_stiffness,
            expander_load=ring.expander_load,
            section=section,
        )

    @property
    def flank_arm(self) -> NDArray:
        """r - R_c at the flank nodes [m]."""
        return self.flank_radius - self.centroid_radius

    def land_gaps(self, h_r: float, phi: float, amplitudes: NDArray) -> tuple[NDArray, NDArray]:
        """Gaps [m] at the upper and lower land nodes for modal amplitudes (k,) of the section's modes.

        The compiled :func:`hifi_solver._kernels.land_gap`, the one definition the solver uses.
        """
        from hifi_solver._kernels import land_gap

        n, section = self.zeta_upper.size, self.section
        shapes = section.mode_shapes if section.modes else np.zeros((2 * n, 0))
        a = np.asarray(amplitudes, dtype=float)
        return (
            land_gap(float(h_r), float(phi), self.zeta_upper, self.profile_upper, np.ascontiguousarray(shapes[:n]), a),
            land_gap(float(h_r), float(phi), self.zeta_lower, self.profile_lower, np.ascontiguousarray(shapes[n:]), a),
        )

    def flank_gaps(self, z_g: float, phi: float) -> tuple[NDArray, NDArray]:
        """Axial gaps [m] of the upper and lower flank at the flank nodes (the compiled flank_gap)."""
        from hifi_solver._kernels import flank_gap

        arm = np.ascontiguousarray(self.flank_arm)
        return (flank_gap(float(z_g), float(phi), arm, self.clearance, True),
                flank_gap(float(z_g), float(phi), arm, self.clearance, False))  # fmt: skip
