"""pipeline.geometry.mesh.self_intersections: known answers."""

import numpy as np

from pipeline.geometry.mesh import self_intersections


def grid_sheet(n=6, z=0.0):
    """An n x n grid of 1 mm squares at height z, two triangles each: (n^2, 3) vertices, faces."""
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    v = np.column_stack([x.ravel(), y.ravel(), np.full(n * n, z)])
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return v, np.concatenate([np.column_stack([a, b, c]), np.column_stack([b, d, c])])


def test_a_flat_grid_and_two_parallel_sheets_do_not_intersect():
    v, f = grid_sheet()
    assert len(self_intersections(v, f)) == 0
    v2, f2 = grid_sheet(z=1.0)
    assert len(self_intersections(np.vstack([v, v2]), np.vstack([f, f2 + len(v)]))) == 0


def test_a_sheet_folded_through_another_is_found():
    v, f = grid_sheet()
    v2, f2 = grid_sheet(z=-0.5)
    v2 = v2[:, [0, 2, 1]] + [0.0, 2.2, -2.5]  # a vertical sheet (y = 1.7, z -2.5..2.5) through the grid
    hits = self_intersections(np.vstack([v, v2]), np.vstack([f, f2 + len(v)]))
    assert len(hits) > 0
    assert set(np.unique(hits)) & set(range(len(f))) and set(np.unique(hits)) & set(range(len(f), 2 * len(f)))
    # only the triangles asked about are tested
    assert len(self_intersections(np.vstack([v, v2]), np.vstack([f, f2 + len(v)]), subset=np.arange(len(f)))) == 0


def _brute_force(v, f):
    """Every edge against every triangle (the definition), one pair at a time."""
    edges = {}
    for t, tri in enumerate(f):
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            edges.setdefault(tuple(sorted((a, b))), t)
    out = []
    for (a, b), owner in sorted(edges.items()):
        p, d = v[a], v[b] - v[a]
        for t, tri in enumerate(f):
            if a in tri or b in tri:
                continue
            q0, e1, e2 = v[tri[0]], v[tri[1]] - v[tri[0]], v[tri[2]] - v[tri[0]]
            m = np.column_stack([-d, e1, e2])
            if abs(np.linalg.det(m)) < 1e-12:
                continue
            s, u, w = np.linalg.solve(m, p - q0)
            if 1e-9 < s < 1 - 1e-9 and u > 1e-9 and w > 1e-9 and u + w < 1 - 1e-9:
                out.append((owner, t))
    return out


def test_the_bounding_sphere_search_finds_exactly_the_pairs_every_edge_against_every_triangle_finds():
    v, f = grid_sheet(8)
    found = 0
    for seed in range(5):
        crumpled = v + np.random.default_rng(seed).normal(0, [0.3, 0.3, 1.5], v.shape)   # folds through itself
        expected = _brute_force(crumpled, f)
        assert [tuple(p) for p in self_intersections(crumpled, f)] == expected
        found += len(expected)
    assert found > 10
