"""Helpers shared by the scan and landmark readers: units, finiteness checks, colour.

Private to ``pipeline.io``; the readers' public functions are in the format modules.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from pipeline.errors import InputError, ScanError
from pipeline.geometry.mesh import UNITS_TO_MM, ScanData, srgb_to_linear
from pipeline.tolerances import DEFAULT_GREY_ALBEDO

log = logging.getLogger("pipeline.io")

#: Spellings accepted for "the units are not known".
UNKNOWN_UNITS = ("unknown", "none", "")
#: Long spellings accepted for the unit names of UNITS_TO_MM.
UNIT_ALIASES = {
    "millimeter": "mm", "millimeters": "mm", "millimetre": "mm", "millimetres": "mm",
    "centimeter": "cm", "centimeters": "cm", "centimetre": "cm", "centimetres": "cm",
    "decimeter": "dm", "decimeters": "dm", "decimetre": "dm", "decimetres": "dm",
    "meter": "m", "meters": "m", "metre": "m", "metres": "m",
    "inch": "in", "inches": "in",
}


def check_units(
    units: str | None,
    path: str | os.PathLike | None = None,
    what: str = "units",
    error: type[InputError] = InputError,
) -> str | None:
    """Normalise a unit name: 'mm', 'cm', 'dm', 'm', 'in' (case-insensitive; long spellings such as
    'millimetres' accepted) or None for unknown ('unknown', 'none', '').

    Raises ``error`` (InputError by default) naming the bad value.
    """
    if units is None:
        return None
    u = str(units).strip().lower()
    u = UNIT_ALIASES.get(u, u)
    if u in UNKNOWN_UNITS:
        return None
    if u not in UNITS_TO_MM:
        raise error(f"unknown {what} {units!r} (expected one of {', '.join(UNITS_TO_MM)})", path)
    return u


def resolve_units(
    requested: str | None, declared: str | None, path: str | os.PathLike, notes: list[str] | None = None
) -> str | None:
    """Pick the units of a file's coordinates from the caller's ``requested`` and the file's ``declared``.

    Both are unit names or None. ``requested`` means "the units of files that do not declare
    theirs" (the CLI's ``--units``), so the file's declaration wins; when the two disagree a warning
    is logged and a note appended. Returns the normalised name, or None for unknown.
    """
    requested = check_units(requested, path)
    if declared is None:
        return requested
    if requested is not None and requested != declared:
        msg = f"file declares units {declared!r}; using them, not the requested {requested!r}"
        log.warning("%s: %s", os.fspath(path), msg)
        if notes is not None:
            notes.append(msg)
    return declared


def to_mm(points: np.ndarray, units: str | None) -> np.ndarray:
    """Scale points to mm. points : (n, 3) any float -> (n, 3) float64 (raw when ``units`` is None)."""
    points = np.asarray(points, dtype=np.float64)
    if units is None:
        return points
    scale = UNITS_TO_MM[units]
    return points * scale if scale != 1.0 else points


def check_finite_points(points: np.ndarray, path: str | os.PathLike, what: str = "points") -> None:
    """Raise ScanError when any row of ``points`` (n, k) holds NaN or inf, naming count and first index."""
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        count = int(bad.sum())
        first = int(np.flatnonzero(bad)[0])
        noun = what if count != 1 else what.rstrip("s")
        verb = "have" if count != 1 else "has"
        raise ScanError(f"{count} {noun} {verb} non-finite coordinates (first at index {first})", path)


def check_nonempty_file(path: str | os.PathLike, error: type[InputError] = ScanError) -> Path:
    """Raise ``error`` when ``path`` is missing, not a file or empty; return it as a Path."""
    p = Path(path)
    if not p.exists():
        raise error("file not found", p)
    if not p.is_file():
        raise error("not a file", p)
    if p.stat().st_size == 0:
        raise error("empty file", p)
    return p


def is_number(word: str) -> bool:
    """True when ``float(word)`` accepts the text (so 'nan', 'inf' and '1e3' count as numbers)."""
    try:
        float(word)
    except ValueError:
        return False
    return True


def colors_from_encoded(values: np.ndarray, path: str | os.PathLike, scale: float | None = None) -> np.ndarray:
    """Decode sRGB-encoded colour to linear float32.

    values : (n, 3) numbers, 0-255 integers or 0-1 floats. ``scale`` is the encoded maximum (255 for
    uchar, 65535 for ushort, 1 for float); None detects it: any value > 1 means 0-255.
    Returns (n, 3) float32 linear in [0, 1]. Raises ScanError on non-finite or out-of-range values.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return np.zeros((0, 3), np.float32)
    if not np.isfinite(v).all():
        bad = ~np.isfinite(v).all(axis=1)
        raise ScanError(
            f"{int(bad.sum())} colours are non-finite (first at index {int(np.flatnonzero(bad)[0])})", path
        )
    if scale is None:
        scale = 255.0 if v.max() > 1.0 else 1.0
    lo, hi = float(v.min()), float(v.max())
    if lo < 0.0 or hi > scale:
        raise ScanError(f"colour values span {lo:g}..{hi:g}, outside 0..{scale:g}", path)
    return srgb_to_linear(v / scale).astype(np.float32)


def grey_colors(n: int) -> np.ndarray:
    """(n, 3) float32 linear grey albedo (tolerances.DEFAULT_GREY_ALBEDO)."""
    return np.full((n, 3), DEFAULT_GREY_ALBEDO, dtype=np.float32)


def no_color_fallback(n: int, path: str | os.PathLike, notes: list[str]) -> np.ndarray:
    """Grey albedo for a scan without colour: logs a warning and appends a note. Returns (n, 3) float32."""
    msg = f"scan has no colour; using grey albedo {DEFAULT_GREY_ALBEDO:g} (linear)"
    log.warning("%s: %s", os.fspath(path), msg)
    notes.append(msg)
    return grey_colors(n)


def make_scan(
    path: str | os.PathLike,
    raw_points: np.ndarray,
    colors: np.ndarray | None,
    units: str | None,
    notes: list[str],
    faces: np.ndarray | None = None,
    grid_index: np.ndarray | None = None,
    grid_shape: tuple[int, int] | None = None,
    device: str = "",
) -> ScanData:
    """Check and assemble a ScanData.

    raw_points : (n, 3) in the file's units; colors : (n, 3) float32 linear or None (grey + warning);
    units : normalised unit name or None (points kept raw, units 'unknown').
    Raises ScanError for an empty or non-finite point set.
    """
    raw_points = np.asarray(raw_points, dtype=np.float64).reshape(-1, 3)
    if len(raw_points) == 0:
        raise ScanError("scan holds no points", path)
    check_finite_points(raw_points, path)
    has_color = colors is not None
    if colors is None:
        colors = no_color_fallback(len(raw_points), path, notes)
    return ScanData(
        points=to_mm(raw_points, units),
        colors=np.ascontiguousarray(colors, dtype=np.float32),
        has_color=has_color,
        source=Path(path),
        faces=None if faces is None else np.ascontiguousarray(faces, dtype=np.int64),
        grid_index=None if grid_index is None else np.ascontiguousarray(grid_index, dtype=np.int32),
        grid_shape=None if grid_shape is None else (int(grid_shape[0]), int(grid_shape[1])),
        units="mm" if units is not None else "unknown",
        declared_units=units if units is not None else "unknown",
        device=device,
        notes=notes,
    )
