"""Scan stage: import a real (or virtual) scan with its landmarks into ``subjects/<id>/scan.usdc``.

Reads any supported scan file (PLY, OBJ + texture, XYZRGB text, depth + colour images with
intrinsics) and its landmark file, checks the landmarks (required names present, each on the scan
surface), and authors one layer: /Subject (FaceStimSubjectAPI when metadata is known) and
/Subject/Scan (points or mesh, displayColor, FaceStimScanAPI, FaceStimLandmarksAPI).
Scans with unknown units are accepted and flagged (``declaredUnits = unknown``).
"""

from __future__ import annotations

import csv
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.atomic import Staging
from pipeline.config import option
from pipeline.errors import InputError, LandmarkError
from pipeline.geometry.landmarks import REQUIRED_LANDMARKS
from pipeline.geometry.mesh import ScanData
from pipeline.io.scans_folder import SUBJECTS_CSV, ScanEntry, find_scans
from pipeline.project import SCAN_LAYER, Project
from pipeline.provenance import Provenance, digest, file_sha256, plain, recorded_inputs
from pipeline.records import Landmarks, ScanRecord, Subject
from pipeline.stages import Progress, StageReport, Timer, is_up_to_date, tick
from pipeline.tolerances import LANDMARK_SURFACE_LIMIT_FACE_FRACTION, LANDMARK_SURFACE_LIMIT_MM
from pipeline.usd.layers import read_layer_data
from pipeline.usd.scan_layer import write_scan_layer

log = logging.getLogger(__name__)

NAME = "scan"
Units = Literal["mm", "cm", "dm", "m", "in"]


@dataclass(frozen=True)
class Config:
    """How scan files are read."""

    units: Units | None = option(None, "units of scan and landmark files that do not declare them "
                                       "(none: unknown, resolved by normalisation)")


def face_width(landmarks: dict[str, np.ndarray]) -> float:
    """Face width estimate, in scan units: contour-to-contour at eye height when annotated, else
    1.5 x the outer-canthal distance (a typical adult ratio, ~140 / 95 mm)."""
    if "contour_eye_r" in landmarks and "contour_eye_l" in landmarks:
        return float(np.linalg.norm(landmarks["contour_eye_l"] - landmarks["contour_eye_r"]))
    return 1.5 * float(np.linalg.norm(landmarks["eye_outer_l"] - landmarks["eye_outer_r"]))


def scan_surface(scan: ScanData) -> tuple[np.ndarray, np.ndarray | None]:
    """(vertices, triangles or None) of the scan surface: its mesh, its triangulated range grid,
    or, for an unstructured cloud, the points alone."""
    from pipeline.geometry.surface import triangulate_grid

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
    from pipeline.geometry.surface import distance_to_surface  # Embree: only when a scan is imported

    names = sorted(landmarks)
    vertices, faces = scan_surface(scan)
    dist = distance_to_surface(np.array([landmarks[n] for n in names]), vertices, faces)
    worst = int(np.argmax(dist))
    if dist[worst] > limit:
        raise LandmarkError(f"landmark {names[worst]!r} is {dist[worst]:.1f} {unit} from the scan surface "
                            f"(limit {rule})", path)


def read_subjects_csv(folder: Path) -> dict[str, Subject]:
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
                out[row["subject_id"]] = Subject(
                    sex=row.get("sex") or "unknown",
                    age_years=float(row.get("age_years") or -1),
                    ethnicity=row.get("ethnicity") or "",
                    seed=int(row.get("seed") or -1),
                    generator=row.get("generator") or "",
                )
            except ValueError as exc:
                raise InputError(f"line {lineno}: {exc}", path) from None
    return out


def import_scan(entry: ScanEntry, config: Config = Config(), subject: Subject | None = None) -> ScanRecord:
    """Read and check one scan and its landmarks (nothing written)."""
    from pipeline.io import read_scan
    from pipeline.io.landmark_files import read_landmarks

    scan = read_scan(entry.scan_path, units=config.units)
    # landmark files that do not state their units share the scan file's
    landmark_units = config.units or (None if scan.declared_units == "unknown" else scan.declared_units)
    points, source = read_landmarks(entry.landmark_path, units=landmark_units)
    check_landmarks(points, scan, entry.landmark_path)
    return ScanRecord(entry.subject_id, scan, Landmarks(points, source), subject,
                      source_sha256=file_sha256(entry.scan_path))


def _sidecar_name(path: Path, scans: Path) -> str:
    """A side file as recorded: relative to the scans folder when inside it, else absolute."""
    try:
        relative = os.path.relpath(path, scans)
    except ValueError:  # another drive
        return str(Path(path).resolve())
    return str(Path(path).resolve()) if relative.startswith("..") else Path(relative).as_posix()


def _inputs(entry: ScanEntry, subject: Subject | None, sidecars, scans: Path) -> dict[str, str] | None:
    """Provenance inputs of one subject: the scan, landmark and side files and its subjects.csv
    row. None when a side file recorded earlier is gone (the layer must be rebuilt)."""
    inputs = {f"scan:{entry.scan_path.name}": file_sha256(entry.scan_path),
              f"landmarks:{entry.landmark_path.name}": file_sha256(entry.landmark_path),
              f"{SUBJECTS_CSV}:{entry.subject_id}": digest(plain(subject)) if subject else "none"}
    for name in sidecars:
        path = scans / name
        if not path.is_file():
            return None
        inputs[f"sidecar:{name}"] = file_sha256(path)
    return inputs


def run(project: Project, config: Config = Config(), subjects=None, *, force: bool = False,
        progress: Progress = None) -> StageReport:
    """Import every scan of ``project.scans`` (or the given subject ids) into
    ``subjects/<id>/scan.usdc``. Unchanged scans are skipped. Layers land together: a bad file
    leaves the project as it was."""
    report = StageReport(NAME)
    if project.scans is None:
        raise InputError("the scan stage needs a scans folder (facestim scan SCANS --project DIR)")
    with Timer(report):
        entries = find_scans(project.scans)
        if subjects is not None:
            wanted = set(s.strip() for s in subjects.split(",")) if isinstance(subjects, str) else set(subjects)
            unknown = sorted(wanted - {e.subject_id for e in entries})
            if unknown:
                raise InputError(f"no scan for subject {unknown[0]!r}", project.scans)
            entries = [e for e in entries if e.subject_id in wanted]
        else:
            gone = sorted(set(project.subject_ids(SCAN_LAYER)) - {e.subject_id for e in entries})
            if gone:
                log.warning("%s: %d subject(s) of the project have no scan in %s and are kept (delete their "
                            "folders to drop them from the model): %s", project.subjects_dir, len(gone),
                            project.scans, ", ".join(gone[:10]) + (", ..." if len(gone) > 10 else ""))
        meta = read_subjects_csv(project.scans)
        project.root.mkdir(parents=True, exist_ok=True)
        project.remove_stale_temps()
        with Staging() as batch:
            for entry in entries:
                subject = meta.get(entry.subject_id)
                target = project.scan_layer(entry.subject_id)
                # side files (an OBJ's texture, ...) are known once the scan was read: take the
                # ones the layer recorded, so checking an unchanged scan reads no scan file
                data = read_layer_data(target) if not force else None
                sidecars = [k.split(":", 1)[1] for k in recorded_inputs(data) if k.startswith("sidecar:")]
                inputs = _inputs(entry, subject, sidecars, project.scans)
                if inputs is not None and is_up_to_date(target, Provenance(NAME, config, inputs), force, data):
                    report.up_to_date.append(entry.subject_id)
                else:
                    record = import_scan(entry, config, subject)
                    sidecars = [_sidecar_name(p, project.scans) for p in record.scan.source_files]
                    inputs = _inputs(entry, subject, sidecars, project.scans)
                    write_scan_layer(target, record, Provenance(NAME, config, inputs), staging=batch)
                    report.written.append(entry.subject_id)
                tick(progress, entry.subject_id)
    return report

