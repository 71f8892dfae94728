"""The virtual multi-view (full-coverage) scanner on analytic spheres (tiny meshes)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.cohort.multiview import ring_views, scan_all_round, seen_from
from pipeline.cohort.writer import write_mesh_scan
from pipeline.errors import InputError, LandmarkError
from pipeline.geometry.mesh import TexturedMesh
from pipeline.geometry.raycast import RayCaster
from pipeline.geometry.surface import distance_to_surface

R = 40.0


def sphere(radius=R, offset=(0.0, 0.0, 0.0), subdivisions=3) -> TexturedMesh:
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    v = np.asarray(s.vertices, np.float64) + np.asarray(offset)
    colors = ((np.asarray(s.vertices) / radius + 1.0) / 2.0).astype(np.float32)  # colour = direction
    return TexturedMesh(v, np.asarray(s.faces, np.int64), colors, name="sphere")


def on_sphere(direction) -> np.ndarray:
    d = np.asarray(direction, np.float64)
    return R * d / np.linalg.norm(d)


LANDMARKS = {"eye_outer_r": on_sphere([-0.5, 0.3, 1]), "eye_outer_l": on_sphere([0.5, 0.3, 1]),
             "mouth_corner_r": on_sphere([-0.3, -0.5, 1]), "mouth_corner_l": on_sphere([0.3, -0.5, 1])}


@pytest.fixture(scope="module")
def scanned():
    mesh = sphere()
    return mesh, scan_all_round(mesh, LANDMARKS, 3, spacing_mm=3.0, pose_deg=0.0, noise_mm=0.0)


def test_the_front_half_is_remeshed_on_the_true_surface_and_the_back_is_not_seen(scanned):
    mesh, scan = scanned
    radius = np.linalg.norm(scan.points, axis=1)
    assert np.abs(radius - R).max() < 0.2        # on the (faceted) sphere: noise 0, centre at the origin
    direction = scan.points / radius[:, None]
    assert direction[:, 2].max() > 0.99 and direction[:, 2].min() > -0.99   # the front seen, the back pole not
    # the whole front half is covered (no view misses it): its template vertices lie on the scan
    front = mesh.vertices[mesh.vertices[:, 2] > 0]
    assert distance_to_surface(front, scan.points, scan.faces).max() < 0.5
    # a vertex set of its own: hardly any remeshed vertex sits on a template vertex
    d = np.linalg.norm(scan.points[:, None] - mesh.vertices[None], axis=2).min(axis=1)
    assert (d < 1e-6).mean() < 0.01
    edges = np.linalg.norm(scan.points[scan.faces] - np.roll(scan.points[scan.faces], 1, axis=1), axis=2)
    assert edges.mean() < 3.0 and np.percentile(edges, 99) < 3.0 * 1.5
    q = scan.points[scan.faces]
    normal = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
    assert (np.einsum("ij,ij->i", normal, q.mean(axis=1)) > 0).all()    # no triangle folded over by the slide
    assert np.linalg.norm(normal, axis=1).min() > 1e-6                 # no zero-area triangle
    assert all(np.isfinite(p).all() for p in scan.landmarks.values())
    # colour sampled from the template where each vertex lies
    np.testing.assert_allclose(scan.colors, (direction + 1) / 2, atol=0.03)


def test_pose_noise_landmarks_and_determinism():
    mesh = sphere()
    a = scan_all_round(mesh, LANDMARKS, 11, spacing_mm=3.0, pose_deg=20.0, noise_mm=0.25)
    b = scan_all_round(mesh, LANDMARKS, 11, spacing_mm=3.0, pose_deg=20.0, noise_mm=0.25)
    c = scan_all_round(mesh, LANDMARKS, 12, spacing_mm=3.0, pose_deg=20.0, noise_mm=0.25)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.faces, b.faces)
    assert not np.array_equal(a.pose, c.pose)
    inverse = np.linalg.inv(a.pose)
    back = a.points @ inverse[:3, :3].T + inverse[:3, 3]
    off = np.linalg.norm(back, axis=1) - R
    assert 0.15 < off.std() < 0.4                 # ~0.25 mm noise along the normal
    for name, p in LANDMARKS.items():
        np.testing.assert_allclose(a.landmarks_true[name], p @ a.pose[:3, :3].T + a.pose[:3, 3], atol=1e-9)
        assert 0 < np.linalg.norm(a.landmarks[name] - a.landmarks_true[name]) < 3.0
    clicked = np.array([a.landmarks[n] for n in sorted(a.landmarks)])
    assert distance_to_surface(clicked, a.points, a.faces).max() < 1e-6   # clicked on the delivered mesh


def test_seen_from_respects_occlusion_and_grazing():
    points = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    # a small occluder 10 mm above the first point only
    occluder = RayCaster(np.array([[-1.0, -1.0, 10.0], [1.0, -1.0, 10.0], [0.0, 1.0, 10.0]]), np.array([[0, 1, 2]]))
    camera = np.array([[0.0, 0.0, 100.0]])
    assert seen_from(points, normals, occluder, camera).tolist() == [False, True, False]  # hidden, seen, grazing
    assert ring_views().shape == (27, 3) and np.allclose(np.linalg.norm(ring_views(), axis=1), 1.0)


def test_skin_mask_and_occluders(scanned):
    mesh = sphere()
    front = mesh.vertices[mesh.faces].mean(axis=1)[:, 1] > 0     # only the upper half is scannable skin
    scan = scan_all_round(mesh, {}, 0, front, spacing_mm=3.0, noise_mm=0.0, pose_deg=0.0)
    assert front[scan.truth_face].all() and scan.landmarks == {}
    # an opaque ball in front hides the skin behind it from the frontal views, not from the side ones
    both = sphere()
    ball = sphere(10.0, (0.0, 0.0, R + 30.0), 2)
    mesh2 = TexturedMesh(np.concatenate([both.vertices, ball.vertices]),
                         np.concatenate([both.faces, ball.faces + len(both.vertices)]),
                         np.concatenate([both.vertex_colors, ball.vertex_colors]))
    skin = np.arange(len(mesh2.faces)) < len(both.faces)
    seen = scan_all_round(mesh2, {}, 0, skin, spacing_mm=3.0, noise_mm=0.0, pose_deg=0.0)
    assert skin[seen.truth_face].all()             # the ball is no skin: not delivered
    assert len(seen.points) > 0.9 * len(scanned[1].points)


def test_bad_input_messages():
    mesh = sphere()
    with pytest.raises(LandmarkError, match=r"landmark 'nose_tip' is 20\.0 mm from the surface of sphere"):
        scan_all_round(mesh, {"nose_tip": np.array([0.0, 0.0, R + 20.0])}, 0, spacing_mm=4.0)
    with pytest.raises(InputError, match="skin must be a non-empty"):
        scan_all_round(mesh, {}, 0, np.zeros(len(mesh.faces), bool))
    with pytest.raises(InputError, match="seed is -1"):
        scan_all_round(mesh, {}, -1)


def test_written_scan_is_read_back_as_a_mesh_by_the_scan_stage(tmp_path, scanned):
    from pipeline.io.scans_folder import find_scans
    from pipeline.stages.scan import import_scan

    _, scan = scanned
    write_mesh_scan(tmp_path, "m01", scan)
    record = import_scan(find_scans(tmp_path)[0])     # checks the landmarks against the mesh surface
    assert record.scan.faces is not None and np.array_equal(record.scan.faces, scan.faces)
    np.testing.assert_allclose(record.scan.points, scan.points, atol=1e-4)   # float32 in the PLY
    assert record.scan.has_color and record.scan.declared_units == "mm"
    assert sorted(record.landmarks.points) == sorted(LANDMARKS)
