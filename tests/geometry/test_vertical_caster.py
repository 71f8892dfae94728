"""VerticalCaster (rays along -Z, binned triangles, float64) against RayCaster (Embree)."""

import numpy as np

from pipeline.geometry.raycast import RayCaster, VerticalCaster


def _terrain(n: int = 40, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A bumpy height field over [0, n - 1]^2 with a second, smaller sheet above part of it (so
    some rays cross two layers and must take the upper one), triangulated on its grid."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64))
    jitter = rng.uniform(-0.3, 0.3, (2, n, n))
    z = np.sin(x / 5) * 3 + np.cos(y / 7) * 2 + rng.normal(0, 0.1, (n, n))
    lower = np.column_stack([(x + jitter[0]).ravel(), (y + jitter[1]).ravel(), z.ravel()])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    sheet = idx[5:20, 5:20]
    upper = lower[sheet.ravel()] * [1.0, 1.0, 0.0] + [0.0, 0.0, 10.0]
    m = len(sheet)
    j = np.arange(m * m).reshape(m, m)
    a, b, c, d = j[:-1, :-1].ravel(), j[:-1, 1:].ravel(), j[1:, :-1].ravel(), j[1:, 1:].ravel()
    top = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)]) + len(lower)
    return np.concatenate([lower, upper]), np.concatenate([faces, top])


def _reference(vertices, faces, xy, z0):
    origins = np.column_stack([xy, np.full(len(xy), z0)])
    return RayCaster(vertices, faces).first_hits(origins, np.broadcast_to([0.0, 0.0, -1.0], origins.shape))


def test_same_hits_as_embree_on_a_two_layer_terrain():
    v, f = _terrain()
    rng = np.random.default_rng(1)
    xy = rng.uniform(-2, 41, (20000, 2))
    z0 = 50.0
    face, dist, bary = VerticalCaster(v, f).first_hits(xy, z0)
    ref_face, ref_dist, _ = _reference(v, f, xy, z0)
    np.testing.assert_array_equal(face >= 0, ref_face >= 0)
    hit = face >= 0
    assert 0.5 * len(xy) < hit.sum() < len(xy)                      # some rays miss beyond the border
    assert (face[hit] != ref_face[hit]).sum() <= 5                    # only where a ray meets a shared edge
    np.testing.assert_allclose(dist[hit], ref_dist[hit], atol=1e-6)
    assert (dist[hit] < 45).sum() > 1000                              # the upper sheet was hit, not the lower
    # the barycentrics reproduce the hit point
    point = np.einsum("rk,rkd->rd", bary[hit], v[f[face[hit]]])
    np.testing.assert_allclose(point[:, :2], xy[hit], atol=1e-9)
    np.testing.assert_allclose(point[:, 2], z0 - dist[hit], atol=1e-9)
    assert np.all(np.isnan(bary[~hit])) and np.all(np.isinf(dist[~hit]))


def test_ties_and_edges_are_deterministic():
    v, f = _terrain(seed=3)
    xy = v[:1600, :2] * 0.999 + 0.0005                                # rays at (nearly) the vertices
    one = VerticalCaster(v, f).first_hits(xy, 50.0)
    two = VerticalCaster(v.copy(), f.copy()).first_hits(xy.copy(), 50.0)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a, b)


def test_edge_on_and_huge_triangles():
    # a vertical (edge-on) triangle is never hit; one huge triangle among small ones falls back
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0], [1, 0, 0], [0, 0, 1.0]])
    f = np.array([[0, 1, 2], [3, 4, 5]])
    face, dist, _ = VerticalCaster(v, f).first_hits(np.array([[0.2, 0.2], [0.5, 0.0], [2.0, 2.0]]), 5.0)
    np.testing.assert_array_equal(face, [0, 0, -1])
    np.testing.assert_allclose(dist[:2], 5.0)
    tv, tf = _terrain(n=12)
    big = np.concatenate([tv, [[-1000, -1000, -5], [1000, -1000, -5], [0, 1000, -5]]])
    bf = np.concatenate([tf, [[len(tv), len(tv) + 1, len(tv) + 2]]])
    caster = VerticalCaster(big, bf)
    xy = np.array([[5.0, 5.0], [500.0, -900.0]])
    face, dist, _ = caster.first_hits(xy, 50.0)
    ref_face, ref_dist, _ = _reference(big, bf, xy, 50.0)
    np.testing.assert_array_equal(face, ref_face)
    np.testing.assert_allclose(dist, ref_dist, atol=1e-6)
    assert face[1] == len(bf) - 1


def test_no_triangles_and_no_rays():
    caster = VerticalCaster(np.zeros((3, 3)), np.zeros((0, 3), np.int64))
    face, dist, bary = caster.first_hits(np.array([[0.0, 0.0]]), 1.0)
    assert face.tolist() == [-1] and np.isinf(dist[0]) and np.isnan(bary).all()
    v, f = _terrain(n=5)
    face, dist, bary = VerticalCaster(v, f).first_hits(np.zeros((0, 2)), 1.0)
    assert face.shape == (0,) and dist.shape == (0,) and bary.shape == (0, 3)
