"""Scan stage: import a real (or virtual) scan with its landmarks into ``subjects/<id>/scan.usdc``.

Reads any supported scan file (PLY, OBJ + texture, XYZRGB text, depth + colour images with
intrinsics) and its landmark file, checks the landmarks (required names present, each on the scan
surface), and authors one layer: /Subject (FaceStimSubjectAPI when metadata is known) and
/Subject/Scan (points or mesh, displayColor, FaceStimScanAPI, FaceStimLandmarksAPI).
Scans with unknown units are accepted and flagged (``declaredUnits = unknown``).
"""

from __future__ import annotations

import csv
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from pipeline.assets.anny import sha256_of
from pipeline.errors import InputError, LandmarkError
from pipeline.geometry.landmarks import REQUIRED_LANDMARKS
from pipeline.geometry.mesh import ScanData
from pipeline.geometry.surface import distance_to_surface, triangulate_grid
from pipeline.io import read_scan
from pipeline.io.landmark_files import read_landmarks
from pipeline.io.scans_folder import SUBJECTS_CSV, ScanEntry, find_scans
from pipeline.tolerances import LANDMARK_SURFACE_LIMIT_FACE_FRACTION, LANDMARK_SURFACE_LIMIT_MM
from pipeline.usd.scan_layer import write_scan_layer

LAYER_NAME = "scan.usdc"


@dataclass(frozen=True)
class Config:
    """units : declared units for files that do not state them (None = unknown)."""

    units: str | None = None


def face_width(landmarks: dict[str, np.ndarray]) -> float:
    """Face width estimate, in scan units: contour-to-contour at eye height when annotated, else
    1.5 x the outer-canthal distance (a typical adult ratio, ~140 / 95 mm)."""
    if "contour_eye_r" in landmarks and "contour_eye_l" in landmarks:
        return float(np.linalg.norm(landmarks["contour_eye_l"] - landmarks["contour_eye_r"]))
    return 1.5 * float(np.linalg.norm(landmarks["eye_outer_l"] - landmarks["eye_outer_r"]))


def scan_surface(scan: ScanData) -> tuple[np.ndarray, np.ndarray | None]:
    """(vertices, triangles or None) of the scan surface: its mesh, its triangulated range grid,
    or, for an unstructured cloud, the points alone."""
    if scan.faces is not None:
        return scan.points, scan.faces
    if scan.grid_index is not None and scan.grid_shape is not None:
        return scan.points, triangulate_grid(scan.grid_index, scan.grid_shape, scan.points)
    return scan.points, None


def check_landmarks(landmarks: dict[str, np.ndarray], scan: ScanData, path: Path) -> None:
    """Required names present and every landmark near the scan surface, else LandmarkError."""
    missing = [n for n in REQUIRED_LANDMARKS if n not in landmarks]
    if missing:
        raise LandmarkError(f"missing landmark {missing[0]!r} (required: {', '.join(REQUIRED_LANDMARKS)})", path)
    if scan.units == "unknown":
        limit, unit = LANDMARK_SURFACE_LIMIT_FACE_FRACTION * face_width(landmarks), "scan units"
        rule = f"{LANDMARK_SURFACE_LIMIT_FACE_FRACTION:.0%} of the face width"
    else:
        limit, unit, rule = LANDMARK_SURFACE_LIMIT_MM, "mm", f"{LANDMARK_SURFACE_LIMIT_MM:g} mm"
    names = sorted(landmarks)
    vertices, faces = scan_surface(scan)
    dist = distance_to_surface(np.array([landmarks[n] for n in names]), vertices, faces)
    worst = int(np.argmax(dist))
    if dist[worst] > limit:
        raise LandmarkError(f"landmark {names[worst]!r} is {dist[worst]:.1f} {unit} from the scan surface "
                            f"(limit {rule})", path)


def read_subjects_csv(folder: Path) -> dict[str, dict]:
    """Optional subject metadata (``subjects.csv``: subject_id, sex, age_years, ethnicity, seed, generator)."""
    path = folder / SUBJECTS_CSV
    if not path.exists():
        return {}
    out = {}
    with open(path, newline="") as handle:
        for lineno, row in enumerate(csv.DictReader(handle), start=2):
            if "subject_id" not in row:
                raise InputError("has no subject_id column", path)
            try:
                out[row["subject_id"]] = {
                    "sex": row.get("sex") or "unknown",
                    "age_years": float(row.get("age_years") or -1),
                    "ethnicity": row.get("ethnicity") or "",
                    "seed": int(row.get("seed") or -1),
                    "generator": row.get("generator") or "",
                }
            except ValueError as exc:
                raise InputError(f"line {lineno}: {exc}", path) from None
    return out


def run(entry: ScanEntry, project: str | os.PathLike, config: Config = Config(),
        subject: dict | None = None) -> Path:
    """Import one scan; returns the written layer path (``<project>/subjects/<id>/scan.usdc``)."""
    scan = read_scan(entry.scan_path, units=config.units)
    # landmark files that do not state their units share the scan file's
    landmark_units = config.units or (None if scan.declared_units == "unknown" else scan.declared_units)
    landmarks, source = read_landmarks(entry.landmark_path, units=landmark_units)
    check_landmarks(landmarks, scan, entry.landmark_path)
    out = Path(project) / "subjects" / entry.subject_id / LAYER_NAME
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        # validated before it is moved into place: nothing invalid ever appears at ``out``
        return write_scan_layer(out, scan, landmarks, source, entry.subject_id, subject=subject,
                                source_sha256=sha256_of(entry.scan_path))
    except BaseException:
        if not any(out.parent.iterdir()):
            out.parent.rmdir()
        raise


def run_folder(scans: str | os.PathLike, project: str | os.PathLike, config: Config = Config(),
               progress: Callable[[str], None] | None = None) -> list[Path]:
    """Import every scan of a scans folder; returns the layer paths.

    Layers are written into a staging folder inside the project and moved into place only when
    every scan has imported, so a bad file leaves the project as it was.
    """
    scans, project = Path(scans), Path(project)
    entries = find_scans(scans)
    meta = read_subjects_csv(scans)
    project.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".scan-staging-", dir=project))
    try:
        for entry in entries:
            run(entry, staging, config, meta.get(entry.subject_id))
            if progress:
                progress(entry.subject_id)
        written = []
        for entry in entries:
            target = project / "subjects" / entry.subject_id
            target.mkdir(parents=True, exist_ok=True)
            os.replace(staging / "subjects" / entry.subject_id / LAYER_NAME, target / LAYER_NAME)
            written.append(target / LAYER_NAME)
        return written
    finally:
        shutil.rmtree(staging, ignore_errors=True)
