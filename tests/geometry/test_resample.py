"""Resampling: analytic surfaces with known answers, holes, a lattice off the scan, the stage on
real layers (virtual cohort, Lee Perry-Smith), and correspondence validity against the range
finder's ground truth (default cohort and ICT-FaceKit identities)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.geometry.lattice import LATTICE_NAMES, patch_lattice
from pipeline.geometry.layout import DEFAULT_LAYOUT, GridLayout
from pipeline.geometry.mesh import ScanData
from pipeline.geometry.resample import (ReferenceFace, ResampleError, cloud_surface, fill_harmonic, is_warp_control,
                                        mean_reference, resample_scan, sample_positions)
from pipeline.geometry.surface import distance_to_surface, triangulate_grid
from pipeline.tolerances import MAX_MIRRORED_FRACTION

# A face-like set of canonical landmarks in the normalised frame (x, y in mm; z from the surface)
FACE_XY = {
    "eye_outer_r": (-45.0, 30.0), "eye_outer_l": (45.0, 30.0), "eye_inner_r": (-15.0, 30.0),
    "eye_inner_l": (15.0, 30.0), "brow_outer_r": (-50.0, 38.0), "brow_mid_r": (-32.0, 44.0),
    "brow_inner_r": (-12.0, 41.0), "brow_outer_l": (50.0, 38.0), "brow_mid_l": (32.0, 44.0),
    "brow_inner_l": (12.0, 41.0), "nasion": (0.0, 32.0), "nose_tip": (0.0, -2.0), "subnasale": (0.0, -15.0),
    "alar_r": (-16.0, -12.0), "alar_l": (16.0, -12.0), "mouth_corner_r": (-24.66, -40.0),
    "mouth_corner_l": (24.66, -40.0), "lip_upper_mid": (0.0, -33.0), "lip_lower_mid": (0.0, -47.0),
    "chin": (0.0, -85.0),
}


def plane(x, y):
    return 0.3 * x - 0.2 * y + 5.0


def paraboloid(x, y):
    return 40.0 - (x**2 + y**2) / 400.0


def grid_scan(f, spacing=0.8, keep=None, x=(-110.0, 110.0), y=(-125.0, 110.0), source="synthetic"):
    """A range-image ScanData on a regular x-y grid (row 0 at the top), z = f(x, y), colours
    linear in x and y; ``keep(x, y)`` selects the points that survive (holes)."""
    xs = np.arange(x[0], x[1] + 1e-9, spacing)
    ys = np.arange(y[1], y[0] - 1e-9, -spacing)
    r, c = np.mgrid[0:len(ys), 0:len(xs)]
    px, py = xs[c.ravel()], ys[r.ravel()]
    mask = np.ones(len(px), bool) if keep is None else keep(px, py)
    pts = np.column_stack([px, py, f(px, py)])[mask]
    colors = np.column_stack([(px + 110) / 220, (py + 125) / 235, np.full(len(px), 0.5)])[mask].astype(np.float32)
    grid = np.column_stack([r.ravel(), c.ravel()])[mask].astype(np.int32)
    return ScanData(points=pts, colors=colors, has_color=True, source=Path(source), grid_index=grid,
                    grid_shape=(len(ys), len(xs)))


def landmarks_on(f):
    return {n: np.array([x, y, f(x, y)]) for n, (x, y) in FACE_XY.items()}


# ------------------------------------------------------------------------- known answers


@pytest.mark.parametrize("surface", [plane, paraboloid])
def test_points_lie_on_the_surface_at_the_interpolated_positions(surface):
    scan = grid_scan(surface)
    lm = landmarks_on(surface)
    res = resample_scan(scan, lm, subject_id="s1")
    lattice = patch_lattice(lm)
    assert not res.filled.any()
    assert np.array_equal(res.points[:, :2], sample_positions(lattice.xy, DEFAULT_LAYOUT))
    # on the triangulated scan surface to float precision, and on the analytic surface to the
    # linear interpolation error of a 0.8 mm grid (exact for the plane)
    tol = 1e-9 if surface is plane else 2e-3
    assert np.abs(res.points[:, 2] - surface(res.points[:, 0], res.points[:, 1])).max() < tol
    sample = res.points[::997]
    assert distance_to_surface(sample, scan.points, res.triangles).max() < 1e-6
    # colours: barycentric interpolation of the per-point colours, exact for linear colours
    expected = np.column_stack([(res.points[:, 0] + 110) / 220, (res.points[:, 1] + 125) / 235,
                                np.full(len(res.points), 0.5)])
    assert np.abs(res.colors - expected).max() < 1e-5
    assert np.allclose(res.lattice_points[:, :2], lattice.flat_xy)
    assert np.abs(res.lattice_points[:, 2] - surface(*lattice.flat_xy.T)).max() < tol


def test_bilinear_patches_share_their_edges():
    lm = landmarks_on(plane)
    lattice = patch_lattice(lm)
    layout = DEFAULT_LAYOUT
    xy = sample_positions(lattice.xy, layout)[layout.global_to_index]  # (300, 300, 2)
    # the step between neighbouring samples across a patch seam lies between the steps on
    # either side of it: no gap, no overlap
    steps = np.linalg.norm(np.diff(xy, axis=1), axis=2)
    seam = steps[:, layout.grid_cols - 1]
    assert np.all(seam > 0.5 * np.minimum(steps[:, layout.grid_cols - 2], steps[:, layout.grid_cols]))
    assert np.all(np.diff(xy[..., 0], axis=1) > 0) and np.all(np.diff(xy[..., 1], axis=0) < 0)


def test_mesh_scans_and_unstructured_clouds():
    grid = grid_scan(paraboloid, spacing=1.5)
    lm = landmarks_on(paraboloid)
    mesh = ScanData(grid.points, grid.colors, True, Path("m.obj"),
                    faces=triangulate_grid(grid.grid_index, grid.grid_shape, grid.points))
    cloud = ScanData(grid.points, grid.colors, True, Path("c.xyz"))
    a = resample_scan(mesh, lm)
    b = resample_scan(cloud, lm)
    assert not a.filled.any() and not b.filled.any()
    assert np.abs(a.points[:, 2] - paraboloid(*a.points[:, :2].T)).max() < 5e-3
    assert np.abs(b.points[:, 2] - paraboloid(*b.points[:, :2].T)).max() < 5e-3
    # the cloud triangulation keeps only the front surface: a second layer 50 mm behind is ignored
    behind = grid.points[::7] - np.array([0.0, 0.0, 50.0])
    both = ScanData(np.concatenate([grid.points, behind]), np.concatenate([grid.colors, grid.colors[::7]]),
                    True, Path("c2.xyz"))
    tri = cloud_surface(both.points)
    assert tri.max() < len(grid.points)
    assert np.abs(resample_scan(both, lm).points[:, 2] - a.points[:, 2]).max() < 0.05


def test_reference_warp_from_the_face_itself_is_its_own_lattice():
    scan = grid_scan(plane)
    lm = landmarks_on(plane)
    own = resample_scan(scan, lm)
    warped = resample_scan(scan, lm, reference=mean_reference([lm]))
    assert np.abs(warped.points - own.points).max() < 1e-6
    assert np.abs(warped.lattice.xy - own.lattice.xy).max() < 1e-6
    # another face's configuration: the warp carries the reference lattice through the landmarks
    moved = {n: v + np.array([3.0, -2.0, 0.0]) for n, v in lm.items()}
    ref = mean_reference([moved])
    res = resample_scan(scan, lm, reference=ref)
    assert np.allclose(res.lattice.xy, own.lattice.xy, atol=1e-6)  # a pure shift is undone exactly
    with pytest.raises(ResampleError, match="shares only 2 landmarks with the reference"):
        resample_scan(scan, lm, reference=ReferenceFace(("nose_tip", "chin"), np.zeros((2, 2))))


def test_warp_controls_leave_out_the_silhouette():
    assert is_warp_control("eye_outer_r") and is_warp_control("chin") and is_warp_control("ibug:62")
    assert not is_warp_control("contour_mouth_l") and not is_warp_control("contour_eye_r")
    # the iBUG jaw line: only its part round the chin (ibug:8 itself is stored as "chin")
    assert [k for k in range(17) if is_warp_control(f"ibug:{k}")] == [6, 7, 8, 9, 10]


def test_harmonic_fill_reproduces_harmonic_functions():
    layout = GridLayout(2, 3, 6, 5)
    rc = layout.index_to_global.astype(float)
    truth = np.column_stack([2 * rc[:, 0] - 3 * rc[:, 1] + 1, rc[:, 0] * rc[:, 1]])  # linear and bilinear
    known = np.random.default_rng(0).random(layout.n_points) < 0.4
    rows, cols = layout.global_shape
    known |= (rc[:, 0] == 0) | (rc[:, 0] == rows - 1) | (rc[:, 1] == 0) | (rc[:, 1] == cols - 1)  # Dirichlet border
    assert np.allclose(fill_harmonic(layout, np.where(known[:, None], truth, 0.0), known), truth)
    with pytest.raises(ResampleError, match="no sample found the scan surface"):
        fill_harmonic(layout, truth, np.zeros(layout.n_points, bool))


# ------------------------------------------------------------------------- holes


def test_a_small_hole_is_filled_smoothly_and_counted():
    centre = np.array([-30.0, 8.0])  # inside patch 13 (eyes to nose base, right eye)
    scan = grid_scan(plane, keep=lambda x, y: np.hypot(x - centre[0], y - centre[1]) > 6.0)
    res = resample_scan(scan, landmarks_on(plane), subject_id="s1")
    d = np.linalg.norm(res.points[:, :2] - centre, axis=1)
    assert res.filled.sum() > 200
    # exactly the samples over the hole in the triangulated surface: the disc, grown by up to one
    # grid diagonal (cells that lost a corner)
    assert res.filled[d < 5.9].all() and not res.filled[d > 6.0 + 0.8 * np.sqrt(2)].any()
    assert set(np.unique(DEFAULT_LAYOUT.patch_of[res.filled])) == {13}
    # within one patch the sample grid is a bilinear map, so a plane is harmonic there: exact fill
    assert np.abs(res.points[:, 2] - plane(*res.points[:, :2].T)).max() < 1e-6
    assert np.abs(res.colors[res.filled, 0] - (res.points[res.filled, 0] + 110) / 220).max() < 1e-5
    assert np.all(np.isnan(res.hit_bary[res.filled])) and np.all(res.hit_triangle[res.filled] == -1)


def test_a_big_hole_fails_naming_the_subject_and_the_patches():
    # across the midline, so the hole's mirror image is a hole too (a one-sided hole is mirrored:
    # test_a_hidden_cheek_is_mirrored_and_flagged)
    scan = grid_scan(plane, keep=lambda x, y: ~((np.abs(x) < 20) & (y > 44) & (y < 74)))  # forehead
    with pytest.raises(ResampleError) as info:
        resample_scan(scan, landmarks_on(plane), subject_id="s007")
    message = str(info.value)
    assert message == ("s007: 7.1 % of points found no scan surface (limit 5 %), mostly in patches "
                       "2 (forehead, right centre), 3 (forehead, left centre) (76 % of them)"), message
    assert "\n" not in message
    # the limit is configurable
    res = resample_scan(scan, landmarks_on(plane), max_filled_fraction=0.2)
    assert 0.05 < res.filled_fraction < 0.2


def test_hits_behind_a_depth_step_count_as_holes():
    # a gap in the face through which the rays see a surface 50 mm behind (the neck behind an
    # unseen jaw side)
    front = grid_scan(plane, keep=lambda x, y: ~((x > 20) & (x < 32) & (y > -10) & (y < 10)))
    back = grid_scan(lambda x, y: plane(x, y) - 50.0, keep=lambda x, y: (x > 18) & (x < 34) & (y > -12) & (y < 12))
    back.grid_index[:, 0] += front.grid_shape[0] + 2  # elsewhere on the sensor
    scan = ScanData(np.concatenate([front.points, back.points]), np.concatenate([front.colors, back.colors]), True,
                    Path("s.ply"), grid_index=np.concatenate([front.grid_index, back.grid_index]),
                    grid_shape=(2 * front.grid_shape[0] + 2, front.grid_shape[1]))
    res = resample_scan(scan, landmarks_on(plane))
    gap = (res.points[:, 0] > 21) & (res.points[:, 0] < 31) & (res.points[:, 1] > -9) & (res.points[:, 1] < 9)
    assert res.filled[gap].all() and gap.sum() > 100
    assert np.abs(res.points[:, 2] - plane(*res.points[:, :2].T)).max() < 0.05


def test_a_lattice_off_the_scan_fails_naming_the_lattice_point():
    scan = grid_scan(plane, keep=lambda x, y: y < 20)  # cut off below the eyes
    with pytest.raises(ResampleError, match=r"^s3: lattice point 'forehead_top:contour_r' at x=-\d+\.\d, y=79\.0 mm "
                                            r"has no scan surface under it \(outside the scan's x-y extent\); it is "):
        resample_scan(scan, landmarks_on(plane), subject_id="s3")
    # holes round both eye corners (round one only, the point is mirrored from the other side)
    scan = grid_scan(plane, keep=lambda x, y: np.hypot(np.abs(x) - 45, y - 30) > 12)
    with pytest.raises(ResampleError, match=r"lattice point 'eye:eye_outer_r' at x=-45\.0, y=30\.0 mm has no scan "
                                            r"surface under it \(the nearest scan point is 12\.\d mm away, limit 10\.0 mm\); "
                                            r"it is eye_outer_r$"):
        resample_scan(scan, landmarks_on(plane))
    # a small hole under a lattice point is filled like any sample
    scan = grid_scan(plane, keep=lambda x, y: np.hypot(x + 45, y - 30) > 3)
    res = resample_scan(scan, landmarks_on(plane))
    k = LATTICE_NAMES.index("eye:eye_outer_r")
    assert abs(res.lattice_points[k, 2] - plane(-45, 30)) < 1.5


# ------------------------------------------------------------------------- the stage on layers


@pytest.fixture(scope="module")
def cohort_project(tmp_path_factory):
    from pipeline.cohort.config import CohortConfig
    from pipeline.cohort.writer import write_cohort
    from pipeline.project import Project
    from pipeline.stages import normalize, scan

    root = tmp_path_factory.mktemp("resample")
    write_cohort(root / "scans", CohortConfig(groups=(("female", 2), ("male", 1)), texture_size=256))
    project = Project(root / "p", scans=root / "scans")
    assert scan.run(project).written == ["s001", "s002", "s003"]
    assert normalize.run(project).written == ["s001", "s002", "s003"]
    return root, project


def _temporary_files(project) -> list[Path]:
    """Staged layers left behind (pipeline.atomic names them .<stem>.<pid>.<hex8>.tmp<suffix>)."""
    return list(project.root.rglob(".*.tmp*"))


def test_stage_scan_normalize_resample_on_files(cohort_project):
    from pipeline.project import NORMALIZE_LAYER
    from pipeline.stages import resample
    from pipeline.usd.resample_layer import read_face_layer
    from pipeline.usd.validate import validation_errors

    root, project = cohort_project
    ids = project.subject_ids(NORMALIZE_LAYER)
    report = resample.run(project)
    assert report.written == ids == ["s001", "s002", "s003"] and report.up_to_date == []
    written = [project.resample_layer(s) for s in ids]
    assert not _temporary_files(project)
    for path in written:
        assert validation_errors(path) == []
        face = read_face_layer(path)
        assert face.points.shape == (90000, 3) and np.all(np.isfinite(face.points))
        assert face.subject_id == path.parent.name and face.subject.sex in ("female", "male")
        assert report.details[face.subject_id]["sex"] == face.subject.sex
        assert face.lattice_names == list(LATTICE_NAMES) and face.lattice_points.shape == (42, 3)
        assert (face.filled & ~face.mirrored).mean() < 0.05 and face.mirrored.mean() < 0.25
        assert not (face.mirrored & ~face.filled).any()  # mirrored points are filled points (the PCA masks them)
        assert report.details[face.subject_id]["mirrored_percent"] == pytest.approx(100 * face.mirrored.mean())
        assert abs(np.median(face.points[:, 2])) < 40  # the face around the normalised origin
    # one subject alone, on its own lattice
    alone = resample.run(project, resample.Config(group_warp=False), subjects=["s001"])
    assert alone.written == ["s001"]
    own = read_face_layer(project.resample_layer("s001"))
    assert np.abs(own.points[:, :2]).max() < 150 and validation_errors(project.resample_layer("s001")) == []


def test_stage_errors_name_the_layer(cohort_project, tmp_path):
    from pipeline.project import Project
    from pipeline.stages import resample

    _, project = cohort_project
    with pytest.raises(InputError, match=r"normalize\.usda: no normalisation layer \(run `facestim normalize` first\)"):
        resample.compute(tmp_path / "normalize.usda")
    with pytest.raises(InputError, match=r"subjects: no subjects with normalize\.usda "
                                         r"\(run `facestim normalize` first\)"):
        resample.run(Project(tmp_path))
    ids = project.subject_ids("normalize.usda")
    before = {s: project.resample_layer(s).stat().st_mtime_ns for s in ids if project.resample_layer(s).exists()}
    with pytest.raises(InputError) as info:
        resample.run(project, resample.Config(max_filled_fraction=0.0))
    text = str(info.value)
    assert text.startswith(str(project.normalize_layer("s001")) + ": s001: ") and "(limit 0 %)" in text
    assert "\n" not in text
    assert {s: project.resample_layer(s).stat().st_mtime_ns for s in before} == before  # nothing changed
    assert not _temporary_files(project)
    with pytest.raises(ValueError, match=r"max filled share is 200 %; it must be in \[0, 100\] %"):
        resample.Config(max_filled_fraction=2)


def test_stage_worker_processes_write_the_same_bytes_and_errors(cohort_project, monkeypatch):
    from pipeline.stages import resample

    _, project = cohort_project
    ids = project.subject_ids("normalize.usda")
    layers = {}
    for workers in ("1", "2"):
        monkeypatch.setenv("FACESTIM_JOBS", workers)
        assert resample.jobs(len(ids)) == int(workers)
        report = resample.run(project, force=True)
        assert report.written == ids and set(report.details) == set(ids)
        layers[workers] = [project.resample_layer(s).read_bytes() for s in ids]
    assert layers["1"] == layers["2"]  # refinement on: both passes ran in worker processes
    messages = {}
    for workers in ("1", "2"):
        monkeypatch.setenv("FACESTIM_JOBS", workers)
        with pytest.raises(InputError) as info:
            resample.run(project, resample.Config(max_filled_fraction=0.0, refine=False), force=True)
        messages[workers] = (type(info.value), str(info.value), info.value.problem, info.value.path)
    assert messages["1"] == messages["2"] and messages["2"][3] == str(project.normalize_layer("s001"))
    assert [project.resample_layer(s).read_bytes() for s in ids] == layers["1"]  # nothing written
    assert not _temporary_files(project)
    monkeypatch.setenv("FACESTIM_JOBS", "two")
    with pytest.raises(InputError, match=r"^FACESTIM_JOBS is 'two'; it must be a whole number >= 1$"):
        resample.jobs(3)
    monkeypatch.delenv("FACESTIM_JOBS")
    assert resample.jobs(1) == 1 and resample.jobs(100) == 1  # one process unless asked
    monkeypatch.setenv("FACESTIM_JOBS", "4")
    assert resample.jobs(100) == 4 and resample.jobs(3) == 3


def test_second_pass_from_the_first_gives_the_same_resampling(cohort_project):
    import dataclasses

    from pipeline.geometry.refine import GridDisplacement
    from pipeline.stages.resample import group_reference
    from pipeline.usd.normalize_layer import read_normalized_scan

    _, project = cohort_project
    reference = group_reference(project, project.subject_ids("normalize.usda"))
    record, _ = read_normalized_scan(project.normalize_layer("s002"))
    scan, landmarks = record.scan, record.landmarks.points
    first = resample_scan(scan, landmarks, reference=reference)
    shape = DEFAULT_LAYOUT.global_shape
    field = GridDisplacement(np.full(shape, 0.7), np.linspace(-1.0, 1.0, shape[1])[None, :].repeat(shape[0], 0))
    slim = dataclasses.replace(first, points=first.points[:, :2].copy(), triangles=first.triangles.astype(np.int32),
                               colors=np.zeros(0), hit_bary=np.zeros(0))
    again = resample_scan(scan, landmarks, reference=reference, displacement=field)
    started = resample_scan(scan, landmarks, reference=reference, displacement=field, start=slim)
    assert again.refined_share == started.refined_share == 1.0
    for name in ("points", "colors", "filled", "mirrored", "lattice_points", "hit_triangle", "triangles"):
        np.testing.assert_array_equal(getattr(again, name), getattr(started, name), err_msg=name)
    np.testing.assert_array_equal(again.hit_bary, started.hit_bary)
    assert again.lattice.derivation == started.lattice.derivation
    assert np.abs(again.points[:, :2] - first.points[:, :2]).max() > 0.3  # the field moved the samples
    with pytest.raises(ValueError, match="start must be an unrefined resampling"):
        resample_scan(scan, landmarks, reference=reference, start=again)


def test_lattice_figure(cohort_project, tmp_path):
    from PIL import Image

    from pipeline.render.lattice import lattice_figure
    from pipeline.stages import resample

    _, project = cohort_project
    face = resample.compute(project.normalize_layer("s001"))
    path = lattice_figure(face, tmp_path / "lattice.png")
    assert path.stat().st_size < 300_000
    with Image.open(path) as img:
        assert img.size[0] > img.size[1] > 500


def test_lee_perry_smith_through_scan_normalize_resample(shared_data, tmp_path):
    from pipeline.project import Project
    from pipeline.stages import normalize, resample, scan
    from pipeline.usd.resample_layer import read_face_layer
    from pipeline.usd.validate import validation_errors

    src = shared_data / "lee-perry-smith"
    scans = tmp_path / "scans"
    scans.mkdir()
    for name in ("LeePerrySmith.obj", "LeePerrySmith.mtl", "Map-COL.jpg"):
        os.symlink(src / name, scans / name)
    shutil.copy(Path(__file__).parents[1] / "data" / "lee_perry_smith.pp", scans / "LeePerrySmith.pp")
    project = Project(tmp_path / "p", scans=scans)
    (subject_id,) = scan.run(project).written
    normalize.run(project)
    # on its own lattice (the paper's method), as a single subject is resampled without a group
    assert resample.run(project, resample.Config(group_warp=False)).written == [subject_id]
    path = project.resample_layer(subject_id)
    assert validation_errors(path) == []
    face = read_face_layer(path)
    assert face.filled.mean() < 0.01 and np.all(np.isfinite(face.points))
    # 12 landmarks: brows, forehead top, alar bases and the contour come from the fallbacks
    assert face.colors.mean() > 0.1  # the texture reached the resampled colours


# ------------------------------------------------------------------------- correspondence

#: Targets (the issue): mean <= 1.5 mm, 95th percentile <= 3 mm over the face outside the eye
#: openings, for both sets. Since the region reaches toward the face outline (issue 7 item 4),
#: they hold for the inner four patch columns (achieved, 20 faces, seed 0: cohort 1.13 / 2.91 mm,
#: ICT 1.02 / 2.43 mm); the two side columns, steep under the frontal rays, are bounded apart
#: (achieved: cohort 2.18 / 6.42 mm, ICT 2.50 / 6.57 mm; the whole face 1.47 / 4.06 and
#: 1.49 / 4.53 mm, where the former, narrower region gave 1.14 / 2.84 and 1.14 / 2.79 mm).
COHORT_MEAN_MM, COHORT_P95_MM = 1.5, 3.0
ICT_MEAN_MM, ICT_P95_MM = 1.5, 3.0
SIDE_MEAN_MM, SIDE_P95_MM = 3.0, 7.5


def _check(faces, ref_v, ref_f, eye, mean, p95, min_indices):
    from tests.validation_helpers import correspondence

    summary, errors = correspondence(faces, ref_v, ref_f, eye)
    assert summary["indices"] > min_indices, summary
    layout = faces[0].resampling.layout
    side = np.isin(layout.patch_of % layout.patch_cols, (0, layout.patch_cols - 1))
    inner, outer = errors[:, ~side], errors[:, side]
    inner, outer = inner[np.isfinite(inner)], outer[np.isfinite(outer)]
    assert inner.mean() <= mean and np.percentile(inner, 95) <= p95, (inner.mean(), np.percentile(inner, 95))
    assert outer.mean() <= SIDE_MEAN_MM and np.percentile(outer, 95) <= SIDE_P95_MM, \
        (outer.mean(), np.percentile(outer, 95))
    # every face within the stage's default limits, the far cheek mirrored
    assert max(f.resampling.filled_fraction for f in faces) <= 0.05
    assert max(f.resampling.mirrored_fraction for f in faces) <= MAX_MIRRORED_FRACTION


def test_correspondence_across_20_cohort_subjects(makehuman):
    from tests.validation_helpers import cohort_subjects, resample_all

    faces, ref_v, ref_f, eye = cohort_subjects(makehuman, 20, seed=0)
    resample_all(faces)
    _check(faces, ref_v, ref_f, eye, COHORT_MEAN_MM, COHORT_P95_MM, 85_000)


def test_correspondence_across_20_ict_identities(shared_data):
    from tests.validation_helpers import ict_subjects, resample_all

    faces, ref_v, ref_f, eye = ict_subjects(20, seed=0)
    # (before the mirrored fill ICT's prominent noses shadowed up to 7 % of the points under the
    # scanner's +-20 deg poses, and the test needed a 10 % hole limit; the stage's default now)
    resample_all(faces)
    _check(faces, ref_v, ref_f, eye, ICT_MEAN_MM, ICT_P95_MM, 85_000)
