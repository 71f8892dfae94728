"""pipeline.geometry.registration on data with known answers: a similarity recovered from
transformed points, closest points against the exact (pruned brute force) ones, the thin-plate
operator's algebra, and a template registered onto a known deformation of itself."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from pipeline.geometry.layout import GridLayout
from pipeline.geometry.raycast import RayCaster
from pipeline.geometry.registration import (RegistrationRules, Similarity, Surface, affine, apply_affine,
                                            closest_on_triangles, cotangent_operators, register, similarity,
                                            smooth_extension, smoothness_operator)


def rotation(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def bumpy_grid(layout: GridLayout, seed: int = 0) -> np.ndarray:
    """A face-sized height field on the layout's grid (mm), with a nose-like bump and steep sides."""
    rc = layout.index_to_global.astype(np.float64)
    rows, cols = layout.global_shape
    x = (rc[:, 1] / (cols - 1) - 0.5) * 120.0
    y = (0.5 - rc[:, 0] / (rows - 1)) * 160.0
    z = 40.0 * np.sqrt(np.clip(1 - (x / 75) ** 2 - (y / 100) ** 2, 0, None)) + 18.0 * np.exp(-(x ** 2 + y ** 2) / 200.0)
    rng = np.random.default_rng(seed)
    return np.stack([x, y, z], 1) + rng.normal(0, 0.02, (len(x), 3))


def test_similarity_recovers_a_known_transform():
    rng = np.random.default_rng(1)
    x = rng.normal(0, 30, (50, 3))
    truth = Similarity(1.13, rotation([0.2, 1, -0.4], 17.0), np.array([4.0, -2.0, 9.0]))
    got = similarity(x, truth.apply(x))
    assert got.scale == pytest.approx(1.13, abs=1e-12)
    np.testing.assert_allclose(got.rotation, truth.rotation, atol=1e-12)
    np.testing.assert_allclose(got.translation, truth.translation, atol=1e-10)
    assert similarity(x, truth.apply(x), scale=False).scale == 1.0
    np.testing.assert_allclose(got.matrix @ np.r_[x[0], 1.0], np.r_[truth.apply(x[:1])[0], 1.0], atol=1e-10)


def test_similarity_and_affine_name_degenerate_input():
    with pytest.raises(ValueError, match="collinear or coincide"):
        similarity(np.outer(np.arange(5.0), [1, 2, 3]), np.outer(np.arange(5.0), [1, 2, 3]))
    with pytest.raises(ValueError, match="2 weighted point pair"):
        similarity(np.eye(3), np.eye(3), weights=np.array([1.0, 1.0, 0.0]))
    with pytest.raises(ValueError, match="coplanar"):
        flat = np.c_[np.random.default_rng(0).normal(size=(10, 2)), np.zeros(10)]
        affine(flat, flat)


def test_affine_recovers_a_known_map():
    rng = np.random.default_rng(2)
    x = rng.normal(0, 20, (40, 3))
    m = np.c_[np.array([[1.1, 0.1, 0.0], [0.0, 0.9, 0.2], [0.05, 0.0, 1.3]]), [1.0, 2.0, 3.0]]
    np.testing.assert_allclose(affine(x, apply_affine(m, x)), m, atol=1e-10)


def test_closest_on_triangles_covers_every_region():
    a, b, c = np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    queries = np.array([[-1, -1, 1], [2, -0.5, 0], [-0.5, 2, -1], [0.5, -1, 0], [-1, 0.5, 0], [1, 1, 0],
                        [0.2, 0.3, 5]], np.float64)
    expected = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5],
                         [0.5, 0.2, 0.3]])
    n = len(queries)
    got = closest_on_triangles(np.tile(a, (n, 1)), np.tile(b, (n, 1)), np.tile(c, (n, 1)), queries)
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_closest_on_triangles_of_zero_area_gives_the_closest_edge_point():
    """Two corners in one place (scans have such triangles): the closest point of the remaining
    edge, never NaN (0/0 in the edge case of the coincident corners)."""
    p0, p1, q = np.zeros(3), np.array([10.0, 0, 0]), np.array([4.0, 3, 0])
    for a, b, c in ((p0, p0, p1), (p0, p1, p0), (p1, p0, p0)):
        got = closest_on_triangles(a[None], b[None], c[None], q[None])
        np.testing.assert_allclose(got @ np.array([a, b, c]), [[4.0, 0, 0]], atol=1e-12)
    layout = GridLayout(1, 1, 6, 6)
    points = bumpy_grid(layout)
    faces = np.vstack([layout.faces, [[0, 0, 7]]])   # a zero-area sliver where queries land
    foot = Surface(points, faces).closest(points[[0, 7]] + [0.1, 0.1, 0.5])
    assert np.isfinite(foot.point).all() and np.isfinite(foot.distance).all()   # NaN before the fix


def test_surface_closest_points_match_the_exact_ones():
    layout = GridLayout(2, 2, 30, 30)
    points = bumpy_grid(layout)
    surface = Surface(points, layout.faces)
    rng = np.random.default_rng(3)
    queries = points[rng.choice(len(points), 400)] + rng.normal(0, 2.0, (400, 3))
    foot = surface.closest(queries)
    _, face, distance = RayCaster(points, layout.faces).closest_points(queries)
    assert np.abs(foot.distance - distance).max() < 0.02
    assert (foot.triangle == face).mean() > 0.95
    np.testing.assert_allclose(foot.bary.sum(axis=1), 1.0, atol=1e-12)
    far = surface.closest(queries[:5] + [0, 0, 500.0], max_distance=10.0)
    assert (far.triangle == -1).all() and np.isinf(far.distance).all() and far.border.all()


def test_surface_over_part_of_a_mesh_ignores_the_vertices_no_triangle_uses():
    """A surface made of some of a mesh's triangles (the fit's skin of a whole head) gives the
    exact closest point of that part even for queries among the other vertices: the mouth
    socket behind the lips found no foot, or another query's, when its nearest vertices were its
    own and not the skin's."""
    layout = GridLayout(2, 2, 30, 30)
    points = bumpy_grid(layout)
    rng = np.random.default_rng(5)
    behind = points[rng.choice(len(points), 300)] + [0.0, 0.0, -6.0] + rng.normal(0, 0.3, (300, 3))
    queries = behind[:40] + rng.normal(0, 0.1, (40, 3))       # in the middle of the unused vertices
    whole = np.vstack([points, behind])
    foot = Surface(whole, layout.faces).closest(queries, max_distance=20.0)
    _, face, distance = RayCaster(points, layout.faces).closest_points(queries)
    assert np.isfinite(foot.distance).all()                   # misses, or IndexError, before the fix
    assert np.abs(foot.distance - distance).max() < 0.02
    assert (foot.triangle == face).mean() > 0.95


def test_thin_plate_operator_is_positive_definite_and_kills_constants_but_for_the_decay():
    layout = GridLayout(1, 1, 12, 12)
    points = bumpy_grid(layout)
    stiffness, mass = cotangent_operators(points, layout.faces)
    np.testing.assert_allclose(np.asarray(stiffness.sum(axis=1)).ravel(), 0.0, atol=1e-9)
    assert (mass > 0).all()
    q, _ = smoothness_operator(points, layout.faces, decay_mm=40.0)
    ones = np.ones(len(points))
    assert ones @ (q @ ones) == pytest.approx(mass.sum() / 40.0 ** 4, rel=1e-9)
    assert np.linalg.eigvalsh(q.toarray()).min() > 0
    assert abs(q - q.T).max() < 1e-12
    assert isinstance(q, sp.csr_matrix)


def test_smooth_extension_keeps_held_values_and_fades():
    layout = GridLayout(1, 1, 20, 40)
    points = bumpy_grid(layout) * [1.0, 1.0, 0.0]
    q, _ = smoothness_operator(points, layout.faces, decay_mm=5.0)
    held = np.flatnonzero(points[:, 0] < points[:, 0].min() + 10)
    out = smooth_extension(q, held, np.ones((len(held), 1)))
    np.testing.assert_allclose(out[held], 1.0)
    far = points[:, 0] > points[:, 0].max() - 10
    assert out[far].max() < 0.1 and out.min() > -0.2


def test_register_pulls_a_template_onto_a_smoothly_deformed_copy():
    layout = GridLayout(2, 2, 30, 30)
    target = bumpy_grid(layout)
    coarse = GridLayout(1, 1, 16, 16)
    template = bumpy_grid(coarse, seed=1)
    deformed = target + np.c_[np.zeros((len(target), 2)), 2.5 * np.sin(target[:, 0] / 25.0)]
    rc = layout.index_to_global
    rows, cols = layout.global_shape
    border = (rc[:, 0] == 0) | (rc[:, 1] == 0) | (rc[:, 0] == rows - 1) | (rc[:, 1] == cols - 1)
    surface = Surface(deformed, layout.faces, border)
    n = len(template)
    reg = register(template, coarse.faces, surface, data=np.ones(n, bool), deformable=np.ones(n, bool),
                   rules=RegistrationRules(stiffness_mm=(16.0, 8.0, 4.0, 2.0)))
    assert reg.paired.mean() > 0.7          # the rest lies over the target's border ring
    assert reg.foot.distance[reg.paired].mean() < 0.05
    assert reg.history[-1] < reg.history[0]
    with pytest.raises(ValueError, match="only 0 template vertices found the target surface within 10 mm"):
        register(template + [0, 0, 200.0], coarse.faces, surface, data=np.ones(n, bool), deformable=np.ones(n, bool))
