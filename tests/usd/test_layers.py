"""pipeline.usd: conversion, layers (atomic save, metadata), validation, the scan layer."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.errors import InputError, ValidationError, WriteError
from pipeline.geometry.mesh import ScanData
from pipeline.records import Landmarks, ScanRecord, Subject
from pipeline.usd import convert, layers, paths
from pipeline.usd.layers import add_sublayer, new_stage, open_stage, save_stage, set_default_prim
from pipeline.usd.scan_layer import POINT_WIDTH_MM, read_scan_layer, write_scan_layer
from pipeline.usd.validate import assert_valid, validation_errors
from pxr import Usd, UsdGeom, Vt

# ----------------------------------------------------------------------------- helpers


def _scan(kind: str = "points", n: int = 60, seed: int = 0) -> ScanData:
    """A small synthetic scan: a noisy 6 x 10 range image, optionally triangulated."""
    rng = np.random.default_rng(seed)
    rows, cols = 6, n // 6
    r, c = np.divmod(np.arange(rows * cols), cols)
    points = np.stack([c * 2.0 - cols, r * 2.0 - rows, rng.normal(0, 1, rows * cols)], axis=1)
    colors = rng.random((rows * cols, 3)).astype(np.float32)
    faces = None
    if kind == "mesh":
        quad = (r[:, None] < rows - 1) & (c[:, None] < cols - 1)
        i = np.flatnonzero(quad)
        faces = np.concatenate([np.stack([i, i + 1, i + cols], 1), np.stack([i + 1, i + cols + 1, i + cols], 1)])
    grid = kind == "range"
    return ScanData(
        points=points, colors=colors, has_color=True, source=Path(""), faces=faces,
        grid_index=np.stack([r, c], 1).astype(np.int32) if grid else None,
        grid_shape=(rows, cols) if grid else None,
        device="facestim virtual range finder 0.1.0" if grid else "TestScanner 3000",
        notes=["first note", "second note"],
    )


LANDMARKS = {
    "mouth_corner_r": np.array([-3.0, -2.0, 1.0]),
    "eye_outer_l": np.array([4.0, 3.0, 0.5]),
    "eye_outer_r": np.array([-4.0, 3.0, 0.5]),
    "mouth_corner_l": np.array([3.0, -2.0, 1.0]),
}
SUBJECT = Subject(sex="female", age_years=31.5, ethnicity="asian 1.00", seed=7,
                  generator="facestim cohort 0.1.0 / MakeHuman hm08 (anny 0.6.2)")


def _record(scan: ScanData, source: str = "manual", subject_id: str = "s001", subject: Subject | None = None,
            source_sha256: str = "", landmarks=None) -> ScanRecord:
    return ScanRecord(subject_id, scan, Landmarks(LANDMARKS if landmarks is None else landmarks, source),
                      subject=subject, source_sha256=source_sha256)


def _write_text(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text).lstrip(), encoding="utf-8")
    return path


# ----------------------------------------------------------------------------- convert


def test_vec3f_roundtrip_is_float32_and_zero_copy_on_read():
    values = np.random.default_rng(1).normal(size=(1000, 3))
    vt = convert.vec3f_array(values)
    assert isinstance(vt, Vt.Vec3fArray) and len(vt) == 1000
    back = convert.to_numpy(vt)
    assert back.shape == (1000, 3) and back.dtype == np.float32
    np.testing.assert_array_equal(back, values.astype(np.float32))
    assert not back.flags.writeable and not back.flags.owndata


def test_other_conversions_roundtrip():
    np.testing.assert_array_equal(convert.to_numpy(convert.vec3d_array(np.eye(3))), np.eye(3))
    np.testing.assert_array_equal(convert.to_numpy(convert.int_array(np.arange(5, dtype=np.int64))), np.arange(5))
    np.testing.assert_array_equal(convert.to_numpy(convert.float_array([0.5, 1.5])), [0.5, 1.5])
    np.testing.assert_array_equal(convert.to_numpy(convert.vec2i_array([[1, 2], [3, 4]])), [[1, 2], [3, 4]])
    assert list(convert.to_numpy(convert.token_array(["b", "a"]))) == ["b", "a"]


def test_conversions_reject_bad_shapes_and_overflow():
    with pytest.raises(ValueError, match=r"shape \(n, 3\), got \(4,\)"):
        convert.vec3f_array(np.zeros(4))
    with pytest.raises(ValueError, match="outside int32"):
        convert.int_array(np.array([2**40]))
    with pytest.raises(ValueError, match="must be integers"):
        convert.int_array(np.array([0.5]))
    with pytest.raises(ValueError, match="no value to convert"):
        convert.to_numpy(None)


# ----------------------------------------------------------------------------- layers


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_new_stage_saves_conventions(tmp_path, suffix):
    path = tmp_path / f"layer{suffix}"
    stage = new_stage(path)
    set_default_prim(stage, UsdGeom.Xform.Define(stage, "/Subject").GetPrim())
    save_stage(stage, path)
    reopened = open_stage(path)
    assert UsdGeom.GetStageMetersPerUnit(reopened) == 0.001
    assert UsdGeom.GetStageUpAxis(reopened) == UsdGeom.Tokens.y
    assert reopened.GetDefaultPrim().GetPath() == paths.SUBJECT
    assert reopened.GetRootLayer().GetFileFormat().formatId == suffix[1:]
    assert validation_errors(reopened) == []


def test_save_refuses_a_layer_without_default_prim(tmp_path):
    stage = new_stage()
    stage.DefinePrim("/Subject", "Xform")
    with pytest.raises(ValidationError, match="no defaultPrim"):
        save_stage(stage, tmp_path / "x.usda")
    assert list(tmp_path.iterdir()) == []


def test_save_refuses_unknown_extension(tmp_path):
    with pytest.raises(ValueError, match=r"must end in \.usda"):
        save_stage(new_stage(), tmp_path / "x.obj")


def _stage_with(name: str) -> Usd.Stage:
    stage = new_stage()
    set_default_prim(stage, stage.DefinePrim(f"/{name}", "Xform"))
    return stage


def test_failed_save_leaves_nothing_behind(tmp_path, monkeypatch):
    def broken_export(layer, target):
        Path(target).write_bytes(b"half a layer")  # a partial temp file exists when it fails
        raise OSError("disk full")

    monkeypatch.setattr(layers, "_export", broken_export)
    with pytest.raises(WriteError, match=r"scan\.usdc: cannot write the file: disk full$") as info:
        save_stage(_stage_with("Subject"), tmp_path / "scan.usdc")
    assert "\n" not in str(info.value) and info.value.path == str(tmp_path / "scan.usdc")
    assert list(tmp_path.iterdir()) == []


def test_failed_save_keeps_the_previous_file(tmp_path, monkeypatch):
    path = save_stage(_stage_with("Old"), tmp_path / "layer.usda")
    before = path.read_bytes()

    def broken_export(layer, target):
        raise KeyboardInterrupt

    monkeypatch.setattr(layers, "_export", broken_export)
    with pytest.raises(KeyboardInterrupt):
        save_stage(_stage_with("New"), path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["layer.usda"]


def test_successful_save_leaves_no_temp_files_and_refreshes_open_layers(tmp_path):
    path = save_stage(_stage_with("Old"), tmp_path / "layer.usdc")
    held = open_stage(path)  # keeps the layer in the registry
    save_stage(_stage_with("New"), path)
    assert [p.name for p in tmp_path.iterdir()] == ["layer.usdc"]
    assert open_stage(path).GetDefaultPrim().GetName() == "New"
    assert held.GetDefaultPrim().GetName() == "New"


def test_validating_save_never_leaves_an_invalid_layer(tmp_path):
    stage = _stage_with("Subject")
    UsdGeom.Points.Define(stage, "/Subject/Outer")
    UsdGeom.Points.Define(stage, "/Subject/Outer/Nested")  # gprims may not nest
    with pytest.raises(ValidationError, match=r"nested\.usdc: 1 USD validation error\(s\): .*InvalidNestedGprims"):
        save_stage(stage, tmp_path / "nested.usdc", validate=True)
    assert list(tmp_path.iterdir()) == []
    save_stage(_stage_with("Subject"), tmp_path / "fine.usdc", validate=True)
    assert [p.name for p in tmp_path.iterdir()] == ["fine.usdc"]


def test_open_stage_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match=r"missing\.usda: no such USD file"):
        open_stage(tmp_path / "missing.usda")
    bad = tmp_path / "garbage.usda"
    bad.write_text("this is not usd", encoding="utf-8")
    with pytest.raises(InputError, match=r"garbage\.usda: cannot read USD file") as info:
        open_stage(bad)
    assert "\n" not in str(info.value)


def test_add_sublayer_authors_a_relative_path_that_composes(tmp_path):
    base = save_stage(_stage_with("Subject"), tmp_path / "subjects" / "s1" / "scan.usdc")
    over_path = tmp_path / "subjects" / "s1" / "normalize.usda"
    stage = _stage_with("Subject")
    assert add_sublayer(stage, base, over_path) == "./scan.usdc"
    save_stage(stage, over_path)
    assert validation_errors(over_path) == []
    composed = open_stage(over_path)
    assert [Path(layer.realPath) for layer in composed.GetLayerStack()[-2:]] == [over_path, base]


# ----------------------------------------------------------------------------- validation


def test_validator_reports_real_problems(tmp_path):
    broken = _write_text(tmp_path / "broken.usda", """
        #usda 1.0
        (
            subLayers = [@./not_there.usda@]
        )
        def Points "Scan" (
            prepend apiSchemas = ["FaceStimScanAPI"]
        )
        {
            float[] points = [1, 2, 3]
            uniform string faceStim:scan:gridSize = "6x10"
        }
        """)
    errors = validation_errors(broken)
    text = "\n".join(errors)
    for expected in ("MissingDefaultPrim", "MissingMetersPerUnitMetadata", "MissingUpAxisMetadata",
                     "UnresolvableDependency", "</Scan.points>", "</Scan.faceStim:scan:gridSize>"):
        assert expected in text, f"{expected} not reported in:\n{text}"
    assert all("\n" not in e for e in errors)
    with pytest.raises(ValidationError, match=r"broken\.usda: \d+ USD validation error\(s\): "):
        assert_valid(broken)


def test_validator_accepts_a_clean_layer(tmp_path):
    clean = _write_text(tmp_path / "clean.usda", """
        #usda 1.0
        (
            defaultPrim = "Subject"
            metersPerUnit = 0.001
            upAxis = "Y"
        )
        def Xform "Subject"
        {
        }
        """)
    assert validation_errors(clean) == []
    assert_valid(clean)


# ----------------------------------------------------------------------------- scan layer


@pytest.mark.parametrize("kind", ["points", "range", "mesh"])
def test_scan_layer_roundtrip(tmp_path, kind):
    scan = _scan(kind)
    path = write_scan_layer(tmp_path / "scan.usdc", _record(scan, "virtual", subject=SUBJECT, source_sha256="ab" * 32))
    assert validation_errors(path) == []
    record = read_scan_layer(path)
    back, landmarks = record.scan, record.landmarks

    np.testing.assert_array_equal(back.points, scan.points.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(back.colors, scan.colors)
    assert back.points.dtype == np.float64 and back.colors.dtype == np.float32
    if kind == "mesh":
        np.testing.assert_array_equal(back.faces, scan.faces)
    else:
        assert back.faces is None
    if kind == "range":
        np.testing.assert_array_equal(back.grid_index, scan.grid_index)
        assert back.grid_shape == scan.grid_shape
    else:
        assert back.grid_index is None and back.grid_shape is None
    assert (back.has_color, back.device, back.notes) == (True, scan.device, scan.notes)
    assert (back.units, back.declared_units) == ("mm", "mm")
    assert isinstance(landmarks, Landmarks) and landmarks.names == sorted(LANDMARKS)
    for name, value in LANDMARKS.items():
        np.testing.assert_array_equal(landmarks[name], value)
    assert landmarks.source == "virtual"
    assert (record.subject_id, record.source_sha256, record.source_file, record.subject) == \
        ("s001", "ab" * 32, "", SUBJECT)


def test_scan_layer_prims_and_schemas(tmp_path):
    path = write_scan_layer(tmp_path / "scan.usdc", _record(_scan("range"), "manual", subject=SUBJECT))
    stage = open_stage(path)
    root, prim = stage.GetPrimAtPath(paths.SUBJECT), stage.GetPrimAtPath(paths.SCAN)
    assert stage.GetDefaultPrim() == root and root.IsA(UsdGeom.Xform) and root.HasAPI("FaceStimSubjectAPI")
    assert prim.IsA(UsdGeom.Points) and prim.HasAPI("FaceStimScanAPI") and prim.HasAPI("FaceStimLandmarksAPI")
    points = UsdGeom.Points(prim)
    assert list(points.GetWidthsAttr().Get()) == [POINT_WIDTH_MM]
    assert points.GetWidthsInterpolation() == UsdGeom.Tokens.constant
    assert UsdGeom.Primvar(points.GetDisplayColorAttr()).GetInterpolation() == UsdGeom.Tokens.vertex
    grid = UsdGeom.PrimvarsAPI(prim).GetPrimvar(paths.GRID_INDEX_PRIMVAR)
    assert grid.GetInterpolation() == UsdGeom.Tokens.vertex and str(grid.GetTypeName()) == "int2[]"
    assert list(prim.GetAttribute("faceStim:landmarks:names").Get()) == sorted(LANDMARKS)
    xyz = np.asarray(points.GetPointsAttr().Get())
    expected = [xyz.min(axis=0) - POINT_WIDTH_MM / 2, xyz.max(axis=0) + POINT_WIDTH_MM / 2]
    np.testing.assert_allclose(np.asarray(points.GetExtentAttr().Get()), expected, rtol=1e-6)


def test_mesh_scan_is_an_unsubdivided_triangle_mesh(tmp_path):
    path = write_scan_layer(tmp_path / "scan.usdc", _record(_scan("mesh")))
    stage = open_stage(path)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(paths.SCAN))
    assert mesh and mesh.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none
    assert set(mesh.GetFaceVertexCountsAttr().Get()) == {3}
    assert not stage.GetPrimAtPath(paths.SUBJECT).HasAPI("FaceStimSubjectAPI")
    assert read_scan_layer(path).subject is None


def test_unknown_units_and_grey_scans_roundtrip(tmp_path):
    scan = _scan("points")
    scan.units, scan.declared_units, scan.has_color = "unknown", "unknown", False
    back = read_scan_layer(write_scan_layer(tmp_path / "scan.usdc", _record(scan, subject_id="s1"))).scan
    assert (back.units, back.declared_units, back.has_color) == ("unknown", "unknown", False)


def test_source_file_is_recorded_as_an_absolute_path(tmp_path, monkeypatch):
    (tmp_path / "raw.ply").write_bytes(b"ply")
    monkeypatch.chdir(tmp_path)
    scan = _scan("points")
    scan.source = Path("raw.ply")
    path = write_scan_layer(tmp_path / "scan.usdc", _record(scan, subject_id="s1"))
    (tmp_path / "raw.ply").unlink()  # provenance, not a dependency: still valid
    assert validation_errors(path) == []
    record = read_scan_layer(path)
    assert record.source_file == str((tmp_path / "raw.ply").resolve())
    assert record.scan.source == (tmp_path / "raw.ply").resolve()


@pytest.mark.parametrize("kind", ["points", "mesh"])
def test_scan_layer_is_byte_identical_when_written_twice(tmp_path, kind):
    record = _record(_scan(kind), "virtual", subject=SUBJECT)
    first = write_scan_layer(tmp_path / "a.usdc", record).read_bytes()
    second = write_scan_layer(tmp_path / "b.usdc", record).read_bytes()
    again = write_scan_layer(tmp_path / "a.usdc", record).read_bytes()
    assert first == second == again


def test_scan_layer_is_byte_identical_across_processes(tmp_path):
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_layers import _record, _scan, SUBJECT
        from pipeline.usd.scan_layer import write_scan_layer
        write_scan_layer(sys.argv[1], _record(_scan("range"), "virtual", subject=SUBJECT))
    """)
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "child.usdc")], check=True)
    here = write_scan_layer(tmp_path / "here.usdc", _record(_scan("range"), "virtual", subject=SUBJECT))
    assert (tmp_path / "child.usdc").read_bytes() == here.read_bytes()


@pytest.mark.parametrize("make, error, message", [
    (lambda: Landmarks(LANDMARKS, "guessed"), ValueError,
     "^landmark source 'guessed' is not one of manual, virtual, automatic$"),
    (lambda: Landmarks({"chin": np.array([0.0, np.nan, 0.0])}), ValueError,
     "^landmark 'chin' must be 3 finite numbers, got "),
    (lambda: Subject(height_cm=170), TypeError, "unexpected keyword argument 'height_cm'"),
    (lambda: Subject(sex="f"), ValueError, "^subject sex 'f' is not one of female, male, unknown$"),
])
def test_scan_records_check_landmarks_and_subjects(make, error, message):
    with pytest.raises(error, match=message):
        make()


@pytest.mark.parametrize("change, message", [
    (lambda s: s.points.__setitem__((0, 0), np.inf), "scan points hold 1 non-finite rows"),
    (lambda s: setattr(s, "colors", s.colors[:5]), r"scan colors must have shape \(60, 3\)"),
    (lambda s: setattr(s, "declared_units", "furlong"), "declared units 'furlong' not one of"),
])
def test_write_scan_layer_checks_inputs(tmp_path, change, message):
    scan = _scan("points")
    scan.source = tmp_path / "raw.ply"
    change(scan)
    with pytest.raises(InputError, match=message) as info:
        write_scan_layer(tmp_path / "out" / "scan.usdc", _record(scan, subject_id="s1"))
    assert str(info.value).startswith(f"{tmp_path / 'raw.ply'}: ") and "\n" not in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_read_scan_layer_rejects_other_layers(tmp_path):
    path = save_stage(_stage_with("Subject"), tmp_path / "empty.usdc")
    with pytest.raises(InputError, match=r"empty\.usdc: no /Subject/Scan prim with FaceStimScanAPI "
                                         r"\(not a scan layer\)"):
        read_scan_layer(path)
