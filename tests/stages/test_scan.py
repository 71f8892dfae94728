"""The scan stage and the CLI end to end: imports, validation, determinism, bad input."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.cohort.config import RangeFinderConfig
from pipeline.cohort.rangefinder import scan_mesh
from pipeline.geometry.surface import distance_to_surface, triangulate_grid
from pipeline.io.ply import write_ply
from pipeline.usd.scan_layer import read_scan_layer
from pipeline.usd.validate import validation_errors

LANDMARKS = {"eye_outer_r": [-45.0, 30.0, 0.0], "eye_outer_l": [45.0, 30.0, 0.0],
             "mouth_corner_r": [-25.0, -40.0, 0.0], "mouth_corner_l": [25.0, -40.0, 0.0],
             "nose_tip": [0.0, 0.0, 0.0]}


def plane_scan(folder, stem="s01", landmarks=LANDMARKS, colours=True, units="mm"):
    """A 1 mm range grid on the plane z = 0 (rows top to bottom), with a landmark file."""
    folder.mkdir(parents=True, exist_ok=True)
    r, c = np.mgrid[0:121, 0:121]
    points = np.stack([c.ravel() - 60.0, 60.0 - r.ravel(), np.zeros(r.size)], 1)
    rgb = np.tile([0.5, 0.3, 0.2], (len(points), 1)) if colours else None
    write_ply(folder / f"{stem}.ply", points, rgb, grid_index=np.stack([r.ravel(), c.ravel()], 1),
              grid_shape=(121, 121), units=units)
    (folder / f"{stem}.json").write_text(json.dumps({"landmarks": landmarks, "units": "mm"}))
    return folder / f"{stem}.ply"


def run_cli(*args) -> int:
    return main(["-q", *map(str, args)])


def nothing_written(project) -> bool:
    """No layer (nor a temporary file of one) and no subject folder the failed run created."""
    subjects = project / "subjects"
    return not subjects.exists() or not any(subjects.iterdir())


def no_temporary_files(project) -> bool:
    """No staged layer left behind (pipeline.atomic names them .<stem>.<pid>.<hex8>.tmp<suffix>)."""
    return not project.exists() or not list(project.rglob(".*.tmp*"))


def test_range_grid_imports_and_validates(tmp_path):
    plane_scan(tmp_path / "scans")
    assert run_cli("scan", tmp_path / "scans", "--project", tmp_path / "p") == 0
    layer = tmp_path / "p/subjects/s01/scan.usdc"
    assert validation_errors(layer) == []
    record = read_scan_layer(layer)
    scan, landmarks = record.scan, record.landmarks
    assert scan.points.shape == (121 * 121, 3) and scan.grid_shape == (121, 121)
    assert scan.has_color and scan.declared_units == "mm" and landmarks.source == "manual"
    assert np.allclose(landmarks["nose_tip"], 0) and record.subject_id == "s01"
    assert len(record.source_sha256) == 64
    assert no_temporary_files(tmp_path / "p")


def test_scan_without_colour_is_accepted_with_grey(tmp_path, caplog):
    plane_scan(tmp_path / "scans", colours=False)
    assert run_cli("scan", tmp_path / "scans", "--project", tmp_path / "p") == 0
    scan = read_scan_layer(tmp_path / "p/subjects/s01/scan.usdc").scan
    assert not scan.has_color and np.allclose(scan.colors, 0.5)
    assert any("colour" in r.getMessage() for r in caplog.records)


def _corrupt(kind, folder):
    ply = plane_scan(folder)
    if kind == "empty":
        ply.write_bytes(b"")
    elif kind == "truncated":
        ply.write_bytes(ply.read_bytes()[:-1000])
    elif kind == "nan":
        r, c = np.mgrid[0:4, 0:4]
        points = np.stack([c.ravel() * 1.0, -r.ravel() * 1.0, np.zeros(16)], 1)
        points[5, 2] = np.nan
        text = "ply\nformat ascii 1.0\nelement vertex 16\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
        ply.write_text(text + "\n".join(" ".join(f"{v}" for v in p) for p in points) + "\n")
    elif kind == "missing":
        lm = {k: v for k, v in LANDMARKS.items() if k != "mouth_corner_l"}
        (folder / "s01.json").write_text(json.dumps({"landmarks": lm}))
    elif kind == "unknown":
        (folder / "s01.json").write_text(json.dumps({"landmarks": {**LANDMARKS, "nose_top": [0, 0, 0]}}))
    elif kind == "off":
        (folder / "s01.json").write_text(json.dumps({"landmarks": {**LANDMARKS, "nose_tip": [0.0, 0.0, 12.0]}}))


@pytest.mark.parametrize("kind, message", [
    ("empty", r"s01\.ply: .*empty"),
    ("truncated", r"s01\.ply: .*(truncated|ends|short)"),
    ("nan", r"s01\.ply: 1 points? ha(s|ve) non-finite coordinates"),
    ("missing", r"s01\.json: missing landmark 'mouth_corner_l'"),
    ("unknown", r"s01\.json: unknown landmark 'nose_top'"),
    ("off", r"s01\.json: landmark 'nose_tip' is 12\.0 mm from the scan surface \(limit 5 mm\)"),
])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, kind, message):
    scans = tmp_path / "scans"
    plane_scan(scans, stem="s00")  # a good scan beside the bad one: it must not land either
    _corrupt(kind, scans)
    assert run_cli("scan", scans, "--project", tmp_path / "p") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("facestim: error: ")
    import re
    assert re.search(message, err[0]), err[0]
    assert nothing_written(tmp_path / "p")
    assert no_temporary_files(tmp_path / "p")


def test_unknown_units_limit_is_five_percent_of_face_width(tmp_path, capsys):
    scans = tmp_path / "scans"
    # a plane in unknown units (0.01 units per mm): face width 1.5 x 0.9 = 1.35 units, limit 0.0675
    lm = {k: [v * 0.01 for v in p] for k, p in LANDMARKS.items()}
    lm["nose_tip"] = [0.0, 0.0, 0.08]
    folder = scans
    folder.mkdir(parents=True)
    r, c = np.mgrid[0:121, 0:121]
    pts = np.stack([(c.ravel() - 60.0) * 0.01, (60.0 - r.ravel()) * 0.01, np.zeros(r.size)], 1)
    write_ply(folder / "s01.ply", pts, None, grid_index=np.stack([r.ravel(), c.ravel()], 1),
              grid_shape=(121, 121), units="unknown")
    (folder / "s01.json").write_text(json.dumps({"landmarks": lm}))
    assert run_cli("scan", scans, "--project", tmp_path / "p") == 2
    err = capsys.readouterr().err
    assert "landmark 'nose_tip' is 0.1 scan units from the scan surface (limit 5% of the face width)" in err
    lm["nose_tip"] = [0.0, 0.0, 0.05]
    (folder / "s01.json").write_text(json.dumps({"landmarks": lm}))
    assert run_cli("scan", scans, "--project", tmp_path / "p") == 0
    scan = read_scan_layer(tmp_path / "p/subjects/s01/scan.usdc").scan
    assert scan.declared_units == "unknown"


def test_same_seed_gives_byte_identical_scan_layers(tmp_path):
    """Regenerating the cohort from the same seed into the same folder and importing it again
    gives the same bytes (the layer records the scan's absolute path, so the folder is kept)."""
    scans = tmp_path / "scans"
    layers, plys = {}, {}
    for run in ("a", "b"):
        shutil.rmtree(scans, ignore_errors=True)
        assert run_cli("cohort", "--out", scans, "--women", 1, "--men", 1, "--seed", 3) == 0
        assert run_cli("scan", scans, "--project", tmp_path / run) == 0
        plys[run] = (scans / "s001.ply").read_bytes()
        layers[run] = [(tmp_path / run / "subjects" / sid / "scan.usdc").read_bytes() for sid in ("s001", "s002")]
    assert layers["a"] == layers["b"] and plys["a"] == plys["b"]
    assert run_cli("cohort", "--out", tmp_path / "c", "--women", 1, "--men", 0, "--seed", 4) == 0
    assert (tmp_path / "c/s001.ply").read_bytes() != plys["a"]


def test_demo_builds_a_model_and_its_scan_landmarks_lie_on_the_surface(tmp_path):
    """The README's main command, on a 3-subject cohort and at 48 px, 2 spp (the design's 512 px,
    32 spp took 2/3 of this test's 4.5 min): every stage's layer validates, and the demo design's
    84 images (2 faces x 7 expressions x 3 gazes x 2 views) come out at that size, as EXR and PNG,
    with the manifest and the contact sheet; the model figures' panels shrink to that size too."""
    from PIL import Image

    assert run_cli("demo", "--project", tmp_path / "p", "--women", 2, "--men", 1, "--size", 48, "--spp", 2) == 0
    project = tmp_path / "p"
    renders = project / "renders" / "demo"
    exr, png = sorted(renders.glob("*_studio.exr")), sorted(renders.glob("*_studio.png"))
    assert len(exr) == len(png) == 84 and {p.stem for p in exr} == {p.stem for p in png}
    assert Image.open(png[0]).size == (48, 48)
    assert (renders / "manifest.csv").read_text().count("\n") == 85 and (renders / "contact_sheet.png").is_file()
    for name in ("normalize.usda", "resample.usdc"):
        layers = sorted(project.glob(f"subjects/*/{name}"))
        assert len(layers) == 3 and all(validation_errors(p) == [] for p in layers)
    assert validation_errors(project / "model.usdc") == []
    assert {"scree.png", "components_shape.png", "components_texture.png"} <= {
        p.name for p in (project / "figures").glob("*.png")}
    assert Image.open(project / "figures/components_shape.png").size[0] < 3 * 256   # 48 px panels, not 256
    for sex in ("female", "male"):                 # the demo's last step: the average faces' rigs
        rig = project / f"faces/average_{sex}/rig.usdc"
        assert validation_errors(rig) == [] and (project / f"faces/average_{sex}/textures/rig_albedo.png").is_file()
    for layer in sorted((tmp_path / "p/subjects").glob("*/scan.usdc")):
        assert validation_errors(layer) == []
        record = read_scan_layer(layer)
        scan, landmarks = record.scan, record.landmarks
        assert landmarks.source == "virtual" and record.subject.sex in ("female", "male")
        assert 20 <= record.subject.age_years <= 29
        tris = triangulate_grid(scan.grid_index, scan.grid_shape, scan.points)
        names = landmarks.names
        d = distance_to_surface(np.array([landmarks[n] for n in names]), scan.points, tris)
        assert d.max() <= 1.0, names[int(np.argmax(d))]
        assert len(names) >= 25


def test_real_head_scan_imports_flagged_unknown_units(tmp_path, shared_data):
    scans = tmp_path / "scans"
    scans.mkdir()
    source = shared_data / "lee-perry-smith"
    for name in ("LeePerrySmith.mtl", "Map-COL.jpg", "Infinite-Level_02_Tangent_SmoothUV.jpg"):
        os.symlink(source / name, scans / name)
    os.symlink(source / "LeePerrySmith.obj", scans / "lps.obj")
    shutil.copy(os.path.join(os.path.dirname(os.path.dirname(__file__)), "data", "lee_perry_smith.pp"), scans / "lps.pp")
    assert run_cli("scan", scans, "--project", tmp_path / "p") == 0
    layer = tmp_path / "p/subjects/lps/scan.usdc"
    assert validation_errors(layer) == []
    record = read_scan_layer(layer)
    scan, landmarks = record.scan, record.landmarks
    assert scan.declared_units == "unknown" and scan.faces is not None and scan.has_color
    assert landmarks.source == "manual" and len(landmarks) == 12


def test_ict_identity_scans_and_imports(tmp_path, shared_data):
    from pipeline.assets.ict import identity, load_face_kit
    from pipeline.cohort.writer import write_virtual_scan

    mesh, landmarks, _ = identity(load_face_kit(shared_data / "ict-facekit-light"), seed=5)
    scan = scan_mesh(mesh, landmarks, RangeFinderConfig(), seed=5)
    write_virtual_scan(tmp_path / "scans", "ict05", scan, template=mesh)
    assert run_cli("scan", tmp_path / "scans", "--project", tmp_path / "p") == 0
    layer = tmp_path / "p/subjects/ict05/scan.usdc"
    assert validation_errors(layer) == []
    stored = read_scan_layer(layer).landmarks
    assert {"eye_outer_r", "mouth_corner_l", "ibug:0", "ibug:62"} <= set(stored.names)


def test_clicks_lie_on_the_surface_the_scan_stage_checks(makehuman):
    """Regression: default cohort subject s026 at the range finder's default +-20 deg pose has its
    mouth contour in a grazing dropout; its click must land on the full-grid triangulation
    (a triangulation of only the points near the landmark once kept a bridging triangle 44 mm
    off the surface)."""
    from pipeline.cohort.config import CohortConfig
    from pipeline.cohort.subjects import generate_subject
    from pipeline.cohort.writer import scan_seed

    subject = generate_subject(makehuman, CohortConfig(), 25)
    scan = scan_mesh(subject.mesh, subject.landmarks, RangeFinderConfig(), scan_seed(0, 25))
    tris = triangulate_grid(scan.grid_index, scan.grid_shape, scan.points)
    names = sorted(scan.landmarks)
    d = distance_to_surface(np.array([scan.landmarks[n] for n in names]), scan.points, tris)
    assert d.max() < 1e-6, names[int(np.argmax(d))]


def test_a_changed_texture_reimports_an_obj_scan(tmp_path):
    """The scan layer records the side files its reader used (.mtl, texture), so a rebuild
    notices a changed texture although the OBJ itself is unchanged."""
    from PIL import Image

    from pipeline.project import Project
    from pipeline.provenance import recorded_inputs
    from pipeline.stages import scan
    from pipeline.usd.layers import read_layer_data
    from tests.io.test_scan_files import make_textured_obj

    scans = tmp_path / "scans"
    scans.mkdir()
    obj = make_textured_obj(scans)
    obj.write_text(obj.read_text().replace("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n",
                                           "v -100 -100 0\nv 100 -100 0\nv 100 100 0\nv -100 100 0\n"))
    (scans / "quad.json").write_text(json.dumps({"landmarks": LANDMARKS, "units": "mm"}))
    project = Project(tmp_path / "p", scans)
    config = scan.Config(units="mm")
    assert scan.run(project, config).written == ["quad"]
    inputs = recorded_inputs(read_layer_data(project.scan_layer("quad")))
    assert sorted(k for k in inputs if k.startswith("sidecar:")) == ["sidecar:quad.mtl", "sidecar:tex.png"]
    assert scan.run(project, config).up_to_date == ["quad"]
    Image.fromarray(np.full((2, 2, 3), 90, np.uint8)).save(scans / "tex.png")
    assert scan.run(project, config).written == ["quad"]
    assert scan.run(project, config).up_to_date == ["quad"]
    assert scan.run(project, scan.Config(units="cm")).written == ["quad"]  # another option: rebuilt
