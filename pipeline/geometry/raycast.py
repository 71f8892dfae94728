"""First-hit ray casting against a triangle mesh (Embree through trimesh, refined in float64).

Embree (``trimesh.ray.ray_pyembree.RayMeshIntersector``, backed by ``embreex``) finds which
triangle each ray hits first; it works in float32. The hit distance and barycentric coordinates
are then recomputed in float64 with the Moeller-Trumbore formula on that triangle, so that
``origin + distance * unit(direction)`` equals ``sum_k bary[k] * vertex_k`` to float64 precision
(about 1e-12 mm at 1 m). This is faster than trimesh's ``intersects_id(return_locations=True)``
followed by ``points_to_barycentric`` (measured 160 ms vs 40 ms for 307k rays) and more exact.

Near a shared edge Embree may report either neighbour; the float64 barycentrics of the reported
triangle may then lie outside [0, 1] by ~1e-7. They are returned as computed (they still sum to
1 and reproduce the hit point exactly).

Results are deterministic: Embree's BVH build and traversal give the same first hit for the same
inputs.
"""

from __future__ import annotations

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from pipeline.errors import InputError

__all__ = ["RayCaster", "VerticalCaster", "first_hits"]

#: |det| below this (relative to |e1||e2|) means the ray is parallel to the triangle plane.
_PARALLEL_EPS = 1e-12
#: A vertical ray hits a triangle whose barycentrics are all >= -this (so that a ray on an edge
#: shared by two triangles hits at least one of them despite rounding).
_EDGE_EPS = 1e-9
#: A mesh whose triangles' x-y boxes cover more than this many bins each on average (huge or
#: very uneven triangles) is cast by Embree instead (:class:`VerticalCaster`).
_MAX_BINS_PER_TRIANGLE = 16


class RayCaster:
    """A reusable first-hit intersector for one triangle mesh.

    vertices : (n, 3) float64, any length unit (mm in this project)
    faces : (m, 3) int64 triangle vertex indices, m >= 1

    Building costs ~15 ms for 20k triangles (Embree BVH); reuse one caster for many ray batches
    against the same mesh (for example several virtual scans of one subject in its own frame).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise InputError(f"ray caster: vertices must be (n, 3) with n >= 1, got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            bad = int((~np.isfinite(v)).any(axis=1).sum())
            raise InputError(f"ray caster: {bad} vertices are not finite")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise InputError(f"ray caster: faces must be (m, 3) with m >= 1, got shape {f.shape}")
        if not np.issubdtype(f.dtype, np.integer):
            raise InputError(f"ray caster: faces must be integer indices, got dtype {f.dtype}")
        f = f.astype(np.int64)
        if f.min() < 0 or f.max() >= len(v):
            raise InputError(
                f"ray caster: face indices span [{int(f.min())}, {int(f.max())}] "
                f"but there are {len(v)} vertices"
            )
        self.vertices = v
        self.faces = f
        self._v0 = v[f[:, 0]]
        self._e1 = v[f[:, 1]] - self._v0
        self._e2 = v[f[:, 2]] - self._v0
        n = np.cross(self._e1, self._e2)
        length = np.linalg.norm(n, axis=1)
        #: (m, 3) float64 unit geometric normals (right-hand rule on the face winding); zero for
        #: degenerate triangles.
        self.face_normals = np.divide(n, length[:, None], out=np.zeros_like(n), where=length[:, None] > 0)
        mesh = trimesh.Trimesh(vertices=v, faces=f, process=False, validate=False)
        self._intersector = RayMeshIntersector(mesh)
        self._bounds = None  # (vertex kd-tree, centroids, bounding radii), built on demand

    def closest_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact closest surface point for a few query points (landmarks).

        points : (k, 3) float64, same unit as the vertices
        Returns (closest (k, 3) float64, face (k,) int64, distance (k,) float64).

        Pruned brute force: a triangle can only be the closest when its bounding sphere comes
        nearer than the nearest vertex, so only those few triangles are tested exactly.
        """
        from scipy.spatial import cKDTree
        from scipy.spatial.distance import cdist
        from trimesh.triangles import closest_point

        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        k = len(p)
        if k == 0:
            return np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros(0)
        if self._bounds is None:
            used = np.unique(self.faces)
            centroid = self._v0 + (self._e1 + self._e2) / 3.0
            corners = np.stack([self._v0, self._v0 + self._e1, self._v0 + self._e2], axis=1)
            radius = np.linalg.norm(corners - centroid[:, None, :], axis=2).max(axis=1)
            self._bounds = (cKDTree(self.vertices[used]), centroid, radius)
        tree, centroid, radius = self._bounds
        upper, _ = tree.query(p)
        out_p = np.empty((k, 3))
        out_f = np.empty(k, dtype=np.int64)
        out_d = np.empty(k)
        for s in range(0, k, 64):  # bounds the (chunk, m) distance matrix
            q = slice(s, min(s + 64, k))
            lower = cdist(p[q], centroid) - radius[None, :]
            qi, fi = np.nonzero(lower <= upper[q, None] + 1e-9)
            tri = np.stack([self._v0[fi], self._v0[fi] + self._e1[fi], self._v0[fi] + self._e2[fi]], axis=1)
            cp = closest_point(tri, p[q][qi])
            dist = np.linalg.norm(cp - p[q][qi], axis=1)
            # per query: the candidate with the smallest distance (ties: lowest face index)
            order = np.lexsort((fi, dist, qi))
            first = order[np.r_[True, qi[order][1:] != qi[order][:-1]]]
            out_p[q], out_f[q], out_d[q] = cp[first], fi[first], dist[first]
        return out_p, out_f, out_d

    def first_hits(
        self, origins: np.ndarray, directions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast rays and return the first triangle each one hits.

        origins : (r, 3) float64, or (3,) for one origin shared by all rays
        directions : (r, 3) float64, need not be unit length (must be non-zero)

        Returns
        -------
        face_index : (r,) int64, index into ``faces``; -1 for a miss
        distance : (r,) float64, Euclidean distance from the origin to the hit (same unit as the
            vertices); ``inf`` for a miss
        bary : (r, 3) float64 barycentric coordinates of the hit on its triangle; NaN for a miss
        """
        d = np.asarray(directions, dtype=np.float64)
        if d.ndim != 2 or d.shape[1] != 3:
            raise InputError(f"ray caster: directions must be (r, 3), got shape {d.shape}")
        o = np.asarray(origins, dtype=np.float64)
        if o.shape == (3,):
            o = np.broadcast_to(o, d.shape)
        if o.shape != d.shape:
            raise InputError(f"ray caster: origins {o.shape} do not match directions {d.shape}")
        r = len(d)
        face = np.full(r, -1, dtype=np.int64)
        distance = np.full(r, np.inf)
        bary = np.full((r, 3), np.nan)
        if r == 0:
            return face, distance, bary
        norm = np.linalg.norm(d, axis=1)
        if not np.all(np.isfinite(norm)) or np.any(norm == 0):
            raise InputError("ray caster: every direction must be finite and non-zero")
        if not np.all(np.isfinite(o)):
            raise InputError("ray caster: every origin must be finite")
        d = d / norm[:, None]

        hit_face = np.asarray(self._intersector.intersects_first(o, d), dtype=np.int64)
        rays = np.flatnonzero(hit_face >= 0)
        if len(rays) == 0:
            return face, distance, bary
        fi = hit_face[rays]
        dd = d[rays]
        e1 = self._e1[fi]
        e2 = self._e2[fi]
        tvec = o[rays] - self._v0[fi]
        p = np.cross(dd, e2)
        det = np.einsum("ij,ij->i", e1, p)
        scale = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
        ok = np.abs(det) > _PARALLEL_EPS * scale
        inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
        q = np.cross(tvec, e1)
        u = np.einsum("ij,ij->i", tvec, p) * inv
        v = np.einsum("ij,ij->i", dd, q) * inv
        t = np.einsum("ij,ij->i", e2, q) * inv
        # A ray Embree saw hitting a triangle it runs parallel to has no well-defined float64
        # hit: report it as a miss rather than invent a point.
        ok &= t > 0
        rays, fi, u, v, t = rays[ok], fi[ok], u[ok], v[ok], t[ok]
        face[rays] = fi
        distance[rays] = t
        bary[rays] = np.stack([1.0 - u - v, u, v], axis=1)
        return face, distance, bary


def _stable_order(keys: np.ndarray) -> np.ndarray:
    """Stable argsort of non-negative integer keys below 2**32 by two 16-bit radix passes."""
    low = np.argsort((keys & 0xFFFF).astype(np.uint16), kind="stable")
    if keys.size == 0 or int(keys.max()) < 0x10000:
        return low
    return low[np.argsort((keys[low] >> 16).astype(np.uint16), kind="stable")]


class VerticalCaster:
    """First hits of rays cast straight down (along -Z) onto a triangle mesh, in float64, without
    Embree: the same answer as :meth:`RayCaster.first_hits` with directions (0, 0, -1), faster to
    build and cast for the resampling's 90,000 parallel rays.

    Each triangle is binned by its x-y bounding box on a square grid of cells (the median box
    size); a ray tests the triangles of its cell: the barycentrics of its x-y in the triangle's
    projection (the Moeller-Trumbore ones for a vertical ray, to rounding), inside when all are
    >= -``_EDGE_EPS``; the hit is the highest such point (the first along -Z), ties to the lowest
    triangle index, so the result is deterministic. Triangles seen edge-on (the ray parallel to
    their plane, as :class:`RayCaster` decides) are never hit. Against :class:`RayCaster`, which
    finds the triangle in float32, hits agree except on a shared edge (either neighbour, the same
    point within ~1e-6 mm) and within ~1e-6 mm of the surface's border.

    vertices : (n, 3) float64; faces : (m, 3) int. Meshes whose triangles are huge or very uneven
    in x-y (more than ``_MAX_BINS_PER_TRIANGLE`` bins per triangle, or far more cells than
    triangles) fall back to Embree (:class:`RayCaster`).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        self._embree = None
        p0 = v[f[:, 0]]
        e1 = v[f[:, 1]] - p0
        e2 = v[f[:, 2]] - p0
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        # |det| > eps |e1| |e2|, squared (no square roots)
        ok = det * det > _PARALLEL_EPS**2 * np.einsum("ij,ij->i", e1, e1) * np.einsum("ij,ij->i", e2, e2)
        self._ids = np.flatnonzero(ok)
        if len(self._ids) < len(f):
            p0, e1, e2, det = p0[ok], e1[ok], e2[ok], det[ok]
        # u = a dx + b dy, w = c dx + d dy for dx, dy = ray x-y - p0 x-y; z = p0 z + u e1 z + w e2 z
        self._p0x, self._p0y, self._p0z = p0[:, 0].copy(), p0[:, 1].copy(), p0[:, 2].copy()
        self._a, self._b = e2[:, 1] / det, -e2[:, 0] / det
        self._c, self._d = -e1[:, 1] / det, e1[:, 0] / det
        self._e1z, self._e2z = e1[:, 2].copy(), e2[:, 2].copy()
        if len(p0) == 0:
            self._cells = np.zeros(2, np.int64)
            self._origin, self._size = np.zeros(2), 1.0
            self._start = np.zeros(1, np.int64)
            self._binned = np.zeros(0, np.int64)
            return
        corner1, corner2 = p0[:, :2] + e1[:, :2], p0[:, :2] + e2[:, :2]
        lo = np.minimum(np.minimum(p0[:, :2], corner1), corner2)
        hi = np.maximum(np.maximum(p0[:, :2], corner1), corner2)
        extent = hi - lo
        size = float(np.median(np.maximum(extent[:, 0], extent[:, 1])))
        self._origin = lo.min(axis=0)
        self._size = size if size > 0 else 1.0
        i0 = ((lo - self._origin) / self._size).astype(np.int64)
        i1 = ((hi - self._origin) / self._size).astype(np.int64)
        self._cells = i1.max(axis=0) + 1
        wide = i1[:, 0] - i0[:, 0] + 1
        count = wide * (i1[:, 1] - i0[:, 1] + 1)
        total = int(count.sum())
        if total > _MAX_BINS_PER_TRIANGLE * len(count) or int(np.prod(self._cells)) > 64 * len(count) + 4096:
            self._embree = RayCaster(v, f)
            return
        tri = np.repeat(np.arange(len(count)), count)
        row, col = np.divmod(np.arange(total) - np.repeat(np.cumsum(count) - count, count), np.repeat(wide, count))
        cell = (np.repeat(i0[:, 1], count) + row) * self._cells[0] + np.repeat(i0[:, 0], count) + col
        self._binned = tri[_stable_order(cell)]  # per cell, ascending triangle index
        self._start = np.zeros(int(np.prod(self._cells)) + 1, np.int64)
        np.cumsum(np.bincount(cell, minlength=len(self._start) - 1), out=self._start[1:])

    def first_hits(self, xy: np.ndarray, z0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast rays from (x, y, z0) along -Z.

        xy : (r, 2) float64; z0 : the rays' start height (above the mesh).
        Returns (face_index (r,) int64 with -1 for a miss, distance (r,) float64 = z0 - hit z with
        inf for a miss, bary (r, 3) float64 with NaN for a miss), as :meth:`RayCaster.first_hits`.
        """
        q = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if self._embree is not None:
            origins = np.column_stack([q, np.full(len(q), float(z0))])
            return self._embree.first_hits(origins, np.broadcast_to([0.0, 0.0, -1.0], origins.shape))
        r = len(q)
        face = np.full(r, -1, dtype=np.int64)
        distance = np.full(r, np.inf)
        bary = np.full((r, 3), np.nan)
        g = np.floor((q - self._origin) / self._size)
        inside = np.flatnonzero(np.all((g >= 0) & (g < self._cells), axis=1))
        cell = g[inside, 1].astype(np.int64) * self._cells[0] + g[inside, 0].astype(np.int64)
        first, count = self._start[cell], self._start[cell + 1] - self._start[cell]
        ray = np.repeat(np.arange(len(inside)), count)                     # candidates, grouped by ray
        tri = self._binned[np.arange(len(ray)) + np.repeat(first - (np.cumsum(count) - count), count)]
        dx = q[inside, 0][ray] - self._p0x[tri]
        dy = q[inside, 1][ray] - self._p0y[tri]
        u = self._a[tri] * dx + self._b[tri] * dy
        w = self._c[tri] * dx + self._d[tri] * dy
        hit = np.flatnonzero((u >= -_EDGE_EPS) & (w >= -_EDGE_EPS) & (u + w <= 1.0 + _EDGE_EPS))
        if len(hit) == 0:
            return face, distance, bary
        ray, tri, u, w = ray[hit], tri[hit], u[hit], w[hit]
        z = self._p0z[tri] + u * self._e1z[tri] + w * self._e2z[tri]
        # per ray the highest hit; among equal heights the first candidate (the lowest index)
        new = np.r_[True, ray[1:] != ray[:-1]]
        group = np.cumsum(new) - 1
        best = np.flatnonzero(z == np.maximum.reduceat(z, np.flatnonzero(new))[group])
        best = best[np.r_[True, group[best][1:] != group[best][:-1]]]
        rays = inside[ray[best]]
        face[rays] = self._ids[tri[best]]
        distance[rays] = float(z0) - z[best]
        bary[rays] = np.stack([1.0 - u[best] - w[best], u[best], w[best]], axis=1)
        return face, distance, bary


def first_hits(
    vertices: np.ndarray, faces: np.ndarray, origins: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-shot first-hit ray cast; see :meth:`RayCaster.first_hits` for shapes and units.

    vertices : (n, 3) float64; faces : (m, 3) int; origins : (r, 3) or (3,); directions : (r, 3)
    Returns (face_index (r,) int64 with -1 for a miss, distance (r,) float64 with inf for a miss,
    bary (r, 3) float64 with NaN for a miss).
    """
    return RayCaster(vertices, faces).first_hits(origins, directions)
