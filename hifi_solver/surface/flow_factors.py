"""Homogenised Reynolds flow and shear factors of a rough gap (Sahlin et al. 2007/2010; docs/model.md 3.6).

The rough surface is at rest and a smooth counter surface slides over it in +x (x the sliding,
axial direction, axis 0 of the height map). On the periodic cell, with g the local gap and
k = g^3, the correctors solve

    div(k (e_x + grad chi_p)) = 0,    div(k (e_y + grad chi_q)) = 0,    div(k grad chi_c - g e_x) = 0,

and the homogenised coefficients are a11 = <k (1 + d chi_p/dx)>, a22 = <k (1 + d chi_q/dy)>,
b12 = <g - k d chi_c/dx>, h_T = <g>; the mean flux is -a11/(12 eta) dp/dx + (U/2) b12. The mean
wall shear on the smooth face is -s_p dp/dx - eta U s_c with s_p = <g (1 + d chi_p/dx)> / 2 and
s_c = <1/g> + 3 <g d chi_c/dx> (from the local Couette-Poiseuille profile).

Discretisation: pixels are cells of constant gap, cell-centred unknowns, one flux per face. The
face conductance and Couette face gap are the exact ones of the two half cells in series,
k_f = 2 g_i^3 g_j^3 / (g_i^3 + g_j^3) and g_f = g_i g_j (g_i^2 + g_j^2) / (g_i^3 + g_j^3), so a
gap that varies along x only (transverse ridges) is solved exactly on any grid; the shear
factors average the exact half-cell stresses. Second order for smooth 2D gaps.

Contact: a closed pixel (g = 0) carries no flow and no fluid shear (its friction is the boundary
friction of the contact pressure); faces next to it have zero conductance. Each connected
cluster of open pixels, and each closed pixel, gets one pinned corrector value, so no system is
singular; a cluster that does not wrap around the cell (no percolation) carries no mean flow,
which is how a11 goes to zero as the gap closes. In the shear factors a film thinner than
``min_film`` counts as ``min_film`` thick (10 nm by default): thinner films are boundary
films, and 1/g would otherwise be set by the pixels next to the contact edges.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hifi_solver.surface.contact import ContactCurve, check_separations
from hifi_solver.surface.topography import validate_heights

if TYPE_CHECKING:  # scipy is imported where it is used: importing this module stays cheap
    from scipy.sparse import csc_matrix

__all__ = ["FlowFactors", "cell_flow_factors", "compute_flow_factors"]

# Thinnest film that carries viscous shear [m] (module docstring): the scale of the adsorbed and
# tribo-films on a run-in liner, whose shear is boundary friction. In heavy contact s_c depends
# on it (at 25 % contact area it is ~6x larger with 1 nm, and jagged in the separation), so it
# is a named parameter.
MIN_FILM = 10e-9

# Faces conducting less than this share of the best face are closed (see _open_faces).
CLOSED_FACE = 1e-12


@dataclass(frozen=True)
class FlowFactors:
    """Homogenised coefficients over the separations, the rough surface at rest (docs/model.md 3.6).

    Arrays of the n separations: ``separation`` [m]; ``a11``, ``a22`` [m^3] Poiseuille
    coefficients along and across the sliding direction; ``b12`` [m] Couette coefficient for
    the smooth surface sliding; ``mean_gap`` h_T [m]; ``shear_p`` s_p [m] and ``shear_c`` s_c
    [1/m] shear factors on the smooth face; ``open_fraction`` [-] share of open pixels.
    """

    separation: NDArray
    a11: NDArray
    a22: NDArray
    b12: NDArray
    mean_gap: NDArray
    shear_p: NDArray
    shear_c: NDArray
    open_fraction: NDArray


def _face_values(g_here: NDArray, g_next: NDArray) -> tuple[NDArray, NDArray]:
    """Conductance k_f [m^3] and Couette gap g_f [m] of the faces between two pixel arrays (0 if one is closed)."""
    cube_here, cube_next = g_here**3, g_next**3
    total = cube_here + cube_next
    safe = np.where(total > 0, total, 1.0)
    conductance = np.where(total > 0, 2 * cube_here * cube_next / safe, 0.0)
    couette = np.where(total > 0, g_here * g_next * (g_here**2 + g_next**2) / safe, 0.0)
    return conductance, couette


def _open_faces(g: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Face conductances kx, ky and Couette gaps gx of a scaled gap ``g`` (n_x, n_y), near-closed faces zeroed.

    The x faces lie between [i, j] and [i + 1, j], the y faces between [i, j] and [i, j + 1]
    (periodic); all three arrays have the shape of ``g``, in its units (k ~ g^3).
    """
    kx, gx = _face_values(g, np.roll(g, -1, axis=0))  # face between [i, j] and [i + 1, j]
    ky, _ = _face_values(g, np.roll(g, -1, axis=1))  # face between [i, j] and [i, j + 1]
    # A face conducting less than this share of the best one is closed: its flow is below the
    # round-off of the cell's mean flow, and keeping it would leave near-singular pivots.
    closed = CLOSED_FACE * max(kx.max(), ky.max())
    return np.where(kx > closed, kx, 0.0), np.where(kx > closed, gx, 0.0), np.where(ky > closed, ky, 0.0)


def _pinned_system(kx: NDArray, ky: NDArray, aspect: float) -> tuple[csc_matrix, NDArray]:
    """The corrector operator (n, n) with one pinned value per cluster, CSC, and ``keep`` (n,): 0 on the pinned rows.

    ``kx``, ``ky`` the face conductances (n_x, n_y); ``aspect`` dy / dx [-]. Pixels are linked
    by their open faces; each connected cluster of open pixels, and each closed pixel, gets one
    pinned (identity) row so that the system is not singular.
    """
    import scipy.sparse as sparse
    from scipy.sparse.csgraph import connected_components

    nx, ny = kx.shape
    n = kx.size
    index = np.arange(n).reshape(nx, ny)
    east, north = np.roll(index, -1, axis=0).ravel(), np.roll(index, -1, axis=1).ravel()
    here = index.ravel()
    wx, wy = kx.ravel(), ky.ravel() / aspect**2
    rows = np.concatenate([here, east, here, north])
    cols = np.concatenate([east, here, north, here])
    links = sparse.csr_matrix((np.concatenate([wx, wx, wy, wy]), (rows, cols)), shape=(n, n))
    links.eliminate_zeros()  # connectivity below is read from the stored entries
    laplacian = sparse.diags(np.asarray(links.sum(axis=1)).ravel()) - links

    # One pinned corrector per connected cluster of open pixels and per closed pixel.
    _, labels = connected_components(links, directed=False)
    _, first = np.unique(labels, return_index=True)
    keep = np.ones(n)
    keep[first] = 0.0
    pin = sparse.diags(keep)
    return (pin @ laplacian @ pin + sparse.diags(1.0 - keep)).tocsc(), keep


def _divergence_x(face: NDArray) -> NDArray:
    """Net outflow through the x faces of each pixel, flattened to (n,)."""
    return (face - np.roll(face, 1, axis=0)).ravel()


def _divergence_y(face: NDArray, aspect: float) -> NDArray:
    """Net outflow through the y faces of each pixel, in units of dx, flattened to (n,)."""
    return ((face - np.roll(face, 1, axis=1)) / aspect).ravel()


def _gradient_x(chi: NDArray) -> NDArray:
    """Difference of a pixel field across each x face (to the pixel at i + 1), per pixel length."""
    return np.roll(chi, -1, axis=0) - chi


def _correctors(kx: NDArray, gx: NDArray, ky: NDArray, aspect: float) -> tuple[NDArray, NDArray, NDArray]:
    """The cell correctors chi_p, chi_q, chi_c (n_x, n_y) of the three cell problems (module docstring)."""
    from scipy.sparse.linalg import splu

    system, keep = _pinned_system(kx, ky, aspect)
    rhs = np.column_stack([_divergence_x(kx), _divergence_y(ky, aspect), -_divergence_x(gx)]) * keep[:, None]
    # The pinned system is symmetric positive definite: no pivoting is needed, and a symmetric
    # fill-reducing ordering keeps the factor small (partial pivoting can cost 30x here).
    factor = splu(system, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    solution = factor.solve(rhs)
    chi_p, chi_q, chi_c = (solution[:, m].reshape(kx.shape) for m in range(3))
    return chi_p, chi_q, chi_c


def _homogenised(
    g: NDArray,
    faces: tuple[NDArray, NDArray, NDArray],
    chi: tuple[NDArray, NDArray, NDArray],
    *,
    aspect: float,
    scale: float,
    min_film: float,
) -> dict[str, float]:
    """:func:`cell_flow_factors`' result from the scaled gap ``g``, its faces (kx, gx, ky) and correctors.

    ``g`` and the faces are in units of ``scale`` [m], the largest gap; the factors returned are in SI.
    """
    kx, gx, ky = faces
    chi_p, chi_q, chi_c = chi
    poiseuille_x = kx * (1 + _gradient_x(chi_p))  # x-face flux of the chi_p problem
    poiseuille_y = ky * (1 + (np.roll(chi_q, -1, axis=1) - chi_q) / aspect)
    couette_x = gx - kx * _gradient_x(chi_c)

    # Half-cell stresses on the smooth face: with a face flux Q in a half cell of gap g,
    # g (1 + chi_p') = Q / g^2 and g chi_c' = 1/g - B / g^2.
    open_pixels = g > 0
    film = np.where(open_pixels, np.maximum(g, min_film / scale), 1.0)
    weight = open_pixels / film**2
    mean_q = (poiseuille_x + np.roll(poiseuille_x, 1, axis=0)) / 2
    mean_b = (couette_x + np.roll(couette_x, 1, axis=0)) / 2
    shear_p = float(np.mean(mean_q * weight)) / 2
    shear_c = float(np.mean(open_pixels * 4 / film - 3 * mean_b * weight))
    return {
        "a11": float(poiseuille_x.mean()) * scale**3,
        "a22": float(poiseuille_y.mean()) * scale**3,
        "b12": float(couette_x.mean()) * scale,
        "mean_gap": float(g.mean()) * scale,
        "shear_p": shear_p * scale,
        "shear_c": shear_c / scale,
        "open_fraction": float(open_pixels.mean()),
    }


def cell_flow_factors(
    gap: ArrayLike, pixel_size: float | tuple[float, float], *, min_film: float = MIN_FILM
) -> dict[str, float]:
    """Flow and shear factors of one periodic gap field ``gap`` [m] (n_x, n_y), >= 0, zero where closed.

    Returns a11, a22 [m^3], b12, mean_gap, shear_p [m], shear_c [1/m] and open_fraction [-].
    """
    g, (dx, dy) = validate_heights(gap, pixel_size)
    if np.any(g < 0):
        raise ValueError(f"gap has negative values (min {g.min():.3g} m): a gap field is >= 0, zero where closed")
    if not min_film > 0:
        raise ValueError(f"min_film = {min_film!r} is not allowed: must be > 0 [m]")
    scale = float(g.max())
    if scale == 0.0:  # fully closed: nothing flows, no fluid shear
        return dict.fromkeys(("a11", "a22", "b12", "mean_gap", "shear_p", "shear_c", "open_fraction"), 0.0)
    # Solved in units of the largest gap and the pixel length dx, scaled back at the end.
    g = g / scale
    aspect = dy / dx
    faces = _open_faces(g)
    chi = _correctors(*faces, aspect)
    return _homogenised(g, faces, chi, aspect=aspect, scale=scale, min_film=min_film)


def compute_flow_factors(
    heights: ArrayLike,
    pixel_size: float | tuple[float, float],
    separations: ArrayLike,
    *,
    contact: ContactCurve | None = None,
    min_film: float = MIN_FILM,
    progress: Callable[[int], None] | None = None,
) -> FlowFactors:
    """Flow and shear factors of a periodic rough surface at rest versus mean separation.

    ``heights`` [m] (n_x, n_y) indexed [i_x, i_y], x the sliding direction, mean removed here;
    ``separations`` [m] strictly increasing. The gap at separation d is the deformed gap of
    ``contact`` (a :class:`ContactCurve` on these heights and separations), or without it the
    rigid gap max(d - heights, 0). The Couette coefficient is for the rough surface at rest; the
    film model turns it into 2 h_T - b12 for the moving liner (docs/model.md 3.6). ``progress``,
    if given, is called with 1 after each separation.
    """
    h, pixel = validate_heights(heights, pixel_size)
    h = h - h.mean()
    d = check_separations(separations)
    if contact is not None:
        if contact.gaps.shape != (d.size, *h.shape) or not np.allclose(contact.separation, d, rtol=0, atol=1e-15):
            raise ValueError(
                f"contact does not match: its separations {contact.separation.tolist()} and gap shape "
                f"{contact.gaps.shape} must equal separations {d.tolist()} and ({d.size}, *{h.shape})"
            )
        gaps = contact.gaps
    else:
        gaps = np.clip(d[:, None, None] - h[None], 0.0, None)
    rows = []
    for k in range(d.size):
        rows.append(cell_flow_factors(gaps[k], pixel, min_film=min_film))
        if progress is not None:
            progress(1)
    columns = {name: np.array([row[name] for row in rows]) for name in rows[0]}
    return FlowFactors(separation=d, **columns)
