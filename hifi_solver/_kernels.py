"""Compiled kernels of the film model and of the coupled ring system (numba, cached on disk).

The one implementation of the model's inner loops: the Python functions of :mod:`reynolds`,
:mod:`friction`, :mod:`mixed` and :mod:`lubricant` call these kernels, and the coupled system
of :mod:`coupled` composes them into one residual, one structured Jacobian and one Newton solve
per time step, so that a step costs compiled arithmetic rather than interpreter dispatch.

Conventions are those of the calling modules (documented there); every kernel is a pure
function of arrays and floats. Compiled code is cached next to this file (or in numba's user
cache when that is read-only), so only the first solve in a fresh environment compiles; the
module is imported only when a solve needs it, so that ``tlocr --help`` never loads numba.
Nothing here uses threads or BLAS: results do not depend on the machine's thread count.

The cache entries of every compiled function are stamped with the contents of this file, of
coupled.py (which compiles these kernels into its own code) and of the modules whose constants
they read (:mod:`hifi_solver._numba_cache`): an edit of any of them rebuilds all of them.
"""

from __future__ import annotations

import math

import numpy as np

from hifi_solver._model_codes import HALF_SOMMERFELD
from hifi_solver._numba_cache import cached_njit

# error_model="numpy": a division by zero gives inf/nan (caught by the callers' finiteness
# checks) rather than raising, and saves the zero tests in the inner loops.
_jit = cached_njit(error_model="numpy")


# -- forcing -----------------------------------------------------------------------------------------


@_jit
def crank_slider(crank_angle_deg, stroke, rod_length, angular_speed):
    """Pin height x [m] above the crank axis, piston speed dx/dt [m/s] and acceleration [m/s2]
    at crank angles (n,) [deg] (hifi_solver.engine.kinematics documents the mechanism)."""
    r = stroke / 2
    position = np.empty_like(crank_angle_deg)
    speed = np.empty_like(crank_angle_deg)
    acceleration = np.empty_like(crank_angle_deg)
    for i in range(crank_angle_deg.size):
        theta = math.radians(crank_angle_deg[i])
        sin, cos = math.sin(theta), math.cos(theta)
        root = math.sqrt(rod_length**2 - (r * sin) ** 2)
        position[i] = r * cos + root
        speed[i] = angular_speed * (-r * sin - r**2 * sin * cos / root)
        acceleration[i] = angular_speed**2 * (
            -r * cos - r**2 * math.cos(2 * theta) / root - r**4 * sin**2 * cos**2 / root**3
        )
    return position, speed, acceleration


@_jit
def oil_viscosity(temperature, constant, a, b, c, scale):
    """eta0 [Pa s] at temperatures (n,) [K]: scale * constant, or scale * a exp(b / (T + c)) (Vogel)
    when ``constant`` is NaN. The callers check T + c > 0 (lubricant.vogel_viscosity)."""
    viscosity = np.empty_like(temperature)
    for i in range(temperature.size):
        viscosity[i] = scale * (constant if not math.isnan(constant) else a * math.exp(b / (temperature[i] + c)))
    return viscosity


# -- the ring's gaps (hifi_solver.dynamics.ring documents the frame and signs) -----------------------------------


@_jit
def land_gap(h_r, phi, zeta, profile, mode_shapes, amplitudes):
    """h = h_r + phi zeta + profile + Phi a at the land nodes (N,) [m]; mode_shapes (N, k)."""
    h = np.empty(zeta.size)
    for i in range(zeta.size):
        elastic = 0.0
        for j in range(amplitudes.size):
            elastic += mode_shapes[i, j] * amplitudes[j]
        h[i] = h_r + phi * zeta[i] + profile[i] + elastic
    return h


@_jit
def flank_gap(z_g, phi, arm, clearance, upper):
    """Axial gap [m] at the flank nodes (M,) of arm r - R_c: c_g - z_g - phi arm (upper), z_g + phi arm."""
    gap = np.empty(arm.size)
    for i in range(arm.size):
        tilt = phi * arm[i]
        gap[i] = clearance - z_g - tilt if upper else z_g + tilt
    return gap


# -- constitutive pieces -----------------------------------------------------------------------------


@_jit
def _haggstrom_step(pressure, beta):
    """The Häggström step f(p) and df/dp [1/Pa] at one pressure [Pa] (paper eq. 2): a cubic
    smoothstep from f = 0 at p = -beta to f = 1 at p = 0."""
    s = min(max((pressure + beta) / beta, 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s), 6.0 * s * (1.0 - s) / beta


@_jit
def haggstrom_fraction(pressure, beta):
    """The Häggström step f(p) and df/dp [1/Pa] at pressures (n,) [Pa] (lubricant.haggstrom_fraction)."""
    fraction = np.empty_like(pressure)
    derivative = np.empty_like(pressure)
    for i in range(pressure.size):
        fraction[i], derivative[i] = _haggstrom_step(pressure[i], beta)
    return fraction, derivative


@_jit
def cavitation_scale(fraction, alpha):
    """Density and viscosity factor (f + alpha) / (1 + alpha) of the Häggström model (lubricant.cavitation_scale)."""
    return (fraction + alpha) / (1.0 + alpha)


@_jit
def pressure_fill(code, pressure, beta, alpha):
    """rho / rho0 and d/dp of a model whose fill follows the pressure (Häggström, half-Sommerfeld)."""
    if code == HALF_SOMMERFELD:
        return np.ones_like(pressure), np.zeros_like(pressure)
    # haggstrom_fraction then cavitation_scale in one loop (two arrays allocated, not four: this
    # runs for each film at every residual); the same operations in the same order.
    both = np.empty((2, pressure.size))
    fill, d_fill = both[0], both[1]
    for i in range(pressure.size):
        fraction, derivative = _haggstrom_step(pressure[i], beta)
        fill[i] = cavitation_scale(fraction, alpha)
        d_fill[i] = derivative / (1.0 + alpha)
    return fill, d_fill


@_jit
def fischer_burmeister(pressure, fill, pressure_scale):
    """phi(a, b) = a + b - sqrt(a^2 + b^2), a = p / p_scale, b = 1 - theta, with d phi/dp and d phi/dtheta.

    At a = b = 0, where phi is not differentiable, the element (1 - 1/sqrt2) of the generalised
    Jacobian is taken for both arguments.
    """
    phi = np.empty_like(pressure)
    d_pressure = np.empty_like(pressure)
    d_fill = np.empty_like(pressure)
    corner = 1.0 - math.sqrt(0.5)
    for i in range(pressure.size):
        a = pressure[i] / pressure_scale
        b = 1.0 - fill[i]
        radius = math.hypot(a, b)
        phi[i] = a + b - radius
        if radius > 0:
            d_pressure[i] = (1.0 - a / radius) / pressure_scale
            d_fill[i] = -(1.0 - b / radius)
        else:
            d_pressure[i] = corner / pressure_scale
            d_fill[i] = -corner
    return phi, d_pressure, d_fill


@_jit
def spline_linear_ends(breaks, coefficients, x):
    """A cubic spline (scipy's PPoly form: ``coefficients`` (4, m) by descending power on the m
    pieces of ``breaks`` (m + 1,)) at x (n,), continued linearly with its end slopes outside."""
    values = np.empty_like(x)
    last = breaks.size - 2
    for i in range(x.size):
        if x[i] < breaks[0]:
            values[i] = coefficients[3, 0] + coefficients[2, 0] * (x[i] - breaks[0])
            continue
        piece = min(max(_segment(breaks, x[i]) - 1, 0), last)
        t = min(x[i], breaks[-1]) - breaks[piece]
        c0, c1, c2, c3 = coefficients[0, piece], coefficients[1, piece], coefficients[2, piece], coefficients[3, piece]
        values[i] = c3 + t * (c2 + t * (c1 + t * c0))
        if x[i] > breaks[-1]:
            values[i] += (c2 + t * (2.0 * c1 + t * 3.0 * c0)) * (x[i] - breaks[-1])
    return values


@_jit
def _segment(knots, h):
    """The first index i with knots[i] >= h (numpy.searchsorted, side 'left')."""
    low, high = 0, knots.size
    while low < high:
        middle = (low + high) >> 1
        if knots[middle] < h:
            low = middle + 1
        else:
            high = middle
    return low


@_jit
def _hunt(knots, h, guess):
    """:func:`_segment` of h, trying the guess and its neighbours first (film nodes in order have
    nearby gaps, so the previous node's segment is almost always right)."""
    size = knots.size
    for segment in (guess, guess + 1, guess - 1):
        inside = 0 <= segment <= size
        if inside and (segment == 0 or knots[segment - 1] < h) and (segment == size or h <= knots[segment]):
            return segment
    return _segment(knots, h)


@_jit
def curves_at(knots, origins, coefficients, h):
    """Curves Q = exp(cubic in h - origin) that share their knots (mixed._Curve), and dQ/dh.

    knots (K,), origins (K + 1,), coefficients (C, K + 1, 4) of log Q per segment, h (N,) [m]:
    one search per h serves all C curves. Returns values and slopes, both (C, N).
    """
    count = coefficients.shape[0]
    both = np.empty((2, count, h.size))  # values and slopes in one allocation
    values, slopes = both[0], both[1]
    segment = np.int64(-1)  # not the literal -1, for which numba would compile _hunt a second time
    for i in range(h.size):
        segment = _hunt(knots, h[i], segment)
        t = h[i] - origins[segment]
        for c in range(count):
            c0 = coefficients[c, segment, 0]
            c1 = coefficients[c, segment, 1]
            c2 = coefficients[c, segment, 2]
            c3 = coefficients[c, segment, 3]
            value = math.exp(c0 + t * (c1 + t * (c2 + t * c3)))
            values[c, i] = value
            slopes[c, i] = value * (c1 + t * (2.0 * c2 + t * (3.0 * c3)))
    return values, slopes


# -- reductions and interpolation by explicit loops -------------------------------------------------
# numba's own array min/max, np.interp and assignments between array slices each compile library
# code on a cold start (an assignment of one slice to another about 2 s, for its shape-error
# message; np.interp 1.4 s; min 0.6 s): these loops (and plain loops for the copies) give the
# same bits, as numba's reductions also run in order, and compile in a fraction of that.
# Integers are passed as variables, never literals: numba compiles a callee again for each
# literal value it is called with (a literal is a type of its own).


@_jit
def smallest(values):
    """min of values (n,), n >= 1; NaN if any value is NaN (as numpy.min)."""
    result = values[0]
    for value in values:
        if math.isnan(value):
            return value
        if value < result:
            result = value
    return result


@_jit
def largest(values):
    """max of values (n,), n >= 1; NaN if any value is NaN (as numpy.max)."""
    result = values[0]
    for value in values:
        if math.isnan(value):
            return value
        if value > result:
            result = value
    return result


@_jit
def largest_magnitude(values):
    """max |values| of values (n,), n >= 1; NaN if any value is NaN (as numpy.max(numpy.abs(values)))."""
    result = abs(values[0])
    for value in values:
        if math.isnan(value):
            return value
        if abs(value) > result:
            result = abs(value)
    return result


@_jit
def all_finite(values):
    """numpy.all(numpy.isfinite(values)) of values (n,)."""
    for value in values:  # noqa: SIM110 (numba compiles no generator expressions)
        if not math.isfinite(value):
            return False
    return True


@_jit
def interp(x, xp, fp):
    """numpy.interp(x, xp, fp) at a scalar x, xp (n,) increasing, n >= 2: numpy's arithmetic and edge
    cases (as numba's facsimile of numpy's C code: fp[0] below, fp[-1] above and at xp[-1], fp[j] at
    a knot, the other end of the interval if the first gives NaN)."""
    n = xp.size
    if math.isnan(x):
        return x
    if x > xp[n - 1]:
        return fp[n - 1]
    if x < xp[0]:
        return fp[0]
    low, high = 0, n  # the largest j with xp[j] <= x (numpy's search returns that interval)
    while low < high:
        middle = (low + high) >> 1
        if xp[middle] <= x:
            low = middle + 1
        else:
            high = middle
    j = low - 1
    if j == n - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    result = slope * (x - xp[j]) + fp[j]
    if math.isnan(result):
        result = slope * (x - xp[j + 1]) + fp[j + 1]
        if math.isnan(result) and fp[j] == fp[j + 1]:
            result = fp[j]
    return result


# -- one film -------------------------------------------------------------------------------------------


@_jit
def _face_terms(j, spacing, pressure, fill, a11, b, viscosity, speed):
    """:func:`face_flux`'s flux [m^2/s] and the terms its derivatives reuse: (flux, face
    conductance, pressure gradient, face b, whether the speed is forward, upwind fill, couette)."""
    conductance_left = a11[j] / (12.0 * viscosity[j])
    conductance_right = a11[j + 1] / (12.0 * viscosity[j + 1])
    face_conductance = 0.5 * (conductance_left + conductance_right)
    gradient = (pressure[j + 1] - pressure[j]) / spacing[j]
    face_b = 0.5 * (b[j] + b[j + 1])
    forward = speed >= 0.0
    upwind = fill[j] if forward else fill[j + 1]
    couette = 0.5 * speed * face_b
    flux = -face_conductance * gradient + couette * upwind
    return flux, face_conductance, gradient, face_b, forward, upwind, couette


@_jit
def face_flux(j, spacing, pressure, fill, a11, da11, b, db, viscosity, speed):
    """The flux [m^2/s] through face j (between nodes j and j + 1) of a film (:func:`film_balance`'s
    arrays) and its derivatives: d/dpressure of the left node (minus that of the right one),
    d/dfill of the left and right nodes, d/dgap of the left and right nodes and d/dspeed.

    q = -(a11 / 12 eta averaged over the face) dp/dx + speed b_face / 2 fill_upwind, the fill taken
    upwind of the speed (reynolds.assemble documents the scheme)."""
    flux, face_conductance, gradient, face_b, forward, upwind, couette = _face_terms(
        j, spacing, pressure, fill, a11, b, viscosity, speed
    )
    dq_dp = face_conductance / spacing[j]
    dq_dfill_left = couette if forward else 0.0
    dq_dfill_right = 0.0 if forward else couette
    dq_dh_left = -0.5 * (da11[j] / (12.0 * viscosity[j])) * gradient + 0.25 * speed * db[j] * upwind
    dq_dh_right = -0.5 * (da11[j + 1] / (12.0 * viscosity[j + 1])) * gradient + 0.25 * speed * db[j + 1] * upwind
    dq_dspeed = 0.5 * face_b * upwind
    return flux, dq_dp, dq_dfill_left, dq_dfill_right, dq_dh_left, dq_dh_right, dq_dspeed


@_jit
def _stored_volumes(volumes, fill, h_t):
    """The stored volumes (2, N) block's rows of a film: row 1 volumes * fill * h_t (N,), in
    numpy's order; row 0, the first N - 1 entries, left for the face fluxes."""
    nodal = np.empty((2, volumes.size))
    for i in range(volumes.size):
        nodal[1, i] = volumes[i] * fill[i] * h_t[i]
    return nodal


@_jit
def _balance(rate, stored, history, flux_right, flux_left):
    """An interior node's balance [m^2/s]: d/dt(stored) by the BDF weights plus outflow minus inflow."""
    return rate * stored + history + flux_right - flux_left


@_jit
def film_balance(spacing, volumes, pressure, fill, d_fill_dp, a11, da11, b, db, h_t, dh_t, viscosity, speed, rate,
                 history):  # fmt: skip
    """Residual and exact Jacobian bands of a film's interior balances (reynolds.assemble documents them).

    Nodal arrays (N,): pressure, fill and d fill/dp, the gap coefficients a11, b, h_T with their
    h-derivatives, viscosity eta0, history; spacing (N-1,). Returns residual (n,), the bands
    (3, n) (rows lower, diag, upper) of d/dpressure (with the fill's chain rule), d/dfill and
    d/dgap (row k on nodes k..k+2), d/dspeed (n,), face fluxes (N-1,) and stored volumes (N,).
    """
    nodes = pressure.size
    faces = nodes - 1
    n = nodes - 2
    # The returned arrays are rows of two blocks: two heap allocations per call, not seven.
    nodal = _stored_volumes(volumes, fill, h_t)
    flux = nodal[0, :faces]
    stored = nodal[1]
    rows = np.empty((11, n))
    d_pressure, d_fill, d_gap = rows[0:3], rows[3:6], rows[6:9]
    residual, d_speed = rows[9], rows[10]
    # One pass over the faces: row k = j - 1 needs its left face j - 1 (kept from the previous
    # pass) and its right face j, so no per-face arrays are stored (each a heap allocation per
    # call); every entry is the same expression, in the same order, as face by face then row by row.
    left_dq_dp = left_dq_dfill_left = left_dq_dfill_right = left_dq_dh_left = left_dq_dh_right = left_dq_dspeed = 0.0
    for j in range(faces):
        flux[j], dq_dp, dq_dfill_left, dq_dfill_right, dq_dh_left, dq_dh_right, dq_dspeed = face_flux(
            j, spacing, pressure, fill, a11, da11, b, db, viscosity, speed
        )
        if j > 0:
            k = j - 1
            i = j  # the node of interior row k; faces i - 1 (left) and i (right)
            residual[k] = _balance(rate, stored[i], history[i], flux[i], flux[i - 1])
            # Row k gets +dq_i from its right face and -dq_{i-1} from its left face.
            fill_lower = -left_dq_dfill_left
            fill_diag = dq_dfill_left - left_dq_dfill_right + rate * volumes[i] * h_t[i]
            fill_upper = dq_dfill_right
            d_fill[0, k], d_fill[1, k], d_fill[2, k] = fill_lower, fill_diag, fill_upper
            # dq/dp_right = -dq/dp_left on every face.
            d_pressure[0, k] = -left_dq_dp + fill_lower * d_fill_dp[k]
            d_pressure[1, k] = dq_dp + left_dq_dp + fill_diag * d_fill_dp[k + 1]
            d_pressure[2, k] = -dq_dp + fill_upper * d_fill_dp[k + 2]
            d_gap[0, k] = -left_dq_dh_left
            d_gap[1, k] = dq_dh_left - left_dq_dh_right + rate * volumes[i] * fill[i] * dh_t[i]
            d_gap[2, k] = dq_dh_right
            d_speed[k] = dq_dspeed - left_dq_dspeed
        left_dq_dp, left_dq_dfill_left, left_dq_dfill_right = dq_dp, dq_dfill_left, dq_dfill_right
        left_dq_dh_left, left_dq_dh_right, left_dq_dspeed = dq_dh_left, dq_dh_right, dq_dspeed
    return residual, d_pressure, d_fill, d_gap, d_speed, flux, stored


@_jit
def film_residual(spacing, volumes, pressure, fill, a11, b, h_t, viscosity, speed, rate, history):
    """:func:`film_balance`'s residual (n,), face fluxes (N-1,) and stored volumes (N,) alone, the
    same bits: a residual without its Jacobian (Newton's trials, the tangent's shadows) skips the
    derivatives' divisions and bands."""
    nodes = pressure.size
    faces = nodes - 1
    nodal = _stored_volumes(volumes, fill, h_t)
    flux = nodal[0, :faces]
    stored = nodal[1]
    residual = np.empty(nodes - 2)
    for j in range(faces):
        flux[j] = _face_terms(j, spacing, pressure, fill, a11, b, viscosity, speed)[0]
        if j > 0:
            residual[j - 1] = _balance(rate, stored[j], history[j], flux[j], flux[j - 1])
    return residual, flux, stored


@_jit
def _positive_part(value):
    """numpy.maximum(value, 0.0) of a float, NaN kept (as numba's ufunc: -0.0 stays -0.0)."""
    return value if (math.isnan(value) or value >= 0.0) else 0.0


@_jit
def _friction_face(p_left, p_right, h_left, h_right, s_p_left, s_p_right):
    """A face's terms of :func:`land_friction`: (load pressure rise, gap rise, face s_p, face load pressure)."""
    return p_right - p_left, h_right - h_left, 0.5 * (s_p_left + s_p_right), 0.5 * (p_left + p_right)


@_jit
def land_friction(volumes, pressure, h, speed, viscosity, factor, d_factor_dp, s_p, ds_p, s_c, ds_c):
    """Viscous force on one land [N/m] and its derivatives (friction.land_friction documents them).

    Returns poiseuille, couette, pressure_push, d_pressure (N,), d_factor (N,), d_gap (N,), d_speed.
    """
    nodes = pressure.size
    poiseuille = 0.0
    pressure_push = 0.0
    derivatives = np.zeros((3, nodes))  # the three returned arrays in one allocation
    d_pressure, d_gap, d_factor = derivatives[0], derivatives[1], derivatives[2]
    p_left = _positive_part(pressure[0])
    for j in range(nodes - 1):
        p_right = _positive_part(pressure[j + 1])
        dp_load, dh, face_s_p, face_p_load = _friction_face(p_left, p_right, h[j], h[j + 1], s_p[j], s_p[j + 1])
        p_left = p_right
        poiseuille -= face_s_p * dp_load
        pressure_push -= face_p_load * dh
        # Face j: node j is its left node, node j + 1 its right one.
        d_pressure[j] += face_s_p - 0.5 * dh
        d_pressure[j + 1] += -face_s_p - 0.5 * dh
        d_gap[j] += -0.5 * dp_load * ds_p[j] + face_p_load
        d_gap[j + 1] += -0.5 * dp_load * ds_p[j + 1] - face_p_load
    density_sum = 0.0
    for i in range(nodes):
        shear = volumes[i] * viscosity[i] * s_c[i]
        density_sum += shear * factor[i]
        if pressure[i] <= 0.0:
            d_pressure[i] = 0.0
        d_pressure[i] -= speed * shear * d_factor_dp[i]
        d_gap[i] -= speed * volumes[i] * viscosity[i] * factor[i] * ds_c[i]
        d_factor[i] = -speed * shear
    return poiseuille, -speed * density_sum, pressure_push, d_pressure, d_factor, d_gap, -density_sum


@_jit
def land_friction_forces(volumes, pressure, h, speed, viscosity, factor, s_p, s_c):
    """:func:`land_friction`'s poiseuille, couette and pressure_push [N/m] alone, the same bits."""
    poiseuille = 0.0
    pressure_push = 0.0
    p_left = _positive_part(pressure[0])
    for j in range(pressure.size - 1):
        p_right = _positive_part(pressure[j + 1])
        dp_load, dh, face_s_p, face_p_load = _friction_face(p_left, p_right, h[j], h[j + 1], s_p[j], s_p[j + 1])
        p_left = p_right
        poiseuille -= face_s_p * dp_load
        pressure_push -= face_p_load * dh
    density_sum = 0.0
    for i in range(pressure.size):
        shear = volumes[i] * viscosity[i] * s_c[i]
        density_sum += shear * factor[i]
    return poiseuille, -speed * density_sum, pressure_push


# Below this sliding speed [m/s] the asperity force falls linearly to zero: a stick region, so
# that the direction of the force is continuous in the ring's groove velocity (a sign() there
# makes the Newton residual jump). The ring crosses it in about ten microseconds at reversal
# (0.1 deg at 1200 rpm). 1e-3 m/s took the default case 1245 steps, 1e-2 m/s 971, FMEP within
# 1.6e-6; a C1 cubic ramp took 1072 (the piston's sign took 770, with the tables of 6b2297c).
STICK_SPEED = 1e-2


@_jit
def _ramp(speed, width):
    """clip(speed / width, -1, 1) (sign(speed) for width = 0) and its derivative [s/m]."""
    if width == 0.0:
        return float(np.sign(speed)), 0.0
    ratio = speed / width
    if abs(ratio) >= 1.0:
        return float(np.sign(ratio)), 0.0
    return ratio, 1.0 / width


@_jit
def boundary_scaling(piston_speed, sliding_speed, u_lim, ring_speed, piston_sign):
    """g of the boundary friction F_c = -mu_b W_c g, and dg/d sliding_speed [s/m] (docs/model.md 3.7).

    The magnitude ramps over u_lim, clip(|u| / u_lim, 0, 1) (1 for u_lim = 0), of the piston's
    speed (as the paper) or, with ``ring_speed``, of the ring's sliding speed on the liner. The
    sign is the sliding speed's, so that the asperity force opposes sliding and never does
    positive work (while the ring crosses its groove near a dead centre the two speeds can have
    opposite signs), or, with ``piston_sign``, the piston speed's: the paper's eq. 8, which does
    positive work while they differ.
    """
    if piston_sign:
        if not ring_speed:
            return _ramp(piston_speed, u_lim)[0], 0.0
        ramp, d_ramp = _ramp(sliding_speed, u_lim)
        direction = float(np.sign(piston_speed))
        return abs(ramp) * direction, float(np.sign(ramp)) * d_ramp * direction
    if ring_speed:
        return _ramp(sliding_speed, u_lim)
    magnitude = abs(_ramp(piston_speed, u_lim)[0])
    direction, d_direction = _ramp(sliding_speed, STICK_SPEED)
    return magnitude * direction, magnitude * d_direction


# -- banded and bordered linear algebra -----------------------------------------------------------------


@_jit
def band_factor(window, lower, upper):
    """LU with partial pivoting of a band matrix, in place (LAPACK's gbtf2, by rows).

    ``window`` (F, 2 lower + upper + 1) holds A[r, c] at window[r, c - r + lower]: the ``lower``
    sub- and ``upper`` super-diagonals, and room for the fill-in of the row interchanges.
    Returns (pivots (F,), multipliers (F, lower), ok): ok is False for a zero pivot.
    """
    size = window.shape[0]
    width = window.shape[1]
    pivots = np.empty(size, dtype=np.int64)
    multipliers = np.zeros((size, max(lower, 1)))
    buffer = np.empty(width)
    for k in range(size):
        last_row = min(k + lower, size - 1)
        last_column = min(k + lower + upper, size - 1)
        best, pivot = -1.0, k
        for r in range(k, last_row + 1):
            value = abs(window[r, k - r + lower])
            if value > best:
                best, pivot = value, r
        pivots[k] = pivot
        if best == 0.0 or not math.isfinite(best):
            return pivots, multipliers, False
        if pivot != k:
            for c in range(k, last_column + 1):
                buffer[c - k] = window[k, c - k + lower]
            for c in range(k, last_column + 1):
                window[k, c - k + lower] = window[pivot, c - pivot + lower]
            for c in range(k, last_column + 1):
                window[pivot, c - pivot + lower] = buffer[c - k]
        diagonal = window[k, lower]
        for r in range(k + 1, last_row + 1):
            factor = window[r, k - r + lower] / diagonal
            multipliers[k, r - k - 1] = factor
            window[r, k - r + lower] = 0.0
            if factor != 0.0:
                for c in range(k + 1, last_column + 1):
                    window[r, c - r + lower] -= factor * window[k, c - k + lower]
    return pivots, multipliers, True


@_jit
def band_solve(window, lower, upper, pivots, multipliers, rhs):
    """Solve with the factors of :func:`band_factor`, in place: rhs (F, R), R right-hand sides."""
    size = window.shape[0]
    columns = rhs.shape[1]
    for k in range(size):
        pivot = pivots[k]
        if pivot != k:
            for j in range(columns):
                rhs[k, j], rhs[pivot, j] = rhs[pivot, j], rhs[k, j]
        for r in range(k + 1, min(k + lower, size - 1) + 1):
            factor = multipliers[k, r - k - 1]
            if factor != 0.0:
                for j in range(columns):
                    rhs[r, j] -= factor * rhs[k, j]
    for k in range(size - 1, -1, -1):
        for c in range(k + 1, min(k + lower + upper, size - 1) + 1):
            entry = window[k, c - k + lower]
            if entry != 0.0:
                for j in range(columns):  # rows of rhs are contiguous: this loop vectorises
                    rhs[k, j] -= entry * rhs[c, j]
        diagonal = window[k, lower]
        for j in range(columns):
            rhs[k, j] /= diagonal


@_jit
def dense_solve(matrix, rhs):
    """x with matrix x = rhs by Gaussian elimination with partial pivoting (small systems); ok flag."""
    column = np.empty((rhs.size, 1))
    for i in range(rhs.size):  # a loop, not a reshape: rhs may be a strided view
        column[i, 0] = rhs[i]
    x, ok = dense_solve_columns(matrix, column)
    return x[:, 0], ok


@_jit
def dense_solve_columns(matrix, rhs):
    """:func:`dense_solve` of the right-hand sides rhs (size, R), the matrix eliminated once for
    all: each column takes the operations, in the order, of its own solve (the same bits)."""
    a = matrix.copy()
    x = rhs.copy()
    size = a.shape[0]
    columns = x.shape[1]
    for k in range(size):
        pivot = k
        for r in range(k + 1, size):
            if abs(a[r, k]) > abs(a[pivot, k]):
                pivot = r
        if a[pivot, k] == 0.0 or not math.isfinite(a[pivot, k]):
            return x, False
        if pivot != k:
            for c in range(size):
                a[k, c], a[pivot, c] = a[pivot, c], a[k, c]
            for j in range(columns):
                x[k, j], x[pivot, j] = x[pivot, j], x[k, j]
        for r in range(k + 1, size):
            factor = a[r, k] / a[k, k]
            if factor != 0.0:
                for c in range(k, size):
                    a[r, c] -= factor * a[k, c]
                for j in range(columns):
                    x[r, j] -= factor * x[k, j]
    total = np.empty(columns)
    for k in range(size - 1, -1, -1):
        for j in range(columns):
            total[j] = x[k, j]
        for c in range(k + 1, size):
            entry = a[k, c]
            for j in range(columns):
                total[j] -= entry * x[c, j]
        for j in range(columns):
            x[k, j] = total[j] / a[k, k]
    return x, True


@_jit
def bordered_solve(window, lower, upper, border_columns, border_rows, corner, rhs):
    """Solve [[A, B], [C, D]] x = rhs: A banded (the films), bordered by a few dense rows and columns.

    A in band storage (:func:`band_factor`, overwritten), B (F, b), C (b, F), D (b, b), rhs
    (F + b,). The Schur complement D - C A^-1 B takes the bordering unknowns (modes and rigid
    motion), so the cost grows linearly with the film size F. Returns (x, ok).

    :func:`bordered_factor` and :func:`bordered_back` do the same in two parts (the factors kept
    for more right-hand sides); this one pass solves A for the right-hand side beside B's columns,
    which Newton's single solve per factorisation needs: built from the two parts instead, the
    default cycle took 0.260 s against 0.240 s (bench_cycle.py --against, same run).
    """
    size = window.shape[0]
    border = corner.shape[0]
    pivots, multipliers, ok = band_factor(window, lower, upper)
    if not ok:
        return rhs.copy(), False
    solved = np.empty((size, border + 1))
    for c in range(size):  # loops, not slice assignments (see smallest)
        solved[c, 0] = rhs[c]
        for j in range(border):
            solved[c, j + 1] = border_columns[c, j]
    band_solve(window, lower, upper, pivots, multipliers, solved)
    schur = corner.copy()
    reduced = rhs[size:].copy()
    for i in range(border):
        for c in range(size):
            weight = border_rows[i, c]
            if weight != 0.0:
                reduced[i] -= weight * solved[c, 0]
                for j in range(border):
                    schur[i, j] -= weight * solved[c, j + 1]
    tail, ok = dense_solve(schur, reduced)
    x = np.empty(size + border)
    for j in range(border):  # a loop, not a slice assignment (see smallest)
        x[size + j] = tail[j]
    for c in range(size):
        total = solved[c, 0]
        for j in range(border):
            total -= solved[c, j + 1] * tail[j]
        x[c] = total
    return x, ok


@_jit
def bordered_factor(window, lower, upper, border_columns, border_rows, corner):
    """The factors of :func:`bordered_solve`'s matrix, for any number of right-hand sides.

    Returns (pivots, multipliers, A^-1 B (F, b), the Schur complement D - C A^-1 B (b, b), ok);
    ``window`` is overwritten by A's band factors (:func:`band_factor`).
    """
    size = window.shape[0]
    border = corner.shape[0]
    pivots, multipliers, ok = band_factor(window, lower, upper)
    solved_columns = np.empty((size, border))
    schur = corner.copy()
    if not ok:
        return pivots, multipliers, solved_columns, schur, False
    for c in range(size):  # loops, not slice assignments (see smallest)
        for j in range(border):
            solved_columns[c, j] = border_columns[c, j]
    band_solve(window, lower, upper, pivots, multipliers, solved_columns)
    for i in range(border):
        for c in range(size):
            weight = border_rows[i, c]
            if weight != 0.0:
                for j in range(border):
                    schur[i, j] -= weight * solved_columns[c, j]
    return pivots, multipliers, solved_columns, schur, True


@_jit
def bordered_back(window, lower, upper, pivots, multipliers, solved_columns, border_rows, schur, rhs):
    """x of :func:`bordered_solve` from the factors of :func:`bordered_factor`; rhs (F + b,). Returns (x, ok)."""
    x, ok = bordered_back_many(window, lower, upper, pivots, multipliers, solved_columns, border_rows, schur,
                               rhs.reshape((1, rhs.size)))  # fmt: skip
    return x[0], ok[0]


@_jit
def bordered_back_many(window, lower, upper, pivots, multipliers, solved_columns, border_rows, schur, rhs):
    """:func:`bordered_back` of the right-hand sides rhs (p, F + b), in one pass over the factors
    (each side's bits those of its own solve). Returns (x (p, F + b), ok (p,)).

    Its last steps are bordered_solve's, on the right-hand sides' own columns: bordered_solve keeps
    its column beside B's in one array for its single pass, which a shared helper would split."""
    size = window.shape[0]
    border = schur.shape[0]
    count = rhs.shape[0]
    # Every array below keeps the right-hand sides along its last, contiguous axis, and each sum
    # runs over the same terms in the same order as for one side alone.
    solved = np.empty((size, count))
    for c in range(size):
        for p in range(count):
            solved[c, p] = rhs[p, c]
    band_solve(window, lower, upper, pivots, multipliers, solved)
    reduced = np.empty((border, count))
    for i in range(border):
        for p in range(count):
            reduced[i, p] = rhs[p, size + i]
        for c in range(size):
            weight = border_rows[i, c]
            if weight != 0.0:
                for p in range(count):
                    reduced[i, p] -= weight * solved[c, p]
    tails, solvable = dense_solve_columns(schur, reduced)
    x = np.empty((count, size + border))
    for p in range(count):
        for j in range(border):
            x[p, size + j] = tails[j, p]
    total = np.empty(count)
    for c in range(size):
        for p in range(count):
            total[p] = solved[c, p]
        for j in range(border):
            entry = solved_columns[c, j]
            for p in range(count):
                total[p] -= entry * tails[j, p]
        for p in range(count):
            x[p, c] = total[p]
    return x, np.full(count, solvable)
