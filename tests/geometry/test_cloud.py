"""Unorganised point clouds (issue 7, "clouds as good as grids"): known answers on analytic
surfaces (a bumpy height field seen obliquely with slopes beyond 60 deg, a closed ellipsoid shell
as a cloud with and without normals, a closed mesh with back faces and an inner shell), the
visibility rules, the sparse-cloud message, PLY normals, determinism, and clouds vs range grids
vs meshes on the same virtual ICT-FaceKit scans."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline.cohort.config import RangeFinderConfig
from pipeline.geometry.viewpoint import rotation_matrix
from pipeline.errors import ScanError
from pipeline.geometry.cloud import estimate_normals, front_layer, triangulate_cloud, view_direction
from pipeline.geometry.mesh import ScanData
from pipeline.geometry.resample import ResampleError, cloud_surface, mean_reference, resample_scan
from pipeline.io.ply import read_ply
from pipeline.tolerances import MIN_CLOUD_POINTS
from tests.geometry.test_resample import FACE_XY

GREY = (0.5, 0.5, 0.5)


def cloud(points: np.ndarray, normals: np.ndarray | None = None, source: str = "cloud.xyz") -> ScanData:
    return ScanData(points=points, colors=np.tile(np.float32(GREY), (len(points), 1)), has_color=True,
                    source=Path(source), normals=normals)


def flat_landmarks(z=0.0) -> dict[str, np.ndarray]:
    """FACE_XY at height z (the lattice uses x and y only)."""
    return {n: np.array([x, y, z]) for n, (x, y) in FACE_XY.items()}


# ------------------------------------------------------------------------- a bumpy height field

AMPLITUDE, WAVE = 6.0, 4.0  # mm: slopes up to atan(6 / 4) = 56 deg from the bumps, 64 deg in all
#: the height field's own frame (its "sensor") -> the normalised frame: seen 20 deg off +Z
TILT = rotation_matrix(20.0, -12.0, 5.0)


def bumpy(x, y):
    return 40.0 - (x**2 + y**2) / 600.0 + AMPLITUDE * np.sin(x / WAVE) * np.sin(y / WAVE)


def bumpy_gradient(x, y):
    return (-x / 300.0 + AMPLITUDE / WAVE * np.cos(x / WAVE) * np.sin(y / WAVE),
            -y / 300.0 + AMPLITUDE / WAVE * np.sin(x / WAVE) * np.cos(y / WAVE))


def bumpy_cloud(spacing=0.9, seed=3) -> np.ndarray:
    """(n, 3) points of the height field on a jittered grid of its own frame, tilted into the
    normalised frame, in a random order: a scan 20 deg off the face direction."""
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.arange(-150.0, 150.0, spacing), np.arange(-160.0, 140.0, spacing))
    x = xs.ravel() + rng.uniform(-0.2, 0.2, xs.size) * spacing
    y = ys.ravel() + rng.uniform(-0.2, 0.2, xs.size) * spacing
    pts = np.column_stack([x, y, bumpy(x, y)]) @ TILT.T
    return pts[rng.permutation(len(pts))]


def bumpy_distance(points: np.ndarray) -> np.ndarray:
    """(n,) distance (mm, to first order) of normalised-frame points from the height field."""
    p = points @ TILT  # back into the height field's frame
    gx, gy = bumpy_gradient(p[:, 0], p[:, 1])
    return np.abs(p[:, 2] - bumpy(p[:, 0], p[:, 1])) / np.sqrt(1.0 + gx**2 + gy**2)


def test_a_steep_bumpy_surface_seen_obliquely_is_reconstructed():
    # the old front-most test dropped every point > 27 deg off the view: 90 % of this face filled
    pts = bumpy_cloud()
    res = resample_scan(cloud(pts), flat_landmarks(), subject_id="bumpy")
    assert not res.filled.any()
    d = bumpy_distance(res.points)
    # chords: triangles up to ~2 mm long on the slopes, curvature up to 6 / 4^2 = 0.375 / mm
    assert d.max() < 0.15 and d.mean() < 0.02
    # the view: the height field's own +Z seen most squarely (its bumps are symmetric)
    surface = triangulate_cloud(pts)
    assert np.degrees(np.arccos(surface.view @ TILT[:, 2])) < 3.0
    # every triangle faces the viewer; every point of this one-layer cloud is visible
    q = pts[surface.triangles]
    assert np.all(np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]) @ surface.view > 0)
    assert surface.visible.all()


def test_estimated_normals_and_the_view_of_a_known_plane():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-50, 50, (4000, 2))
    normal = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    pts = np.column_stack([xy, -(normal[0] * xy[:, 0] + normal[1] * xy[:, 1]) / normal[2]])
    n = estimate_normals(pts)
    assert np.abs(n @ normal - 1.0).max() < 1e-9
    # a plane is seen most squarely along its normal
    assert np.degrees(np.arccos(view_direction(n) @ normal)) < 0.2
    # the view search stays within its cone of the prior
    far = np.tile([0.0, -1.0, 0.1], (10, 1)) / np.linalg.norm([0.0, -1.0, 0.1])
    assert np.degrees(np.arccos(view_direction(far, search_deg=30.0)[2])) <= 30.0 + 1e-6


def test_holes_stay_holes_but_grazing_surface_is_kept():
    # a paraboloid cloud (0.7 mm apart) with a 6 mm hole: the samples over the hole are filled,
    # not bridged by long triangles
    rng = np.random.default_rng(2)
    xy = np.mgrid[-110:110:0.7, -125:110:0.7].reshape(2, -1).T + rng.uniform(-0.1, 0.1, (1, 2))
    xy = xy[np.hypot(xy[:, 0] - 20.0, xy[:, 1] + 10.0) > 6.0]
    pts = np.column_stack([xy, 40.0 - (xy**2).sum(axis=1) / 400.0])
    res = resample_scan(cloud(pts), flat_landmarks(), subject_id="hole")
    inside = np.hypot(res.points[:, 0] - 20.0, res.points[:, 1] + 10.0) < 5.0
    assert res.filled[inside].all() and not res.filled[np.hypot(res.points[:, 0] - 20.0,
                                                                 res.points[:, 1] + 10.0) > 8.0].any()
    # a wall at 78 deg to the view beside a wider flat floor, its points 0.7 mm apart across the
    # view (3.3 mm in depth): its triangles' edges are ~5 x the median, kept as grazing surface
    g = np.mgrid[0:40:0.7, -20:20:0.7].reshape(2, -1).T
    floor = np.column_stack([-g[:, 0] * 3.0 - 1.0, g[:, 1], np.zeros(len(g))])
    floor = np.concatenate([floor + np.array([d, 0.0, 0.0]) for d in (0.0, 0.7 / 3.0, 1.4 / 3.0)])
    wall = np.column_stack([g[:, 0], g[:, 1], g[:, 0] * np.tan(np.radians(78.0))])
    pts = np.concatenate([floor, wall])
    on_wall = np.arange(len(floor), len(pts))
    for factor, kept in ((12.0, 0.99), (4.0, 0.0)):  # (CLOUD_STEEP_EDGE_FACTOR; off)
        tri = triangulate_cloud(pts, view=np.array([0.0, 0.0, 1.0]), steep_edge_factor=factor).triangles
        share = np.isin(on_wall, tri).mean()
        assert share > kept if kept else share < 0.05, (factor, share)


# ------------------------------------------------------------------------- visibility rules


def test_a_slope_is_not_an_occlusion_but_a_layer_behind_is():
    rng = np.random.default_rng(1)
    u = rng.uniform(-40, 40, (20000, 2))
    view = np.array([0.0, 0.0, 1.0])
    for slope_deg in (30.0, 60.0, 80.0):
        a = np.radians(slope_deg)
        steep = np.column_stack([u[:, 0] * np.cos(a), u[:, 1], u[:, 0] * np.sin(a)])
        spacing = 0.5
        assert front_layer(steep, view, spacing).all(), slope_deg
    # a plane 20 mm behind a sloped one, half as dense: all of it hidden where the front covers it
    front = np.column_stack([u[:, 0] * np.cos(np.radians(60)), u[:, 1], u[:, 0] * np.sin(np.radians(60))])
    behind = front[::2] + np.array([0.0, 0.0, -20.0])
    visible = front_layer(np.concatenate([front, behind]), view, 0.5)
    assert visible[:len(front)].all() and not visible[len(front):].any()
    # a far outlier switches to the sparse cell lookup: same answer
    far = np.array([[1e5, 1e5, 0.0]])
    assert np.array_equal(front_layer(np.concatenate([front, behind, far]), view, 0.5)[:-1], visible)


# ------------------------------------------------------------------------- closed shells and meshes

AXES = np.array([110.0, 140.0, 95.0])  # mm, a head-sized ellipsoid
CENTRE = np.array([0.0, -10.0, -40.0])


def ellipsoid_distance(points: np.ndarray) -> np.ndarray:
    """(n,) distance (mm, to first order) of points from the ellipsoid's front (+Z) half."""
    x, y, z = points.T
    u = 1.0 - ((x - CENTRE[0]) / AXES[0]) ** 2 - ((y - CENTRE[1]) / AXES[1]) ** 2
    root = np.sqrt(u)
    gx = -AXES[2] * (x - CENTRE[0]) / AXES[0] ** 2 / root
    gy = -AXES[2] * (y - CENTRE[1]) / AXES[1] ** 2 / root
    return np.abs(z - CENTRE[2] - AXES[2] * root) / np.sqrt(1.0 + gx**2 + gy**2)


def ellipsoid_shell(n: int = 60000) -> tuple[np.ndarray, np.ndarray]:
    """(points (n, 3) mm, outward unit normals (n, 3)): a Fibonacci lattice over the whole
    ellipsoid, front and back, as a photogrammetry cloud would cover a head."""
    k = np.arange(n) + 0.5
    phi, theta = np.arccos(1.0 - 2.0 * k / n), np.pi * (1.0 + 5.0**0.5) * k
    s = np.column_stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)])
    normals = s / AXES
    return CENTRE + s * AXES, normals / np.linalg.norm(normals, axis=1, keepdims=True)


@pytest.mark.parametrize("normals", ["none", "outward", "inward", "unoriented"])
def test_a_closed_shell_cloud_gives_its_front_surface(normals):
    pts, outward = ellipsoid_shell()
    sign = np.where(np.random.default_rng(4).random(len(pts)) < 0.5, -1.0, 1.0)[:, None]
    given = {"none": None, "outward": outward, "inward": -outward, "unoriented": sign * outward}[normals]
    res = resample_scan(cloud(pts, given), flat_landmarks(), subject_id="shell")
    assert not res.filled.any()
    assert ellipsoid_distance(res.points).max() < 0.02  # chords of a 1.6 mm lattice
    hit = pts[res.triangles[res.hit_triangle]]
    assert np.all(hit[:, :, 2] > CENTRE[2])  # no triangle reaches the back of the shell


def test_the_cloud_normals_hide_the_surfaces_facing_away():
    pts, normals = ellipsoid_shell(20000)
    back = normals[:, 2] < 0
    with_n = triangulate_cloud(pts, normals)
    assert not with_n.visible[back & (normals @ with_n.view < 0)].any()
    # NaN normals are unknown: estimated, with the same front surface
    partly = normals.copy()
    partly[::3] = np.nan
    mixed = triangulate_cloud(pts, partly)
    assert np.degrees(np.arccos(mixed.view @ with_n.view)) < 5.0  # a half shell: any view near +Z
    facing = normals[:, 2] > 0.5
    assert mixed.visible[facing].all() and with_n.visible[facing].all()
    assert not mixed.visible[back & (normals @ mixed.view < 0) & np.isfinite(partly[:, 0])].any()
    with pytest.raises(ResampleError, match=r"^s09: the cloud has 20000 points but normals of shape \(5, 3\)$"):
        cloud_surface(pts, normals=normals[:5], subject_id="s09")


def test_a_closed_mesh_with_back_faces_and_an_inner_shell_gives_its_front_surface():
    # a photogrammetry head: closed, its back faces behind, an inner closed surface (eyeballs,
    # a skull) inside; every ray must stop on the outer front surface
    outer = trimesh.creation.icosphere(subdivisions=5)
    inner = trimesh.creation.icosphere(subdivisions=3)
    vertices = np.concatenate([outer.vertices * AXES + CENTRE, inner.vertices * 40.0 + CENTRE])
    faces = np.concatenate([outer.faces, inner.faces + len(outer.vertices)]).astype(np.int64)
    scan = ScanData(points=vertices, colors=np.tile(np.float32(GREY), (len(vertices), 1)), has_color=True,
                    source=Path("head.obj"), faces=faces)
    res = resample_scan(scan, flat_landmarks(), subject_id="mesh")
    assert not res.filled.any()
    assert ellipsoid_distance(res.points).max() < 0.05  # the chords of ~7 mm triangles
    tri = vertices[res.triangles[res.hit_triangle]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(normal[:, 2] > 0)  # front faces only (the icosphere is wound outward)
    assert np.all(res.triangles[res.hit_triangle] < len(outer.vertices))


# ------------------------------------------------------------------------- bad input, files, determinism


def test_a_cloud_too_sparse_to_triangulate_names_subject_count_and_limit():
    rng = np.random.default_rng(5)
    xy = rng.uniform(-40, 40, (1000, 2))  # inside every lattice's region
    pts = np.column_stack([xy, 40.0 - (xy**2).sum(axis=1) / 400.0])
    with pytest.raises(ResampleError, match=rf"^s07: the point cloud has 1000 points over the face region, too "
                                            rf"sparse to triangulate \(limit {MIN_CLOUD_POINTS}\)$"):
        resample_scan(cloud(pts), flat_landmarks(), subject_id="s07")
    assert MIN_CLOUD_POINTS == 2000  # the tolerance's comment quotes it
    # enough points, all on one line: qhull's own reason, after the subject
    x = np.linspace(-40, 40, 2500)
    with pytest.raises(ResampleError, match=r"^s02: cannot triangulate the point cloud: QH6154 "):
        resample_scan(cloud(np.column_stack([x, 0.5 * x, np.zeros_like(x)])), flat_landmarks(), subject_id="s02")


def test_ply_vertex_normals_are_read(tmp_path):
    path = tmp_path / "n.ply"
    rows = ["0 0 0 0 0 2", "1 0 0 0 3 4", "0 1 0 0 0 0", "1 1 1 1 0 0"]
    path.write_text("ply\nformat ascii 1.0\ncomment units mm\nelement vertex 4\nproperty float x\n"
                    "property float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\n"
                    "end_header\n" + "\n".join(rows) + "\n")
    scan = read_ply(path)
    assert np.allclose(scan.normals[[0, 1, 3]], [[0, 0, 1], [0, 0.6, 0.8], [1, 0, 0]])
    assert np.isnan(scan.normals[2]).all()
    assert any("1 of 4 vertex normals are zero-length" in n for n in scan.notes)
    assert read_ply(_without_normals(path, tmp_path)).normals is None
    path.write_text(path.read_text().replace("1 0 0 0 3 4", "1 0 0 0 nan 4"))
    with pytest.raises(ScanError, match=r"n\.ply: vertex 1 has a non-finite normal \(1 vertices in all\)$"):
        read_ply(path)


def _without_normals(path: Path, folder: Path) -> Path:
    text = path.read_text()
    head, body = text.split("end_header\n")
    head = "".join(line + "\n" for line in head.splitlines() if not line.startswith("property float n"))
    body = "\n".join(" ".join(r.split()[:3]) for r in body.strip().splitlines()) + "\n"
    out = folder / "plain.ply"
    out.write_text(head + "end_header\n" + body)
    return out


def test_the_same_cloud_gives_the_same_surface():
    pts = bumpy_cloud(spacing=1.2)
    a, b = cloud_surface(pts), cloud_surface(pts.copy())
    assert np.array_equal(a, b)
    # another order of the same points (in general position): the same surface
    order = np.random.default_rng(9).permutation(len(pts))
    lm = flat_landmarks()
    first = resample_scan(cloud(pts), lm)
    again = resample_scan(cloud(pts[order]), lm)
    assert np.array_equal(first.filled, again.filled)
    assert np.abs(first.points - again.points).max() < 1e-9
    assert np.array_equal(np.sort(np.sort(order[again.triangles], axis=1), axis=0),
                          np.sort(np.sort(first.triangles, axis=1), axis=0))


# ------------------------------------------------------------------------- clouds vs grids (ICT)


def test_clouds_and_meshes_match_range_grids_on_ict_faces(shared_data):
    from tests import validation_helpers as vh

    grids, meshes, ref_v, ref_f, eye = vh.ict_subject_forms(3, seed=0, finder=RangeFinderConfig(pose_deg=15.0))
    forms = {"grid": grids, "cloud": [vh.as_cloud(f, seed=1) for f in grids],
             "cloud with normals": [vh.as_cloud(f, seed=2, normals=vh.grid_normals(f.scan)) for f in grids],
             "mesh": meshes}
    reference = mean_reference([f.landmarks for f in grids])
    summary = {}
    for name, faces in forms.items():
        for f in faces:
            f.resampling = resample_scan(f.scan, f.landmarks, max_filled_fraction=0.05, subject_id=f.subject_id,
                                         reference=reference)
        summary[name] = vh.correspondence(faces, ref_v, ref_f, eye)[0]
    for name in ("cloud", "cloud with normals", "mesh"):
        for g, c in zip(grids, forms[name]):
            # at most the grid's filled share + 1 percentage point, and the stage's 5 % limit
            assert c.resampling.filled_fraction <= g.resampling.filled_fraction + 0.01, (name, c.subject_id)
            assert c.resampling.filled_fraction <= 0.05
        tol = 0.1 if name != "mesh" else 0.15  # the mesh is the noise-free head itself
        assert abs(summary[name]["mean"] - summary["grid"]["mean"]) < tol, (name, summary)
        # the mesh also shows the far cheek that the grid scans lose (and mirror: not counted), steep
        # under the frontal rays at the face outline: 2 % more pairs there, p95 +0.17 mm measured
        tol_p95 = tol if name != "mesh" else 0.25
        assert abs(summary[name]["p95"] - summary["grid"]["p95"]) < tol_p95, (name, summary)
    # the head mesh has its back faces: the rays take its front surface
    for f in meshes:
        tri = f.scan.points[f.resampling.triangles[f.resampling.hit_triangle[~f.resampling.filled]]]
        facing = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2] > 0
        assert facing.mean() > 0.999, f.subject_id
