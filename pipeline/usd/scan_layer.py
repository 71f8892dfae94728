"""The scan layer: ``<project>/subjects/<id>/scan.usdc``, written by the scan stage.

Contents (paths from :mod:`pipeline.usd.paths`)::

    /Subject        Xform, defaultPrim; FaceStimSubjectAPI when subject metadata is given
    /Subject/Scan   UsdGeom.Mesh (scan.faces given; triangles, subdivisionScheme none) or
                    UsdGeom.Points (constant widths POINT_WIDTH_MM); points point3f[];
                    primvars:displayColor color3f[] vertex (linear Rec.709);
                    primvars:faceStim:gridIndex int2[] vertex (range images only); extent;
                    normals normal3f[] vertex when the file had them (zero vectors: unknown);
                    FaceStimScanAPI + FaceStimLandmarksAPI

Points are stored as float32, so a round trip is exact up to float32 rounding. The file is
written atomically as crate and validated; the same inputs give byte-identical files.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from pipeline.atomic import Staging
from pipeline.errors import InputError
from pipeline.geometry.mesh import UNITS_TO_MM, ScanData
from pipeline.provenance import Provenance
from pipeline.records import Landmarks, ScanRecord
from pipeline.usd import convert, paths
from pipeline.usd.layers import new_stage, open_stage, save_stage, set_default_prim
from pipeline.usd.plugin import LANDMARKS_API, SCAN_API
from pipeline.usd.subject_api import author_subject_api, read_subject_api, set_schema_attribute as _set

logger = logging.getLogger(__name__)

#: Display width of a point of a point-cloud scan (mm); only affects viewers.
POINT_WIDTH_MM = 0.5
#: Tokens allowed for faceStim:scan:declaredUnits (see schemas/schema.usda).
DECLARED_UNITS: tuple[str, ...] = (*UNITS_TO_MM, "unknown")
_SCAN = "faceStim:scan:"
_LM = "faceStim:landmarks:"


# --------------------------------------------------------------------------- checks


def _check_scan(scan: ScanData) -> int:
    """Check array shapes and values of ``scan``; returns the point count."""
    points = np.asarray(scan.points)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"scan points must have shape (n, 3) with n > 0, got {points.shape}")
    n = len(points)
    if not np.isfinite(points).all():
        raise ValueError(f"scan points hold {int((~np.isfinite(points)).any(axis=1).sum())} non-finite rows")
    if np.asarray(scan.colors).shape != (n, 3):
        raise ValueError(f"scan colors must have shape ({n}, 3), got {np.asarray(scan.colors).shape}")
    if scan.faces is not None:
        faces = np.asarray(scan.faces)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"scan faces must have shape (m, 3), got {faces.shape}")
        if faces.size and (faces.min() < 0 or faces.max() >= n):
            raise ValueError(f"scan faces index vertices {faces.min()}..{faces.max()}, but there are {n}")
    if scan.normals is not None and np.asarray(scan.normals).shape != (n, 3):
        raise ValueError(f"scan normals must have shape ({n}, 3), got {np.asarray(scan.normals).shape}")
    if scan.grid_index is not None and np.asarray(scan.grid_index).shape != (n, 2):
        raise ValueError(f"scan grid_index must have shape ({n}, 2), got {np.asarray(scan.grid_index).shape}")
    if scan.declared_units not in DECLARED_UNITS:
        raise ValueError(f"declared units {scan.declared_units!r} not one of {DECLARED_UNITS}")
    return n


# --------------------------------------------------------------------------- writing


def _source_string(source) -> str:
    """Absolute path of an existing source file, else the source as given ('' for none)."""
    if source is None:
        return ""
    text = os.fspath(source)
    if text in ("", "."):
        return ""
    path = Path(text)
    return str(path.resolve()) if path.is_file() else text


def _define_geometry(stage: Usd.Stage, scan: ScanData) -> UsdGeom.PointBased:
    """Define /Subject/Scan as a Mesh (faces given) or Points, with points and extent."""
    points = np.asarray(scan.points, dtype=np.float32)
    lo, hi = points.min(axis=0).astype(np.float64), points.max(axis=0).astype(np.float64)
    if scan.faces is not None:
        geom = UsdGeom.Mesh.Define(stage, paths.SCAN)
        faces = np.asarray(scan.faces)
        geom.CreateFaceVertexCountsAttr(convert.int_array(np.full(len(faces), 3)))
        geom.CreateFaceVertexIndicesAttr(convert.int_array(faces.reshape(-1)))
        geom.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    else:
        geom = UsdGeom.Points.Define(stage, paths.SCAN)
        geom.CreateWidthsAttr(convert.float_array([POINT_WIDTH_MM]))
        geom.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        lo, hi = lo - POINT_WIDTH_MM / 2, hi + POINT_WIDTH_MM / 2
    geom.CreatePointsAttr(convert.vec3f_array(points))
    geom.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*lo), Gf.Vec3f(*hi)]))
    if scan.normals is not None:
        # unknown (NaN) normals are stored as zero vectors, which USD readers ignore
        normals = np.nan_to_num(np.asarray(scan.normals, np.float64), nan=0.0)
        geom.CreateNormalsAttr(convert.vec3f_array(normals))
        geom.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    return geom


def _author_primvars(geom: UsdGeom.PointBased, scan: ScanData) -> None:
    """displayColor (linear RGB, vertex) and, for range images, the sensor grid index."""
    geom.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(convert.vec3f_array(scan.colors))
    if scan.grid_index is not None:
        primvar = UsdGeom.PrimvarsAPI(geom).CreatePrimvar(
            paths.GRID_INDEX_PRIMVAR, Sdf.ValueTypeNames.Int2Array, UsdGeom.Tokens.vertex)
        primvar.Set(convert.vec2i_array(scan.grid_index))


def _author_scan_api(prim: Usd.Prim, scan: ScanData, subject_id: str, source_sha256: str) -> None:
    """Apply and fill FaceStimScanAPI."""
    prim.ApplyAPI(SCAN_API)
    rows, cols = scan.grid_shape if scan.grid_shape is not None else (0, 0)
    _set(prim, _SCAN + "subjectId", subject_id)
    _set(prim, _SCAN + "device", scan.device or "")
    _set(prim, _SCAN + "declaredUnits", scan.declared_units)
    _set(prim, _SCAN + "notes", Vt.StringArray([str(n) for n in scan.notes]))
    _set(prim, _SCAN + "sourceFile", _source_string(scan.source))
    _set(prim, _SCAN + "sourceSha256", source_sha256)
    _set(prim, _SCAN + "hasColor", bool(scan.has_color))
    _set(prim, _SCAN + "gridSize", Gf.Vec2i(int(rows), int(cols)))


def _author_landmarks_api(prim: Usd.Prim, landmarks: Landmarks) -> None:
    """Apply and fill FaceStimLandmarksAPI (names sorted)."""
    prim.ApplyAPI(LANDMARKS_API)
    _set(prim, _LM + "names", convert.token_array(landmarks.names))
    _set(prim, _LM + "positions", convert.vec3f_array(landmarks.array()))
    _set(prim, _LM + "source", landmarks.source)


def build_scan_stage(record: ScanRecord, path: str | os.PathLike | None = None) -> Usd.Stage:
    """The scan layer as an unsaved in-memory stage (see :func:`write_scan_layer`)."""
    _check_scan(record.scan)
    stage = new_stage(path)
    root = UsdGeom.Xform.Define(stage, paths.SUBJECT).GetPrim()
    set_default_prim(stage, root)
    if record.subject is not None:
        author_subject_api(root, record.subject)
    geom = _define_geometry(stage, record.scan)
    _author_primvars(geom, record.scan)
    _author_scan_api(geom.GetPrim(), record.scan, record.subject_id, record.source_sha256)
    _author_landmarks_api(geom.GetPrim(), record.landmarks)
    return stage


def write_scan_layer(path: str | os.PathLike, record: ScanRecord, provenance: Provenance | None = None,
                     staging: Staging | None = None) -> Path:
    """Write and validate the scan layer; returns ``path``.

    record.scan : points (n, 3) float64 mm (raw units if declared_units is 'unknown'),
    colors (n, 3) linear RGB, faces (m, 3) int or None, grid_index (n, 2) int or None;
    record.landmarks : same frame and units as the points.

    ``path`` should end in .usdc (crate; .usda works but is large and slow). The file is
    validated before it is moved into place (or staged, with ``staging``), so nothing invalid
    is ever left at ``path``. Raises ValueError on bad arrays, ValidationError if the layer does
    not validate, WriteError when it cannot be written.
    """
    try:
        stage = build_scan_stage(record, path)
    except ValueError as exc:
        raise InputError(str(exc), record.scan.source) from None
    return save_stage(stage, path, validate=True, provenance=provenance, staging=staging)


# --------------------------------------------------------------------------- reading


def _get(prim: Usd.Prim, name: str):
    return prim.GetAttribute(name).Get()


def _read_geometry(prim: Usd.Prim) -> tuple[np.ndarray, np.ndarray | None]:
    """(points (n, 3) float64, faces (m, 3) int64 or None) of the scan prim."""
    geom = UsdGeom.PointBased(prim)
    points = convert.to_numpy(geom.GetPointsAttr().Get()).astype(np.float64)
    if not prim.IsA(UsdGeom.Mesh):
        return points, None
    mesh = UsdGeom.Mesh(prim)
    counts = convert.to_numpy(mesh.GetFaceVertexCountsAttr().Get())
    if counts.size and not (counts == 3).all():
        raise ValueError(f"{prim.GetPath()}: scan mesh has non-triangle faces")
    faces = convert.to_numpy(mesh.GetFaceVertexIndicesAttr().Get()).astype(np.int64).reshape(-1, 3)
    return points, faces


def read_scan_layer(path: str | os.PathLike) -> ScanRecord:
    """Read a scan layer written by :func:`write_scan_layer` (points float64 from float32
    storage; colours (n, 3) float32; grid_index (n, 2) int32). InputError (one line, naming
    the file) when it cannot be opened or is not a scan layer."""
    stage = open_stage(path)
    prim = stage.GetPrimAtPath(paths.SCAN)
    if not prim or not prim.HasAPI(SCAN_API):
        raise InputError(f"no {paths.SCAN} prim with {SCAN_API} (not a scan layer)", path)
    try:
        points, faces = _read_geometry(prim)
    except ValueError as exc:
        raise InputError(str(exc), path) from None
    primvars = UsdGeom.PrimvarsAPI(prim)
    colors = convert.to_numpy(UsdGeom.Gprim(prim).GetDisplayColorAttr().Get()).astype(np.float32)
    grid_pv = primvars.GetPrimvar(paths.GRID_INDEX_PRIMVAR)
    grid_index = convert.to_numpy(grid_pv.Get()).astype(np.int32) if grid_pv and grid_pv.HasValue() else None
    normals_attr = UsdGeom.PointBased(prim).GetNormalsAttr()
    normals = None
    if normals_attr.HasAuthoredValue():
        normals = convert.to_numpy(normals_attr.Get()).astype(np.float64).reshape(-1, 3)
        normals[~(np.abs(normals) > 0).any(axis=1)] = np.nan  # zero vectors: unknown
    rows, cols = _get(prim, _SCAN + "gridSize")
    declared = str(_get(prim, _SCAN + "declaredUnits"))
    source_file = str(_get(prim, _SCAN + "sourceFile"))
    scan = ScanData(
        points=points,
        colors=colors,
        has_color=bool(_get(prim, _SCAN + "hasColor")),
        source=Path(source_file),
        faces=faces,
        grid_index=grid_index,
        grid_shape=(int(rows), int(cols)) if (rows, cols) != (0, 0) else None,
        units="unknown" if declared == "unknown" else "mm",
        declared_units=declared,
        device=str(_get(prim, _SCAN + "device")),
        notes=[str(n) for n in _get(prim, _SCAN + "notes")],
        normals=normals,
    )
    names = [str(n) for n in _get(prim, _LM + "names")]
    positions = convert.to_numpy(_get(prim, _LM + "positions")).astype(np.float64).reshape(-1, 3)
    try:
        landmarks = Landmarks({name: positions[i] for i, name in enumerate(names)}, str(_get(prim, _LM + "source")))
    except ValueError as exc:
        raise InputError(str(exc), path) from None
    return ScanRecord(subject_id=str(_get(prim, _SCAN + "subjectId")), scan=scan, landmarks=landmarks,
                      subject=read_subject_api(stage.GetPrimAtPath(paths.SUBJECT)),
                      source_sha256=str(_get(prim, _SCAN + "sourceSha256")), source_file=source_file)
