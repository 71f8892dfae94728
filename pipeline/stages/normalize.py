"""Normalize stage: ``subjects/<id>/normalize.usda`` = scan.usdc + the paper's pose/scale
normalisation (section 4.2) as an xform op on /Subject with FaceStimNormalizeAPI parameters."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import InputError
from pipeline.geometry.normalize import (GENERIC_MOUTH_WIDTH_MM, REFERENCE_POINTS, Normalization,
                                         NormalizationError, normalization, protrusion)
from pipeline.usd.normalize_layer import write_normalize_layer
from pipeline.usd.scan_layer import read_scan_layer

LAYER_NAME = "normalize.usda"
SCAN_LAYER = "scan.usdc"


@dataclass(frozen=True)
class Config:
    """method : "paper" (scale the mouth width to ``mouth_width_mm``) or "rigid" (metric scans keep
    their size); mouth_width_mm : the generic expression model's mouth width."""

    method: str = "paper"
    mouth_width_mm: float = GENERIC_MOUTH_WIDTH_MM


def compute(scan_path: Path, config: Config = Config()) -> Normalization:
    """The checked normalisation of a scan layer; InputError naming the layer on bad landmarks."""
    scan, landmarks, _, _ = read_scan_layer(scan_path)
    missing = [n for n in REFERENCE_POINTS if n not in landmarks]
    if missing:
        raise InputError(f"missing landmark {missing[0]!r} needed for normalisation", scan_path)
    if config.method == "rigid" and scan.units == "unknown":
        raise InputError("rigid normalisation needs a metric scan, but its units are unknown "
                         "(use the paper method, which scales by the mouth width)", scan_path)
    try:
        result = normalization(landmarks, config.method, config.mouth_width_mm)
    except NormalizationError as exc:
        raise InputError(str(exc), scan_path) from None
    landmarks_n = {n: result.apply(p) for n, p in landmarks.items()}
    depth = protrusion(result.apply(scan.points), landmarks_n)
    if depth < 0:
        raise InputError(f"left/right landmarks look swapped: the face surface lies {-depth:.1f} mm behind "
                         "the eye/mouth-corner plane on average (check eye_outer_r is on the subject's right)",
                         scan_path)
    return result


def run(subject_dir: str | os.PathLike, config: Config = Config()) -> Path:
    """Normalise one subject; returns the written normalize.usda."""
    subject_dir = Path(subject_dir)
    scan_path = subject_dir / SCAN_LAYER
    if not scan_path.is_file():
        raise InputError("no scan layer (run `facestim scan` first)", scan_path)
    return write_normalize_layer(subject_dir / LAYER_NAME, scan_path, compute(scan_path, config))
