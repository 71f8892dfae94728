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
from pipeline.project import MODEL_LAYER
from pipeline.provenance import Provenance, file_sha256
from pipeline.records import Subject
from pipeline.stages.face import as_project, face_path, load_model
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
    what a coefficient-only path loses; border_slope : how steep the shape blend is
    (:func:`pipeline.model.regions.border_slope`, 99th percentile; 0 for texture only);
    description : the recipe recorded in the layer."""

    path: Path
    name: str
    source: str
    changed: int
    exact: int
    shape_rms_mm: float
    texture_rms: float
    border_slope: float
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
    known = as_project(project).face_names()
    shown = ", ".join(known[:6]) + (", ..." if len(known) > 6 else "") if known else "none yet"
    raise InputError(f"no face {name!r}: not {AVERAGE!r}, not a face under faces/ ({shown}) and not a training "
                     "subject of the model", path)


def _part(part: str) -> tuple[bool, bool]:
    if part not in R.PARTS:
        raise InputError(f"part {part!r} is not one of {', '.join(R.PARTS)}")
    return part in ("shape", "both"), part in ("texture", "both")


def standardise(project, faces, standard: str, regions, *, part: str = "both", blend_mm: float = R.DEFAULT_BLEND_MM,
                prefix: str = "std_", names=None) -> list[StandardisedFace]:
    """Write ``faces/<prefix><face>/face.usdc`` (or ``names``) for every face: its ``regions`` taken
    from ``standard`` (``part`` "shape", "texture" or "both"), blended over ``blend_mm`` mm.

    faces : face names (module docstring); regions : "eyes,mouth" or a list (RegionError naming the
    valid regions otherwise). Everything is checked before anything is written; the outputs land
    together. Returns one :class:`StandardisedFace` per face, in order.
    """
    faces = _names(faces)
    out_names = list(names) if names is not None else [f"{prefix}{f}" for f in faces]
    if len(out_names) != len(faces):
        raise InputError(f"{len(out_names)} output names for {len(faces)} faces")
    return _write(project, [(f, standard, out) for f, out in zip(faces, out_names)], regions, part, blend_mm,
                  "standardised", "choose another --out-prefix")


def swap(project, donor: str, host: str, regions, name: str, *, part: str = "both",
         blend_mm: float = R.DEFAULT_BLEND_MM) -> StandardisedFace:
    """``faces/<name>/face.usdc``: the host face with the donor's ``regions`` (shape, texture or both)."""
    return _write(project, [(host, donor, name)], regions, part, blend_mm, "with swapped features",
                  "choose another --name")[0]


def swap_name(host: str, regions, donor: str) -> str:
    """The name of ``host`` with the ``regions`` of ``donor`` in a swap set: ``host-eyes_mouth-of-donor``."""
    label = "_".join(r.strip() for r in (regions.split(",") if isinstance(regions, str) else regions))
    return f"{host}-{label}-of-{donor}"


def swap_set(project, faces, regions, *, part: str = "both", blend_mm: float = R.DEFAULT_BLEND_MM) -> list[StandardisedFace]:
    """A feature-swap design: every face with the ``regions`` of every other face, named by
    :func:`swap_name` (k faces give k (k - 1) outputs, host-major order); all land together."""
    faces = _names(faces)
    if len(faces) < 2:
        raise InputError(f"a swap set needs at least two faces, got {', '.join(faces)}")
    jobs = [(host, donor, swap_name(host, regions, donor)) for host in faces for donor in faces if donor != host]
    return _write(project, jobs, regions, part, blend_mm, "with swapped features", "rename the faces")


def design_toml(name: str, identities, expression: str = "neutral", resolution: int = 512, spp: int = 32) -> str:
    """A starter design (format: :mod:`pipeline.render.design`) that renders ``identities`` (faces
    that have a rig) frontally with one expression, looking ahead: e.g. the faces of a swap set
    and their originals. Edit it to add expressions, gaze and views."""
    listed = ", ".join(f'"{i}"' for i in identities)
    return (f'name = "{name}"\nidentities = [{listed}]\n\n[expressions]\n{expression} = "{expression}"\n\n'
            '[gaze]\nstraight = {azimuth = 0}\n\n[views]\nfrontal = {azimuth = 0}\n\n'
            '[camera]\ndistance = 700\nfocal_length = 50\nvertical_aperture = 20\n\n'
            f'[render]\nresolution = [{resolution}, {resolution}]\nspp = {spp}\nseed = 1\nquality = "preview"\n'
            'formats = ["exr", "png8"]\n')


def _names(faces) -> list[str]:
    names = [f.strip() for f in (faces.split(",") if isinstance(faces, str) else faces)]
    if not names or any(not f for f in names):
        raise InputError(f"no face named in {faces!r}")
    if len(set(names)) != len(names):
        raise InputError(f"a face is named twice in {', '.join(names)}")
    return names


def _write(project, jobs, regions, part: str, blend_mm: float, verb: str, hint: str) -> list[StandardisedFace]:
    """jobs : (face, standard, output name) triples. Checks everything, then stages every output."""
    project = as_project(project)
    chosen = R.parse_regions(regions)
    use_shape, use_texture = _part(part)
    out_names = [out for _, _, out in jobs]
    for out in out_names:
        face_path(project, out)                         # InputError for a name that is not a folder name
    inputs = {f for f, _, _ in jobs} | {s for _, s, _ in jobs}
    clash = sorted(set(out_names) & inputs) or [n for n in out_names if out_names.count(n) > 1]
    if clash:
        raise InputError(f"output name {clash[0]!r} would overwrite an input or another output ({hint})")
    model = load_model(project)
    region_set = R.model_regions(model)
    weights = region_set.weights(chosen, blend_mm)
    loaded = {n: load_face(project, model, n) for n in sorted(inputs)}
    what = {"shape": "shape", "texture": "texture", "both": "shape and texture"}[part]
    model_hash = file_sha256(project.model_layer)
    results = []
    with Staging() as batch:
        for face_name, standard_name, out in jobs:
            face, reference = loaded[face_name], loaded[standard_name]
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
                                            projection.shape_rms_mm, projection.texture_rms,
                                            R.border_slope(region_set, points - face.points, weights), description))
    for r in results:
        log.debug("wrote %s: %s", r.path, r.description)
    return results
