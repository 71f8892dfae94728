"""Plain-text point clouds: one point per line, ``x y z`` or ``x y z r g b``.

Values are separated by whitespace or commas; ``#`` starts a comment; blank lines are skipped.
Every line must have the same number of values (3 or 6). Colour is sRGB-encoded, either 0-255
integers or 0-1 floats: when any colour value is > 1 the whole file is read as 0-255.
A comment line ``# units mm`` (cm, dm, m, in) declares the units, as in the project's PLY files.
"""

from __future__ import annotations

import io
import os
import re
import warnings

import numpy as np

from pipeline.errors import ScanError
from pipeline.geometry.mesh import ScanData
from pipeline.io._common import check_nonempty_file, check_units, colors_from_encoded, make_scan, resolve_units

_UNITS_COMMENT = re.compile(r"^\s*#\s*units\s*[:=]?\s*(\S+)\s*$", re.IGNORECASE | re.MULTILINE)


def _declared_units(text: str, path) -> str | None:
    """The units of the last ``# units X`` comment line, or None."""
    declared = None
    for match in _UNITS_COMMENT.finditer(text):
        declared = check_units(match.group(1), path, what="units in '# units' comment", error=ScanError)
    return declared


def _fast_table(text: str) -> np.ndarray | None:
    """(n, k) float64 via numpy's C parser, or None when the text is not a clean table of 3 or 6 columns
    (the line-by-line path then finds and names the problem)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
            table = np.loadtxt(io.StringIO(text.replace(",", " ")), dtype=np.float64, comments="#", ndmin=2)
    except ValueError:
        return None
    return table if table.shape[1] in (3, 6) and len(table) else None


def _data_lines(text: str) -> list[tuple[int, str]]:
    """(line number, cleaned line) for each data line (comments and blank lines dropped)."""
    lines = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].replace(",", " ").strip()
        if line:
            lines.append((lineno, line))
    return lines


def _parse_table(lines: list[tuple[int, str]], path) -> np.ndarray:
    """(n, k) float64 table, k = 3 or 6. Raises ScanError naming the first bad line."""
    rows = [line.split() for _, line in lines]
    width = len(rows[0])
    for (lineno, line), row in zip(lines, rows):
        if len(row) != width or width not in (3, 6):
            expected = f"{width} values like the first data line" if width in (3, 6) else "3 or 6 values"
            raise ScanError(f"line {lineno} has {len(row)} values (expected {expected}): {line[:60]!r}", path)
    try:
        return np.array(rows, dtype=np.float64)
    except ValueError:
        for (lineno, line), row in zip(lines, rows):
            try:
                [float(v) for v in row]
            except ValueError:
                raise ScanError(f"line {lineno} holds a non-numeric value: {line[:60]!r}", path) from None
        raise


def read_xyzrgb(path: str | os.PathLike, units: str | None = None) -> ScanData:
    """Read a text point cloud (``.xyz``, ``.xyzrgb``, ``.txt``).

    units : the file's units when it declares none (``# units mm``); None -> raw, 'unknown'.
    Returns ScanData: points (n, 3) float64 mm (or raw), colors (n, 3) float32 linear
    (grey, has_color False, a note and a warning when the file has only x y z).
    Raises ScanError for empty, ragged, non-numeric or non-finite files.
    """
    path = check_nonempty_file(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ScanError("not a text point cloud (the file is not UTF-8 text)", path) from None
    declared = _declared_units(text, path)
    table = _fast_table(text)
    if table is None:
        lines = _data_lines(text)
        if not lines:
            raise ScanError("no points (only comments or blank lines)", path)
        table = _parse_table(lines, path)
    notes: list[str] = []
    units_used = resolve_units(units, declared, path, notes)
    colors = colors_from_encoded(table[:, 3:6], path) if table.shape[1] == 6 else None
    return make_scan(path, table[:, :3], colors, units_used, notes)
