"""PCA stage: ``<project>/subjects/*/resample.usdc`` -> ``<project>/model.usdc`` (paper section 4.4).

Reads every resampled face of the project (subjects in sorted id order), checks that they share
one layout and topology and hold only finite values, fits independent shape and texture PCA
(:mod:`pipeline.model.pca`) and writes the morphable model layer (:mod:`pipeline.usd.model_layer`).

``--scale metric`` (the default) and ``procrustes`` also read each subject's normalisation scale,
``faceStim:normalize:scale`` on /Subject of ``normalize.usda`` (that one small layer, not the
composed stage), and, unless the method was "rigid" (metric already), the scan's
``faceStim:scan:declaredUnits`` from ``scan.usdc``; the model's provenance then lists each
``normalize.usda`` read (it records its scan.usdc's hash, so a changed scan changes it). A face
without ``normalize.usda`` (a resampled face authored elsewhere) is taken at the size it has
(scale 1). ``--scale paper`` reads only the resampled faces, as the paper does.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
from pxr import Sdf

from pipeline.config import option
from pipeline.errors import InputError
from pipeline.geometry.layout import GridLayout
from pipeline.model.pca import DEFAULT_VARIANCE, SCALES, TEXTURE_MASKS, MorphableModel, TrainingSet, fit_morphable_model
from pipeline.project import MODEL_LAYER, NORMALIZE_LAYER, RESAMPLE_LAYER, Project
from pipeline.provenance import Provenance, file_sha256
from pipeline.stages import Progress, StageReport, Timer, is_up_to_date, tick
from pipeline.usd import paths
from pipeline.usd.model_layer import write_model_layer
from pipeline.usd.normalize_layer import read_normalization
from pipeline.usd.resample_layer import read_face_layer

log = logging.getLogger(__name__)

NAME = "pca"
#: Fewest training faces the stage accepts (2 give a one-component model, 3 the least with a
#: leave-one-out error).
MIN_SUBJECTS = 3


@dataclass(frozen=True)
class Config:
    """Which components the model keeps (``components`` wins over ``variance``)."""

    variance: float = option(DEFAULT_VARIANCE, "share of the total variance the kept components reach (0-1)")
    components: int | None = option(None, "keep this many components instead (capped at the data's rank, M - 1)")
    texture_variance: float | None = option(None, "texture's share, when it should differ from shape's")
    texture_components: int | None = option(None, "texture's component count, when it should differ from shape's")
    scale: Literal["metric", "paper", "procrustes"] = option(
        "metric", "size of the faces the shape PCA sees: metric = true size (each face's points divided by its "
                  "normalisation scale; needs scans of known units); paper = as normalised, mouth width "
                  "49.32 mm (paper 4.2); procrustes = generalised Procrustes alignment to unit centroid size "
                  "(size removed, each subject's centroid size recorded)")
    texture_mask: Literal["eyes", "filled", "none"] = option(
        "eyes", "texels the texture PCA leaves out (imputed with the other faces' mean there): eyes = the eye "
                "openings and each face's hole-filled points; filled = only the hole-filled points; none = "
                "every texel (the paper)")

    def __post_init__(self):
        for name, choices in (("scale", SCALES), ("texture_mask", TEXTURE_MASKS)):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name.replace('_', ' ')} {getattr(self, name)!r} is not one of {', '.join(choices)}")
        for name in ("variance", "texture_variance"):
            value = getattr(self, name)
            if value is not None and not 0 < value <= 1:
                raise ValueError(f"{name.replace('_', ' ')} share must be in (0, 1], got {value:g}")
        for name in ("components", "texture_components"):
            value = getattr(self, name)
            if value is not None and int(value) < 1:
                raise ValueError(f"{name.replace('_', ' ')} count must be >= 1, got {value}")


def describe_layout(layout: GridLayout) -> str:
    return (f"{layout.patch_rows} x {layout.patch_cols} patches of {layout.grid_rows} x {layout.grid_cols} "
            f"samples")


def _face_vertex_indices(path: Path) -> np.ndarray | None:
    """faceVertexIndices of the face mesh as authored in the layer file, (3 t,) int32, or None."""
    layer = Sdf.Layer.FindOrOpen(str(path))
    spec = layer.GetAttributeAtPath(paths.FACE.AppendProperty("faceVertexIndices")) if layer else None
    return None if spec is None or spec.default is None else np.asarray(spec.default)


def _check_finite(values: np.ndarray, what: str, path: Path) -> None:
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        raise InputError(f"{int(bad.sum())} vertices have non-finite {what} (first: vertex {int(np.argmax(bad))})",
                         path)


def load_faces(layers: list[Path]) -> TrainingSet:
    """Read and check resampled faces for the model; the lattice is the faces' mean (or empty
    when they differ). InputError naming the offending file for a layout, topology or
    non-finite value that does not fit."""
    if len(layers) < MIN_SUBJECTS:
        raise InputError(f"{len(layers)} resampled face(s) found, the model needs at least {MIN_SUBJECTS}")
    first = None
    points = colors = filled = None
    subjects, sex, age, lattices = [], [], [], []
    for i, path in enumerate(layers):
        face = read_face_layer(path)
        if first is None:
            first = face
            n = face.layout.n_points
            points, colors = np.empty((len(layers), n, 3)), np.empty((len(layers), n, 3))
            filled = np.zeros((len(layers), n), bool)
            expected = face.layout.faces.ravel().astype(np.int32)
        elif face.layout != first.layout:
            raise InputError(f"layout {describe_layout(face.layout)} differs from {describe_layout(first.layout)} of "
                             f"{layers[0]} (every face of a model shares one layout)", path)
        indices = _face_vertex_indices(path)
        if indices is None or not np.array_equal(indices, expected):
            raise InputError(f"mesh topology (faceVertexIndices) differs from the shared layout's triangulation "
                             f"({describe_layout(face.layout)})", path)
        _check_finite(face.points, "points", path)
        _check_finite(face.colors, "colours", path)
        points[i], colors[i], filled[i] = face.points, face.colors, face.filled
        subjects.append(face.subject_id)
        sex.append(face.subject.sex if face.subject else "unknown")
        age.append(face.subject.age_years if face.subject else -1.0)
        lattices.append((tuple(face.lattice_names), np.asarray(face.lattice_points, np.float64)))
    names = lattices[0][0]
    if all(n == names and p.shape == lattices[0][1].shape for n, p in lattices):
        lattice = np.mean([p for _, p in lattices], axis=0).reshape(-1, 3)
        per_face = np.stack([p.reshape(-1, 3) for _, p in lattices])
    else:
        names, lattice, per_face = (), np.zeros((0, 3)), np.zeros((len(layers), 0, 3))
    return TrainingSet(points, colors, first.layout, tuple(subjects), tuple(sex), np.array(age), names, lattice,
                       filled, per_face)


def normalize_inputs(project: Project, ids, scale: str) -> dict[str, str]:
    """{"<id>/normalize.usda": SHA-256} of the normalisation layers ``scale`` reads (none for paper)."""
    if scale == "paper":
        return {}
    return {f"{s}/{NORMALIZE_LAYER}": file_sha256(project.normalize_layer(s)) for s in ids
            if project.normalize_layer(s).is_file()}


def load_training(project: Project, ids, scale: str = SCALES[0]) -> TrainingSet:
    """The training faces of ``ids`` (:func:`load_faces`) with what ``scale`` needs: each face's
    normalisation scale and whether its size is known (:func:`read_normalization`). For "metric",
    InputError naming the first subject whose scan units are unknown."""
    training = load_faces([project.resample_layer(s) for s in ids])
    if scale == "paper":
        return training
    scales, known = np.ones(len(ids)), np.ones(len(ids), bool)
    for i, subject_id in enumerate(ids):
        path = project.normalize_layer(subject_id)
        if not path.is_file():
            continue                           # authored elsewhere: taken at the size it has
        record = read_normalization(path, project.scan_layer(subject_id))
        scales[i], known[i] = record.scale, record.metric
        if scale == "metric" and not record.metric:
            raise InputError(f"subject {subject_id}: scan units are unknown (faceStim:scan:declaredUnits), so its "
                             "true size is unknown and the model cannot be metric; use --scale paper (or "
                             "--scale procrustes)", project.scan_layer(subject_id))
    return replace(training, normalize_scale=scales, size_known=known)


def build_model(project: Project, config: Config = Config(), subjects=None) -> MorphableModel:
    """The morphable model of the project's resampled faces (all, or the given ids); nothing written."""
    ids = _training_ids(project, subjects)
    training = load_training(project, ids, config.scale)
    try:
        model = fit_morphable_model(training, config.variance, config.components, config.texture_variance,
                                    config.texture_components, config.scale, config.texture_mask)
    except ValueError as exc:
        raise InputError(str(exc), project.subjects_dir) from None
    for what, pca in (("shape", model.shape), ("texture", model.texture)):
        log.info("%s: %d components explain %.1f%% of the variance of %d faces", what, pca.n_components,
                 100 * pca.explained_variance_ratio.sum(), model.n_subjects)
    if config.texture_mask == "eyes" and not len(model.texture_excluded_points):
        log.warning("texture mask: no face records its eye-corner lattice points, so no eye region was left out "
                    "(only hole-filled points)")
    return model


def _training_ids(project: Project, subjects) -> list[str]:
    ids = project.select(subjects, RESAMPLE_LAYER, needed_by="resample") if subjects is not None else \
        project.subject_ids(RESAMPLE_LAYER)
    if len(ids) < MIN_SUBJECTS:
        raise InputError(f"{len(ids)} resampled face(s) ({RESAMPLE_LAYER}) found, the model needs at least "
                         f"{MIN_SUBJECTS} (run `facestim resample` first)", project.subjects_dir)
    return ids


def run(project: Project, config: Config = Config(), subjects=None, *, force: bool = False,
        progress: Progress = None) -> StageReport:
    """Fit the model of the project's resampled faces (all, or the given ids) and write
    ``<project>/model.usdc``; skipped when no face and no option changed."""
    report = StageReport(NAME)
    with Timer(report):
        ids = _training_ids(project, subjects)
        inputs = {f"{s}/{RESAMPLE_LAYER}": file_sha256(project.resample_layer(s)) for s in ids}
        inputs.update(normalize_inputs(project, ids, config.scale))
        provenance = Provenance(NAME, config, inputs)
        if is_up_to_date(project.model_layer, provenance, force):
            report.up_to_date.append(MODEL_LAYER)
        else:
            project.remove_stale_temps()
            model = build_model(project, config, ids)
            write_model_layer(project.model_layer, model, provenance)
            report.written.append(MODEL_LAYER)
            report.details[MODEL_LAYER] = {
                "faces": model.n_subjects, "shape_components": model.shape.n_components,
                "texture_components": model.texture.n_components, "scale": model.scale,
                "shape_variance": float(model.shape.explained_variance_ratio.sum()),
                "texture_variance": float(model.texture.explained_variance_ratio.sum())}
        tick(progress, MODEL_LAYER)
    return report
