"""Known-answer tests of the scan conform (:mod:`pipeline.model.conform`): a synthetic head -- a
sphere of radius 100 mm whose front cap (the 'resampled region') lies on a true ellipsoid and whose
other vertices follow it smoothly, i.e. up to 4 mm off the truth beyond the cap, as the fit's
extrapolation is -- conformed to a range-grid scan of the true ellipsoid seen from +Z."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.geometry.surface import triangulate_grid
from pipeline.model.conform import ConformRules, boundary_vertices, conform_to_scan, oriented, outside_skin, scan_surface

AXES = np.array([104.0, 97.0, 105.0])      # the true head: an ellipsoid (x, y, z semi-axes, mm)
CAP_Z = 75.0                               # inside vertices: z above this (the resampled region)


def sphere(rows: int = 48, cols: int = 72):
    """A UV sphere of radius 100 mm, triangles wound outward: (points (n, 3), faces (m, 3))."""
    theta = np.linspace(0, np.pi, rows + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, cols, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.sin(p), np.cos(t), np.sin(t) * np.cos(p)], axis=-1).reshape(-1, 3)
    points = 100.0 * np.vstack([ring, [[0, 1, 0], [0, -1, 0]]])
    top, bottom = len(ring), len(ring) + 1
    idx = np.arange(len(ring)).reshape(rows - 1, cols)
    faces = []
    for i in range(rows - 2):
        for j in range(cols):
            a, b, c, d = idx[i, j], idx[i, (j + 1) % cols], idx[i + 1, j], idx[i + 1, (j + 1) % cols]
            faces += [[a, c, b], [b, c, d]]
    for j in range(cols):
        faces.append([top, idx[0, j], idx[0, (j + 1) % cols]])
        faces.append([bottom, idx[-1, (j + 1) % cols], idx[-1, j]])
    return points, oriented(points, np.array(faces, np.int64))


def on_truth(points: np.ndarray) -> np.ndarray:
    """Radial projection onto the true ellipsoid."""
    u = points / np.linalg.norm(points, axis=1, keepdims=True)
    return u / np.sqrt(((u / AXES) ** 2).sum(axis=1, keepdims=True))


def truth_error(points: np.ndarray) -> np.ndarray:
    """Distance to the true ellipsoid (radial approximation; < 1e-2 mm off for these axes and errors)."""
    return np.linalg.norm(points - on_truth(points), axis=1)


def synthetic_head():
    """(head, faces, inside ids, free, data): the cap on the truth, the rest 4 % too far out, the
    error growing smoothly over 40 mm below the cap (a smooth extrapolation, wrong by up to 4 mm)."""
    points, faces = sphere()
    inside = np.flatnonzero(points[:, 2] > CAP_Z)
    w = np.clip((points[:, 2] - (CAP_Z - 40.0)) / 40.0, 0.0, 1.0)
    w = w * w * (3 - 2 * w)
    head = on_truth(points) * (1 + 0.04 * (1 - w))[:, None]
    head[inside] = on_truth(points[inside])
    free, data = outside_skin(len(head), inside, np.full(len(head), -1), np.zeros(0, np.int64))
    return head, faces, inside, free, data


def range_scan(spacing: float = 1.5, offset_mm: float = 0.0, hole: tuple | None = None, seed: int = 3):
    """A range grid of the true ellipsoid (grown by ``offset_mm``) seen from +Z, samples at more than
    75 deg to the view dropped, 0.1 mm noise; hole: (centre x-y, radius) cut out. -> Surface."""
    rng = np.random.default_rng(seed)
    a, b, c = AXES + offset_mm
    xs = np.arange(-a, a, spacing)
    ys = np.arange(-b, b, spacing)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    inner = 1 - (gx / a) ** 2 - (gy / b) ** 2
    ok = inner > 0
    z = c * np.sqrt(np.where(ok, inner, 1.0))
    normal = np.stack([gx / a ** 2, gy / b ** 2, z / c ** 2], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    ok &= normal[..., 2] > np.cos(np.radians(75))
    if hole is not None:
        ok &= np.hypot(gx - hole[0][0], gy - hole[0][1]) > hole[1]
    rows, cols = np.nonzero(ok)
    pts = np.stack([gx[ok], gy[ok], z[ok]], axis=1)
    pts += rng.normal(0, 0.1, len(pts))[:, None] * normal[ok]
    tri = triangulate_grid(np.stack([rows, cols], 1), gx.shape, pts)
    return scan_surface(pts, tri)


@pytest.fixture(scope="module")
def head():
    return synthetic_head()


@pytest.fixture(scope="module")
def conformed(head):
    x, faces, inside, free, data = head
    return conform_to_scan(x, faces, range_scan(), free, data)


def test_seen_outside_vertices_land_on_the_true_surface(head, conformed):
    x, faces, inside, free, data = head
    seen = conformed.paired
    before, after = truth_error(x[seen]), truth_error(conformed.head[seen])
    print(f"\n{seen.sum()} of {data.sum()} outside vertices conformed; error to the truth {before.mean():.2f} mm mean "
          f"/ {before.max():.2f} max before, {after.mean():.3f} / {after.max():.3f} after")
    assert seen.sum() > 300 and before.max() > 2.5 and before.mean() > 0.4
    assert after.max() <= 0.3 and after.mean() <= 0.1
    assert conformed.residual_mean_mm <= 0.15 and 0 < conformed.share < 1


def test_the_inside_and_unseen_back_stay_and_the_border_has_no_seam(head, conformed):
    x, faces, inside, free, data = head
    new = conformed.head
    np.testing.assert_array_equal(new[inside], x[inside])
    back = x[:, 2] < -40.0             # never seen: the scan is a front view
    assert not conformed.paired[back].any()
    shift = np.linalg.norm(new - x, axis=1)
    # the correction fades into the unseen back (decay ~40 mm), without overshooting the truth there
    assert shift[back].max() < 0.5 * shift[conformed.paired].max()
    assert (truth_error(new[back]) <= truth_error(x[back]) + 0.05).all()
    # no seam: the edges across the cap's border keep their length within 2 %, as they did before
    # (both their ends move continuously: inside ones not at all, their outside neighbours little)
    cross = np.isin(faces, inside).sum(axis=1) % 3 != 0
    e = np.concatenate([faces[cross][:, [0, 1]], faces[cross][:, [1, 2]], faces[cross][:, [2, 0]]])
    length = lambda p: np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1)  # noqa: E731
    assert np.abs(length(new) / length(x) - 1).max() < 0.02


def test_a_hole_in_the_scan_is_bridged_smoothly(head):
    """Skin under a 12 mm hole (cut under the chin) pairs with nothing; it follows its conformed
    surroundings: near the truth, and far nearer than before."""
    x, faces, inside, free, data = head
    centre, radius = np.array([0.0, -80.0]), 12.0
    result = conform_to_scan(x, faces, range_scan(hole=(centre, radius)), free, data)
    under = data & (np.hypot(x[:, 0] - centre[0], x[:, 1] - centre[1]) < radius - 4) & (x[:, 2] > 0)
    assert under.sum() >= 5 and not result.paired[under].any()
    before, after = truth_error(x[under]), truth_error(result.head[under])
    print(f"\nunder the hole ({under.sum()} v): error {before.mean():.2f} mm before, {after.mean():.3f} after "
          f"(max {after.max():.3f})")
    assert after.max() <= 0.5 and after.mean() < 0.25 * before.mean()


def test_a_surface_beyond_the_capture_distance_is_ignored(head):
    """A scan 15 mm outside the head (capture 10 mm) pairs with nothing: the head is unchanged."""
    x, faces, inside, free, data = head
    result = conform_to_scan(x, faces, range_scan(offset_mm=15.0), free, data, ConformRules())
    assert not result.paired.any()
    np.testing.assert_array_equal(result.head, x)


def test_boundary_and_orientation():
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    tri = np.array([[0, 2, 1], [1, 2, 3]])          # wound toward -Z
    assert (oriented(points, tri) == tri[:, ::-1]).all()
    assert boundary_vertices(4, tri).all()
    s, f = sphere(8, 12)
    assert not boundary_vertices(len(s), f).any()
    assert (oriented(s, f[:, ::-1]) == f).all()      # a closed mesh: outward by its volume
