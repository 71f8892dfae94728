"""Fit stage (``facestim fit``): ``<project>/fit.usdc`` = the generic expression model fitted through a
sample face, with the correspondence every face of the layout reuses (paper sections 5.1-5.2;
:mod:`pipeline.model.fit`).

The sample face is the resampled subject named by ``--sample`` (a subject id, or the path of a
resample.usdc / face.usdc layer), by default the resampled subject closest to the mean of the
project's resampled faces (smallest RMS distance over the 90,000 points, in the normalised frame
as resampled). Its landmarks come from its ``normalize.usda`` (every landmark the generic model
also has), else from the patch-lattice points its resample.usdc records (eye and mouth corners,
subnasale, chin, forehead top). Its eye openings (:func:`pipeline.model.pca.eye_region_mask` of its
lattice) are left out of the fit's data term (``eye_openings``; :func:`fit_generic_model`). The generic model is the CC0 default or ``--model PATH`` (a USD
rig, a FACSHuman targets folder, an ICT-FaceKit Light folder;
:func:`pipeline.assets.expression.load_expression_model`).

Not part of ``facestim build`` / ``demo``: run it after ``pca`` (it needs only resampled faces).
Provenance: the sample's resample.usdc (and its normalize.usda when there is one), the generic
model's content, and for the default sample every candidate's resample.usdc and normalize.usda
(a changed face can change which one is closest to the mean).

Errors are :class:`~pipeline.errors.InputError` (one line naming the file), a fit that does not
converge :class:`~pipeline.model.fit.FitError` with its residual.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.config import option
from pipeline.errors import InputError
from pipeline.model.fit import RULES, FitError, FitRules, fit_generic_model
from pipeline.project import FIT_LAYER, NORMALIZE_LAYER, RESAMPLE_LAYER, Project
from pipeline.provenance import Provenance, digest, file_sha256
from pipeline.stages import Progress, StageReport, Timer, is_up_to_date, tick
from pipeline.tolerances import FIT_MAX_RESIDUAL_MM

log = logging.getLogger(__name__)

NAME = "fit"
#: Patch-lattice points (pipeline.geometry.lattice) that are landmarks of the face they were
#: built from, for sample faces without a normalize.usda.
LATTICE_LANDMARKS = {
    "eye:eye_outer_r": "eye_outer_r", "eye:eye_inner_r": "eye_inner_r", "eye:eye_inner_l": "eye_inner_l",
    "eye:eye_outer_l": "eye_outer_l", "mouth:eye_inner_r": "mouth_corner_r", "mouth:eye_inner_l": "mouth_corner_l",
    "nose_base:midline": "subnasale", "chin:midline": "chin", "forehead_top:midline": "forehead_top",
}


@dataclass(frozen=True)
class Config:
    """Which face the generic model is fitted through, and how."""

    sample: str | None = option(None, "the sample face: a subject id or a resample.usdc / face.usdc path (default: "
                                      "the resampled subject closest to the mean face)")
    model: str | None = option(None, "the generic expression model: a USD rig, a FACSHuman targets folder or an "
                                     "ICT-FaceKit Light folder (default: the CC0 MakeHuman model)", metavar="PATH")
    correspondence: Literal["barycentric", "nearest"] = option(
        "barycentric", "default correspondence rule stored in fit.usdc: barycentric = barycentric coordinates on the "
                       "resampled surface plus the normal offset; nearest = the nearest of the 90,000 points (the "
                       "paper's rule); both are stored")
    max_residual_mm: float = option(FIT_MAX_RESIDUAL_MM, "fail when the mean distance of the fitted face region from "
                                                         "the resampled surface exceeds this (mm)", metavar="MM")
    eye_openings: bool = option(True, "leave the sample's eye openings (the scanned eyeball surface, "
                                      "pipeline.model.pca.eye_region_mask of its lattice) out of the fit's data "
                                      "term, so the lids and eye sockets follow their surroundings instead of "
                                      "lying on the eyeball (issue 9)")
    rules: FitRules = option(FitRules(), "the fit's constants", cli=False)

    def __post_init__(self):
        if self.correspondence not in RULES:
            raise ValueError(f"correspondence {self.correspondence!r} is not one of {', '.join(RULES)}")
        if not self.max_residual_mm > 0:
            raise ValueError(f"max residual must be > 0 mm, got {self.max_residual_mm:g}")


@dataclass(frozen=True)
class Sample:
    """The sample face: id, its layer, the face (ResampledFace), landmarks, normalize.usda (or None)."""

    id: str
    layer: Path
    face: object
    landmarks: dict
    normalize: Path | None


def closest_to_mean(project: Project, ids: list[str]) -> str:
    """The subject whose resampled face is closest (RMS over the points) to the mean of ``ids``."""
    from pipeline.usd.resample_layer import read_face_layer

    if len(ids) == 1:
        return ids[0]
    points = None
    for i, subject_id in enumerate(ids):
        face = read_face_layer(project.resample_layer(subject_id))
        if points is None:
            points = np.empty((len(ids),) + face.points.shape, np.float32)
        elif face.points.shape != points.shape[1:]:
            raise InputError(f"{len(face.points)} points, not the {points.shape[1]} of the other faces",
                             project.resample_layer(subject_id))
        points[i] = face.points
    mean = points.mean(axis=0, dtype=np.float64)
    rms = [float(np.sqrt(((p - mean) ** 2).sum(axis=1).mean())) for p in points]
    best = int(np.argmin(rms))
    log.info("sample face: %s, %.2f mm RMS from the mean of %d resampled faces", ids[best], rms[best], len(ids))
    return ids[best]


def _sample_layer(project: Project, sample: str) -> tuple[str, Path]:
    path = Path(sample)
    if path.suffix.lower() in (".usd", ".usda", ".usdc") or "/" in sample:
        if not path.is_file():
            raise InputError("no such face layer (--sample)", path)
        return path.parent.name, path
    layer = project.resample_layer(sample)
    if not layer.is_file():
        raise InputError(f"no {RESAMPLE_LAYER} for sample {sample!r} (run `facestim resample` first)", layer)
    return sample, layer


def load_sample(project: Project, sample_id: str, layer: Path) -> Sample:
    """Read the sample face and its landmarks (normalize.usda, else the lattice points)."""
    from pipeline.usd.normalize_layer import read_normalized_landmarks
    from pipeline.usd.resample_layer import read_face_layer

    face = read_face_layer(layer)
    normalize = layer.with_name(NORMALIZE_LAYER)
    if normalize.is_file():
        return Sample(sample_id, layer, face, read_normalized_landmarks(normalize).points, normalize)
    lattice = dict(zip(face.lattice_names, np.asarray(face.lattice_points, np.float64).reshape(-1, 3)))
    landmarks = {name: lattice[key] for key, name in LATTICE_LANDMARKS.items() if key in lattice}
    if not landmarks:
        raise InputError(f"the sample face has no landmarks (no {NORMALIZE_LAYER} beside it and no patch lattice)",
                         layer)
    return Sample(sample_id, layer, face, landmarks, None)


def model_digest(model) -> str:
    """Content hash of a generic model's geometry, landmarks and regions (what the fit reads)."""
    from pipeline.usd.fit_layer import model_sha256

    return digest({"geometry": model_sha256(model.vertices, model.faces), "landmarks": model.landmark_ids,
                   "regions": {k: np.flatnonzero(v) for k, v in model.regions.items()}})


def run(project: Project, config: Config = Config(), subjects=None, *, force: bool = False,
        progress: Progress = None) -> StageReport:
    """Fit the generic model through the sample face and write ``<project>/fit.usdc``; skipped
    when the sample, its landmarks, the model and the options are unchanged.

    subjects : the candidates for the default sample (None: every resampled subject); ignored
    when ``config.sample`` names the sample."""
    from pipeline.assets.expression import load_expression_model
    from pipeline.usd.fit_layer import model_sha256, write_fit_layer
    from pipeline.usd.normalize_layer import read_normalization

    report = StageReport(NAME)
    with Timer(report):
        if config.sample:
            sample_id, layer = _sample_layer(project, config.sample)
            inputs = {"sample": file_sha256(layer)}
            if layer.with_name(NORMALIZE_LAYER).is_file():
                inputs["sample normalize"] = file_sha256(layer.with_name(NORMALIZE_LAYER))
        else:
            ids = project.select(subjects, RESAMPLE_LAYER, needed_by="resample")
            inputs = {}
            for s in ids:
                inputs[f"{s}/{RESAMPLE_LAYER}"] = file_sha256(project.resample_layer(s))
                if project.normalize_layer(s).is_file():
                    inputs[f"{s}/{NORMALIZE_LAYER}"] = file_sha256(project.normalize_layer(s))
        model = load_expression_model(config.model)
        inputs["model"] = model_digest(model)
        provenance = Provenance(NAME, config, inputs)
        if is_up_to_date(project.fit_layer, provenance, force):
            report.up_to_date.append(FIT_LAYER)
            tick(progress, FIT_LAYER)
            return report
        project.remove_stale_temps()
        if not config.sample:
            sample_id = closest_to_mean(project, ids)
            layer = project.resample_layer(sample_id)
        normalize = layer.with_name(NORMALIZE_LAYER)
        sample = load_sample(project, sample_id, layer)
        openings = None
        if config.eye_openings:
            from pipeline.model.pca import eye_region_mask

            openings = eye_region_mask(sample.face.points, sample.face.lattice_names, sample.face.lattice_points)
        try:
            fit = fit_generic_model(model, sample.face.points, sample.face.layout, sample.landmarks,
                                    rule=config.correspondence, rules=config.rules,
                                    max_residual_mm=config.max_residual_mm, sample=sample_id,
                                    eye_openings=openings)
        except FitError as exc:
            raise FitError(exc.problem, layer) from None
        scale = read_normalization(normalize).scale if normalize.is_file() else 1.0
        try:
            relative = str(layer.resolve().relative_to(project.root.resolve()))
        except ValueError:
            relative = str(layer.resolve())
        write_fit_layer(project.fit_layer, fit, licence=model.licence,
                        model_hash=model_sha256(model.vertices, model.faces), sample_layer=relative,
                        sample_scale=scale, residual_limit=config.max_residual_mm, provenance=provenance)
        report.written.append(FIT_LAYER)
        r = fit.residual
        report.details[FIT_LAYER] = {"sample": sample_id, "model": model.name or model.source,
                                     "residual_mean_mm": r.mean_mm, "residual_p95_mm": r.p95_mm,
                                     "residual_max_mm": r.max_mm, "face_vertices": r.count, "coverage": r.coverage,
                                     "inside": len(fit.inside), "iterations": r.iterations}
        tick(progress, FIT_LAYER)
    return report
