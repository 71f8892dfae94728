"""Plain-array containers for meshes and scans (no pxr, no Mitsuba).

Conventions: positions are float64 in millimetres unless a scan declares its units unknown;
colours are *linear* Rec.709 RGB in [0, 1] (sRGB-encoded inputs are decoded on import);
texture images have row 0 at the top, i.e. at v = 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

UNITS_TO_MM: dict[str, float] = {"mm": 1.0, "cm": 10.0, "dm": 100.0, "m": 1000.0, "in": 25.4}


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding. c : (..., 3) float in [0, 1] -> same shape, linear."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB encoding. c : (..., 3) linear in [0, 1] -> same shape, encoded."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Relative luminance Y of linear Rec.709 RGB. rgb : (..., 3) -> (...)."""
    return np.asarray(rgb) @ np.array([0.2126, 0.7152, 0.0722])


def triangulate_polygons(counts: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate polygons given as (face vertex counts, flat vertex indices).

    Returns (triangles (m, 3) int64, source polygon index per triangle (m,) int64).
    """
    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    n_tri = np.maximum(counts - 2, 0)
    poly = np.repeat(np.arange(len(counts)), n_tri)
    k = np.arange(n_tri.sum()) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    s = starts[poly]
    tris = np.stack([indices[s], indices[s + k + 1], indices[s + k + 2]], axis=1)
    return tris, poly


@dataclass(frozen=True)
class TexturedMesh:
    """A triangle mesh with colour, from a texture where a face has UVs, else per-vertex colours.

    vertices : (n, 3) float64, mm
    faces : (m, 3) int64 triangle vertex indices
    vertex_colors : (n, 3) float32 linear RGB, used for faces without UVs
    uv : (k, 2) float64 texture coordinates or None
    uv_faces : (m, 3) int64 indices into ``uv`` per triangle corner (a row of -1: no UVs) or None
    texture : (H, W, 3) float32 linear RGB, row 0 at v = 1, or None
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray
    uv: np.ndarray | None = None
    uv_faces: np.ndarray | None = None
    texture: np.ndarray | None = None
    name: str = ""

    def points_at(self, face_index: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Surface points. face_index : (p,) int; bary : (p, 3) -> (p, 3) mm."""
        tri = self.vertices[self.faces[face_index]]
        return np.einsum("pk,pkd->pd", bary, tri)

    def colors_at(self, face_index: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Linear RGB albedo at surface points. face_index : (p,); bary : (p, 3) -> (p, 3) float32."""
        out = np.einsum("pk,pkd->pd", bary, self.vertex_colors[self.faces[face_index]].astype(np.float64))
        if self.texture is not None and self.uv is not None and self.uv_faces is not None:
            uvf = self.uv_faces[face_index]
            has = uvf[:, 0] >= 0
            if has.any():
                uv = np.einsum("pk,pkd->pd", bary[has], self.uv[uvf[has]])
                out[has] = sample_texture(self.texture, uv)
        return out.astype(np.float32)


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup with wrap-around. texture : (H, W, C), row 0 at v = 1; uv : (p, 2) -> (p, C)."""
    h, w = texture.shape[:2]
    x = (np.mod(uv[:, 0], 1.0)) * w - 0.5
    y = (1.0 - np.mod(uv[:, 1], 1.0)) * h - 0.5
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x0m, x1m = np.mod(x0, w), np.mod(x0 + 1, w)
    y0c, y1c = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    t = texture.astype(np.float64)
    top = t[y0c, x0m] * (1 - fx) + t[y0c, x1m] * fx
    bot = t[y1c, x0m] * (1 - fx) + t[y1c, x1m] * fx
    return top * (1 - fy) + bot * fy


@dataclass
class ScanData:
    """A scan as imported: points (and triangles, for mesh scans) with colour.

    points : (n, 3) float64, mm when ``units`` is known (converted on import), else raw file units
    colors : (n, 3) float32 linear RGB in [0, 1] (grey when the file has none)
    has_color : False when the file carried no colour
    faces : (m, 3) int64 for mesh scans, else None
    grid_index : (n, 2) int32 (row, col) of each point on the sensor grid for range images, else None
    grid_shape : (rows, cols) of that grid, else None
    units : 'mm' (converted) or 'unknown'
    declared_units : what the file or user declared: 'mm', 'cm', 'm', ... or 'unknown'
    source_files : files read besides ``source`` (an OBJ's .mtl and texture, a range image's
        depth and colour images), so a build notices when one of them changes
    normals : (n, 3) float64 unit vertex normals in the frame of ``points``, pointing out of the
        surface (toward the sensor), NaN rows where unknown; or None. Code that moves ``points``
        must rotate these with them (or set them to None).
    """

    points: np.ndarray
    colors: np.ndarray
    has_color: bool
    source: Path
    faces: np.ndarray | None = None
    grid_index: np.ndarray | None = None
    grid_shape: tuple[int, int] | None = None
    units: str = "mm"
    declared_units: str = "mm"
    device: str = ""
    notes: list[str] = field(default_factory=list)
    source_files: list[Path] = field(default_factory=list)
    normals: np.ndarray | None = None


def self_intersections(vertices: np.ndarray, faces: np.ndarray, subset: np.ndarray | None = None,
                       eps: float = 1e-9) -> np.ndarray:
    """Edges of a triangle mesh that pierce one of its triangles (a self-intersection), numpy/scipy
    (Moeller-Trumbore segment tests of every edge against every triangle not sharing a vertex with
    it whose bounding sphere it reaches).

    vertices : (n, 3) float64; faces : (m, 3) int; subset : optional (k,) triangle ids to test among
    themselves (a region such as the lips). Returns (p, 2) int64 rows [a triangle owning the
    piercing edge, the pierced triangle], ordered by edge then triangle; empty when none.
    """
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    tri_ids = np.arange(len(f)) if subset is None else np.asarray(subset, np.int64)
    tris = f[tri_ids]
    if not len(tris):
        return np.zeros((0, 2), np.int64)
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    owner = np.tile(tri_ids, 3)
    edges, first = np.unique(np.sort(edges, axis=1), axis=0, return_index=True)
    owner = owner[first]
    corners = v[tris]                                                          # (k, 3, 3)
    centre = corners.mean(axis=1)
    reach = np.linalg.norm(corners - centre[:, None], axis=2).max(axis=1)
    middle = (v[edges[:, 0]] + v[edges[:, 1]]) / 2
    half = np.linalg.norm(v[edges[:, 1]] - v[edges[:, 0]], axis=1) / 2
    # candidates by bins of triangle size, so a few large triangles do not widen every search
    ei, ti, low = [], [], -np.inf
    for bound in np.unique(np.quantile(reach, [0.5, 0.9, 1.0])):
        members = np.flatnonzero((reach > low) & (reach <= bound))
        low = bound
        if not len(members):
            continue
        near = cKDTree(centre[members]).query_ball_point(middle, half + bound + eps)
        ei.append(np.repeat(np.arange(len(edges)), [len(h) for h in near]))
        ti.append(members[np.concatenate([np.asarray(h, np.int64) for h in near])] if len(ei[-1]) else
                  np.zeros(0, np.int64))
    ei, ti = np.concatenate(ei), np.concatenate(ti)
    close = np.linalg.norm(middle[ei] - centre[ti], axis=1) <= half[ei] + reach[ti] + eps
    ei, ti = ei[close], ti[close]
    shares = (tris[ti] == edges[ei, 0:1]).any(axis=1) | (tris[ti] == edges[ei, 1:2]).any(axis=1)
    ei, ti = ei[~shares], ti[~shares]
    a = corners[ti, 0]
    e1, e2 = corners[ti, 1] - a, corners[ti, 2] - a
    p0 = v[edges[ei, 0]]
    d = v[edges[ei, 1]] - p0
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", h, e1)
    ok = np.abs(det) > eps
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    t0 = p0 - a
    u = np.einsum("ij,ij->i", t0, h) * inv
    q = np.cross(t0, e1)
    w = np.einsum("ij,ij->i", d, q) * inv
    t = np.einsum("ij,ij->i", q, e2) * inv
    hit = ok & (u > eps) & (w > eps) & (u + w < 1 - eps) & (t > eps) & (t < 1 - eps)
    ei, ti = ei[hit], ti[hit]
    order = np.lexsort((ti, ei))
    return np.column_stack([owner[ei[order]], tri_ids[ti[order]]]).astype(np.int64)


def vertex_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) float64 unit area-weighted vertex normals (counter-clockwise triangles face outwards)."""
    points = np.asarray(points, np.float64)
    a, b, c = (points[faces[:, i]] for i in range(3))
    face_normals = np.cross(b - a, c - a)
    normals = np.zeros_like(points)
    for i in range(3):
        np.add.at(normals, faces[:, i], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
