"""Landmark files: MeshLab PickedPoints (``.pp``), JSON and CSV; the project's JSON writer.

Formats read (names may be canonical, ``ibug:N``, or a mix; see pipeline.geometry.landmarks):

``.pp``   ``<PickedPoints><point x="" y="" z="" name="" active="1"/>...`` (``active="0"`` skipped)
``.json`` ``{"landmarks": {name: [x, y, z]}, "source": "manual", "units": "mm"}`` (``source`` and
          ``units`` optional; the landmarks may also be a list of ``{"name", "x", "y", "z"}``),
          or a bare list of ``{"name", "x", "y", "z"}``
``.csv``  header ``name,x,y,z`` (any column order, extra columns ignored); optional comment lines
          ``# units mm`` and ``# source manual``

Positions are converted to mm when the units are known: the file's declaration (JSON ``units``,
CSV ``# units``) wins; the ``units`` argument applies to files that declare none (a warning when
the two differ); unknown units keep the raw numbers. ``source`` is one of LANDMARK_SOURCES; files that do not say are 'manual'.

A file may name one point twice (tools export both ``ibug:36`` and ``eye_outer_r``): identical
positions (within LANDMARK_DUPLICATE_TOLERANCE, in the file's units) are kept once; different
positions are an error naming both entries.
"""

from __future__ import annotations

import csv
import difflib
import io
import json
import logging
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.atomic import atomic_write_bytes
from pipeline.errors import LandmarkError
from pipeline.geometry.landmarks import CANONICAL_LANDMARKS, LANDMARK_SOURCES, REQUIRED_LANDMARKS, canonical_name
from pipeline.io._common import check_nonempty_file, check_units, resolve_units, to_mm
from pipeline.tolerances import LANDMARK_DUPLICATE_TOLERANCE

log = logging.getLogger(__name__)

LANDMARK_SUFFIXES = (".pp", ".json", ".csv")


@dataclass
class LandmarkSet:
    """Landmarks as read from a file.

    landmarks : canonical name -> (3,) float64, mm when ``units`` is 'mm', else raw file units
    source : 'manual', 'virtual' or 'automatic'
    units : 'mm' (converted) or 'unknown'; declared_units : what the file or caller declared
    """

    landmarks: dict[str, np.ndarray]
    source: str
    units: str
    declared_units: str
    path: Path
    notes: list[str] = field(default_factory=list)


@dataclass
class _Raw:
    """Entries as written in a file: (name, (x, y, z), where) plus the file's source / units, if any."""

    entries: list[tuple[str, object, str]] = field(default_factory=list)
    source: str | None = None
    units: str | None = None


# ---------------------------------------------------------------------------------------- formats


def _parse_pp(text: str, path: Path) -> _Raw:
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise LandmarkError(f"malformed XML: {exc}", path) from None
    if root.tag != "PickedPoints":
        raise LandmarkError(f"not a MeshLab PickedPoints file (root element is <{root.tag}>)", path)
    raw = _Raw()
    for i, point in enumerate(root.iter("point")):
        if point.get("active", "1").strip() == "0":
            continue
        name = point.get("name")
        if name is None:
            raise LandmarkError(f"<point> {i} has no 'name' attribute", path)
        missing = [a for a in "xyz" if point.get(a) is None]
        if missing:
            raise LandmarkError(f"landmark {name!r} lacks attribute {missing[0]!r}", path)
        raw.entries.append((name, [point.get(a) for a in "xyz"], f"<point> {i}"))
    return raw


def _parse_json(text: str, path: Path) -> _Raw:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise LandmarkError(f"malformed JSON: {exc}", path) from None
    raw = _Raw()
    if isinstance(doc, dict):
        if "landmarks" not in doc:
            raise LandmarkError("JSON object has no 'landmarks' key", path)
        raw.source = doc.get("source")
        raw.units = doc.get("units")
        doc = doc["landmarks"]
    if isinstance(doc, dict):
        raw.entries = [(str(name), value, f"landmark {name!r}") for name, value in doc.items()]
    elif isinstance(doc, list):
        for i, item in enumerate(doc):
            if not isinstance(item, dict) or "name" not in item:
                raise LandmarkError(f"landmark entry {i} must be an object with 'name', 'x', 'y', 'z'", path)
            raw.entries.append((str(item["name"]), item, f"entry {i}"))
    else:
        raise LandmarkError("JSON 'landmarks' must be an object {name: [x, y, z]} or a list", path)
    return raw


def _parse_csv(text: str, path: Path) -> _Raw:
    raw = _Raw()
    data_lines = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped.startswith("#"):
            words = stripped[1:].replace(":", " ").replace("=", " ").split()
            if len(words) == 2 and words[0].lower() in ("units", "source"):
                setattr(raw, words[0].lower(), words[1])
        elif stripped:
            data_lines.append((lineno, line))
    if not data_lines:
        raise LandmarkError("CSV has no header line 'name,x,y,z'", path)
    rows = list(csv.reader(io.StringIO("\n".join(line for _, line in data_lines))))
    header = [h.strip().lower() for h in rows[0]]
    missing = [c for c in ("name", "x", "y", "z") if c not in header]
    if missing:
        raise LandmarkError(f"malformed CSV: header {','.join(rows[0])!r} lacks column "
                            f"{missing[0]!r} (expected 'name,x,y,z')", path)
    cols = [header.index(c) for c in ("name", "x", "y", "z")]
    for (lineno, _), row in zip(data_lines[1:], rows[1:]):
        if len(row) != len(header):
            raise LandmarkError(f"malformed CSV: line {lineno} has {len(row)} fields, the header "
                                f"{len(header)}", path)
        raw.entries.append((row[cols[0]], [row[c] for c in cols[1:]], f"line {lineno}"))
    return raw


_PARSERS = {".pp": _parse_pp, ".json": _parse_json, ".csv": _parse_csv}


# ---------------------------------------------------------------------------------------- checks


def _position(value, name: str, where: str, path: Path) -> np.ndarray:
    """(3,) float64 from [x, y, z] or {"x", "y", "z"}; raises LandmarkError naming the landmark."""
    if isinstance(value, dict):
        if not all(k in value for k in "xyz"):
            raise LandmarkError(f"landmark {name!r} ({where}) needs 'x', 'y' and 'z'", path)
        value = [value[k] for k in "xyz"]
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise LandmarkError(f"landmark {name!r} ({where}) must have 3 coordinates, got {value!r}", path)
    try:
        xyz = np.array([float(v) for v in value], dtype=np.float64)
    except (TypeError, ValueError):
        raise LandmarkError(f"landmark {name!r} ({where}) has a non-numeric coordinate: {value!r}", path) from None
    if not np.isfinite(xyz).all():
        raise LandmarkError(f"landmark {name!r} has non-finite coordinates ({', '.join(f'{v:g}' for v in xyz)})",
                            path)
    return xyz


def _canonical(name: str, path: Path) -> str:
    """canonical_name, with a LandmarkError naming the unknown name, a suggestion and the vocabulary."""
    try:
        return canonical_name(name)
    except KeyError:
        close = difflib.get_close_matches(name.strip(), list(CANONICAL_LANDMARKS), n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise LandmarkError(
            f"unknown landmark {name.strip()!r} ({hint}names come from the canonical vocabulary "
            f"pipeline.geometry.landmarks.CANONICAL_LANDMARKS, e.g. 'eye_outer_r', or are 'ibug:0'..'ibug:67')",
            path,
        ) from None


def map_names(entries, path: Path) -> dict[str, np.ndarray]:
    """[(name as written, position, where)] -> {canonical name: (3,) float64, the file's units}.

    Two entries that map to the same canonical name (``ibug:36`` and ``eye_outer_r``, or one name
    written twice) are one landmark when their positions agree within LANDMARK_DUPLICATE_TOLERANCE
    per coordinate (raw numbers, before unit conversion); the first is kept. Otherwise a
    LandmarkError names both entries and both positions.
    """
    out: dict[str, np.ndarray] = {}
    spelled: dict[str, str] = {}
    for name, value, where in entries:
        name = str(name).strip()
        key = _canonical(name, path)
        xyz = _position(value, name, where, path)
        if key not in out:
            spelled[key] = name
            out[key] = xyz
        elif not np.all(np.abs(xyz - out[key]) <= LANDMARK_DUPLICATE_TOLERANCE):
            raise LandmarkError(f"landmark {key!r} given twice with different positions: "
                                f"{spelled[key]} {_coords(out[key])} and {name} {_coords(xyz)}", path)
    return out


def _coords(xyz: np.ndarray) -> str:
    """'(1, 2, 3.5)': each coordinate as its shortest round-trip decimal, whole numbers without '.0'."""
    return f"({', '.join(_num(v).removesuffix('.0') for v in xyz)})"


def _check_source(source, path: Path) -> str:
    if source is None:
        return "manual"
    if source not in LANDMARK_SOURCES:
        raise LandmarkError(f"unknown landmark source {source!r} (expected one of {', '.join(LANDMARK_SOURCES)})",
                            path)
    return str(source)


# ---------------------------------------------------------------------------------------- public


def read_landmark_file(path: str | os.PathLike, units: str | None = None) -> LandmarkSet:
    """Read a ``.pp``, ``.json`` or ``.csv`` landmark file (see the module doc) with its units.

    Raises LandmarkError for empty, malformed files, unknown names, a landmark given twice with
    different positions (see ``map_names``), non-finite coordinates. Does not check that required
    landmarks are present (see ``check_required``).
    """
    path = check_nonempty_file(path, error=LandmarkError)
    parser = _PARSERS.get(path.suffix.lower())
    if parser is None:
        raise LandmarkError(f"unsupported landmark file type {path.suffix!r} "
                            f"(expected {', '.join(LANDMARK_SUFFIXES)})", path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise LandmarkError("not a UTF-8 text file", path) from None
    raw = parser(text, path)
    if not raw.entries:
        raise LandmarkError("file holds no landmarks", path)
    landmarks = map_names(raw.entries, path)
    notes: list[str] = []
    declared = check_units(raw.units, path, what="units in landmark file", error=LandmarkError)
    used = resolve_units(units, declared, path, notes)
    landmarks = {k: to_mm(v[None], used)[0] for k, v in landmarks.items()}
    return LandmarkSet(landmarks, _check_source(raw.source, path), "mm" if used else "unknown",
                       used or "unknown", path, notes)


def read_landmarks(path: str | os.PathLike, units: str | None = None) -> tuple[dict[str, np.ndarray], str]:
    """Read a landmark file. Returns ({canonical name: (3,) float64 mm, or raw when the units are
    unknown}, source). Use ``read_landmark_file`` to learn which (its ``units``)."""
    result = read_landmark_file(path, units)
    return result.landmarks, result.source


def check_required(
    landmarks: dict[str, np.ndarray],
    path: str | os.PathLike | None = None,
    required: tuple[str, ...] = REQUIRED_LANDMARKS,
) -> None:
    """Raise LandmarkError naming the required landmarks (REQUIRED_LANDMARKS) that are missing."""
    missing = [name for name in required if name not in landmarks]
    if len(missing) == 1:
        raise LandmarkError(f"missing landmark {missing[0]!r} (required: {', '.join(required)})", path)
    if missing:
        raise LandmarkError(f"missing landmarks {', '.join(repr(m) for m in missing)} "
                            f"(required: {', '.join(required)})", path)


def write_landmarks_json(
    path: str | os.PathLike, landmarks: dict[str, np.ndarray], source: str, units: str = "mm"
) -> Path:
    """Write landmarks as the project's JSON atomically; sorted names, the same input gives the same bytes.

    landmarks : name (canonical or ibug:N) -> (3,) float, in ``units`` ('mm', other known units, or
    'unknown'). Raises LandmarkError for unknown names, a landmark given twice (``ibug:N`` and its
    canonical name) with different positions, or non-finite coordinates.
    """
    path = Path(path)
    source = _check_source(source, path)
    unit_name = check_units(units, path, error=LandmarkError) or "unknown"
    checked = map_names([(str(k), list(np.asarray(v, dtype=np.float64).reshape(-1)), f"landmark {k!r}")
                         for k, v in landmarks.items()], path)
    body = ",\n".join(f"    {json.dumps(name)}: [{', '.join(_num(c) for c in checked[name])}]"
                      for name in sorted(checked))
    text = (f'{{\n  "source": {json.dumps(source)},\n  "units": {json.dumps(unit_name)},\n'
            f'  "landmarks": {{\n{body}\n  }}\n}}\n')
    return atomic_write_bytes(path, text.encode("utf-8"))


def _num(x: float) -> str:
    """Shortest round-trip decimal; -0.0 written as 0.0 for stable bytes."""
    return repr(float(x) + 0.0)
