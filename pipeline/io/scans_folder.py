"""A scans folder: scan files, each beside a landmark file of the same stem.

Scan files: ``.ply``, ``.obj``, ``.xyz``, ``.xyzrgb``, ``.txt`` and ``<stem>.intrinsics.json`` (a
range image; its depth and colour images are named inside it). Landmark files: ``.pp``,
``.json`` (other than ``*.intrinsics.json``), ``.csv``. The subject id is the stem
(``s01.ply`` + ``s01.pp`` -> ``s01``; ``s01.intrinsics.json`` -> ``s01``). Everything else
(``*.truth.npz`` ground truth, ``.mtl``, images, hidden files) is ignored. Extensions match
case-insensitively; stems are compared exactly. Only the folder itself is searched, not subfolders.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import InputError, LandmarkError, ScanError
from pipeline.io.depth import INTRINSICS_SUFFIX
from pipeline.io.landmark_files import LANDMARK_SUFFIXES

log = logging.getLogger(__name__)

SCAN_SUFFIXES = (".ply", ".obj", ".xyz", ".xyzrgb", ".txt")


@dataclass(frozen=True)
class ScanEntry:
    """One subject of a scans folder: its id (the file stem), scan file and landmark file."""

    subject_id: str
    scan_path: Path
    landmark_path: Path


def classify(path: Path) -> tuple[str, str] | None:
    """('scan' | 'landmarks', stem) for a file a scans folder uses, None for one it ignores."""
    name = path.name
    lower = name.lower()
    if name.startswith("."):
        return None
    if lower.endswith(INTRINSICS_SUFFIX):
        stem = name[: -len(INTRINSICS_SUFFIX)]
        return ("scan", stem) if stem else None
    suffix = path.suffix.lower()
    if suffix in SCAN_SUFFIXES:
        return "scan", path.stem
    if suffix in LANDMARK_SUFFIXES:
        return "landmarks", path.stem
    return None


#: Folder-level files that are neither scans nor landmarks (subject metadata, cohort settings).
SUBJECTS_CSV = "subjects.csv"
COHORT_JSON = "cohort.json"
SIDECAR_FILES = frozenset({SUBJECTS_CSV, COHORT_JSON})


def find_scans(folder: str | os.PathLike) -> list[ScanEntry]:
    """List the scans of a folder, sorted by subject id (plain string order).

    Raises InputError when the folder is missing, ScanError when it holds no scan or two scans
    share a stem, LandmarkError when a scan has no landmark file or two landmark files share a stem.
    A landmark-type file without a scan (e.g. the cohort's subjects.csv, cohort.json) is ignored.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("scans folder not found" if not folder.exists() else "not a folder", folder)
    scans: dict[str, Path] = {}
    marks: dict[str, Path] = {}
    for path in sorted(p for p in folder.iterdir() if p.is_file()):
        kind = classify(path)
        if kind is None:
            continue
        role, stem = kind
        table = scans if role == "scan" else marks
        if stem in table:
            error = ScanError if role == "scan" else LandmarkError
            what = "scan files" if role == "scan" else "landmark files"
            raise error(f"two {what} for subject {stem!r}: {table[stem].name} and {path.name}", path)
        table[stem] = path
    if not scans:
        raise ScanError(f"no scan files ({', '.join(SCAN_SUFFIXES)} or *{INTRINSICS_SUFFIX}) in the folder", folder)
    entries = []
    for stem in sorted(scans):
        if stem not in marks:
            expected = ", ".join(stem + s for s in LANDMARK_SUFFIXES)
            raise LandmarkError(f"scan has no landmark file (expected one of {expected})", scans[stem])
        entries.append(ScanEntry(stem, scans[stem], marks[stem]))
    for stem in sorted(set(marks) - set(scans)):
        if marks[stem].name not in SIDECAR_FILES:
            log.info("%s: no scan of the same stem; ignored", marks[stem])
    return entries
