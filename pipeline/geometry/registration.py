"""Rigid and non-rigid registration of a template mesh to a target surface, pure numpy/scipy.

Used by the fit stage (:mod:`pipeline.model.fit`) to fit the generic expression model through a
resampled face, but free of any model: meshes are plain arrays.

* :func:`similarity` -- the least-squares similarity (Umeyama 1991) of corresponding points;
* :class:`Surface` -- a target triangle mesh with closest-point queries that return the
  triangle, barycentric coordinates, distance and interpolated normal of each foot point;
* :func:`smoothness_operator` -- the discrete thin-plate energy of a displacement field on a mesh
  (cotangent Laplacian, lumped mass), plus a decay term that lets it fade away from the data;
* :func:`register` -- landmark-guided affine ICP, then non-rigid ICP: the template's
  displacement field minimises the area-weighted squared distance of its vertices to their
  closest target points plus ``alpha`` times its thin-plate energy, with ``alpha`` stepped down
  from stiff to supple (Amberg, Romdhani & Vetter 2007, "Optimal step nonrigid ICP", with a
  displacement field instead of per-vertex affine transforms).

Conventions: points are ``(n, 3) float64`` in one length unit (mm in this project); triangles
``(m, 3) int64`` wound counter-clockwise seen from outside (normals point out of the surface);
transforms act on column vectors, ``y = s R x + t``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from pipeline.geometry.mesh import vertex_normals

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- similarity


@dataclass(frozen=True)
class Similarity:
    """``y = scale * rotation @ x + translation``. rotation : (3, 3) float64 with det +1;
    translation : (3,) float64 (same unit as the points); scale : float (unitless)."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n, 3) float64."""
        return self.scale * np.asarray(points, np.float64) @ self.rotation.T + self.translation

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) float64 column-vector matrix: [y, 1] = M @ [x, 1]."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m


def similarity(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None,
               scale: bool = True) -> Similarity:
    """The similarity (rotation, translation and, with ``scale``, a uniform scale) minimising
    ``sum_i w_i |s R x_i + t - y_i|^2`` (Umeyama 1991; no reflection).

    source, target : (n, 3) float64 corresponding points, n >= 3 not collinear; weights : (n,) >= 0
    (None: equal). ValueError when the points do not fix a transform.
    """
    x, y = np.asarray(source, np.float64), np.asarray(target, np.float64)
    w = np.ones(len(x)) if weights is None else np.asarray(weights, np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3 or w.shape != (len(x),):
        raise ValueError(f"similarity: source {x.shape}, target {y.shape} and weights {w.shape} do not match")
    if (w > 0).sum() < 3 or w.sum() <= 0:
        raise ValueError(f"similarity: {int((w > 0).sum())} weighted point pair(s); at least 3 are needed")
    w = w / w.sum()
    mx, my = w @ x, w @ y
    xc, yc = x - mx, y - my
    cov = (yc * w[:, None]).T @ xc
    u, s, vt = np.linalg.svd(cov)
    if s[1] <= 1e-12 * max(s[0], 1e-300):
        raise ValueError("similarity: the points are collinear or coincide")
    d = np.diag([1.0, 1.0, 1.0 if np.linalg.det(u @ vt) >= 0 else -1.0])
    rotation = u @ d @ vt
    var = float(w @ (xc ** 2).sum(axis=1))
    factor = float(np.trace(np.diag(s) @ d) / var) if scale else 1.0
    return Similarity(factor, rotation, my - factor * rotation @ mx)


def affine(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The affine map minimising ``sum_i w_i |A x_i + b - y_i|^2``: (3, 4) float64 ``[A | b]``.

    source, target : (n, 3); weights : (n,) >= 0. ValueError when the weighted points are coplanar
    (the map is then not fixed)."""
    x, y = np.asarray(source, np.float64), np.asarray(target, np.float64)
    w = np.ones(len(x)) if weights is None else np.asarray(weights, np.float64)
    xh = np.column_stack([x, np.ones(len(x))])
    sw = np.sqrt(np.clip(w, 0.0, None))[:, None]
    a = xh * sw
    if np.linalg.matrix_rank(a, tol=1e-9 * max(np.abs(a).max(), 1e-300)) < 4:
        raise ValueError("affine: the weighted points are coplanar (fewer than 4 in general position)")
    solution, *_ = np.linalg.lstsq(a, y * sw, rcond=None)
    return solution.T


def apply_affine(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``A x + b`` for a (3, 4) ``[A | b]``: (n, 3) -> (n, 3) float64."""
    return np.asarray(points, np.float64) @ matrix[:, :3].T + matrix[:, 3]


def polar_rotation(linear: np.ndarray) -> np.ndarray:
    """The rotation of a (3, 3) matrix's polar decomposition (the nearest rotation, det +1)."""
    u, _, vt = np.linalg.svd(linear)
    d = np.diag([1.0, 1.0, 1.0 if np.linalg.det(u @ vt) >= 0 else -1.0])
    return u @ d @ vt


# --------------------------------------------------------------------------- closest points


def closest_on_triangles(a: np.ndarray, b: np.ndarray, c: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (n, 3) float64 of the point of triangle (a, b, c) closest to p,
    row by row (Ericson, Real-Time Collision Detection, 5.1.5); every input (n, 3).
    Degenerate triangles give a closest vertex or edge point."""
    ab, ac, ap = b - a, c - a, p - a
    bp, cp = p - b, p - c

    def dot(u, v):
        return np.einsum("ij,ij->i", u, v)

    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    n = len(p)
    bary = np.full((n, 3), np.nan)
    todo = np.ones(n, bool)

    def take(mask, values):
        nonlocal todo
        m = mask & todo
        if np.ndim(values) == 2:  # 0/0 on a degenerate edge (two corners coincide): a later case answers
            m &= np.isfinite(values).all(axis=1)
        bary[m] = values[m] if np.ndim(values) == 2 else values
        todo &= ~m

    with np.errstate(divide="ignore", invalid="ignore"):
        take((d1 <= 0) & (d2 <= 0), np.array([1.0, 0.0, 0.0]))
        take((d3 >= 0) & (d4 <= d3), np.array([0.0, 1.0, 0.0]))
        v = d1 / (d1 - d3)
        take((vc <= 0) & (d1 >= 0) & (d3 <= 0), np.column_stack([1 - v, v, np.zeros(n)]))
        take((d6 >= 0) & (d5 <= d6), np.array([0.0, 0.0, 1.0]))
        w = d2 / (d2 - d6)
        take((vb <= 0) & (d2 >= 0) & (d6 <= 0), np.column_stack([1 - w, np.zeros(n), w]))
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        take((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), np.column_stack([np.zeros(n), 1 - w, w]))
        denom = va + vb + vc
        v, w = vb / denom, vc / denom
        take(np.isfinite(v) & np.isfinite(w), np.column_stack([1 - v - w, v, w]))
    if todo.any():  # fully degenerate (all corners coincide): the first corner
        bary[todo] = [1.0, 0.0, 0.0]
    return bary


@dataclass(frozen=True)
class Foot:
    """Closest points of queries on a :class:`Surface`.

    point : (q, 3) float64; triangle : (q,) int64 row of the surface's triangles; bary : (q, 3)
    float64 barycentric coordinates on it; distance : (q,) float64; normal : (q, 3) float64 unit
    interpolated vertex normal at the foot; border : (q,) bool, True when the triangle touches an
    excluded (border) vertex of the surface, i.e. the query may lie beyond the surface's edge.
    """

    point: np.ndarray
    triangle: np.ndarray
    bary: np.ndarray
    distance: np.ndarray
    normal: np.ndarray
    border: np.ndarray


class Surface:
    """A target triangle mesh for closest-point queries.

    points : (N, 3) float64; triangles : (M, 3) int64; border : (N,) bool vertices at the
    surface's edge (a foot on a triangle touching one is flagged, see :class:`Foot`), or None.

    Queries test the triangles around the ``neighbours`` nearest vertices of each query, which
    finds the exact closest point on meshes of even density (like the resampled grid) whenever the
    query is nearer the surface than a few edge lengths.
    """

    def __init__(self, points: np.ndarray, triangles: np.ndarray, border: np.ndarray | None = None,
                 neighbours: int = 6):
        self.points = np.asarray(points, np.float64)
        self.triangles = np.asarray(triangles, np.int64)
        n = len(self.points)
        self.neighbours = int(neighbours)
        self.normals = vertex_normals(self.points, self.triangles)
        flat = self.triangles.ravel()
        order = np.argsort(flat, kind="stable")
        counts = np.bincount(flat, minlength=n)
        # only corners of some triangle can lead to a closest point: a vertex no triangle uses
        # (the rest of a head when the surface is one part of its mesh) has no candidates, and
        # a query whose nearest vertices are all such would find no foot at all
        self._tree_vertices = np.flatnonzero(counts)
        self.tree = cKDTree(self.points[self._tree_vertices])
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        width = max(int(counts.max()), 1)
        incident = np.full((n, width), -1, np.int64)
        rank = np.arange(len(flat)) - np.repeat(start, counts)
        incident[flat[order], rank] = order // 3
        self.incident = incident
        edge = np.zeros(n, bool) if border is None else np.asarray(border, bool)
        self.border_triangle = edge[self.triangles].any(axis=1)
        corners = self.points[self.triangles]
        edges = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2)
        #: 99th percentile edge length
        self.typical_edge = float(np.percentile(edges, 99)) if edges.size else 0.0
        centres = corners.mean(axis=1)
        radius = np.linalg.norm(corners - centres[:, None], axis=2).max(axis=1) if edges.size else np.zeros(0)
        long = radius > self.typical_edge
        # long (stretched) triangles can hold a query's closest point without any of their
        # corners being among its nearest vertices: they are tested by bounding sphere instead
        self._long = (np.flatnonzero(long), centres[long], radius[long]) if long.any() else None
        self._long_tree = cKDTree(centres[long]) if long.any() else None

    def closest(self, queries: np.ndarray, max_distance: float = np.inf) -> Foot:
        """The closest surface point of each query, (q, 3) float64 -> :class:`Foot`.

        Candidates: the triangles around the query's ``neighbours`` nearest vertices and every
        long triangle (bounding radius above the 99th percentile edge length: its corners can all
        be far from a point near its middle) whose bounding sphere comes nearer than the nearest
        vertex. On the resampled grids this finds the exact closest point for all but ~1 in 2,000
        queries, which then get one about 0.01 mm farther. Queries with no surface vertex within ``max_distance`` plus
        twice the 99th percentile edge are misses: triangle -1, distance inf, point, bary and
        normal NaN, border True (bounding the search makes far queries cheap)."""
        q = np.asarray(queries, np.float64).reshape(-1, 3)
        used = self._tree_vertices
        k = max(min(self.neighbours, len(used)), 1)
        bound = max_distance + 2.0 * self.typical_edge if np.isfinite(max_distance) else np.inf
        dist, near = self.tree.query(q, k, distance_upper_bound=bound)
        dist, near = dist.reshape(len(q), -1), near.reshape(len(q), -1)
        rows = np.flatnonzero(np.isfinite(dist[:, 0]))
        if not len(rows):
            nan = np.full((len(q), 3), np.nan)
            return Foot(nan, np.full(len(q), -1, np.int64), nan.copy(), np.full(len(q), np.inf), nan.copy(),
                        np.ones(len(q), bool))
        near = near[rows]
        near = used[np.where(near < len(used), near, near[:, :1])]
        ring = np.sort(self.incident[near].reshape(len(rows), -1), axis=1)
        ring[:, 1:][ring[:, 1:] == ring[:, :-1]] = -1     # neighbouring vertices share triangles
        qr, p = q[rows], self.points
        # the triangles around the nearest vertices: a dense (rows, candidates) table
        qi, ci = np.nonzero(ring >= 0)
        tri = self.triangles[ring[qi, ci]]
        bary = closest_on_triangles(p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]], qr[qi])
        foot = np.einsum("ij,ijk->ik", bary, p[tri])
        d2 = np.full(ring.shape, np.inf)
        d2[qi, ci] = ((foot - qr[qi]) ** 2).sum(axis=1)
        slot = np.full(ring.shape, -1, np.int64)
        slot[qi, ci] = np.arange(len(qi))
        best = np.argmin(d2, axis=1)
        r = np.arange(len(rows))
        pick = slot[r, best]
        best_d2, best_t, best_b, best_p = d2[r, best], ring[r, best], bary[pick], foot[pick]
        if self._long is not None and len(rows):
            ids, centres, radius = self._long
            lists = self._long_tree.query_ball_point(qr, dist[rows, 0] + radius.max())
            counts = np.fromiter((len(x) for x in lists), np.int64, len(lists))
            if counts.sum():
                lq = np.repeat(r, counts)
                lt = np.concatenate([np.asarray(x, np.int64) for x in lists if len(x)])
                # a long triangle counts only if its bounding sphere comes nearer than the nearest vertex
                keep = np.linalg.norm(qr[lq] - centres[lt], axis=1) <= dist[rows, 0][lq] + radius[lt]
                lq, lt = lq[keep], ids[lt[keep]]
                tri = self.triangles[lt]
                lb = closest_on_triangles(p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]], qr[lq])
                lf = np.einsum("ij,ijk->ik", lb, p[tri])
                ld2 = ((lf - qr[lq]) ** 2).sum(axis=1)
                order = np.lexsort((ld2, lq))
                first = order[np.r_[True, lq[order][1:] != lq[order][:-1]]] if len(order) else order
                better = first[ld2[first] < best_d2[lq[first]]]
                at = lq[better]
                best_d2[at], best_t[at], best_b[at], best_p[at] = ld2[better], lt[better], lb[better], lf[better]
        triangle = np.full(len(q), -1, np.int64)
        triangle[rows] = best_t
        out_b = np.full((len(q), 3), np.nan)
        out_p = np.full((len(q), 3), np.nan)
        out_b[rows], out_p[rows] = best_b, best_p
        distance = np.full(len(q), np.inf)
        distance[rows] = np.sqrt(best_d2)
        normal = np.full((len(q), 3), np.nan)
        normal[rows] = self.at(triangle[rows], out_b[rows])[1]
        border = np.ones(len(q), bool)
        border[rows] = self.border_triangle[triangle[rows]]
        return Foot(out_p, triangle, out_b, distance, normal, border)

    def at(self, triangle: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (q, 3) and unit interpolated normals (q, 3) at barycentric positions."""
        corners = self.triangles[np.asarray(triangle, np.int64)]
        point = np.einsum("ij,ijk->ik", bary, self.points[corners])
        normal = np.einsum("ij,ijk->ik", bary, self.normals[corners])
        length = np.linalg.norm(normal, axis=1, keepdims=True)
        return point, np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)


# --------------------------------------------------------------------------- smoothness


def cotangent_operators(points: np.ndarray, triangles: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """The cotangent stiffness matrix C ((n, n) csr, positive semi-definite: ``x^T C x`` is the
    Dirichlet energy of a piecewise-linear field, unit mm^0) and the lumped vertex areas M
    ((n,) float64, mm^2; a third of each incident triangle, floored at 1e-6 of the mean so no
    vertex weighs nothing). Cotangents of near-degenerate angles are clamped to +-100."""
    p = np.asarray(points, np.float64)
    n = len(p)
    tri = np.asarray(triangles, np.int64)
    rows, cols, vals = [], [], []
    cross = np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]])
    double_area = np.linalg.norm(cross, axis=1)
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        u, v = p[tri[:, j]] - p[tri[:, i]], p[tri[:, k]] - p[tri[:, i]]
        with np.errstate(divide="ignore", invalid="ignore"):
            cot = np.einsum("ij,ij->i", u, v) / double_area
        cot = np.clip(np.nan_to_num(cot, nan=0.0, posinf=100.0, neginf=-100.0), -100.0, 100.0)
        w = 0.5 * cot
        rows += [tri[:, j], tri[:, k], tri[:, j], tri[:, k]]
        cols += [tri[:, k], tri[:, j], tri[:, j], tri[:, k]]
        vals += [-w, -w, w, w]
    stiffness = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    mass = np.zeros(n)
    for i in range(3):
        np.add.at(mass, tri[:, i], double_area / 6.0)
    floor = 1e-6 * max(float(mass[mass > 0].mean()) if (mass > 0).any() else 1.0, 1e-300)
    return stiffness, np.maximum(mass, floor)


def smoothness_operator(points: np.ndarray, triangles: np.ndarray, decay_mm: float) -> tuple[sp.csr_matrix, np.ndarray]:
    """``Q = C M^-1 C + decay^-4 M`` ((n, n) csr, positive definite) and M ((n,) mm^2).

    ``d^T Q d`` is the thin-plate (bending) energy of a displacement field d on the mesh plus a
    term that makes a field with no data decay over about ``decay_mm``: minimising it with some
    vertices held gives a smooth (C1 across the held region's edge) extension that fades to 0 far
    from them instead of extrapolating their gradient. Vertices of a component with no held
    vertex get 0."""
    stiffness, mass = cotangent_operators(points, triangles)
    q = stiffness @ sp.diags(1.0 / mass) @ stiffness + sp.diags(mass / float(decay_mm) ** 4)
    return q.tocsr(), mass


def smooth_extension(operator: sp.csr_matrix, held: np.ndarray, values: np.ndarray,
                     free: np.ndarray | None = None) -> np.ndarray:
    """Minimise ``d^T Q d`` over the free vertices with ``d[held] = values``: (n, k) float64
    (rows outside ``held`` and ``free``: 0). held : (h,) int64; values : (h, k); free : (n,) bool
    vertices to solve for (None: all not held)."""
    n = operator.shape[0]
    values = np.asarray(values, np.float64).reshape(len(held), -1)
    out = np.zeros((n, values.shape[1]))
    out[held] = values
    mask = np.ones(n, bool) if free is None else np.asarray(free, bool).copy()
    mask[held] = False
    unknown = np.flatnonzero(mask)
    if len(unknown):
        a = operator[unknown][:, unknown].tocsc()
        rhs = -(operator[unknown][:, held] @ values)
        out[unknown] = splu(a).solve(np.asarray(rhs))
    return out


# --------------------------------------------------------------------------- registration


@dataclass(frozen=True)
class RegistrationRules:
    """Constants of :func:`register` (lengths in mm).

    stiffness_mm : the non-rigid levels, stiff to supple: ``alpha = l^4`` for each l, so the fit
        suppresses deformations of wavelengths below about 2 pi l (thin-plate energy against
        area-weighted squared distances). affine_iterations : ICP iterations of the global affine
        stage before them. iterations : ICP iterations per level at most (a level ends earlier
        when no vertex moves more than ``tolerance_mm``). capture_mm : a vertex pairs with its
        closest target point only nearer than this; max_normal_deg : and only when their normals
        differ by less than this. landmark_weight : a landmark pair weighs as much as this many
        mean-area vertices. decay_mm : the decay length of the displacement of vertices without
        data (:func:`smoothness_operator`).
    """

    stiffness_mm: tuple[float, ...] = (32.0, 16.0, 8.0, 4.0, 2.0, 1.0)
    affine_iterations: int = 8
    iterations: int = 6
    tolerance_mm: float = 0.01
    capture_mm: float = 10.0
    max_normal_deg: float = 60.0
    landmark_weight: float = 20.0
    decay_mm: float = 40.0

    def __post_init__(self):
        if not self.stiffness_mm or any(not s > 0 for s in self.stiffness_mm):
            raise ValueError(f"stiffness lengths must be > 0 mm, got {self.stiffness_mm}")
        for name in ("capture_mm", "decay_mm", "tolerance_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.max_normal_deg <= 180:
            raise ValueError(f"max_normal_deg must be in (0, 180], got {self.max_normal_deg}")


@dataclass
class Registration:
    """The result of :func:`register`.

    points : (n, 3) float64 registered template (rows outside ``deformable`` as given);
    affine : (3, 4) the global affine stage's map; foot : the closest target points of
    ``points``; paired : (n,) bool vertices that found a valid target point in the last
    iteration; iterations : ICP iterations run; history : mean distance (mm) of the paired
    vertices after each level (affine first).
    """

    points: np.ndarray
    affine: np.ndarray
    foot: Foot
    paired: np.ndarray
    iterations: int
    history: list[float] = field(default_factory=list)


def _pairs(surface: Surface, points: np.ndarray, normals: np.ndarray, data: np.ndarray,
           rules: RegistrationRules) -> tuple[Foot, np.ndarray]:
    """Closest points of the data vertices (other rows: misses) and which of them pair."""
    n = len(points)
    rows = np.flatnonzero(data)
    part = surface.closest(points[rows], rules.capture_mm)
    foot = Foot(np.full((n, 3), np.nan), np.full(n, -1, np.int64), np.full((n, 3), np.nan), np.full(n, np.inf),
                np.full((n, 3), np.nan), np.ones(n, bool))
    for name in ("point", "triangle", "bary", "distance", "normal", "border"):
        getattr(foot, name)[rows] = getattr(part, name)
    with np.errstate(invalid="ignore"):
        cos = np.einsum("ij,ij->i", normals, foot.normal)
    ok = data & ~foot.border & (foot.distance < rules.capture_mm) & (cos > np.cos(np.radians(rules.max_normal_deg)))
    return foot, ok


def register(template: np.ndarray, triangles: np.ndarray, surface: Surface, *, data: np.ndarray,
             deformable: np.ndarray, landmarks: tuple[np.ndarray, np.ndarray] | None = None,
             rules: RegistrationRules = RegistrationRules()) -> Registration:
    """Fit a template mesh to a target surface: affine ICP, then non-rigid ICP.

    template : (n, 3) float64, roughly aligned already (e.g. by :func:`similarity` of landmarks);
    triangles : (m, 3) int64 its faces; surface : the target; data : (n, bool) vertices that may
    pair with target points (others follow by smoothness); deformable : (n,) bool vertices moved
    (the rest, e.g. separate eyeball meshes, stay as given; they must not share a triangle with
    deformable ones); landmarks : (vertex ids (l,) int64, target positions (l, 3)) pulled
    together with weight ``rules.landmark_weight``, or None.

    Raises ValueError when fewer than 4 vertices pair with the surface (nothing to fit).
    """
    x = np.asarray(template, np.float64)
    n = len(x)
    tri = np.asarray(triangles, np.int64)
    data = np.asarray(data, bool) & np.asarray(deformable, bool)
    lm_ids, lm_pos = (np.zeros(0, np.int64), np.zeros((0, 3))) if landmarks is None else \
        (np.asarray(landmarks[0], np.int64), np.asarray(landmarks[1], np.float64))
    operator, mass = smoothness_operator(x, tri, rules.decay_mm)
    mean_area = float(mass[data].mean()) if data.any() else float(mass.mean())
    lm_w = rules.landmark_weight * mean_area
    history, iterations = [], 0

    # -- affine ICP
    matrix = np.hstack([np.eye(3), np.zeros((3, 1))])
    for _ in range(rules.affine_iterations):
        y = apply_affine(matrix, x)
        foot, ok = _pairs(surface, y, vertex_normals(y, tri), data, rules)
        iterations += 1
        if ok.sum() < 4:
            raise ValueError(f"only {int(ok.sum())} template vertices found the target surface within "
                             f"{rules.capture_mm:g} mm (the initial alignment is off)")
        src = np.concatenate([x[ok], x[lm_ids]])
        dst = np.concatenate([foot.point[ok], lm_pos])
        w = np.concatenate([mass[ok], np.full(len(lm_ids), lm_w)])
        new = affine(src, dst, w)
        change = np.abs(apply_affine(new, x[data]) - apply_affine(matrix, x[data])).max()
        matrix = new
        if change < rules.tolerance_mm:
            break
    base = apply_affine(matrix, x)
    y = base.copy()
    foot, ok = _pairs(surface, y, vertex_normals(y, tri), data, rules)
    history.append(float(foot.distance[ok].mean()) if ok.any() else float("nan"))

    # -- non-rigid ICP over the deformable vertices
    free = np.flatnonzero(deformable)
    index = np.full(n, -1, np.int64)
    index[free] = np.arange(len(free))
    q = operator[free][:, free].tocsc()
    lm_keep = index[lm_ids] >= 0
    lm_rows, lm_targets = index[lm_ids[lm_keep]], lm_pos[lm_keep]
    lm_diag = np.bincount(lm_rows, minlength=len(free)) * lm_w
    displacement = np.zeros((len(free), 3))
    for length in rules.stiffness_mm:
        alpha = float(length) ** 4
        for _ in range(rules.iterations):
            y = base.copy()
            y[free] += displacement
            foot, ok = _pairs(surface, y, vertex_normals(y, tri), data, rules)
            iterations += 1
            if ok.sum() < 4:
                raise ValueError(f"only {int(ok.sum())} template vertices found the target surface within "
                                 f"{rules.capture_mm:g} mm")
            w = np.where(ok[free], mass[free], 0.0)
            a = (alpha * q + sp.diags(w + lm_diag)).tocsc()
            rhs = w[:, None] * np.where(ok[free, None], foot.point[free] - base[free], 0.0)
            np.add.at(rhs, lm_rows, lm_w * (lm_targets - base[lm_ids[lm_keep]]))
            new = splu(a).solve(rhs)
            change = float(np.abs(new - displacement).max())
            displacement = new
            if change < rules.tolerance_mm:
                break
        y = base.copy()
        y[free] += displacement
        foot, ok = _pairs(surface, y, vertex_normals(y, tri), data, rules)
        history.append(float(foot.distance[ok].mean()) if ok.any() else float("nan"))
        log.debug("non-rigid level %g mm: mean distance %.3f mm over %d vertices", length, history[-1], ok.sum())
    return Registration(y, matrix, foot, ok, iterations, history)
