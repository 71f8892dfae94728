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

__all__ = ["RayCaster", "first_hits"]

#: |det| below this (relative to |e1||e2|) means the ray is parallel to the triangle plane.
_PARALLEL_EPS = 1e-12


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


def first_hits(
    vertices: np.ndarray, faces: np.ndarray, origins: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-shot first-hit ray cast; see :meth:`RayCaster.first_hits` for shapes and units.

    vertices : (n, 3) float64; faces : (m, 3) int; origins : (r, 3) or (3,); directions : (r, 3)
    Returns (face_index (r,) int64 with -1 for a miss, distance (r,) float64 with inf for a miss,
    bary (r, 3) float64 with NaN for a miss).
    """
    return RayCaster(vertices, faces).first_hits(origins, directions)
