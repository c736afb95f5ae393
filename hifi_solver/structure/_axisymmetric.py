"""Axisymmetric linear elasticity on a meshed (r, z) profile: the generic part of the section model.

Coordinates are (r, z): r the radius from the cylinder axis, z axial, both [m]; point arrays have
shape (2, n) with row 0 = r, row 1 = z. The displacement is (u_r, u_z) and the strains are

    eps = [du_r/dr, du_z/dz, u_r/r, gamma_rz = du_r/dz + du_z/dr],

so the strain energy per radian of circumference is 1/2 int eps^T D eps r dA. Every integral here
carries the weight r and is "per radian": multiply by 2 pi for the whole ring, divide by a
radius R to get a quantity per unit circumference at R.

The mesh: straight-sided triangles from a Delaunay triangulation of points placed on the
boundary and interface segments (pieces at most the local spacing h long) and of hexagonal
lattices of spacing h (h doubling away from refinement boxes), each lattice point kept at least
0.6 times the larger of h and the piece length away from every segment piece. A piece then has
an empty diametral circle (it is a Gabriel edge), so it is an edge of the triangulation: the
mesh conforms to the boundary and to the material interfaces, which is checked, never assumed.
Elements are quadratic (P2) Lagrange triangles.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import skfem
from scipy import sparse
from scipy.spatial import Delaunay
from skfem.element.discrete_field import DiscreteField

__all__ = [
    "LEVEL_WIDTH",
    "Arc",
    "ElasticFE",
    "Line",
    "Material",
    "MeshMorph",
    "build_fe",
    "isotropic",
    "mesh_profile",
    "morph_mesh",
    "refine_mesh",
    "slotted_web",
    "strains",
    "traction_load",
    "triangle_estimate",
]

# Lattice points closer to a segment piece than this many times the larger of the piece length
# and their own spacing are dropped: above 1/2 every piece has an empty diametral circle (a
# Gabriel edge, so it is in the Delaunay triangulation); 0.6 leaves margin and avoids slivers.
_LATTICE_CLEARANCE = 0.6

# Each coarsening level of a graded mesh spans this many of its own lattice spacings. 3 since solver
# 0.4.0 (4 before): 16 % fewer DOFs on the default section when it changed, for the same cycle
# figures (docs/model.md 3.8.1); 2 makes slivers (tests/hifi_solver/structure/test_section.py's angle bound).
LEVEL_WIDTH = 3.0


# -- geometry ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Line:
    """A straight segment from ``start`` to ``end``, (r, z) [m]."""

    start: tuple[float, float]
    end: tuple[float, float]

    def at(self, s: np.ndarray) -> np.ndarray:
        """Points at fractions s (k,) of the way from start to end, shape (k, 2)."""
        a, b = np.asarray(self.start), np.asarray(self.end)
        return a + s[:, None] * (b - a)

    def length(self) -> float:
        return float(np.hypot(self.end[0] - self.start[0], self.end[1] - self.start[1]))


@dataclass(frozen=True)
class Arc:
    """A circular arc about ``centre`` from ``start`` to ``end`` (both on the circle), (r, z) [m].

    ``clockwise`` gives the sense of travel; the arc is the one swept that way.
    """

    centre: tuple[float, float]
    start: tuple[float, float]
    end: tuple[float, float]
    clockwise: bool

    def _angles(self) -> tuple[float, float, float]:
        c = np.asarray(self.centre)
        a, b = np.asarray(self.start) - c, np.asarray(self.end) - c
        t0, t1 = math.atan2(a[1], a[0]), math.atan2(b[1], b[0])
        if self.clockwise and t1 > t0:
            t1 -= 2 * math.pi
        if not self.clockwise and t1 < t0:
            t1 += 2 * math.pi
        return float(np.hypot(*a)), t0, t1

    def at(self, s: np.ndarray) -> np.ndarray:
        radius, t0, t1 = self._angles()
        t = t0 + s * (t1 - t0)
        return np.asarray(self.centre) + radius * np.column_stack((np.cos(t), np.sin(t)))

    def length(self) -> float:
        radius, t0, t1 = self._angles()
        return radius * abs(t1 - t0)


Segment = Line | Arc


def _discretise(segments: Sequence[Segment], spacing) -> list[np.ndarray]:
    """Points along each segment, ends included, pieces at most the local ``spacing(points)`` [m] long.

    The pieces are equal steps of the integral of ds / spacing, so a graded size varies smoothly.
    The spacing is evaluated once for the samples of all segments (it is a tree query).
    """
    samples = np.linspace(0.0, 1.0, 201)
    local = spacing(np.concatenate([segment.at(samples) for segment in segments])).reshape(len(segments), -1)
    out = []
    for segment, size in zip(segments, local, strict=True):
        density = np.concatenate(([0.0], np.cumsum(0.5 * (1 / size[1:] + 1 / size[:-1]) * np.diff(samples))))
        density *= segment.length()
        n = max(1, math.ceil(density[-1] - 1e-9))
        points = segment.at(np.interp(np.linspace(0.0, density[-1], n + 1), density, samples))
        points[0], points[-1] = segment.start, segment.end  # ends exactly as given: neighbours share them
        out.append(points)
    return out


def _inside(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon test; points (n, 2), polygon vertices (m, 2) in order.

    A point's horizontal ray crosses edge k when y0_k <= y < y1_k (or the other way round), so
    with the points sorted by y each edge's candidates are one contiguous run, found by binary
    search: the work grows with the crossings, not with points times edges.
    """
    x, y = points[:, 0], points[:, 1]
    order = np.argsort(y, kind="stable")
    sorted_y = y[order]
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    first = np.searchsorted(sorted_y, np.minimum(y0, y1), side="left")
    stop = np.searchsorted(sorted_y, np.maximum(y0, y1), side="left")
    runs = stop - first
    edge = np.repeat(np.arange(len(polygon)), runs)
    position = np.arange(runs.sum()) - np.repeat(np.cumsum(runs) - runs, runs) + np.repeat(first, runs)
    point = order[position]
    crossing = x0[edge] + (y[point] - y0[edge]) * (x1[edge] - x0[edge]) / (y1[edge] - y0[edge])
    crossings = np.bincount(point[x[point] < crossing], minlength=len(points))
    return crossings % 2 == 1


def _box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Distance [m] from points (n, 2) to the nearest box (k, 4) = (r_lo, z_lo, r_hi, z_hi); inf if none."""
    if len(boxes) == 0:
        return np.full(len(points), np.inf)
    dr = np.maximum(np.maximum(boxes[None, :, 0] - points[:, None, 0], points[:, None, 0] - boxes[None, :, 2]), 0)
    dz = np.maximum(np.maximum(boxes[None, :, 1] - points[:, None, 1], points[:, None, 1] - boxes[None, :, 3]), 0)
    return np.min(np.hypot(dr, dz), axis=1)


class _Grading:
    """Where a graded mesh coarsens: level 0 (spacing ``size``) in the refine boxes (k, 4), up to
    ``levels`` away from them, each level ``LEVEL_WIDTH`` of its spacings wide; and at most
    ``arc_level`` on and near the boundary's arcs, growing from there the same way. The arcs'
    level bounds their chords: a chord h on a circle of radius R cuts off about h^3 / (12 R) of
    area, so chords on the coarsest level would cost a section its mass."""

    def __init__(self, boundary: Sequence[Segment], size: float, refine: Sequence[tuple[float, float, float, float]],
                 levels: int, arc_level: int | None) -> None:  # fmt: skip
        from scipy.spatial import cKDTree

        self.boxes = np.asarray(refine, dtype=float).reshape(-1, 4)
        self.size, self.levels, self.arc_level = size, levels, arc_level
        arcs = [segment for segment in boundary if isinstance(segment, Arc)] if arc_level is not None else []
        # the arcs sampled at the finest spacing: their distance to within half of it
        samples = [arc.at(np.linspace(0.0, 1.0, math.ceil(arc.length() / size) + 1)) for arc in arcs]
        self.arcs = cKDTree(np.concatenate(samples)) if samples else None

    def level(self, points: np.ndarray) -> np.ndarray:
        """The coarsening level at points (n, 2): integers in [0, levels]."""
        if self.levels == 0:
            return np.zeros(len(points), dtype=int)
        far = _box_distance(points, self.boxes) / (LEVEL_WIDTH * self.size)
        level = np.floor(np.log2(1 + far)).astype(int)
        if self.arcs is not None and self.arc_level < self.levels:  # else the arcs change no level
            base = self.arc_level
            reach = LEVEL_WIDTH * self.size * 2.0**base * (2.0 ** (self.levels - base) - 1)  # beyond: no effect
            distance, _ = self.arcs.query(points, distance_upper_bound=reach)
            distance = np.minimum(distance, reach)  # inf where no sample is within reach
            near_arcs = base + np.floor(np.log2(1 + distance / (LEVEL_WIDTH * self.size * 2.0**base))).astype(int)
            level = np.minimum(level, near_arcs)
        return np.minimum(level, self.levels)

    def spacing(self, points: np.ndarray) -> np.ndarray:
        """The element size [m] at points (n, 2)."""
        return self.size * 2.0 ** self.level(points)

    def may_be_on(self, points: np.ndarray, level: int) -> np.ndarray:
        """False where points (n, 2) are certainly not on ``level``, by a bounding box test (a
        superset of ``self.level(points) == level``, for a lattice before :meth:`level`).

        Below the coarsest level and the arcs' level, a point's level is that of its distance d
        to the refine boxes, floor(log2(1 + d / (LEVEL_WIDTH size))), which is ``level`` only for
        d < LEVEL_WIDTH size (2^(level + 1) - 1).
        """
        if self.levels == 0 or level >= self.levels or (self.arcs is not None and level >= self.arc_level):
            return np.ones(len(points), dtype=bool)
        reach = LEVEL_WIDTH * self.size * (2.0 ** (level + 1) - 1) * (1 + 1e-9)  # 1e-9: log2's round-off
        lo, hi = self.boxes[:, :2].min(axis=0) - reach, self.boxes[:, 2:].max(axis=0) + reach
        return np.all((points >= lo) & (points <= hi), axis=1)


def triangle_estimate(
    boundary: Sequence[Segment],
    size: float,
    *,
    refine: Sequence[tuple[float, float, float, float]] = (),
    levels: int = 0,
    arc_level: int | None = None,
    samples: int = 200,
) -> float:
    """About how many triangles :func:`mesh_profile` makes of a profile, without meshing it.

    The integral of dA / a(h) over the profile, a(h) = sqrt(3)/4 h^2 the area of a lattice
    triangle of the local spacing h, by the midpoint rule on a ``samples``-square grid over its
    bounding box: a few milliseconds for any size, where meshing grows as size^-2.
    """
    polygon = np.concatenate([segment.at(np.linspace(0.0, 1.0, 33))[:-1] for segment in boundary])
    lo, hi = polygon.min(axis=0), polygon.max(axis=0)
    cell = (hi - lo) / samples
    axes = [lo[k] + cell[k] * (np.arange(samples) + 0.5) for k in range(2)]
    points = np.column_stack([grid.ravel() for grid in np.meshgrid(*axes, indexing="ij")])
    points = points[_inside(points, polygon)]
    spacing = _Grading(boundary, size, refine, levels, arc_level).spacing(points)
    return float(np.sum(cell[0] * cell[1] / (math.sqrt(3) / 4 * spacing**2)))


def _merged_pieces(chains: list[np.ndarray], scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The distinct points (m, 2) [m] of the discretised segments ``chains`` and their pieces (k, 2) as point indices.

    ``scale`` [m] is the profile's size: points closer than 1e-9 of it are one point.
    """
    # Shared segment ends are given with the same coordinates; rounding merges them robustly.
    key = np.round(np.concatenate(chains) / (1e-9 * scale)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    fixed = np.concatenate(chains)[first]
    piece_ids, offset = [], 0
    for chain in chains:
        ids = inverse[offset : offset + len(chain)]
        piece_ids.append(np.column_stack((ids[:-1], ids[1:])))
        offset += len(chain)
    return fixed, np.concatenate(piece_ids)


def _graded_lattice(grading: _Grading, polygon: np.ndarray, size: float, levels: int) -> np.ndarray:
    """Hexagonal lattice points (n, 2) [m] inside ``polygon`` (m, 2), each from the lattice of its own level.

    Level k's lattice has spacing ``size`` 2^k [m].
    """
    from scipy.spatial import cKDTree

    lo, hi = polygon.min(axis=0), polygon.max(axis=0)
    lattice = np.zeros((0, 2))
    for k in range(levels + 1):
        h = size * 2.0**k
        rows = np.arange(lo[1], hi[1] + h, h * math.sqrt(3) / 2)
        cols = np.arange(lo[0] - h, hi[0] + h, h)
        shift = 0.5 * h * (np.arange(len(rows)) % 2)
        points = np.column_stack(((cols[None, :] + shift[:, None]).ravel(), np.repeat(rows, len(cols))))
        points = points[grading.may_be_on(points, k)]
        points = points[grading.level(points) == k]
        points = points[_inside(points, polygon)]
        if len(lattice) and len(points):
            # Where a coarser lattice meets a finer one, points closer than 0.7 of the coarse
            # spacing to a finer point would make slivers.
            near, _ = cKDTree(lattice).query(points)
            points = points[near > 0.7 * h]
        lattice = np.concatenate((lattice, points))
    return lattice


def _clear_of_pieces(lattice: np.ndarray, grading: _Grading, fixed: np.ndarray, pieces: np.ndarray) -> np.ndarray:
    """The ``lattice`` points (n, 2) [m] that keep the clearance (``_LATTICE_CLEARANCE``) from every piece.

    ``pieces`` (k, 2) are index pairs into the segment points ``fixed`` (m, 2) [m].
    """
    from scipy.spatial import cKDTree

    starts, ends = fixed[pieces[:, 0]], fixed[pieces[:, 1]]
    lengths = np.hypot(*(ends - starts).T)
    own = grading.spacing(lattice)
    reach = _LATTICE_CLEARANCE * max(float(lengths.max()), float(own.max())) + float(lengths.max()) / 2
    candidates = cKDTree((starts + ends) / 2).query_ball_point(lattice, reach)
    point = np.repeat(np.arange(len(lattice)), [len(c) for c in candidates])
    piece = np.concatenate([np.asarray(c, dtype=int) for c in candidates] + [np.zeros(0, dtype=int)])
    d = ends[piece] - starts[piece]
    t = np.clip(np.einsum("ij,ij->i", lattice[point] - starts[piece], d) / lengths[piece] ** 2, 0.0, 1.0)
    gap = np.hypot(*(lattice[point] - starts[piece] - t[:, None] * d).T)
    # the clearance holds for each piece against the larger of its length and the point's spacing
    too_close = gap <= _LATTICE_CLEARANCE * np.maximum(lengths[piece], own[point])
    keep = np.bincount(point[too_close], minlength=len(lattice)) == 0
    return lattice[keep]


def _triangulate(nodes: np.ndarray, polygon: np.ndarray, size: float) -> np.ndarray:
    """Delaunay triangles (m, 3) of ``nodes`` (n, 2) [m] inside ``polygon``, counter-clockwise.

    Raises RuntimeError for a degenerate triangle (area below 1e-12 ``size``^2) or an unused node.
    """
    triangles = Delaunay(nodes).simplices
    centroids = nodes[triangles].mean(axis=1)
    triangles = triangles[_inside(centroids, polygon)]
    signed = _signed_areas(nodes, triangles)
    if np.any(np.abs(signed) <= 1e-12 * size**2) or len(np.unique(triangles)) < len(nodes):
        # A flat triangle or a point Qhull left out (collinear input) would leave a hanging node.
        raise RuntimeError("mesh has a degenerate triangle or an unused point; change the mesh size slightly")
    triangles[signed < 0] = triangles[signed < 0][:, [0, 2, 1]]
    return triangles


def _check_conforming(triangles: np.ndarray, pieces: np.ndarray, count: int) -> None:
    """Raises RuntimeError unless every piece (k, 2) is an edge of the triangles (m, 3) on ``count`` nodes."""
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    sorted_pieces = np.sort(pieces, axis=1)
    # an edge (a, b), a < b, as the one integer a * count + b
    missing = ~np.isin(sorted_pieces[:, 0] * count + sorted_pieces[:, 1], edges[:, 0] * count + edges[:, 1])
    if np.any(missing):
        raise RuntimeError(f"mesh does not conform: {missing.sum()} boundary/interface pieces are not mesh edges")


def mesh_profile(
    boundary: Sequence[Segment],
    interfaces: Sequence[Segment],
    size: float,
    *,
    refine: Sequence[tuple[float, float, float, float]] = (),
    levels: int = 0,
    arc_level: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A conforming triangle mesh of a profile: nodes (2, n_nodes) [m] and triangles (3, n_triangles).

    ``boundary`` is the closed outline, segment after segment, each starting where the previous
    one ended; ``interfaces`` are segments inside the profile (material boundaries) whose ends lie
    on boundary points. ``size`` [m] is the element size; with ``refine`` boxes
    (r_lo, z_lo, r_hi, z_hi) [m] it holds in the boxes and doubles ``levels`` times away from
    them, each level ``LEVEL_WIDTH`` of its spacings wide; ``arc_level``, if given, is the
    coarsest level on the boundary's arcs (see :class:`_Grading`). Raises ValueError for a non-positive
    size or negative levels, RuntimeError if a segment piece is not a mesh edge.
    """
    if not size > 0:
        raise ValueError(f"size = {size!r} is not allowed: expected a mesh size > 0 m")
    if levels < 0 or (levels > 0 and not refine):
        raise ValueError(f"levels = {levels!r} is not allowed: expected >= 0, and refine boxes when > 0")
    grading = _Grading(boundary, size, refine, levels, arc_level)
    chains = _discretise([*boundary, *interfaces], grading.spacing)
    outline = chains[: len(boundary)]
    polygon = np.concatenate([pts[:-1] for pts in outline])
    fixed, pieces = _merged_pieces(chains, float(np.max(np.ptp(polygon, axis=0))))
    lattice = _clear_of_pieces(_graded_lattice(grading, polygon, size, levels), grading, fixed, pieces)
    nodes = np.concatenate((fixed, lattice))
    triangles = _triangulate(nodes, polygon, size)
    _check_conforming(triangles, pieces, len(nodes))
    return nodes.T.copy(), triangles.T.copy()


def _signed_areas(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Twice the signed area [m^2] of triangles (m, 3) of points (n, 2): > 0 counter-clockwise."""
    a, b, c = (points[triangles[:, k]] for k in range(3))
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def refine_mesh(nodes: np.ndarray, triangles: np.ndarray, times: int) -> tuple[np.ndarray, np.ndarray]:
    """Split every triangle into four, ``times`` times: nested meshes of one discrete geometry."""
    mesh = skfem.MeshTri(nodes, triangles).refined(times)
    return mesh.p, mesh.t


def _locate(points: np.ndarray, segment: Segment, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Which points (n, 2) lie on a segment (within ``tolerance`` [m]), and their fractions along
    it (a Line's length, an Arc's angle): (n,) bool and (n,) float."""
    if isinstance(segment, Line):
        a, b = np.asarray(segment.start), np.asarray(segment.end)
        fraction = (points - a) @ (b - a) / ((b - a) @ (b - a))
        distance = np.hypot(*(points - a - fraction[:, None] * (b - a)).T)
    else:
        radius, t0, t1 = segment._angles()
        relative = points - np.asarray(segment.centre)
        sweep = t1 - t0
        # the angle from the start in the sense of travel, in [0, 2 pi)
        turned = np.mod((np.arctan2(relative[:, 1], relative[:, 0]) - t0) * np.sign(sweep), 2 * math.pi)
        turned[turned > 2 * math.pi - tolerance / radius] = 0.0  # the start, seen from just behind it
        fraction = turned / abs(sweep)
        distance = np.abs(np.hypot(*relative.T) - radius)
    slack = tolerance / segment.length()
    return (distance <= tolerance) & (fraction >= -slack) & (fraction <= 1 + slack), np.clip(fraction, 0.0, 1.0)


def morph_mesh(nodes: np.ndarray, triangles: np.ndarray, segments: Sequence[Segment],
               moved_segments: Sequence[Segment]) -> np.ndarray:  # fmt: skip
    """The nodes (2, n) [m] of a mesh of ``segments`` (the outline and interfaces it was made for)
    moved onto ``moved_segments``, the same segments of another profile; the triangles stay.

    A node on a segment keeps its fraction along it (of a Line's length, of an Arc's angle), so the
    moved boundary lies on the moved outline; the other nodes follow the harmonic extension of
    those moves (P1 Laplace on the mesh, a node on a refined arc's chord among them). The moved
    nodes are a smooth function of the segments' ends: sections of neighbouring designs on one
    mesh, whose differences have none of a new mesh's jumps. Raises ValueError if the segments
    differ in number or kind, or if the move turns a triangle inside out. :class:`MeshMorph`
    keeps the work that depends on the mesh alone, for many moves of one mesh.
    """
    return MeshMorph.of(nodes, triangles, segments).onto(moved_segments)


@dataclass(frozen=True, eq=False)
class MeshMorph:
    """A mesh of ``segments``, ready to move onto the same segments of other profiles
    (:func:`morph_mesh`): which nodes lie on which segment and where along it, and the
    factorised Laplacian of the free nodes, both the mesh's alone.

    ``nodes`` (2, n) [m], ``triangles`` (3, m); ``placements``: per segment, the indices of the
    nodes it places and their fractions along it; ``free``/``fixed``: the nodes the harmonic
    extension moves and those the segments place; ``coupling`` the Laplacian's free-fixed block.
    """

    nodes: np.ndarray
    triangles: np.ndarray
    kinds: tuple[str, ...]
    placements: tuple[tuple[np.ndarray, np.ndarray], ...]
    free: np.ndarray
    fixed: np.ndarray
    coupling: object
    factor: object

    @classmethod
    def of(cls, nodes: np.ndarray, triangles: np.ndarray, segments: Sequence[Segment]) -> MeshMorph:
        """The morph of the mesh (nodes (2, n) [m], triangles (3, m)) made for ``segments``."""
        from scipy.sparse.linalg import splu
        from skfem.models.poisson import laplace

        points = nodes.T
        scale = float(np.max(np.ptp(points, axis=0)))
        placed = np.zeros(len(points), dtype=bool)
        placements = []
        for segment in segments:
            on, fraction = _locate(points, segment, 1e-9 * scale)
            on &= ~placed  # a corner keeps its first segment's place, the next one's start
            placements.append((np.flatnonzero(on), fraction[on]))
            placed |= on
        laplacian = laplace.assemble(skfem.Basis(skfem.MeshTri(nodes, triangles), skfem.ElementTriP1())).tocsr()
        free, fixed = np.flatnonzero(~placed), np.flatnonzero(placed)
        interior = laplacian[free][:, free].tocsc()
        return cls(nodes, triangles, tuple(type(segment).__name__ for segment in segments), tuple(placements), free,
                   fixed, laplacian[free][:, fixed], splu(interior))  # fmt: skip

    def onto(self, moved_segments: Sequence[Segment]) -> np.ndarray:
        """The nodes (2, n) [m] moved onto ``moved_segments`` (:func:`morph_mesh`)."""
        moved_kinds = [type(segment).__name__ for segment in moved_segments]
        if list(self.kinds) != moved_kinds:
            raise ValueError(f"the moved profile's segments ({', '.join(moved_kinds)}) are not the mesh's "
                             f"({', '.join(self.kinds)}): a mesh moves only onto a profile of the same "
                             "outline")  # fmt: skip
        points = self.nodes.T
        target = points.copy()
        for (index, fraction), moved in zip(self.placements, moved_segments, strict=True):
            target[index] = moved.at(fraction)
        move = target - points
        move[self.free] = self.factor.solve(np.asfortranarray(-(self.coupling @ move[self.fixed])))
        moved = points + move
        if np.any(np.sign(_signed_areas(moved, self.triangles.T)) != np.sign(_signed_areas(points, self.triangles.T))):
            raise ValueError("the move turns a triangle of the mesh inside out: the profiles are too far apart")
        return moved.T


# -- materials -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Material:
    """An elastic material: the 4x4 matrix D [Pa] on [eps_rr, eps_zz, eps_tt, gamma_rz] and density [kg/m3]."""

    elasticity: tuple[tuple[float, ...], ...]
    density: float


def isotropic(elastic_modulus: float, poisson_ratio: float, density: float) -> Material:
    """Isotropic solid: E [Pa], nu [-], rho [kg/m3]."""
    e, nu = elastic_modulus, poisson_ratio
    lam = e * nu / ((1 + nu) * (1 - 2 * nu))
    mu = e / (2 * (1 + nu))
    d = lam + 2 * mu
    return Material(((d, lam, lam, 0.0), (lam, d, lam, 0.0), (lam, lam, d, 0.0), (0.0, 0.0, 0.0, mu)), density)


def slotted_web(
    elastic_modulus: float, poisson_ratio: float, density: float, solid_fraction: float, hoop_factor: float
) -> Material:
    """The web between drain slots, smeared into an orthotropic solid (docs/model.md 3.8).

    The slots cut the hoop, so the bridges between them carry in-plane (r, z) stress with free
    slot faces: plane stress E/(1 - nu^2), shear modulus G, both scaled by the solid fraction, as
    is the density. The hoop is carried only by bending of the bridges: hoop modulus
    hoop_factor * solid_fraction * E, uncoupled from the in-plane strains.
    """
    e, nu, s = elastic_modulus, poisson_ratio, solid_fraction
    plane = s * e / (1 - nu**2)
    shear = s * e / (2 * (1 + nu))
    hoop = hoop_factor * s * e
    return Material(
        ((plane, nu * plane, 0.0, 0.0), (nu * plane, plane, 0.0, 0.0), (0.0, 0.0, hoop, 0.0), (0.0, 0.0, 0.0, shear)),
        s * density,
    )


# -- finite elements -----------------------------------------------------------------------


class _VectorElement(skfem.ElementVector):
    """skfem's vector element, evaluating each scalar shape function once for all its components.

    skfem's evaluates the scalar function again for every component (twice for P2 vectors in the
    plane, a third of the basis's cost). The last evaluation is kept with the mapping and points
    it was made on, and reused only for those same objects; the fields are those of skfem's.
    """

    _last: tuple | None = None

    def gbasis(self, mapping, X, i, tind=None):
        scalar, component = divmod(i, self.dim)
        last = self._last
        if last is None or not (last[0] is mapping and last[1] is X and last[2] == scalar and last[3] is tind):
            last = self._last = (mapping, X, scalar, tind, self.elem.gbasis(mapping, X, scalar, tind)[0].astuple)
        fields = []
        for field in last[4]:
            if field is None:
                fields.append(None)
            else:
                vector = np.zeros((self.dim, *field.shape))
                vector[component] = field
                fields.append(vector)
        return (DiscreteField(*fields),)


def strains(u, x) -> tuple:
    """The axisymmetric strains [eps_rr, eps_zz, eps_tt, gamma_rz] of a vector field u at points x = (r, z)."""
    return (u.grad[0][0], u.grad[1][1], u[0] / x[0], u.grad[0][1] + u.grad[1][0])


def _stiffness(basis, tables: np.ndarray, material: np.ndarray) -> sparse.csr_matrix:
    """The stiffness int eps(v)^T D eps(u) r dA [N/m per radian] of a vector basis, (N, N) CSR.

    ``tables`` (n_materials, 4, 4): the elasticity D of each material; ``material``
    (n_triangles,): each element's index into them. The element matrices are batched matrix
    products over all elements and quadrature points, one BLAS product per material for the
    stresses (skfem's generic assembly calls a form once per pair of local basis functions: 144
    calls for P2 vectors, five times slower; a batched 4 x 4 product per element, twice slower).
    """
    r = basis.mapping.F(basis.X)[0]  # (n_triangles, n_quadrature)
    strain = np.array([strains(phi, (r,)) for (phi,) in basis.basis])  # (12, 4, n_triangles, n_quadrature)
    count, functions = r.shape[0], strain.shape[0]
    local = np.ascontiguousarray(strain.transpose(2, 0, 3, 1))  # (n_triangles, 12, n_quadrature, 4)
    stressed = np.empty_like(local)
    for index, table in enumerate(tables):
        inside = material == index
        stressed[inside] = local[inside] @ table  # D symmetric: the rows eps^T D
    stressed *= (basis.dx * r)[:, None, :, None]
    # element[e, j, i] = sum over quadrature points and strains of (D eps_j) . eps_i r dA
    element = stressed.reshape(count, functions, -1) @ local.reshape(count, functions, -1).transpose(0, 2, 1)
    dofs = basis.element_dofs.T  # (n_triangles, 12)
    rows = np.broadcast_to(dofs[:, None, :], element.shape)
    cols = np.broadcast_to(dofs[:, :, None], element.shape)
    return sparse.coo_matrix((element.ravel(), (rows.ravel(), cols.ravel())), shape=(basis.N, basis.N)).tocsr()


@dataclass(frozen=True, eq=False)
class ElasticFE:
    """A P2 axisymmetric elasticity model on one mesh, per radian of circumference.

    ``mesh`` (skfem MeshTri), ``basis`` (vector P2 basis), ``stiffness`` [N/m per radian]
    (n_dofs, n_dofs) sparse, ``material`` (n_triangles,) index into ``materials``.
    Integrals of the element density are available from :meth:`integrate`.
    """

    mesh: object
    basis: object
    stiffness: object
    material: np.ndarray
    materials: tuple[Material, ...]

    @property
    def density(self) -> np.ndarray:
        """Density [kg/m3] of each element, shape (n_triangles,)."""
        return np.array([m.density for m in self.materials])[self.material]

    def integrate(self, function, *, weight_density: bool = True) -> float:
        """int f(r, z) [rho] r dA per radian; ``function`` maps (r, z) arrays to values."""
        basis = self.basis
        r, z = basis.mapping.F(basis.X)
        rho = self.density[:, None] if weight_density else 1.0
        return float(np.sum(function(r, z) * rho * r * basis.dx))

    def load(self, fr, fz) -> np.ndarray:
        """Load vector [N per radian] of the body force rho * (fr, fz) [N/kg]; fr, fz map (r, z) to values."""
        basis = self.basis
        r, z = basis.mapping.F(basis.X)  # (n_triangles, n_quadrature)
        weight = self.density[:, None] * r * basis.dx
        field = np.array([np.broadcast_to(fr(r, z), r.shape), np.broadcast_to(fz(r, z), r.shape)]) * weight
        # int rho (f . phi_i) r dA per element and local function, in one pass (as _stiffness): (12, n_triangles)
        values = np.array([np.einsum("ceq,ceq->e", np.asarray(phi), field) for (phi,) in basis.basis])
        return np.bincount(basis.element_dofs.ravel(), values.ravel(), minlength=basis.N)

    def component_dofs(self) -> tuple[np.ndarray, np.ndarray]:
        """Global DOF indices of u_r and u_z, in the order of ``basis.doflocs`` columns of each."""
        r_dofs, z_dofs = self.basis.split_indices()
        return r_dofs, z_dofs

    def interpolate(self, ur, uz) -> np.ndarray:
        """The DOF vector of the field (ur(r, z), uz(r, z)) (exact for polynomials of degree <= 2)."""
        r_dofs, z_dofs = self.component_dofs()
        x = self.basis.doflocs
        u = np.zeros(self.basis.N)
        u[r_dofs] = ur(*x[:, r_dofs])
        u[z_dofs] = uz(*x[:, z_dofs])
        return u


def traction_load(fe: ElasticFE, facets: np.ndarray, traction) -> np.ndarray:
    """Load vector [N per radian] of a surface traction on boundary facets.

    ``traction(r, z, n_r, n_z) -> (t_r, t_z)`` [Pa] at facet quadrature points, n the outward normal.
    """

    @skfem.LinearForm
    def form(v, w):
        tr, tz = traction(w.x[0], w.x[1], w.n[0], w.n[1])
        return (tr * v[0] + tz * v[1]) * w.x[0]

    # Order 6 integrates a traction up to quadratic in s against P2 times r exactly.
    return form.assemble(skfem.FacetBasis(fe.mesh, fe.basis.elem, facets=facets, intorder=6))


def build_fe(
    nodes: np.ndarray, triangles: np.ndarray, materials: Sequence[Material], material: np.ndarray
) -> ElasticFE:
    """Assemble the stiffness on a mesh: nodes (2, n) [m], triangles (3, m), material (m,) indices."""
    if np.min(nodes[0]) <= 0:
        raise ValueError(f"the profile must lie at r > 0 (off the axis); its smallest radius is {np.min(nodes[0]):g} m")
    mesh = skfem.MeshTri(nodes, triangles)
    # Order 4 integrates the P2 stiffness (degree 2 times r) exactly and the 1/r hoop term to
    # far below the discretisation error at any r / h of interest here.
    basis = skfem.Basis(mesh, _VectorElement(skfem.ElementTriP2()), intorder=4)
    tables = np.array([m.elasticity for m in materials])  # (n_materials, 4, 4)
    stiffness = _stiffness(basis, tables, np.asarray(material))
    return ElasticFE(mesh, basis, stiffness, np.asarray(material), tuple(materials))
