"""Feature standardisation and feature swaps (``facestim standardise``, ``facestim swap``).

A set of faces is made to share chosen regions (:mod:`pipeline.model.regions`: eyes, brows, nose,
mouth, chin, outline, cheeks, forehead) of a **standard** face -- its shape, its texture or both --
while the rest of each face stays its own, blended smoothly over a band of ``blend_mm`` mm at the
region border. A swap is the same operation for one face: the host keeps everything but the
donor's regions ("the eyes of A in the face of B").

**Where the blend happens**: in the 90,000-point layout itself (points and colours of
``faces/<name>/face.usdc``), not in model coefficients, because only there is it exact: the
standardised regions of every output carry bit-identical float32 points and colours. The outputs
are written as ``faces/<out>/face.usdc`` like any synthesised face (no lattice, no filled points),
and the rig stage (``facestim rig --face <out>``) reads them as it reads any face. The blended face
is usually *not* in the span of the model (a region-local change is not a combination of whole-face
components): projected back to coefficients (eq. 1) it loses the part outside the span -- each
result reports that reconstruction error (``shape_rms_mm``, ``texture_rms``), which is what a
coefficient-only path (e.g. a morph between a standardised face and another in coefficient space)
would lose. Use the face.usdc, not the coefficients, for stimuli.

**Faces and the standard** are named as: ``average`` (the model mean: coefficients 0), a face under
``faces/<name>/face.usdc``, or a training subject id (its model reconstruction from its training
coefficients). All are in the model's frame and units (a metric model: true-size mm).

Every output is staged and the batch lands together (:class:`pipeline.atomic.Staging`): a bad
region name, a missing face or a name clash is reported before anything is written.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.atomic import Staging
from pipeline.errors import InputError
from pipeline.geometry.layout import ResampledFace
from pipeline.model import regions as R
from pipeline.model import synthesis
from pipeline.model.pca import MorphableModel
from pipeline.project import MODEL_LAYER, Project
from pipeline.provenance import Provenance, file_sha256
from pipeline.records import Subject
from pipeline.stages.face import _project, face_path, load_model
from pipeline.usd.resample_layer import read_face_layer, write_face_layer

log = logging.getLogger(__name__)

NAME = "standardise"
#: The name of the model mean as a face or standard.
AVERAGE = "average"


@dataclass(frozen=True)
class FaceData:
    """A face in the model's frame: points (n, 3) float64 mm, colors (n, 3) float64 linear in [0, 1]."""

    name: str
    points: np.ndarray
    colors: np.ndarray
    subject: Subject
    source: str


@dataclass(frozen=True)
class StandardisedFace:
    """path : the written face.usdc; name : its face name; source : the face it was made from;
    changed : samples whose value changed (w > 0); exact : samples carrying the standard exactly
    (w = 1); shape_rms_mm / texture_rms : error of its projection into the model (eq. 1), i.e.
    what a coefficient-only path loses; description : the recipe recorded in the layer."""

    path: Path
    name: str
    source: str
    changed: int
    exact: int
    shape_rms_mm: float
    texture_rms: float
    description: str


def load_face(project, model: MorphableModel, name: str) -> FaceData:
    """``average``, a face under faces/, or a training subject id (module docstring)."""
    if name == AVERAGE:
        points, colors = model.mean_face()
        return FaceData(name, points.copy(), np.clip(colors, 0, 1), Subject(), f"the mean of {model.n_subjects} subjects")
    path = face_path(project, name)
    if path.is_file():
        face = read_face_layer(path)
        if face.points.shape != (model.n_points, 3):
            raise InputError(f"face {name!r} has {len(face.points)} points, the model {model.n_points}", path)
        return FaceData(name, face.points.astype(np.float64), face.colors.astype(np.float64),
                        face.subject or Subject(), f"faces/{name}")
    if name in model.subjects:
        row = model.index_of(name)
        points, colors = synthesis.synthesize(model, synthesis.training_coefficients(model, row))
        return FaceData(name, points, np.clip(colors, 0, 1), Subject(sex=model.sex[row], age_years=float(model.age_years[row])),
                        f"training subject {name} (model reconstruction)")
    known = _project(project).face_names()
    shown = ", ".join(known[:6]) + (", ..." if len(known) > 6 else "") if known else "none yet"
    raise InputError(f"no face {name!r}: not {AVERAGE!r}, not a face under faces/ ({shown}) and not a training "
                     "subject of the model", path)


def _part(part: str) -> tuple[bool, bool]:
    if part not in R.PARTS:
        raise InputError(f"part {part!r} is not one of {', '.join(R.PARTS)}")
    return part in ("shape", "both"), part in ("texture", "both")


def standardise(project, faces, standard: str, regions, *, part: str = "both", blend_mm: float = R.DEFAULT_BLEND_MM,
                prefix: str = "std_", names=None, verb: str = "standardised") -> list[StandardisedFace]:
    """Write ``faces/<prefix><face>/face.usdc`` (or ``names``) for every face: its ``regions`` taken
    from ``standard`` (``part`` "shape", "texture" or "both"), blended over ``blend_mm`` mm.

    faces : face names (module docstring); regions : "eyes,mouth" or a list (RegionError naming the
    valid regions otherwise). Everything is checked before anything is written; the outputs land
    together. Returns one :class:`StandardisedFace` per face, in order.
    """
    project = _project(project)
    chosen = R.parse_regions(regions)
    use_shape, use_texture = _part(part)
    faces = [f.strip() for f in (faces.split(",") if isinstance(faces, str) else faces)]
    if not faces or any(not f for f in faces):
        raise InputError(f"no face named in {faces!r}")
    if len(set(faces)) != len(faces):
        raise InputError(f"a face is named twice in {', '.join(faces)}")
    out_names = list(names) if names is not None else [f"{prefix}{f}" for f in faces]
    if len(out_names) != len(faces):
        raise InputError(f"{len(out_names)} output names for {len(faces)} faces")
    for out in out_names:
        face_path(project, out)                         # InputError for a name that is not a folder name
    clash = sorted(set(out_names) & (set(faces) | {standard}))
    if clash or len(set(out_names)) != len(out_names):
        raise InputError(f"output name {(clash or out_names)[0]!r} would overwrite an input or another output "
                         "(choose another --out-prefix / --name)")
    model = load_model(project)
    region_set = R.model_regions(model)
    weights = region_set.weights(chosen, blend_mm)
    reference = load_face(project, model, standard)
    inputs = [load_face(project, model, f) for f in faces]
    what = {"shape": "shape", "texture": "texture", "both": "shape and texture"}[part]
    model_hash = file_sha256(project.model_layer)
    results = []
    with Staging() as batch:
        for face, out in zip(inputs, out_names):
            points = R.blend_faces(face.points, reference.points, weights) if use_shape else face.points
            colors = R.blend_faces(face.colors, reference.colors, weights) if use_texture else face.colors
            description = (f"{face.source} {verb}: {what} of {'+'.join(chosen)} from {reference.source} "
                           f"(blend {blend_mm:g} mm)")
            subject = Subject(sex=face.subject.sex, age_years=face.subject.age_years,
                              generator=f"facestim {__version__} {NAME}: {description}; {MODEL_LAYER}")
            layer = ResampledFace(points=points, colors=colors.astype(np.float32), filled=np.zeros(model.n_points, bool),
                                  layout=model.layout, subject_id=out, lattice_names=[],
                                  lattice_points=np.zeros((0, 3)), subject=subject)
            config = {"recipe": description, "regions": list(chosen), "part": part, "blend_mm": blend_mm}
            path = write_face_layer(face_path(project, out), layer,
                                    Provenance(NAME, config, {MODEL_LAYER: model_hash}), staging=batch)
            projection = synthesis.project(model, points, colors)
            results.append(StandardisedFace(path, out, face.name, int((weights > 0).sum()), int((weights == 1).sum()),
                                            projection.shape_rms_mm, projection.texture_rms, description))
    for r in results:
        log.debug("wrote %s: %s", r.path, r.description)
    return results


def swap(project, donor: str, host: str, regions, name: str, *, part: str = "both",
         blend_mm: float = R.DEFAULT_BLEND_MM) -> StandardisedFace:
    """``faces/<name>/face.usdc``: the host face with the donor's ``regions`` (shape, texture or both)."""
    return standardise(project, [host], donor, regions, part=part, blend_mm=blend_mm, names=[name],
                       verb="with swapped features")[0]
