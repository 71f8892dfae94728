"""``facestim build``: scan -> normalize -> resample -> pca over a folder of scans, timed per stage.

Library entry point for the CLI's build and demo commands; returns a report the CLI prints as a
summary table. Stages run in order over all subjects; a bad scan stops the build with the stage's
one-line error (layers already written by earlier stages stay valid).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from pipeline.stages import normalize, pca, resample, scan


@dataclass
class BuildReport:
    """seconds : stage -> wall seconds; subjects : id -> {points, filled_percent}; model summary."""

    project: Path
    seconds: dict[str, float] = field(default_factory=dict)
    subjects: dict[str, dict] = field(default_factory=dict)
    model: dict = field(default_factory=dict)


def build_project(scans: str | os.PathLike, project: str | os.PathLike,
                  scan_config: scan.Config = scan.Config(), normalize_config: normalize.Config = normalize.Config(),
                  resample_config: resample.Config = resample.Config(), pca_config: pca.Config = pca.Config(),
                  progress: Callable[[str, str], None] | None = None) -> BuildReport:
    """Run the four stages; ``progress(stage, subject_id)`` is called after each subject."""
    from pipeline.usd.resample_layer import read_face_layer

    project = Path(project)
    report = BuildReport(project)
    tick = progress or (lambda stage, item: None)

    start = time.perf_counter()
    layers = scan.run_folder(scans, project, scan_config, progress=lambda sid: tick("scan", sid))
    report.seconds["scan"] = time.perf_counter() - start
    dirs = [layer.parent for layer in layers]

    start = time.perf_counter()
    for d in dirs:
        normalize.run(d, normalize_config)
        tick("normalize", d.name)
    report.seconds["normalize"] = time.perf_counter() - start

    start = time.perf_counter()
    resample.run_group(dirs, resample_config, progress=lambda sid: tick("resample", sid))
    report.seconds["resample"] = time.perf_counter() - start
    for d in dirs:
        face = read_face_layer(d / resample.LAYER_NAME)
        report.subjects[d.name] = {"filled_percent": 100.0 * face.filled.mean(),
                                   "sex": (face.subject or {}).get("sex", "unknown")}

    start = time.perf_counter()
    model = pca.build_model(project, pca_config)
    pca.write_model_layer(project / pca.LAYER_NAME, model)
    report.seconds["pca"] = time.perf_counter() - start
    tick("pca", "model.usdc")
    report.model = {"faces": model.n_subjects, "shape_components": model.shape.n_components,
                    "texture_components": model.texture.n_components,
                    "shape_variance": float(model.shape.explained_variance_ratio.sum()),
                    "texture_variance": float(model.texture.explained_variance_ratio.sum())}
    return report
