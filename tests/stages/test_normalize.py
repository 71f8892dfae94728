"""The normalize stage on real layers: composition, validation, error messages."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.geometry.normalize import GENERIC_MOUTH_WIDTH_MM
from pipeline.usd.normalize_layer import read_normalized_landmarks, read_normalized_scan
from pipeline.usd.validate import validation_errors
from tests.stages.test_scan import LANDMARKS, plane_scan


@pytest.fixture(scope="module")
def cohort_project(tmp_path_factory):
    project = tmp_path_factory.mktemp("norm") / "p"
    scans = project.parent / "scans"
    assert main(["-q", "cohort", "--out", str(scans), "--women", "1", "--men", "1"]) == 0
    assert main(["-q", "scan", str(scans), "--project", str(project)]) == 0
    return project


def test_normalize_layer_composes_and_validates(cohort_project):
    assert main(["-q", "normalize", "--project", str(cohort_project)]) == 0
    for sid in ("s001", "s002"):
        layer = cohort_project / "subjects" / sid / "normalize.usda"
        assert validation_errors(layer) == []
        text = layer.read_text()
        assert "./scan.usdc" in text and "xformOp:transform" in text and "FaceStimNormalizeAPI" in text
        record, params = read_normalized_scan(layer)
        lm = record.landmarks
        assert record.subject_id == sid and record.scan.units == "mm" and params["method"] == "paper"
        np.testing.assert_allclose(read_normalized_landmarks(layer).array(), lm.array(), atol=1e-9)   # mm; a midline z is 0 or 2e-13
        assert np.linalg.norm(lm["mouth_corner_l"] - lm["mouth_corner_r"]) == pytest.approx(GENERIC_MOUTH_WIDTH_MM)
        assert lm["eye_outer_l"][0] > 0 > lm["eye_outer_r"][0]
        assert abs(lm["eye_outer_l"][2] - lm["eye_outer_r"][2]) < 1e-3
        assert lm["nose_tip"][2] > 10  # the nose points down +Z
        assert lm["forehead_top"][1] > lm["chin"][1]


def run_cli(*args):
    return main(["-q", *map(str, args)])


@pytest.mark.parametrize("change, message", [
    ({"eye_outer_r": LANDMARKS["eye_outer_l"], "eye_outer_l": LANDMARKS["eye_outer_r"],
      "mouth_corner_r": LANDMARKS["mouth_corner_l"], "mouth_corner_l": LANDMARKS["mouth_corner_r"]},
     r"scan\.usdc: left/right landmarks look swapped"),
    ({"mouth_corner_r": [-1.0, 30.0, 0.0], "mouth_corner_l": [1.0, 30.0, 0.0]},
     r"scan\.usdc: reference points are collinear"),
])
def test_bad_reference_points(tmp_path, capsys, change, message):
    scans = tmp_path / "scans"
    plane_scan(scans)
    # give the plane a nose so handedness is decidable: a bump toward +Z
    from pipeline.io.ply import write_ply
    r, c = np.mgrid[0:121, 0:121]
    x, y = c.ravel() - 60.0, 60.0 - r.ravel()
    pts = np.stack([x, y, 25 * np.exp(-(x**2 + (y + 5) ** 2) / 600)], 1)
    write_ply(scans / "s01.ply", pts, None, grid_index=np.stack([r.ravel(), c.ravel()], 1), grid_shape=(121, 121))
    bump = lambda v: [v[0], v[1], float(25 * np.exp(-(v[0] ** 2 + (v[1] + 5) ** 2) / 600))]  # noqa: E731
    lm = {**{k: bump(v) for k, v in LANDMARKS.items()}, **{k: bump(v) if k.startswith("eye") else v
                                                           for k, v in change.items()}}
    (scans / "s01.json").write_text(json.dumps({"landmarks": lm}))
    assert run_cli("scan", scans, "--project", tmp_path / "p") == 0
    assert run_cli("normalize", "--project", tmp_path / "p") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(message, err[0]), err
    assert not (tmp_path / "p/subjects/s01/normalize.usda").exists()


def test_rigid_needs_metric_units_and_missing_subject(tmp_path, capsys):
    assert run_cli("normalize", "--project", tmp_path / "nothing") == 2
    assert "no subjects with scan.usdc" in capsys.readouterr().err
    plane_scan(tmp_path / "scans", units="unknown")
    (tmp_path / "scans/s01.json").write_text(json.dumps({"landmarks": LANDMARKS}))
    assert run_cli("scan", tmp_path / "scans", "--project", tmp_path / "p") == 0
    assert run_cli("normalize", "--project", tmp_path / "p", "--method", "rigid") == 2
    assert "scan.usdc: rigid normalisation needs a metric scan, but its units are unknown" in capsys.readouterr().err


def test_cloud_normals_travel_to_the_normalised_frame(tmp_path):
    """Vertex normals of a PLY cloud are stored in scan.usdc (zero vectors for unknown ones) and
    turned with the face into the normalised frame."""
    from pipeline.io.ply import read_ply_elements
    from pipeline.project import Project
    from pipeline.stages import normalize, scan
    from pipeline.usd.normalize_layer import read_normalized_scan
    from pipeline.usd.scan_layer import read_scan_layer

    scans = tmp_path / "scans"
    path = plane_scan(scans)  # the plane z = 0 faces +Z
    header, elements = read_ply_elements(path)
    points = np.column_stack([elements["vertex"][k] for k in ("x", "y", "z")]).astype(np.float64)
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    normals[5] = 0.0  # unknown
    lines = ["ply", "format ascii 1.0", f"element vertex {len(points)}", "property float x", "property float y",
             "property float z", "property float nx", "property float ny", "property float nz", "end_header"]
    lines += [" ".join(f"{v:g}" for v in (*p, *n)) for p, n in zip(points, normals)]
    (scans / "s01.ply").write_text("\n".join(lines) + "\n")
    project = Project(tmp_path / "p", scans)
    scan.run(project, scan.Config(units="mm"))
    stored = read_scan_layer(project.scan_layer("s01")).scan.normals
    assert np.isnan(stored[5]).all() and np.allclose(np.delete(stored, 5, axis=0), [0, 0, 1])
    normalize.run(project)
    record, _ = read_normalized_scan(project.normalize_layer("s01"))
    turned = np.delete(record.scan.normals, 5, axis=0)
    np.testing.assert_allclose(np.linalg.norm(turned, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(turned, np.tile([0.0, 0.0, 1.0], (len(turned), 1)), atol=1e-6)  # faces +Z
