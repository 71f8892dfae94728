"""Range images: a depth image + a colour image + pinhole intrinsics, back-projected to points.

The scan is named by ``<stem>.intrinsics.json``::

    {"depth": "s01_depth.png", "color": "s01_color.png",
     "fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5,
     "depth_scale_mm": 1.0, "device": "optional scanner name"}

Paths are relative to the JSON file. ``depth_scale_mm`` is millimetres per depth unit (1.0 for the
usual 16-bit mm PNG, 1000.0 for float metres). Depth: a single-channel 16-bit PNG / TIFF (Pillow),
a float TIFF, or an EXR (channel ``Z``, ``depth``, ``Y`` or ``R``, or its only channel); 0 or
non-finite means no data, negative depth is an error. ``color`` may be omitted (grey + warning).

Back-projection (OpenCV pinhole: u right, v down, z forward; u, v integer pixel indices) into the
project frame (Y up, the sensor looks down -Z, the face looks toward +Z)::

    X = (u - cx) z / fx,   Y = -(v - cy) z / fy,   Z = -z
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from pipeline.errors import ScanError
from pipeline.geometry.mesh import ScanData, srgb_to_linear
from pipeline.io._common import check_nonempty_file, check_units, make_scan

log = logging.getLogger(__name__)

INTRINSICS_SUFFIX = ".intrinsics.json"
_EXR_DEPTH_CHANNELS = ("Z", "depth", "Y", "R")


def read_intrinsics(path: str | os.PathLike) -> dict:
    """Read and check ``<stem>.intrinsics.json``. Returns the dict with 'depth'/'color' resolved to
    Paths (color may be None) and fx, fy, cx, cy, depth_scale_mm as floats (pixels; mm per unit)."""
    path = check_nonempty_file(path)
    try:
        spec = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ScanError(f"malformed JSON: {exc}", path) from None
    if not isinstance(spec, dict):
        raise ScanError("intrinsics JSON must be an object", path)
    missing = [k for k in ("depth", "fx", "fy", "cx", "cy", "depth_scale_mm") if k not in spec]
    if missing:
        raise ScanError(f"intrinsics JSON lacks {', '.join(repr(k) for k in missing)}", path)
    out = dict(spec)
    for key in ("fx", "fy", "cx", "cy", "depth_scale_mm"):
        value = spec[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ScanError(f"intrinsics {key!r} must be a finite number, got {value!r}", path)
        out[key] = float(value)
    for key in ("fx", "fy", "depth_scale_mm"):
        if out[key] <= 0:
            raise ScanError(f"intrinsics {key!r} must be positive, got {out[key]:g}", path)
    out["depth"] = path.parent / str(spec["depth"])
    out["color"] = path.parent / str(spec["color"]) if spec.get("color") else None
    return out


def read_depth_image(path: Path, scan_path: Path) -> np.ndarray:
    """(H, W) float64 depth in file units (NaN where there is no data: 0 or non-finite)."""
    if not path.is_file():
        raise ScanError(f"depth image {str(path)!r} not found", scan_path)
    if path.suffix.lower() == ".exr":
        depth = _read_exr_depth(path, scan_path)
    else:
        depth = _read_pillow(path, scan_path, "depth image")
        if depth.ndim != 2:
            raise ScanError(f"depth image {path.name} must have one channel, it has {depth.shape[2]}", scan_path)
    depth = depth.astype(np.float64)
    depth[~np.isfinite(depth) | (depth == 0)] = np.nan
    negative = np.nan_to_num(depth, nan=0.0) < 0
    if negative.any():
        v, u = np.argwhere(negative)[0]
        raise ScanError(f"depth image {path.name} has {int(negative.sum())} negative depths "
                        f"(first at row {v}, column {u})", scan_path)
    return depth


def _read_pillow(path: Path, scan_path: Path, what: str) -> np.ndarray:
    try:
        with Image.open(path) as image:
            image.load()
            return np.asarray(image)
    except (UnidentifiedImageError, OSError) as exc:
        raise ScanError(f"{what} {str(path)!r} cannot be read: {exc}", scan_path) from None


def _read_exr_depth(path: Path, scan_path: Path) -> np.ndarray:
    import OpenEXR

    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            channels = {name: np.array(ch.pixels) for name, ch in f.channels().items()}
    except Exception as exc:  # OpenEXR raises plain RuntimeError / Exception
        raise ScanError(f"depth image {str(path)!r} cannot be read: {exc}", scan_path) from None
    if len(channels) == 1:
        return next(iter(channels.values()))
    for name in _EXR_DEPTH_CHANNELS:
        if name in channels:
            return channels[name]
    raise ScanError(f"depth EXR {path.name} has no depth channel (looked for "
                    f"{', '.join(_EXR_DEPTH_CHANNELS)}; it has {', '.join(sorted(channels))})", scan_path)


def read_color_image(path: Path, shape: tuple[int, int], depth_path: Path, scan_path: Path) -> np.ndarray:
    """(H, W, 3) float32 linear RGB from an 8-bit (or 16-bit) sRGB image of the depth image's size."""
    if not path.is_file():
        raise ScanError(f"colour image {str(path)!r} not found", scan_path)
    try:
        with Image.open(path) as image:
            image.load()
            if image.size != (shape[1], shape[0]):
                raise ScanError(
                    f"colour image {path.name} is {image.size[0]}x{image.size[1]} but depth image "
                    f"{depth_path.name} is {shape[1]}x{shape[0]} (width x height; they must match)", scan_path)
            if image.mode.startswith("I;16"):
                encoded = np.asarray(image, dtype=np.float64) / 65535.0
                encoded = np.repeat(encoded[..., None], 3, axis=2)
            else:
                encoded = np.asarray(image.convert("RGB"), dtype=np.float64) / 255.0
    except (UnidentifiedImageError, OSError) as exc:
        raise ScanError(f"colour image {str(path)!r} cannot be read: {exc}", scan_path) from None
    return srgb_to_linear(encoded).astype(np.float32)


def back_project(depth_mm: np.ndarray, fx: float, fy: float, cx: float, cy: float):
    """Back-project valid pixels of a depth image into the project frame.

    depth_mm : (H, W) float64, mm along the optical axis (NaN: no data); fx, fy, cx, cy : pixels.
    Returns points (n, 3) float64 mm (X right, Y up, Z toward the viewer: Z = -depth) and
    grid_index (n, 2) int32 (row v, column u), row-major order.
    """
    v, u = np.nonzero(np.isfinite(depth_mm))
    z = depth_mm[v, u]
    points = np.stack([(u - cx) * z / fx, -(v - cy) * z / fy, -z], axis=1)
    return points, np.stack([v, u], axis=1).astype(np.int32)


def read_depth_pair(path: str | os.PathLike, units: str | None = None) -> ScanData:
    """Read a range image named by ``<stem>.intrinsics.json`` (see the module doc).

    units : ignored apart from a warning when not 'mm' — ``depth_scale_mm`` fixes the units.
    Returns ScanData: points (n, 3) float64 mm for the n valid pixels, colors (n, 3) float32 linear,
    grid_index (n, 2) int32 (v, u), grid_shape = the depth image's (H, W), units 'mm'.
    Raises ScanError for bad JSON, missing or unreadable images, a colour / depth size mismatch,
    negative depth, or no valid pixel.
    """
    path = Path(path)
    spec = read_intrinsics(path)
    notes: list[str] = []
    requested = check_units(units, path)
    if requested not in (None, "mm"):
        msg = f"units {requested!r} requested but depth_scale_mm fixes the units; ignored"
        log.warning("%s: %s", path, msg)
        notes.append(msg)
    depth = read_depth_image(spec["depth"], path) * spec["depth_scale_mm"]
    if not np.isfinite(depth).any():
        raise ScanError(f"depth image {spec['depth'].name} has no valid pixel (all 0 or non-finite)", path)
    points, grid_index = back_project(depth, spec["fx"], spec["fy"], spec["cx"], spec["cy"])
    colors = None
    if spec["color"] is not None:
        image = read_color_image(spec["color"], depth.shape, spec["depth"], path)
        colors = image[grid_index[:, 0], grid_index[:, 1]]
    scan = make_scan(path, points, colors, "mm", notes, grid_index=grid_index,
                     grid_shape=depth.shape, device=str(spec.get("device", "")))
    scan.source_files = [spec["depth"]] + ([spec["color"]] if spec["color"] is not None else [])
    return scan
