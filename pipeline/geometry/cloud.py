"""Surfaces from unorganised point clouds (numpy/scipy): normals, the view, the visible layer and
a triangulation as good as the sensor grid's.

A range image is triangulated on its sensor grid, i.e. in the scanner's own projection, where
every point it recorded is visible and neighbouring pixels are neighbours on the surface. An
unorganised cloud has lost that grid. :func:`cloud_surface` recovers an equivalent projection:

1. **normals** (:func:`estimate_normals`): the smallest principal axis of each point's
   ``CLOUD_NORMAL_NEIGHBOURS`` nearest neighbours, or the cloud's own normals where it has them;
2. **view** (:func:`view_direction`): the direction, within ``CLOUD_VIEW_SEARCH_DEG`` of the
   prior (+Z, the normalised face direction), that sees the cloud's surface most squarely: it
   maximises the ``CLOUD_VIEW_PERCENTILE`` percentile of n . v over the points. Seen along it, a
   single-view scan has no surface turned away (the scanner dropped everything beyond 75 deg), so
   the projection along the view does not fold; estimated normals are oriented toward the view
   (two rounds: toward the prior, then toward the first estimate);
3. **visible layer** (:func:`front_layer`): along the view, points are binned in cells
   ``CLOUD_CELL_SPACINGS`` spacings wide; a point is hidden when a depth *gap* of more than
   ``CLOUD_LAYER_GAP_SPACINGS`` spacings (at least ``CLOUD_LAYER_GAP_MIN_MM``) separates it from
   points in front of it in its own cell, or from the front-most points of the cells on both
   sides of it. One sloped surface spreads its points evenly in depth and rises on one side only,
   however steep, and leaves no such gap; a second surface behind the first (the back of a head,
   the far wall of a photogrammetry shell, a cheek behind the nose) does. With the cloud's own
   normals, points facing away from the view (n . v <= 0) are hidden as well;
4. **triangles**: Delaunay in the plane normal to the view, less triangles with a 3D edge longer
   than ``max_edge_factor`` x the median edge (as :func:`pipeline.geometry.surface.triangulate_grid`
   does on a grid: silhouettes, occlusion boundaries and holes are not bridged) -- except on
   surface seen at a grazing angle, whose points lie close together across the view but far
   apart in depth: a triangle that faces the view within ``CLOUD_STEEP_FACING_DEG`` and whose
   edges seen along the view are within the same limit stays up to ``CLOUD_STEEP_EDGE_FACTOR`` x
   the median edge (on the far cheek of a face turned 20 deg this closes most holes a grid leaves).

The spacing is the median distance (3D) from a point to its nearest neighbour. Every step is
deterministic and, but for exact ties, independent of the order of the points: subsets are
regular strides through the points sorted by position (:func:`spread_sample`), ties in the view
search go to the first candidate, and the Delaunay triangulation of points in general position is
unique.

Frames: points and normals in one frame (mm), the prior view a unit vector in it; the resample
stage works in the normalised frame, where the face looks toward +Z.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay, cKDTree

from pipeline.errors import InputError
from pipeline.tolerances import (
    CLOUD_CELL_SPACINGS,
    CLOUD_LAYER_GAP_MIN_MM,
    CLOUD_LAYER_GAP_SPACINGS,
    CLOUD_NORMAL_NEIGHBOURS,
    CLOUD_STEEP_EDGE_FACTOR,
    CLOUD_STEEP_FACING_DEG,
    CLOUD_UNORIENTED_NORMALS_FRACTION,
    CLOUD_VIEW_PERCENTILE,
    CLOUD_VIEW_SEARCH_DEG,
)

__all__ = ["CloudError", "CloudSurface", "spread_sample", "point_spacing", "estimate_normals", "orient",
           "view_direction", "projection_basis", "front_layer", "triangulate_cloud"]

#: About this many points (a regular stride) estimate the view: their normals score each candidate.
_VIEW_SAMPLE = 2000
#: front_layer keeps a dense z-buffer of its cells up to this many cells (8 bytes each).
_DENSE_CELLS = 4_000_000


class CloudError(InputError):
    """A point cloud gives no surface (degenerate, or too few points)."""


@dataclass(frozen=True)
class CloudSurface:
    """The result of :func:`triangulate_cloud`.

    triangles : (m, 3) int64 indices into the cloud's points, wound counter-clockwise seen from
        ``view`` (their normals point toward the viewer)
    view : (3,) float64 unit view direction (from the surface toward the viewer)
    visible : (n,) bool, the points of the visible layer (the triangulated ones are among them)
    spacing : float, mm: the median nearest-neighbour distance
    """

    triangles: np.ndarray
    view: np.ndarray
    visible: np.ndarray
    spacing: float


def spread_sample(points: np.ndarray, count: int) -> np.ndarray:
    """Indices of about ``count`` points spread over the cloud, whatever the order of its points:
    a regular stride through the points sorted by x, then y, then z.
    points : (n, 3) float64. Returns (<= count + 1,) int64 indices, ascending in that sort."""
    p = np.asarray(points, np.float64)
    order = np.lexsort((p[:, 2], p[:, 1], p[:, 0]))
    return order[::max(1, len(p) // max(int(count), 1))]


def point_spacing(points: np.ndarray, tree: cKDTree | None = None) -> float:
    """Median 3D distance (mm) from a point to its nearest other point, over ~5,000 points
    (:func:`spread_sample`). points : (n, 3) float64, mm, n >= 2. Returns a float > 0 (1.0 when
    every point coincides)."""
    p = np.asarray(points, np.float64)
    tree = cKDTree(p) if tree is None else tree
    q = p[spread_sample(p, 5000)]
    d = tree.query(q, k=2)[0][:, 1]
    d = d[d > 0]
    return float(np.median(d)) if len(d) else 1.0


def estimate_normals(points: np.ndarray, toward: np.ndarray = (0.0, 0.0, 1.0),
                     neighbours: int = CLOUD_NORMAL_NEIGHBOURS, tree: cKDTree | None = None,
                     at: np.ndarray | None = None) -> np.ndarray:
    """Unit normals by local PCA: the eigenvector of the smallest eigenvalue of the covariance of
    each point's ``neighbours`` nearest points (itself included), signed so that n . toward >= 0.

    points : (n, 3) float64, mm; toward : (3,) direction; at : optional (q,) int indices of the
    points whose normals are wanted (default all). Returns (q, 3) float64 unit vectors.
    """
    p = np.asarray(points, np.float64)
    k = int(min(neighbours, len(p)))
    if k < 3:
        raise CloudError(f"{len(p)} points give no normals (need at least 3)")
    tree = cKDTree(p) if tree is None else tree
    idx = tree.query(p if at is None else p[at], k=k)[1]
    nb = p[idx]
    nb -= nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    normals = np.linalg.eigh(cov)[1][:, :, 0]
    return orient(normals, toward)


def orient(normals: np.ndarray, toward) -> np.ndarray:
    """Flip the (n, 3) normals whose dot product with the (3,) direction ``toward`` is negative."""
    t = np.asarray(toward, np.float64)
    return np.where((normals @ t < 0)[:, None], -normals, normals)


def _candidates(prior: np.ndarray, centre: tuple[float, float], half: float,
                step: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions normalise(a e1 + b e2 + prior) over a grid of (a, b) (tangent-plane
    coordinates around the prior); returns ((c, 3) directions, (c, 2) coordinates)."""
    e1, e2 = projection_basis(prior)
    n = int(round(half / step))
    g = np.arange(-n, n + 1) * step
    a, b = np.meshgrid(centre[0] + g, centre[1] + g, indexing="ij")
    ab = np.column_stack([a.ravel(), b.ravel()])
    d = ab[:, :1] * e1 + ab[:, 1:] * e2 + prior
    return d / np.linalg.norm(d, axis=1, keepdims=True), ab


def view_direction(normals: np.ndarray, prior=(0.0, 0.0, 1.0), search_deg: float = CLOUD_VIEW_SEARCH_DEG,
                   percentile: float = CLOUD_VIEW_PERCENTILE) -> np.ndarray:
    """The direction within ``search_deg`` of ``prior`` that maximises the ``percentile``-th
    percentile of n . v: the view that sees the surface most squarely, none of it edge-on.

    normals : (n, 3) float64 unit, oriented (NaN rows ignored). Coarse-to-fine grid search in the
    tangent plane of the prior (steps of ~5.7, 1.4, 0.3 and 0.06 deg). Returns (3,) float64 unit.
    """
    prior = np.asarray(prior, np.float64)
    prior = prior / np.linalg.norm(prior)
    n = np.asarray(normals, np.float64)
    n = n[np.isfinite(n).all(axis=1)]
    if len(n) == 0:
        return prior
    n = n[::max(1, len(n) // _VIEW_SAMPLE)]  # at most ~2 x _VIEW_SAMPLE normals
    kth = min(len(n) - 1, int(percentile / 100.0 * len(n)))
    centre, half = (0.0, 0.0), float(np.tan(np.radians(search_deg)))
    for step in (0.1, 0.025, 0.005, 0.001):
        dirs, ab = _candidates(prior, centre, half, step)
        # n . v for every candidate and normal (written out: a K = 3 matmul is slow in BLAS)
        dots = dirs[:, :1] * n[:, 0] + dirs[:, 1:2] * n[:, 1] + dirs[:, 2:] * n[:, 2]
        score = np.partition(dots, kth, axis=1)[:, kth]  # the percentile, as an order statistic
        inside = np.hypot(ab[:, 0], ab[:, 1]) <= np.tan(np.radians(search_deg)) + 1e-12
        score[~inside] = -np.inf
        best = int(np.argmax(score))
        centre, half = (float(ab[best, 0]), float(ab[best, 1])), 2.0 * step
    return dirs[best]


def projection_basis(view: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (e1, e2) with (e1, e2, view) right-handed and orthonormal; for view = +Z
    they are +X and +Y. view : (3,) unit. Returns ((3,), (3,)) float64."""
    v = np.asarray(view, np.float64)
    up = np.array([0.0, 1.0, 0.0]) if abs(v[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(up, v)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(v, e1)


def front_layer(points: np.ndarray, view: np.ndarray, spacing: float,
                cell_spacings: float = CLOUD_CELL_SPACINGS, gap_spacings: float = CLOUD_LAYER_GAP_SPACINGS,
                gap_min_mm: float = CLOUD_LAYER_GAP_MIN_MM) -> np.ndarray:
    """(n,) bool: the points not hidden behind another surface along ``view``.

    points : (n, 3) float64, mm; view : (3,) unit (toward the viewer); spacing : mm. Points are
    binned in cells ``cell_spacings`` x spacing wide in the plane normal to the view, and with
    gap = max(gap_spacings x spacing, gap_min_mm) a point is hidden when

    * in its own cell, sorted front to back, a depth gap larger than ``gap`` lies between it and
      at least two points in front (one stray point in front hides nothing), or
    * on both sides of it -- the two cells beside it along a row, a column or a diagonal -- the
      whole front sheet (the points in front of the cell's first gap) lies more than ``gap`` in
      front of it (a hidden point in a cell that the surface in front leaves empty or holds one
      point of).

    A sloped surface spreads its points evenly in depth, so a cell of it and its neighbours
    overlap in depth however steep it is: neither rule takes slope for occlusion.
    """
    p = np.asarray(points, np.float64)
    if len(p) == 0:
        return np.zeros(0, bool)
    e1, e2 = projection_basis(view)
    uv = np.column_stack([p @ e1, p @ e2])
    depth = p @ np.asarray(view, np.float64)
    ij = np.floor((uv - uv.min(axis=0)) / (cell_spacings * spacing)).astype(np.int64) + 1
    stride = int(ij[:, 1].max()) + 2  # a border of empty cells: no neighbour wraps to another row
    key = ij[:, 0] * stride + ij[:, 1]
    gap = max(gap_spacings * spacing, gap_min_mm)
    # own cell: sorted by cell, then front to back
    order = np.lexsort((-depth, key))
    k, d = key[order], depth[order]
    start = np.r_[True, k[1:] != k[:-1]]
    first = np.flatnonzero(start)
    group = np.cumsum(start) - 1
    rank = np.arange(len(k)) - first[group]
    step = np.r_[False, (d[:-1] - d[1:]) > gap] & ~start
    seen = np.cumsum(step & (rank >= 2))
    hidden = np.zeros(len(p), bool)
    hidden[order[seen - seen[first][group] > 0]] = True
    # neighbours on both sides: each occupied cell's front sheet (its points before any gap)
    # ends at depth `front` (cells sorted by key)
    seen = np.cumsum(step)
    sheet = np.bincount(group, weights=(seen - seen[first][group]) == 0).astype(np.int64)
    cells, front = k[first], d[first + sheet - 1]
    size = (int(ij[:, 0].max()) + 2) * stride
    if size <= _DENSE_CELLS:  # a z-buffer of the cells (the usual case: ~10^5 cells for a face)
        grid = np.full(size, -np.inf)
        grid[cells] = front

        def front_at(q: np.ndarray) -> np.ndarray:
            return grid[q]
    else:  # a sparse one (a cloud with far outliers)
        def front_at(q: np.ndarray) -> np.ndarray:
            pos = np.minimum(np.searchsorted(cells, q), len(cells) - 1)
            return np.where(cells[pos] == q, front[pos], -np.inf)

    for offset in (1, stride, stride + 1, stride - 1):
        hidden |= (front_at(key + offset) > depth + gap) & (front_at(key - offset) > depth + gap)
    return ~hidden


def triangulate_cloud(points: np.ndarray, normals: np.ndarray | None = None, prior=(0.0, 0.0, 1.0),
                      max_edge_factor: float = 4.0, view: np.ndarray | None = None,
                      steep_edge_factor: float = CLOUD_STEEP_EDGE_FACTOR,
                      steep_facing_deg: float = CLOUD_STEEP_FACING_DEG) -> CloudSurface:
    """Triangles over the visible surface of an unorganised point cloud (see the module docstring).

    points : (n, 3) float64, mm, n >= 3
    normals : optional (n, 3) float64 unit normals of the points, pointing out of the surface
        (toward the sensor); they decide the view and hide points facing away from it. Rows of
        NaN, or all when None, are estimated (:func:`estimate_normals`) where the view needs them.
        Judged on the points in front along the prior: when more than 1 -
        ``CLOUD_UNORIENTED_NORMALS_FRACTION`` of them face away from it, the normals point into
        the surface and are turned round; when more than that fraction (but not most) do, they
        are unoriented: oriented like estimated ones and not used to hide points.
    prior : (3,) the expected view direction (the normalised frame's +Z)
    max_edge_factor : triangles with a 3D edge longer than this x the median 3D edge are
        dropped, but for steep surface: a triangle facing the view within ``steep_facing_deg``
        whose edges seen along the view are that short stays up to ``steep_edge_factor`` x the
        median 3D edge (a surface seen at a grazing angle is sampled sparsely in depth, not
        across it; a depth step or a hole is not kept by this)
    view : (3,) unit view direction to use instead of estimating one
    Returns a :class:`CloudSurface`. Raises CloudError for normals that do not match the points
    and when qhull cannot triangulate them.
    """
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise CloudError(f"a cloud of shape {p.shape} gives no surface (need (n, 3), n >= 3)")
    prior = np.asarray(prior, np.float64) / np.linalg.norm(prior)
    given = None if normals is None else np.asarray(normals, np.float64)
    if given is not None and given.shape != p.shape:
        raise CloudError(f"the cloud has {len(p)} points but normals of shape {given.shape}")
    has_given = np.zeros(len(p), bool) if given is None else np.isfinite(given).all(axis=1)
    tree = cKDTree(p)
    spacing = point_spacing(p, tree)
    # the points in front along the prior (not the back of a full head)
    first = np.flatnonzero(front_layer(p, prior, spacing))
    hide_by_normals = given is not None and has_given[first].any()
    if hide_by_normals:
        away = float(np.mean(given[first[has_given[first]]] @ prior < 0))
        if away > 1.0 - CLOUD_UNORIENTED_NORMALS_FRACTION:  # pointing into the surface: turn them round
            given = -given
        elif away > CLOUD_UNORIENTED_NORMALS_FRACTION:  # unoriented: orient them, as estimated ones
            given = orient(np.where(has_given[:, None], given, 0.0), prior)
            given[~has_given] = np.nan
            hide_by_normals = False
    if view is None:
        # the front points estimate the view
        sample = first[np.sort(spread_sample(p[first], _VIEW_SAMPLE))]
        own = has_given[sample]
        n = np.empty((len(sample), 3))
        if own.any():
            n[own] = given[sample[own]]
        if not own.all():
            n[~own] = estimate_normals(p, prior, tree=tree, at=sample[~own])
        use = ~own | (n @ prior > 0)  # the cloud's own normals: those facing the prior's half
        n, estimated = n[use], ~own[use] | (not hide_by_normals)
        v = view_direction(n, prior)
        if estimated.any():  # orient the estimated normals toward the first estimate, and again
            n[estimated] = orient(n[estimated], v)
            v = view_direction(n, prior)
    else:
        v = np.asarray(view, np.float64) / np.linalg.norm(view)
    visible = front_layer(p, v, spacing)
    if hide_by_normals:
        visible &= ~has_given | (np.where(has_given[:, None], given, 0.0) @ v > 0)
    keep = np.flatnonzero(visible)
    if len(keep) < 3:
        return CloudSurface(np.zeros((0, 3), np.int64), v, visible, spacing)
    e1, e2 = projection_basis(v)
    uv = np.column_stack([p[keep] @ e1, p[keep] @ e2])
    try:
        simplices = Delaunay(uv).simplices
    except Exception as exc:  # qhull: degenerate (collinear) input
        raise CloudError(f"cannot triangulate the point cloud: {str(exc).strip().splitlines()[0]}") from None
    tri, q, w = keep[simplices], p[keep[simplices]], uv[simplices]
    edges = np.linalg.norm(q - np.roll(q, 1, axis=1), axis=2)  # (m, 3) 3D edge lengths, mm
    across = np.linalg.norm(w - np.roll(w, 1, axis=1), axis=2)  # (m, 3) the same seen along the view
    edge, median = edges.max(axis=1), np.median(edges)
    normal = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
    facing = np.abs(normal @ v) > np.cos(np.radians(steep_facing_deg)) * np.linalg.norm(normal, axis=1)
    short = edge < max_edge_factor * median
    steep = facing & (across.max(axis=1) < max_edge_factor * median) & (edge < steep_edge_factor * median)
    tri, normal = tri[short | steep], normal[short | steep]
    # counter-clockwise seen from the viewer: the normal (b - a) x (c - a) points along v
    flip = normal @ v < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return CloudSurface(tri.astype(np.int64), v, visible, spacing)
