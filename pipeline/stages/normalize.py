"""Normalize stage: ``subjects/<id>/normalize.usda`` = scan.usdc + the paper's pose/scale
normalisation (section 4.2) as an xform op on /Subject with FaceStimNormalizeAPI parameters."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pipeline.atomic import Staging
from pipeline.config import option
from pipeline.errors import InputError
from pipeline.geometry.landmarks import REQUIRED_LANDMARKS
from pipeline.geometry.normalize import GENERIC_MOUTH_WIDTH_MM, Normalization, NormalizationError, normalization, protrusion
from pipeline.project import SCAN_LAYER, Project
from pipeline.provenance import Provenance, file_sha256
from pipeline.stages import Progress, StageReport, Timer, is_up_to_date, tick
from pipeline.usd.normalize_layer import write_normalize_layer
from pipeline.usd.scan_layer import read_scan_layer

NAME = "normalize"


@dataclass(frozen=True)
class Config:
    """How faces are put into the normalised frame."""

    method: Literal["paper", "rigid"] = option(
        "paper", "paper: scale the mouth width to --mouth-width-mm (paper 4.2); rigid: keep the metric size "
                 "(needs scans of known units)")
    mouth_width_mm: float = option(GENERIC_MOUTH_WIDTH_MM, "mouth width of the generic expression model (mm), "
                                                           "the paper method's target")

    def __post_init__(self):
        if self.method not in ("paper", "rigid"):
            raise ValueError(f"method {self.method!r} is not 'paper' or 'rigid'")
        if not self.mouth_width_mm > 0:
            raise ValueError(f"mouth_width_mm must be > 0, got {self.mouth_width_mm:g}")


def compute(scan_path: Path, config: Config = Config()) -> Normalization:
    """The checked normalisation of a scan layer; InputError naming the layer on bad landmarks."""
    record = read_scan_layer(scan_path)
    scan, landmarks = record.scan, record.landmarks.points
    missing = [n for n in REQUIRED_LANDMARKS if n not in landmarks]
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


def run(project: Project, config: Config = Config(), subjects=None, *, force: bool = False,
        progress: Progress = None) -> StageReport:
    """Normalise the subjects' scans (all that have scan.usdc, or the given ids); unchanged ones
    are skipped; the layers land together."""
    report = StageReport(NAME)
    with Timer(report):
        ids = project.select(subjects, SCAN_LAYER, needed_by="scan")
        project.remove_stale_temps()
        with Staging() as batch:
            for subject_id in ids:
                scan_path = project.scan_layer(subject_id)
                target = project.normalize_layer(subject_id)
                provenance = Provenance(NAME, config, {SCAN_LAYER: file_sha256(scan_path)})
                if is_up_to_date(target, provenance, force):
                    report.up_to_date.append(subject_id)
                else:
                    write_normalize_layer(target, scan_path, compute(scan_path, config), provenance, batch)
                    report.written.append(subject_id)
                tick(progress, subject_id)
    return report
