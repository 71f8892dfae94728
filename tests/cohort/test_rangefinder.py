"""Virtual range finder and ray caster, tested on analytic shapes built in code (habit 7)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from pipeline.cohort.config import RangeFinderConfig
from pipeline.cohort.rangefinder import load_truth, pixel_directions, pose_matrix, save_truth, scan_mesh
from pipeline.errors import InputError, LandmarkError
from pipeline.geometry.mesh import TexturedMesh, luminance
from pipeline.geometry.raycast import RayCaster, first_hits

D = 1000.0


def plane_mesh(size: float = 1000.0, n: int = 21) -> TexturedMesh:
    """A flat square at z = 0 facing +Z (counter-clockwise seen from +Z), grey."""
    xs = np.linspace(-size / 2, size / 2, n)
    gx, gy = np.meshgrid(xs, xs, indexing="xy")
    v = np.stack([gx.ravel(), gy.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return TexturedMesh(v, f.astype(np.int64), np.full((len(v), 3), 0.5, np.float32), name="plane")


def sphere_mesh(radius: float = 100.0, subdivisions: int = 5, scale=(1.0, 1.0, 1.0), offset=(0.0, 0.0, 0.0)):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    v = np.asarray(s.vertices, dtype=np.float64) * np.asarray(scale) + np.asarray(offset)
    colors = np.full((len(v), 3), 0.5, np.float32)
    return TexturedMesh(v, np.asarray(s.faces, dtype=np.int64), colors, name="sphere")


def face_normals(mesh: TexturedMesh, face: np.ndarray) -> np.ndarray:
    tri = mesh.vertices[mesh.faces[face]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def apply(pose: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ pose[:3, :3].T + pose[:3, 3]


@pytest.fixture(scope="module")
def sphere():
    return sphere_mesh()


# ------------------------------------------------------------------------------ ray caster


def test_first_hits_single_triangle_known_answer():
    v = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    f = np.array([[0, 1, 2]])
    origins = np.array([[2.0, 3.0, 5.0], [20.0, 20.0, 5.0], [1.0, 1.0, -5.0]])
    dirs = np.array([[0.0, 0.0, -2.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    face, dist, bary = first_hits(v, f, origins, dirs)
    assert face.dtype == np.int64 and face.tolist() == [0, -1, 0]
    np.testing.assert_allclose(dist[[0, 2]], [5.0, 5.0], atol=1e-12)
    np.testing.assert_allclose(bary[0], [0.5, 0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(bary[2], [0.8, 0.1, 0.1], atol=1e-12)
    assert np.isinf(dist[1]) and np.all(np.isnan(bary[1]))


def test_first_hits_takes_the_nearest_surface_and_reproduces_the_point(sphere):
    caster = RayCaster(sphere.vertices, sphere.faces)
    rng = np.random.default_rng(3)
    dirs = np.column_stack([rng.uniform(-0.05, 0.05, (500, 2)), -np.ones(500)])
    origin = np.array([0.0, 0.0, 1000.0])
    face, dist, bary = caster.first_hits(origin, dirs)
    assert np.all(face >= 0)
    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    hit = origin + dist[:, None] * unit
    np.testing.assert_allclose(sphere.points_at(face, bary), hit, atol=1e-9)
    # the front of the sphere, not the back
    assert np.all(hit[:, 2] > 0)
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-12)


def test_first_hits_validates_inputs():
    v = np.zeros((3, 3))
    with pytest.raises(InputError, match=r"face indices span \[0, 3\] but there are 3 vertices"):
        RayCaster(v, np.array([[0, 1, 3]]))
    caster = RayCaster(np.eye(3), np.array([[0, 1, 2]]))
    with pytest.raises(InputError, match="every direction must be finite and non-zero"):
        caster.first_hits(np.zeros(3), np.zeros((1, 3)))
    face, dist, bary = caster.first_hits(np.zeros((0, 3)), np.zeros((0, 3)))
    assert face.shape == (0,) and dist.shape == (0,) and bary.shape == (0, 3)


# ------------------------------------------------------------------------------ plane


def plane_residuals(scan):
    """Range error along each ray for the plane z = -D: |p| - D / |d_z|."""
    d = pixel_directions(scan.config, scan.grid_index[:, 0], scan.grid_index[:, 1])
    t_true = D / -d[:, 2]
    return np.linalg.norm(scan.points, axis=1) - t_true


def test_plane_depth_matches_within_noise():
    cfg = RangeFinderConfig(pose_deg=0, noise_mm=0.2, landmark_jitter_mm=0)
    scan = scan_mesh(plane_mesh(), None, cfg, seed=11)
    assert scan.points.shape == (640 * 480, 3) and scan.points.dtype == np.float64
    assert scan.grid_shape == (480, 640)
    assert scan.colors.dtype == np.float32 and scan.grid_index.dtype == np.int32
    res = plane_residuals(scan)
    sigma = cfg.noise_mm
    assert abs(res.std() / sigma - 1.0) < 0.2, res.std()
    assert abs(res.mean()) < 0.01
    assert np.mean(np.abs(res) > 4 * sigma) < 1e-3
    assert np.abs(res).max() < 6 * sigma
    # each point lies on its own pixel's ray
    d = pixel_directions(cfg, scan.grid_index[:, 0], scan.grid_index[:, 1])
    assert np.abs(np.cross(scan.points, d)).max() < 1e-9


def test_plane_without_noise_is_exact():
    cfg = RangeFinderConfig(pose_deg=0, noise_mm=0, landmark_jitter_mm=0, width=160, height=120)
    scan = scan_mesh(plane_mesh(), None, cfg, seed=0)
    assert len(scan.points) == 160 * 120
    assert np.abs(scan.points[:, 2] + D).max() < 1e-6
    assert np.abs(plane_residuals(scan)).max() < 1e-6
    # pixel geometry: the horizontal field of view spans +-tan(fov / 2) at depth D
    half = D * math.tan(math.radians(cfg.field_of_view_deg / 2))
    pixel = 2 * half / cfg.width
    assert scan.points[:, 0].min() == pytest.approx(-half + pixel / 2, abs=1e-6)
    assert scan.points[:, 0].max() == pytest.approx(half - pixel / 2, abs=1e-6)
    top = scan.points[scan.grid_index[:, 0] == 0, 1]
    assert np.all(top > 0)  # row 0 is the top of the picture (+y)


# ------------------------------------------------------------------------------ sphere


def analytic_sphere_hits(cfg, radius):
    """Incidence angle (deg) of every pixel's ray on the exact sphere at (0, 0, -D); NaN = miss."""
    rows, cols = np.mgrid[0 : cfg.height, 0 : cfg.width]
    rows, cols = rows.ravel(), cols.ravel()
    d = pixel_directions(cfg, rows, cols)
    c = np.array([0.0, 0.0, -D])
    b = d @ c
    disc = b**2 - (c @ c - radius**2)
    t = b - np.sqrt(np.where(disc >= 0, disc, np.nan))
    n = (t[:, None] * d - c) / radius
    angle = np.degrees(np.arccos(np.clip(-(d * n).sum(axis=1), -1, 1)))
    return rows, cols, angle


def test_sphere_radius_and_grazing_dropouts(sphere):
    cfg = RangeFinderConfig(pose_deg=0, noise_mm=0, landmark_jitter_mm=0)
    scan = scan_mesh(sphere, None, cfg, seed=2)
    centre = np.array([0.0, 0.0, -D])
    r = np.linalg.norm(scan.points - centre, axis=1)
    assert np.abs(r - 100.0).max() < 0.05  # facet sag of a subdivision-5 icosphere < 0.02 mm

    # no kept sample is seen at more than the grazing limit (by its triangle's own normal)
    n = face_normals(sphere, scan.truth_face)
    d = scan.points / np.linalg.norm(scan.points, axis=1, keepdims=True)
    incidence = np.degrees(np.arccos(np.clip(-(d * n).sum(axis=1), -1, 1)))
    assert incidence.max() <= cfg.grazing_dropout_deg + 1e-9

    # near the silhouette everything is dropped; well inside it, everything is kept
    rows, cols, angle = analytic_sphere_hits(cfg, 100.0)
    kept = np.zeros((cfg.height, cfg.width), dtype=bool)
    kept[scan.grid_index[:, 0], scan.grid_index[:, 1]] = True
    kept = kept[rows, cols]
    rim = angle > cfg.grazing_dropout_deg + 2
    inner = angle < cfg.grazing_dropout_deg - 2
    assert rim.sum() > 1000
    assert not kept[rim].any()
    assert kept[inner].all()
    assert scan.drop_counts["grazing"] > 0 and scan.drop_counts["dark"] == 0


def test_sphere_noise_along_rays(sphere):
    cfg = RangeFinderConfig(pose_deg=0, noise_mm=0.3, landmark_jitter_mm=0)
    clean = scan_mesh(sphere, None, RangeFinderConfig(pose_deg=0, noise_mm=0, landmark_jitter_mm=0), seed=5)
    noisy = scan_mesh(sphere, None, cfg, seed=5)
    np.testing.assert_array_equal(clean.grid_index, noisy.grid_index)
    along = np.linalg.norm(noisy.points, axis=1) - np.linalg.norm(clean.points, axis=1)
    assert abs(along.std() / cfg.noise_mm - 1) < 0.05
    r = np.linalg.norm(noisy.points - np.array([0.0, 0.0, -D]), axis=1)
    assert np.abs(r - 100.0).max() < 6 * cfg.noise_mm + 0.05


def test_dark_albedo_drops_out():
    mesh = sphere_mesh()
    colors = mesh.vertex_colors.copy()
    colors[mesh.vertices[:, 0] > 0] = 0.01  # luminance 0.01 < 0.02
    mesh = TexturedMesh(mesh.vertices, mesh.faces, colors, name="half-dark")
    cfg = RangeFinderConfig(pose_deg=0, noise_mm=0, landmark_jitter_mm=0)
    scan = scan_mesh(mesh, None, cfg, seed=0)
    assert luminance(scan.colors).min() >= cfg.dark_luminance
    x = mesh.points_at(scan.truth_face, scan.truth_bary)[:, 0]
    assert x.max() < 5.0  # only triangles straddling x = 0 interpolate up to >= 0.02
    assert (x < -5).sum() > 10_000
    assert scan.drop_counts["dark"] > 10_000


def test_holes_remove_exactly_the_disc_pixels():
    base = dict(pose_deg=0, noise_mm=0, landmark_jitter_mm=0, width=320, height=240)
    full = scan_mesh(plane_mesh(), None, RangeFinderConfig(**base), seed=9)
    cfg = RangeFinderConfig(**base, holes=5, hole_radius_px=12)
    holed = scan_mesh(plane_mesh(), None, cfg, seed=9)
    assert holed.hole_centers.shape == (5, 2)
    rows, cols = np.mgrid[0:240, 0:320]
    in_disc = np.zeros((240, 320), dtype=bool)
    for r, c in holed.hole_centers:
        in_disc |= (rows - r) ** 2 + (cols - c) ** 2 <= 12**2
    kept = np.zeros((240, 320), dtype=bool)
    kept[holed.grid_index[:, 0], holed.grid_index[:, 1]] = True
    assert len(full.points) == 240 * 320
    assert np.array_equal(kept, ~in_disc)
    assert holed.drop_counts["hole"] == in_disc.sum() == 240 * 320 - len(holed.points)
    assert in_disc.sum() > 1000  # five discs of ~450 pixels, maybe overlapping or clipped


# ------------------------------------------------------------------------------ pose, truth


def test_pose_and_ground_truth_reproduce_the_points():
    mesh = sphere_mesh(scale=(1.0, 1.3, 0.8), offset=(10.0, -20.0, 5.0), subdivisions=4)
    cfg = RangeFinderConfig(pose_deg=20, noise_mm=0, landmark_jitter_mm=0)
    scan = scan_mesh(mesh, None, cfg, seed=7)
    pose = scan.pose
    assert pose.shape == (4, 4) and pose.dtype == np.float64
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    assert np.all(np.abs(scan.pose_angles_deg) <= 20) and np.abs(scan.pose_angles_deg).max() > 1
    np.testing.assert_allclose(pose, pose_matrix(scan.pose_angles_deg, (10.0, -20.0, 5.0), D), atol=1e-12)
    np.testing.assert_allclose(apply(pose, np.array([10.0, -20.0, 5.0])), [0, 0, -D], atol=1e-9)
    truth = mesh.points_at(scan.truth_face, scan.truth_bary)
    np.testing.assert_allclose(apply(pose, truth), scan.points, atol=1e-6)
    back = apply(np.linalg.inv(pose), scan.points)
    np.testing.assert_allclose(back, truth, atol=1e-6)


def test_frontal_pose_faces_the_sensor():
    mesh = plane_mesh(size=200.0)
    scan = scan_mesh(mesh, None, RangeFinderConfig(pose_deg=0, noise_mm=0, landmark_jitter_mm=0), seed=1)
    np.testing.assert_array_equal(scan.pose_angles_deg, 0.0)
    n = face_normals(mesh, scan.truth_face) @ scan.pose[:3, :3].T
    np.testing.assert_allclose(n, np.tile([0.0, 0.0, 1.0], (len(n), 1)), atol=1e-12)


def test_same_seed_same_arrays_different_seed_different_noise(sphere):
    cfg = RangeFinderConfig(holes=2)
    lm = {"a": sphere.vertices[10], "b": sphere.vertices[200]}
    s1 = scan_mesh(sphere, lm, cfg, seed=42)
    s2 = scan_mesh(sphere, lm, cfg, seed=42)
    for name in ("points", "colors", "grid_index", "truth_face", "truth_bary", "pose", "hole_centers"):
        np.testing.assert_array_equal(getattr(s1, name), getattr(s2, name))
    for name in lm:
        np.testing.assert_array_equal(s1.landmarks[name], s2.landmarks[name])
    s3 = scan_mesh(sphere, lm, cfg, seed=43)
    assert not np.array_equal(s1.pose, s3.pose)
    frontal = RangeFinderConfig(pose_deg=0)
    f1, f2 = scan_mesh(sphere, None, frontal, seed=1), scan_mesh(sphere, None, frontal, seed=2)
    np.testing.assert_array_equal(f1.grid_index, f2.grid_index)
    assert not np.array_equal(f1.points, f2.points)
    # a reused caster gives the same scan
    caster = RayCaster(sphere.vertices, sphere.faces)
    s4 = scan_mesh(sphere, lm, cfg, seed=42, caster=caster)
    np.testing.assert_array_equal(s1.points, s4.points)


def test_truth_file_round_trip_and_deterministic_bytes(tmp_path, sphere):
    lm = {"nose_tip": sphere.vertices[5], "chin": sphere.vertices[50]}
    scan = scan_mesh(sphere, lm, RangeFinderConfig(holes=1, width=200, height=150), seed=3)
    a, b = tmp_path / "s01.truth.npz", tmp_path / "s02.truth.npz"
    save_truth(a, scan)
    save_truth(b, scan)
    assert a.read_bytes() == b.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s01.truth.npz", "s02.truth.npz"]
    truth = load_truth(a)
    np.testing.assert_array_equal(truth.truth_face, scan.truth_face)
    np.testing.assert_array_equal(truth.truth_bary, scan.truth_bary)
    np.testing.assert_array_equal(truth.grid_index, scan.grid_index)
    np.testing.assert_array_equal(truth.pose, scan.pose)
    np.testing.assert_array_equal(truth.hole_centers, scan.hole_centers)
    assert truth.grid_shape == (150, 200)
    assert truth.config == scan.config and truth.seed == 3 and truth.mesh_name == "sphere"
    assert list(truth.landmarks_true) == ["nose_tip", "chin"]
    np.testing.assert_array_equal(truth.landmarks_true["chin"], scan.landmarks_true["chin"])
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(2))
    with pytest.raises(InputError, match="not a facestim scan truth file: missing"):
        load_truth(bad)


def test_to_scan_data(sphere):
    scan = scan_mesh(sphere, None, RangeFinderConfig(width=100, height=80), seed=0)
    data = scan.to_scan_data("s01.ply")
    assert data.points is scan.points and data.grid_shape == (80, 100) and data.units == "mm"
    assert "virtual range finder" in data.device


# ------------------------------------------------------------------------------ landmarks


def test_landmarks_exact_and_jittered_in_tangent_plane(sphere):
    rng = np.random.default_rng(0)
    front = np.flatnonzero(sphere.vertices[sphere.faces].mean(axis=1)[:, 2] > 30)
    faces = rng.choice(front, 300, replace=False)
    bary = rng.dirichlet([1, 1, 1], 300)
    pts = sphere.points_at(faces, bary)
    lm = {f"p{i:03d}": p for i, p in enumerate(pts)}

    unsnapped = dict(landmarks_on_scan=False)
    exact = scan_mesh(sphere, lm, RangeFinderConfig(landmark_jitter_mm=0, noise_mm=0, **unsnapped), seed=4)
    for name, p in lm.items():
        np.testing.assert_allclose(exact.landmarks_true[name], apply(exact.pose, p), atol=1e-9)
        np.testing.assert_array_equal(exact.landmarks[name], exact.landmarks_true[name])

    sigma = 0.5
    scan = scan_mesh(sphere, lm, RangeFinderConfig(landmark_jitter_mm=sigma, **unsnapped), seed=4)
    names = list(lm)
    off = np.stack([scan.landmarks[n] - scan.landmarks_true[n] for n in names])
    length = np.linalg.norm(off, axis=1)
    assert length.mean() == pytest.approx(sigma * math.sqrt(math.pi / 2), rel=0.1)
    normals = face_normals(sphere, faces) @ scan.pose[:3, :3].T
    assert np.abs((off * normals).sum(axis=1)).max() < 1e-9  # in the tangent plane
    centre = apply(scan.pose, np.zeros(3))
    r = np.linalg.norm(np.stack([scan.landmarks[n] for n in names]) - centre, axis=1)
    assert np.abs(r - 100.0).max() < 1.0
    # the jitter draws do not depend on the order the landmarks are given in
    reversed_lm = dict(reversed(list(lm.items())))
    reordered = scan_mesh(sphere, reversed_lm, RangeFinderConfig(landmark_jitter_mm=sigma, **unsnapped), seed=4)
    for n in names:
        np.testing.assert_array_equal(reordered.landmarks[n], scan.landmarks[n])


def test_clicked_landmarks_lie_on_the_scan_surface(sphere):
    """By default the annotator clicks on the scan: every landmark is on the triangulated range
    image (within float error), and the click stays near the true point where the surface was seen."""
    from pipeline.geometry.surface import distance_to_surface, triangulate_grid

    lm = {"front": np.array([0.0, 0.0, 100.0]), "side": np.array([100.0, 0.0, 0.0])}
    scan = scan_mesh(sphere, lm, RangeFinderConfig(pose_deg=0), seed=2)
    tris = triangulate_grid(scan.grid_index, scan.grid_shape, scan.points)
    d = distance_to_surface(np.stack([scan.landmarks[n] for n in lm]), scan.points, tris)
    assert d.max() < 1e-6
    assert np.linalg.norm(scan.landmarks["front"] - scan.landmarks_true["front"]) < 2.0
    # the silhouette point is dropped (grazing): the click lands on the nearest surviving surface
    assert np.linalg.norm(scan.landmarks["side"] - scan.landmarks_true["side"]) > 2.0


def test_landmark_off_the_surface_is_rejected(sphere):
    message = r"landmark 'far' is 6\d\.\d mm from the surface of mesh 'sphere' \(limit 5 mm\)"
    with pytest.raises(LandmarkError, match=message):
        scan_mesh(sphere, {"far": np.array([0.0, 0.0, 160.0])}, RangeFinderConfig(), seed=0)
    with pytest.raises(LandmarkError, match=r"landmark 'bad' must be 3 finite coordinates"):
        scan_mesh(sphere, {"bad": np.array([0.0, np.nan, 100.0])}, RangeFinderConfig(), seed=0)


# ------------------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(distance_mm=0), r"RangeFinderConfig.distance_mm is 0; it must be > 0 mm"),
        (dict(distance_mm=float("nan")), r"distance_mm is nan; it must be a finite number > 0 mm"),
        (dict(width=0), r"RangeFinderConfig.width is 0; it must be an integer in \[1, 8192\] pixels"),
        (dict(height=2.5), r"RangeFinderConfig.height is 2.5; it must be an integer"),
        (dict(field_of_view_deg=180), r"field_of_view_deg is 180; it must be in \(0, 170\) deg"),
        (dict(noise_mm=-0.1), r"RangeFinderConfig.noise_mm is -0.1; it must be >= 0 mm"),
        (dict(grazing_dropout_deg=95), r"grazing_dropout_deg is 95; it must be in \(0, 90\] deg"),
        (dict(dark_luminance=1.5), r"dark_luminance is 1.5; it must be in \[0, 1\]"),
        (dict(pose_deg=-1), r"pose_deg is -1; it must be in \[0, 90\] deg"),
        (dict(holes=-1), r"RangeFinderConfig.holes is -1; it must be an integer in \[0, 10000\]"),
        (dict(holes=True), r"RangeFinderConfig.holes is True; it must be an integer"),
        (dict(hole_radius_px=0), r"hole_radius_px is 0; it must be > 0 pixels"),
        (dict(landmark_jitter_mm="0.5"), r"landmark_jitter_mm is '0.5'; it must be a finite number >= 0 mm"),
    ],
)
def test_config_validation_messages(kwargs, message):
    with pytest.raises(InputError, match=message):
        RangeFinderConfig(**kwargs)


def test_config_json_round_trip():
    cfg = RangeFinderConfig(holes=3, pose_deg=5.5)
    assert RangeFinderConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(InputError, match=r"unknown keys \['colour'\]"):
        RangeFinderConfig.from_json('{"colour": 1}')


def test_scan_input_errors(sphere):
    with pytest.raises(InputError, match=r"at or behind the sensor at distance_mm=50"):
        scan_mesh(sphere, None, RangeFinderConfig(distance_mm=50), seed=0)
    with pytest.raises(InputError, match=r"mesh 'sphere' is outside the sensor's field of view"):
        scan_mesh(sphere, None, RangeFinderConfig(pose_deg=0), seed=0, centre=(1000.0, 0.0, 0.0))
    with pytest.raises(InputError, match=r"seed is -1; it must be an integer in \[0, 2\*\*63\)"):
        scan_mesh(sphere, None, RangeFinderConfig(), seed=-1)
    other = RayCaster(plane_mesh().vertices, plane_mesh().faces)
    with pytest.raises(InputError, match="the given RayCaster was built on a different mesh"):
        scan_mesh(sphere, None, RangeFinderConfig(), seed=0, caster=other)
    dark = TexturedMesh(sphere.vertices, sphere.faces, np.zeros_like(sphere.vertex_colors), name="black")
    message = r"virtual scan of mesh 'black' kept no sample \(\d+ rays: \d+ missed, \d+ grazing, \d+ dark"
    with pytest.raises(InputError, match=message):
        scan_mesh(dark, None, RangeFinderConfig(width=64, height=48), seed=0)
