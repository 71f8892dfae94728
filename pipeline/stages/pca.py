"""PCA stage: ``<project>/subjects/*/resample.usdc`` -> ``<project>/model.usdc`` (paper section 4.4).

Reads every resampled face of the project (subjects in sorted id order), checks that they share
one layout and topology and hold only finite values, fits independent shape and texture PCA
(:mod:`pipeline.model.pca`) and writes the morphable model layer (:mod:`pipeline.usd.model_layer`).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Sdf

from pipeline.errors import InputError
from pipeline.geometry.layout import GridLayout
from pipeline.model.pca import DEFAULT_VARIANCE, MorphableModel, fit_morphable_model
from pipeline.usd import paths
from pipeline.usd.model_layer import write_model_layer
from pipeline.usd.resample_layer import read_face_layer

log = logging.getLogger(__name__)

LAYER_NAME = "model.usdc"
RESAMPLE_LAYER = "resample.usdc"
#: Fewest training faces the stage accepts (2 give a one-component model, 3 the least with a
#: leave-one-out error).
MIN_SUBJECTS = 3


@dataclass(frozen=True)
class Config:
    """Which components to keep.

    variance : share of the total variance to reach (0 < v <= 1, default 0.98), used when
    ``components`` is None. components : a fixed count (capped at the data's rank, M - 1).
    texture_variance / texture_components : the same for texture when it should differ (None: as shape).
    """

    variance: float = DEFAULT_VARIANCE
    components: int | None = None
    texture_variance: float | None = None
    texture_components: int | None = None

    def __post_init__(self):
        for name in ("variance", "texture_variance"):
            value = getattr(self, name)
            if value is not None and not 0 < value <= 1:
                raise InputError(f"{name.replace('_', ' ')} share must be in (0, 1], got {value:g}")
        for name in ("components", "texture_components"):
            value = getattr(self, name)
            if value is not None and int(value) < 1:
                raise InputError(f"{name.replace('_', ' ')} count must be >= 1, got {value}")


def describe_layout(layout: GridLayout) -> str:
    return (f"{layout.patch_rows} x {layout.patch_cols} patches of {layout.grid_rows} x {layout.grid_cols} "
            f"samples")


def find_faces(project: str | os.PathLike) -> list[Path]:
    """The project's resampled-face layers, sorted by subject id."""
    return sorted((Path(project) / "subjects").glob(f"*/{RESAMPLE_LAYER}"), key=lambda p: p.parent.name)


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


def load_faces(layers: list[Path]):
    """Read and check resampled faces for the model.

    Returns (points (M, n, 3) float64 mm, colors (M, n, 3) float64, layout, subjects, sex,
    age_years (M,), lattice_names, lattice_points (k, 3) mean over faces or empty). InputError
    naming the offending file for a layout, topology or non-finite value that does not fit.
    """
    if len(layers) < MIN_SUBJECTS:
        raise InputError(f"{len(layers)} resampled face(s) found, the model needs at least {MIN_SUBJECTS}")
    first = None
    points = colors = None
    subjects, sex, age, lattices = [], [], [], []
    for i, path in enumerate(layers):
        face = read_face_layer(path)
        if first is None:
            first = face
            n = face.layout.n_points
            points, colors = np.empty((len(layers), n, 3)), np.empty((len(layers), n, 3))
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
        points[i], colors[i] = face.points, face.colors
        subject = face.subject or {}
        subjects.append(face.subject_id)
        sex.append(subject.get("sex", "unknown"))
        age.append(float(subject.get("age_years", -1.0)))
        lattices.append((tuple(face.lattice_names), np.asarray(face.lattice_points, np.float64)))
    names = lattices[0][0]
    if all(n == names and p.shape == lattices[0][1].shape for n, p in lattices):
        lattice = np.mean([p for _, p in lattices], axis=0).reshape(-1, 3)
    else:
        names, lattice = (), np.zeros((0, 3))
    return points, colors, first.layout, subjects, sex, np.array(age), names, lattice


def build_model(project: str | os.PathLike, config: Config = Config()) -> MorphableModel:
    """The morphable model of a project's resampled faces (nothing written)."""
    project = Path(project)
    layers = find_faces(project)
    if len(layers) < MIN_SUBJECTS:
        raise InputError(f"{len(layers)} resampled face(s) ({RESAMPLE_LAYER}) found, the model needs at least "
                         f"{MIN_SUBJECTS} (run `facestim resample` first)", project / "subjects")
    points, colors, layout, subjects, sex, age, names, lattice = load_faces(layers)
    try:
        model = fit_morphable_model(points, colors, layout, subjects, sex, age, config.variance, config.components,
                                    config.texture_variance, config.texture_components, names, lattice)
    except ValueError as exc:
        raise InputError(str(exc), project / "subjects") from None
    for what, pca in (("shape", model.shape), ("texture", model.texture)):
        log.info("%s: %d components explain %.1f%% of the variance of %d faces", what, pca.n_components,
                 100 * pca.explained_variance_ratio.sum(), model.n_subjects)
    return model


def run(project: str | os.PathLike, config: Config = Config()) -> Path:
    """Fit the model of a project and write ``<project>/model.usdc``; returns its path."""
    project = Path(project)
    return write_model_layer(project / LAYER_NAME, build_model(project, config))


def write_synthetic_subjects(project: str | os.PathLike, layout: GridLayout = GridLayout(), n_female: int = 30,
                             n_male: int = 30, seed: int = 0) -> list[Path]:
    """Write stand-in ``subjects/<id>/resample.usdc`` layers of synthetic face-like data
    (:func:`pipeline.model.synthesis.synthetic_training_faces`), for tests, benchmarks and figures
    until resampled scans exist. Returns the written paths (ids s001...)."""
    from pipeline.geometry.layout import ResampledFace
    from pipeline.model.synthesis import synthetic_training_faces
    from pipeline.usd.resample_layer import write_face_layer

    points, colors, subjects, sex, age = synthetic_training_faces(layout, n_female, n_male, seed)
    written = []
    for i, subject_id in enumerate(subjects):
        face = ResampledFace(points[i], colors[i].astype(np.float32), np.zeros(layout.n_points, bool), layout,
                             subject_id, [], np.zeros((0, 3)),
                             {"sex": sex[i], "age_years": float(age[i]),
                              "generator": f"facestim synthetic_training_faces (seed {seed})"})
        written.append(write_face_layer(Path(project) / "subjects" / subject_id / RESAMPLE_LAYER, face))
    return written
