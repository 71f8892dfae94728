"""Scan and landmark file I/O (pure file formats + numpy; no pxr).

``read_scan(path, units=None)`` dispatches on the file name:

=====================================  ==========================================
``.ply``                               ``pipeline.io.ply.read_ply``
``.obj`` (+ ``.mtl``, ``map_Kd``)      ``pipeline.io.obj.read_obj``
``.xyz``, ``.xyzrgb``, ``.txt``        ``pipeline.io.xyzrgb.read_xyzrgb``
``<stem>.intrinsics.json``             ``pipeline.io.depth.read_depth_pair``
=====================================  ==========================================

Every reader returns a ``pipeline.geometry.mesh.ScanData``: points in mm when the units are known
(given or declared by the file), else raw with ``units='unknown'``; colours decoded from sRGB to
linear float32; a scan without colour gets grey albedo, ``has_color=False``, a note and a logged
warning. Bad files raise ``ScanError`` / ``LandmarkError`` with a one-line message naming the file.
"""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.errors import ScanError
from pipeline.geometry.mesh import ScanData
from pipeline.io.depth import INTRINSICS_SUFFIX, read_depth_pair
from pipeline.io.landmark_files import (
    LandmarkSet,
    check_required,
    read_landmark_file,
    read_landmarks,
    write_landmarks_json,
)
from pipeline.io.obj import read_obj, read_obj_scan_and_mesh, read_textured_mesh
from pipeline.io.ply import read_ply, write_ply
from pipeline.io.scans_folder import ScanEntry, find_scans
from pipeline.io.xyzrgb import read_xyzrgb

_READERS = {".ply": read_ply, ".obj": read_obj, ".xyz": read_xyzrgb, ".xyzrgb": read_xyzrgb, ".txt": read_xyzrgb}


def read_scan(path: str | os.PathLike, units: str | None = None) -> ScanData:
    """Read any supported scan file (see the module doc) into a ScanData.

    units : the file's units ('mm', 'cm', 'dm', 'm', 'in') when it declares none; None -> declared
    or 'unknown'. Raises ScanError for an unsupported extension or a bad file.
    """
    path = Path(path)
    if path.name.lower().endswith(INTRINSICS_SUFFIX):
        return read_depth_pair(path, units)
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise ScanError(f"unsupported scan format {path.suffix or path.name!r} (expected "
                        f"{', '.join(_READERS)} or *{INTRINSICS_SUFFIX})", path)
    return reader(path, units)


__all__ = [
    "LandmarkSet", "ScanEntry", "check_required", "find_scans", "read_depth_pair", "read_landmark_file",
    "read_landmarks", "read_obj", "read_obj_scan_and_mesh", "read_ply", "read_scan", "read_textured_mesh",
    "read_xyzrgb", "write_landmarks_json", "write_ply",
]
