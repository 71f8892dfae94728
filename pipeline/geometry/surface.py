"""Surfaces from scans: range-grid triangulation and point-to-surface distances (numpy/scipy/trimesh)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pipeline.geometry.raycast import RayCaster


def triangulate_grid(grid_index: np.ndarray, grid_shape: tuple[int, int], points: np.ndarray,
                     max_edge_factor: float = 4.0) -> np.ndarray:
    """Triangulate a point cloud that lies on a range-image grid.

    Each 2 x 2 pixel cell whose corners are valid becomes two triangles (three valid corners make
    one). Triangles with an edge longer than ``max_edge_factor`` x the median grid edge are dropped
    (depth discontinuities at silhouettes must not be bridged).

    grid_index : (n, 2) int (row, col) of each point; grid_shape : (rows, cols); points : (n, 3)
    Returns (m, 3) int64 indices into ``points``.
    """
    grid_index = np.asarray(grid_index)
    if len(grid_index) == 0:
        return np.zeros((0, 3), np.int64)
    # only the cells over the points' bounding box of pixels can hold a triangle; they are taken in
    # the full grid's row-major order, so the triangles come out exactly as over the whole grid
    lo = grid_index.min(axis=0)
    rows, cols = grid_index.max(axis=0) - lo + 1
    lookup = np.full((rows + 1, cols + 1), -1, np.int64)
    lookup[grid_index[:, 0] - lo[0], grid_index[:, 1] - lo[1]] = np.arange(len(grid_index))
    a = lookup[:-1, :-1].ravel()
    b = lookup[:-1, 1:].ravel()
    c = lookup[1:, :-1].ravel()
    d = lookup[1:, 1:].ravel()
    # a b      split along the b-c diagonal, or (three-corner cells only) along a-d;
    # c d      a missing corner invalidates all but one of the four, so no triangle repeats
    full = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    three = ~full & ((a >= 0).astype(np.int8) + (b >= 0) + (c >= 0) + (d >= 0) == 3)
    corners = [(a, c, b, full | (three & (d < 0))), (b, c, d, full | (three & (a < 0))),
               (a, c, d, three & (b < 0)), (a, d, b, three & (c < 0))]
    tris = np.concatenate([np.stack([p[use], q[use], r[use]], 1) for p, q, r, use in corners])
    if len(tris) == 0:
        return np.zeros((0, 3), np.int64)
    corner = [points[tris[:, i]] for i in range(3)]
    edges = np.stack([np.linalg.norm(corner[i] - corner[(i + 1) % 3], axis=1) for i in range(3)], axis=1)
    limit = max_edge_factor * np.median(edges)
    return tris[(edges < limit).all(axis=1)].astype(np.int64)


def distance_to_surface(queries: np.ndarray, vertices: np.ndarray, faces: np.ndarray | None) -> np.ndarray:
    """Exact distance from each query point to a triangle mesh (without faces: to the nearest point).

    Only triangles that can hold the closest point are tested: the nearest vertex bounds the
    distance by d, so the closest point's triangle has a vertex within d + (longest edge).
    queries : (q, 3); vertices : (n, 3); faces : (m, 3) or None -> (q,) same units.
    """
    queries = np.asarray(queries, np.float64).reshape(-1, 3)
    tree = cKDTree(vertices)
    nearest, _ = tree.query(queries)
    if faces is None or len(faces) == 0:
        return nearest
    tri = vertices[faces]
    longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max()
    near = np.zeros(len(vertices), bool)
    for hits in tree.query_ball_point(queries, nearest + longest):
        near[hits] = True
    candidates = faces[near[faces].any(axis=1)]
    return RayCaster(vertices, candidates).closest_points(queries)[2]
