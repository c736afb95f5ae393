"""Analytic reference solutions, shared by the tests and the documentation.

Each function states the problem it solves exactly; the tests compare the discretised models
against them (docs/model.md 6).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

# -- lubricant films (hifi_solver.film.reynolds) ------------------------------------------------------


def inclined_slider_load(
    *, viscosity: float, speed: float, length: float, outlet_gap: float, gap_ratio: float
) -> float:
    """Load per unit width [N/m] of an infinitely wide plane inclined slider, full film.

    Gap falling linearly from gap_ratio * outlet_gap to outlet_gap over ``length``, one surface
    sliding at ``speed`` toward the outlet, ambient pressure at both ends:
    w = 6 eta U L^2 / (h0^2 (k - 1)^2) (ln k - 2 (k - 1) / (k + 1)).
    """
    k = gap_ratio
    return 6 * viscosity * speed * length**2 / (outlet_gap**2 * (k - 1) ** 2) * (math.log(k) - 2 * (k - 1) / (k + 1))


def parabolic_slider_load(*, viscosity: float, speed: float, radius: float, min_gap: float) -> float:
    """Load per unit width [N/m] of a parabolic (cylinder-on-plane) slider, Reynolds cavitation conditions.

    Gap h0 + x^2 / (2 R), one surface sliding at ``speed``, flooded far upstream:
    w = 4.895 eta u_m R / h0 with the mean surface speed u_m = U / 2 (the rigid-cylinder result of
    Martin's problem with the Reynolds exit condition).
    """
    return 4.895 * viscosity * (speed / 2) * radius / min_gap


def parallel_squeeze_pressure(
    x: ArrayLike, *, viscosity: float, length: float, gap: float, approach_speed: float
) -> NDArray:
    """Pressure [Pa] between infinitely wide parallel plates of ``length`` approaching at ``approach_speed``.

    h constant in space, dh/dt = -V, p = 0 at x = 0 and x = L: p = 6 eta V x (L - x) / h^3, a
    parabola (so a 3-point finite-volume scheme reproduces it exactly on any grid).
    """
    x = np.asarray(x, dtype=float)
    return 6 * viscosity * approach_speed * x * (length - x) / gap**3


def parallel_squeeze_load(*, viscosity: float, length: float, gap: float, approach_speed: float) -> float:
    """Load per unit width [N/m] of the parallel squeeze film: eta V L^3 / h^3."""
    return viscosity * approach_speed * length**3 / gap**3


def double_parabolic_slider(nodes_per_pad: int) -> tuple[NDArray, NDArray]:
    """The bearing of the paper's Fig. 4: two 1 mm pads in series, h = h0 + delta xi^2, xi in [-1, 1].

    Pad 1: h0 = 3.0 um, delta = 5.0 um; pad 2: h0 = 3.2 um, delta = 4.8 um (the paper gives no
    geometry; unequal pads keep pad 2 from repeating pad 1). Returns nodes x [m] (2 n - 1,) and
    the gap h [m] at them; at 10 m/s the film ruptures on pad 1 and reforms on pad 2.
    """
    xi = np.linspace(-1.0, 1.0, nodes_per_pad)
    x_pad = (xi + 1.0) * 0.5e-3
    x = np.concatenate([x_pad, 1e-3 + x_pad[1:]])
    h = np.concatenate([3.0e-6 + 5.0e-6 * xi**2, (3.2e-6 + 4.8e-6 * xi**2)[1:]])
    return x, h


# -- ring cross section (hifi_solver.structure.section) ---------------------------------------------------


def lame_cylinder_radial_displacement(
    r: ArrayLike,
    *,
    inner_radius: float,
    outer_radius: float,
    pressure: float,
    elastic_modulus: float,
    poisson_ratio: float,
) -> NDArray:
    """Radial displacement [m] of a thick-walled cylinder under internal pressure, plane strain (Lamé).

    Cylinder a <= r <= b, pressure p on r = a, r = b free, axial displacement zero everywhere:
    u_r = (1 + nu) p a^2 / (E (b^2 - a^2)) ((1 - 2 nu) r + b^2 / r); u_z = 0.
    """
    r = np.asarray(r, dtype=float)
    a, b, nu = inner_radius, outer_radius, poisson_ratio
    return (1 + nu) * pressure * a**2 / (elastic_modulus * (b**2 - a**2)) * ((1 - 2 * nu) * r + b**2 / r)


def thin_ring_twist_stiffness(*, elastic_modulus: float, second_moment: float, centroid_radius: float) -> float:
    """Twist stiffness [N m/m per rad] of a thin closed ring, per unit centroid circumference: E I / R_c^2.

    A rotation phi of the cross section about its centroid strains the hoop by -phi (z - z_c) / r;
    with the section free in its plane only the hoop stress E eps works, so the energy per unit
    centroid circumference is E I phi^2 / (2 R_c^2) for a section thin against R_c, with
    I = int (z - z_c)^2 dA (b h^3 / 12 for a solid b x h rectangle, b radial, h axial).
    """
    return elastic_modulus * second_moment / centroid_radius**2


def thin_ring_radial_stiffness(*, elastic_modulus: float, area: float, radius: float) -> float:
    """Radial stiffness [N/m per m] of a thin closed ring, per unit circumference: E A / R^2.

    A uniform radial displacement u strains the hoop by u / R; the hoop force E A u / R balances a
    radial line load E A u / R^2 per unit circumference.
    """
    return elastic_modulus * area / radius**2


def timoshenko_cantilever_deflection(
    *,
    load: float,
    length: float,
    thickness: float,
    elastic_modulus: float,
    poisson_ratio: float,
    shear_factor: float = 5 / 6,
) -> float:
    """Tip deflection [m] of a clamped strip of unit width under a tip line load [N/m], Timoshenko.

    delta = P L^3 / (3 E' I) + P L / (k G t) with I = t^3 / 12, the plate modulus E' = E / (1 - nu^2)
    (a wide strip bends in plane strain), G = E / (2 (1 + nu)) and the shear factor k.
    """
    plate = elastic_modulus / (1 - poisson_ratio**2)
    shear = elastic_modulus / (2 * (1 + poisson_ratio))
    bending = load * length**3 / (3 * plate * thickness**3 / 12)
    return bending + load * length / (shear_factor * shear * thickness)


# -- rough surfaces (hifi_solver.surface.contact, hifi_solver.surface.flow_factors) ----------------------------------


def sinusoid_gap_moments(mean_gap: float, amplitude: float) -> dict[int, float]:
    """Averages <h^n> over a period of h = mean_gap + amplitude cos(theta), |amplitude| < mean_gap.

    Keys n = 3, 1, -1, -2, -3: <h^3> = h0^3 (1 + 3 e^2 / 2), <h> = h0, <h^-1> = 1 / (h0 sqrt(1 - e^2)),
    <h^-2> = 1 / (h0^2 (1 - e^2)^(3/2)), <h^-3> = (1 + e^2 / 2) / (h0^3 (1 - e^2)^(5/2)), e = amplitude / h0.
    """
    e = amplitude / mean_gap
    if not abs(e) < 1:
        raise ValueError(f"amplitude = {amplitude!r} is not allowed: |amplitude| < mean_gap = {mean_gap!r}")
    root = math.sqrt(1 - e * e)
    return {
        3: mean_gap**3 * (1 + 1.5 * e * e),
        1: mean_gap,
        -1: 1 / (mean_gap * root),
        -2: 1 / (mean_gap**2 * root**3),
        -3: (1 + e * e / 2) / (mean_gap**3 * root**5),
    }


def ridge_flow_factors(moments: dict[int, float], normal_x: float) -> dict[str, float]:
    """Homogenised coefficients of a gap varying along one direction only (straight ridges), docs/model.md 3.6.

    ``moments`` the averages <h^n> (as :func:`sinusoid_gap_moments`), ``normal_x`` the x component
    n_x of the unit normal to the ridges (1: transverse ridges, 0: longitudinal). With the
    corrector depending on the normal coordinate only:
    a11 = (1 - n_x^2) <h^3> + n_x^2 / <h^-3>, a22 = n_x^2 <h^3> + (1 - n_x^2) / <h^-3>,
    b12 = (1 - n_x^2) <h> + n_x^2 <h^-2> / <h^-3>, s_p = b12 / 2,
    s_c = (1 + 3 n_x^2) <h^-1> - 3 n_x^2 <h^-2>^2 / <h^-3>, h_T = <h>.
    """
    across = normal_x**2
    transverse_b = moments[-2] / moments[-3]
    b12 = (1 - across) * moments[1] + across * transverse_b
    return {
        "a11": (1 - across) * moments[3] + across / moments[-3],
        "a22": across * moments[3] + (1 - across) / moments[-3],
        "b12": b12,
        "mean_gap": moments[1],
        "shear_p": b12 / 2,
        "shear_c": (1 + 3 * across) * moments[-1] - 3 * across * moments[-2] ** 2 / moments[-3],
    }


def hertz_sphere(*, load: float, radius: float, e_star: float) -> dict[str, float]:
    """Elastic sphere on a flat (Hertz): contact radius a [m], peak pressure p0 [Pa], approach delta [m].

    a = (3 W R / (4 E*))^(1/3), p0 = 3 W / (2 pi a^2), delta = a^2 / R for a load W [N].
    """
    a = (3 * load * radius / (4 * e_star)) ** (1 / 3)
    return {"contact_radius": a, "peak_pressure": 3 * load / (2 * math.pi * a * a), "approach": a * a / radius}


def hertz_load(*, approach: float, radius: float, e_star: float) -> float:
    """Hertz load W [N] of a sphere pressed ``approach`` [m] into a flat: W = 4/3 E* sqrt(R) delta^(3/2)."""
    return 4 / 3 * e_star * math.sqrt(radius) * approach**1.5


# -- global sensitivity (pipelines.optimization.sensitivity.sobol_sensitivity) -------------------------------


def ishigami_sobol_indices(*, a: float = 7.0, b: float = 0.1) -> dict[str, NDArray]:
    """Exact Sobol indices of the Ishigami function f = sin x1 + a sin^2 x2 + b x3^4 sin x1, the
    x_i independent and uniform on [-pi, pi] (Ishigami and Homma 1990).

    Partial variances: V1 = (1 + b pi^4 / 5)^2 / 2, V2 = a^2 / 8, V3 = 0, V13 = 8 b^2 pi^8 / 225,
    the others 0; V = V1 + V2 + V13. Returns ``first_order`` (V1, V2, V3) / V and ``total_order``
    (V1 + V13, V2, V13) / V, both (3,).
    """
    v1 = 0.5 * (1 + b * math.pi**4 / 5) ** 2
    v2 = a * a / 8
    v13 = 8 * b * b * math.pi**8 / 225
    total = v1 + v2 + v13
    return {
        "first_order": np.array([v1, v2, 0.0]) / total,
        "total_order": np.array([v1 + v13, v2, v13]) / total,
    }


def zdt1_hypervolume(reference: tuple[float, float] = (1.0, 1.0)) -> float:
    """Area dominated by the ZDT1 Pareto front f2 = 1 - sqrt(f1), f1 in [0, 1] (both minimised),
    bounded by ``reference`` (r1, r2) with r1 >= 1 and 0 <= r2 <= 1 (Zitzler, Deb and Thiele 2000).

    The front enters the box at f1 = s = (1 - r2)^2, so the area is the integral of
    r2 - 1 + sqrt(f1) over [s, 1] plus the strip (r1 - 1) r2 right of f1 = 1:
    (r2 - 1)(1 - s) + 2/3 (1 - s^(3/2)) + (r1 - 1) r2; 2/3 for the reference (1, 1).
    """
    r1, r2 = reference
    if not (r1 >= 1 and 0 <= r2 <= 1):
        raise ValueError(f"reference = {reference!r} is not allowed: expected r1 >= 1 and 0 <= r2 <= 1")
    start = (1 - r2) ** 2
    area_to_one = (r2 - 1) * (1 - start) + 2 / 3 * (1 - start**1.5)
    return area_to_one + (r1 - 1) * r2
