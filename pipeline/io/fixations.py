"""Fixation-sequence files for dynamic gaze (``facestim gaze RIG --sequence FILE``).

Two formats, chosen by the suffix.

TOML (``.toml``)::

    fps = 60              # frames per second of the written samples (default: the stage's
                          # timeCodesPerSecond)
    space = "head"        # targets' frame: "head" (the rig's, default) or "stage" (world)
    start = 0             # time code of frame 0 (default: the stage's start time code)

    [[fixation]]          # one table per fixation, times strictly increasing
    time = 0.0            # s: when the saccade to this fixation starts (the first: held from 0)
    target = [0, 0, 1000] # x, y, z mm in `space` ...

    [[fixation]]
    time = 0.8
    angles = [15, -10, 600]   # ... or azimuth, elevation deg (+ left, + up) and distance mm
                              # from the cyclopean point, head frame (distance default 1000)

CSV (``.csv``): a header row then one row per fixation, either ``time,x,y,z`` (targets in the
head frame) or ``time,azimuth,elevation,distance``; ``#`` starts a comment line. The CSV form has
no fps / space / start: the command line's ``--fps`` and the defaults apply.

:func:`read_fixations` returns a :class:`FixationFile`; errors are InputError naming the file and
the fixation.
"""

from __future__ import annotations

import csv
import io
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import InputError, read_text_file


class FixationFileError(InputError):
    """A fixation file that cannot be read (one line naming the file and the entry)."""


@dataclass(frozen=True)
class FixationFile:
    """fixations : [(time_s, kind, (3,) values)] with kind 'target' (x, y, z mm) or 'angles' (az, el
    deg, distance mm); fps, space, start : as in the file (None: not given)."""

    fixations: list[tuple[float, str, tuple[float, float, float]]]
    fps: float | str | None
    space: str | None
    start: float | None


def _numbers(value, n_min: int, n_max: int, what: str, path: Path) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or not n_min <= len(value) <= n_max or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        raise FixationFileError(f"{what} {value!r} must be {n_min}{'-' + str(n_max) if n_max != n_min else ''} "
                                "finite numbers", path)
    return tuple(float(v) for v in value)


def _entry(i: int, time, kind: str, values, path: Path) -> tuple[float, str, tuple[float, float, float]]:
    if isinstance(time, bool) or not isinstance(time, (int, float)) or not math.isfinite(time) or time < 0:
        raise FixationFileError(f"fixation {i}: time {time!r} must be a number of seconds >= 0", path)
    if kind == "target":
        return float(time), kind, _numbers(values, 3, 3, f"fixation {i}: target", path)
    a = _numbers(values, 2, 3, f"fixation {i}: angles", path)
    return float(time), kind, (a[0], a[1], a[2] if len(a) == 3 else 1000.0)


def read_fixations(path: str | os.PathLike) -> FixationFile:
    """Read a fixation file (module docstring)."""
    path = Path(path)
    text = read_text_file(path, FixationFileError, "fixation file")
    suffix = path.suffix.lower()
    if suffix == ".toml":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise FixationFileError(f"not valid TOML ({exc})", path) from None
        unknown = sorted(set(data) - {"fps", "space", "start", "fixation"})
        if unknown:
            raise FixationFileError(f"unknown key {unknown[0]!r} (known: fps, space, start, [[fixation]])", path)
        items = data.get("fixation")
        if not isinstance(items, list) or not items:
            raise FixationFileError("no [[fixation]] tables", path)
        out = []
        for i, item in enumerate(items):
            kinds = [k for k in ("target", "angles") if k in item]
            extra = sorted(set(item) - {"time", "target", "angles"})
            if extra:
                raise FixationFileError(f"fixation {i}: unknown key {extra[0]!r} (time, target or angles)", path)
            if "time" not in item or len(kinds) != 1:
                raise FixationFileError(f"fixation {i}: needs a time and exactly one of target, angles", path)
            out.append(_entry(i, item["time"], kinds[0], item[kinds[0]], path))
        space = data.get("space")
        if space is not None and space not in ("head", "stage"):
            raise FixationFileError(f"space {space!r} must be \"head\" or \"stage\"", path)
        start = data.get("start")
        if start is not None and (isinstance(start, bool) or not isinstance(start, (int, float))):
            raise FixationFileError(f"start {start!r} must be a time code (a number)", path)
        return FixationFile(out, data.get("fps"), space, None if start is None else float(start))
    if suffix == ".csv":
        rows = [r for r in csv.reader(io.StringIO(text)) if r and not r[0].lstrip().startswith("#")]
        if len(rows) < 2:
            raise FixationFileError("needs a header row and at least one fixation row", path)
        header = [h.strip().lower() for h in rows[0]]
        forms = {("time", "x", "y", "z"): "target", ("time", "azimuth", "elevation", "distance"): "angles"}
        kind = forms.get(tuple(header))
        if kind is None:
            raise FixationFileError(f"header {','.join(header)!r} must be time,x,y,z or time,azimuth,elevation,distance",
                                    path)
        out = []
        for i, row in enumerate(rows[1:]):
            try:
                values = [float(v) for v in row]
            except ValueError:
                raise FixationFileError(f"fixation {i} (row {i + 2}): {','.join(row)!r} is not four numbers", path) from None
            if len(values) != 4:
                raise FixationFileError(f"fixation {i} (row {i + 2}) has {len(values)} values (4)", path)
            out.append(_entry(i, values[0], kind, values[1:], path))
        return FixationFile(out, None, None, None)
    raise FixationFileError(f"unknown fixation file type {suffix or '(none)'!r} (.toml or .csv)", path)
