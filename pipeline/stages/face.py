"""Face stage (``facestim face``): synthesise a face from the project's morphable model.

Every entry point reads ``<project>/model.usdc``, computes the face's coefficients with
:mod:`pipeline.model.synthesis` and writes ``<project>/faces/<name>/face.usdc`` in the resampled
layout (:func:`pipeline.usd.resample_layer.write_face_layer`), so later stages treat real and
synthetic faces alike. The layer's FaceStimSubjectAPI records how the face was made: ``generator``
holds the recipe (e.g. ``facestim 0.1.0 face: caricature x1.5 of s001 relative to the mean of all
60 subjects; model.usdc``), ``seed`` the seed of a random face, ``sex``/``age_years`` what is known.
Synthetic faces carry no patch lattice (they were not resampled from a scan) and no filled points.
Colours are clipped to the albedo range [0, 1].

Each entry point returns a :class:`FaceResult` (the path, the coefficients, the recipe and, for
projections, the reconstruction error).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline import __version__
from pipeline.config import flag_of, option
from pipeline.errors import InputError
from pipeline.geometry.layout import ResampledFace
from pipeline.model import synthesis
from pipeline.model.pca import MorphableModel
from pipeline.model.synthesis import Coefficients
from pipeline.project import MODEL_LAYER, Project
from pipeline.provenance import Provenance, file_sha256
from pipeline.records import Subject
from pipeline.usd.model_layer import read_model_layer
from pipeline.usd.resample_layer import read_face_layer, write_face_layer

log = logging.getLogger(__name__)

NAME = "face"
#: The recipe's modes and the options each accepts (every other option must stay unset).
MODES: dict[str, tuple[str, ...]] = {
    "average": ("sex", "subjects"), "caricature": ("of", "relative_to"), "random": ("radius", "seed"),
    "coefficients": (), "attribute": ("source",), "project_scan": (),
}


@dataclass(frozen=True)
class Config:
    """One synthesised face: exactly one mode (average ... project_scan) and that mode's options.
    Coefficients, radii and factors are in SD units."""

    average: bool = option(False, "average of the training subjects (--sex, --subjects)", mode=True)
    caricature: float | None = option(None, "scale a face's deviation from a mean (1.5 caricature, 0.5 "
                                            "anti-caricature; --of, --relative-to)", mode=True, metavar="FACTOR")
    random: bool = option(False, "random face at --radius R from --seed S", mode=True)
    coefficients: str | None = option(None, '"shape=0.5,-1.2;texture=0.3" (SD units)', mode=True, metavar="SPEC")
    attribute: str | None = option(None, "move a face (--from) along a regression direction: age=+10 (change), "
                                         "age=35 or sex=1 / sex=male (target)", mode=True, metavar="A=V")
    project_scan: str | None = option(None, "project a resample.usdc into the model and write its "
                                            "reconstruction; prints the error", mode=True, metavar="LAYER")
    sex: Literal["female", "male"] | None = option(None, "--average: only this sex")
    subjects: str | None = option(None, "--average: comma-separated subject ids")
    of: str | None = option(None, "--caricature: subject id or face layer path")
    relative_to: Literal["all", "female", "male"] | None = option(None, "--caricature: reference mean (none: all)")
    radius: float | None = option(None, "--random: Mahalanobis radius (typical faces: about sqrt(k))")
    seed: int | None = option(None, "--random: seed (none: 0)")
    source: str | None = option(None, "--attribute: subject id or face layer path", flag="--from")

    @property
    def mode(self) -> str:
        given = [m for m in MODES if getattr(self, m) not in (None, False)]
        if len(given) != 1:
            raise ValueError("give exactly one of " + ", ".join(flag_of(_field(m)) for m in MODES))
        return given[0]

    def __post_init__(self):
        mode = self.mode
        for f in fields(self):
            if f.name not in MODES and getattr(self, f.name) is not None and f.name not in MODES[mode]:
                raise ValueError(f"{flag_of(f)} does not apply to {flag_of(_field(mode))}")


def _field(name: str):
    return next(f for f in fields(Config) if f.name == name)


def run(project, name: str, config: Config) -> "FaceResult":
    """Synthesise the face ``config`` describes as ``<project>/faces/<name>/face.usdc``."""
    mode = config.mode
    if mode == "average":
        subjects = [s.strip() for s in config.subjects.split(",") if s.strip()] if config.subjects else None
        return average(project, name, sex=config.sex, subjects=subjects)
    if mode == "caricature":
        return caricature(project, name, config.caricature, config.of, config.relative_to or "all")
    if mode == "random":
        if config.radius is None:
            raise InputError("--random needs --radius R (Mahalanobis distance in SD units)")
        return random_face(project, name, config.radius, config.seed or 0)
    if mode == "coefficients":
        return from_coefficients(project, name, **parse_coefficients(config.coefficients))
    if mode == "attribute":
        return attribute(project, name, *parse_attribute(config.attribute), config.source)
    return project_scan(project, name, config.project_scan)


@dataclass(frozen=True)
class FaceResult:
    """path : the written face.usdc; coefficients : the face in model space (SD units);
    description : the recipe recorded in the layer; shape_rms_mm / texture_rms : reconstruction
    error of a projected scan (None otherwise)."""

    path: Path
    coefficients: Coefficients
    description: str
    shape_rms_mm: float | None = None
    texture_rms: float | None = None


# ----------------------------------------------------------------------------- I/O


def as_project(project) -> Project:
    return project if isinstance(project, Project) else Project(project)


def model_path(project) -> Path:
    return as_project(project).model_layer


def load_model(project: str | os.PathLike) -> MorphableModel:
    """The project's morphable model; InputError when model.usdc is missing or unreadable."""
    path = model_path(project)
    if not path.is_file():
        raise InputError("no morphable model (run `facestim pca` first)", path)
    return read_model_layer(path)


def face_path(project, name: str) -> Path:
    """``<project>/faces/<name>/face.usdc``; InputError for a name that is not a plain folder name."""
    return as_project(project).face_layer(name)


def _describe_model(model: MorphableModel) -> str:
    return (f"{MODEL_LAYER} ({model.n_subjects} subjects, {model.shape.n_components} shape / "
            f"{model.texture.n_components} texture components)")


def write_face(project: str | os.PathLike, name: str, model: MorphableModel, coefficients: Coefficients,
               description: str, sex: str = "unknown", age_years: float = -1.0, seed: int = -1) -> Path:
    """Synthesise ``coefficients`` and write them as ``<project>/faces/<name>/face.usdc``."""
    path = face_path(project, name)
    points, colors = synthesis.synthesize(model, coefficients)
    outside = float(np.mean((colors < 0) | (colors > 1)))
    if outside > 0.001:
        log.info("%s: %.1f%% of the colour values lie outside [0, 1] and are clipped", name, 100 * outside)
    generator = f"facestim {__version__} face: {description}; {_describe_model(model)}"
    subject = Subject(sex=sex, age_years=age_years, seed=seed, generator=generator)
    face = ResampledFace(points=points, colors=np.clip(colors, 0.0, 1.0).astype(np.float32),
                         filled=np.zeros(model.n_points, bool), layout=model.layout, subject_id=name,
                         lattice_names=[], lattice_points=np.zeros((0, 3)), subject=subject)
    provenance = Provenance(NAME, {"recipe": description}, {MODEL_LAYER: file_sha256(model_path(project))})
    return write_face_layer(path, face, provenance)


def _value_error(exc: ValueError, project) -> InputError:
    return InputError(str(exc), model_path(project))


def _known_age(ages: np.ndarray) -> float:
    known = ages[ages >= 0]
    return float(known.mean()) if known.size else -1.0


def _common_sex(model: MorphableModel, rows) -> str:
    sexes = {model.sex[i] for i in rows}
    return sexes.pop() if len(sexes) == 1 else "unknown"


# ----------------------------------------------------------------------------- entry points


def average(project, name: str, sex: str | None = None, subjects=None) -> FaceResult:
    """Average face of the training subjects with the given ``sex`` and/or ids (default: all)."""
    model = load_model(project)
    try:
        rows = synthesis.select_subjects(model, sex=sex, subjects=subjects)
    except ValueError as exc:
        raise _value_error(exc, project) from None
    c = synthesis.average(model, rows)
    chosen = f"{sex} " if sex else ""
    ids = [model.subjects[i] for i in rows]
    listed = f" ({', '.join(ids)})" if subjects is not None else ""
    description = f"average of {len(rows)} {chosen}subjects{listed}"
    path = write_face(project, name, model, c, description, _common_sex(model, rows), _known_age(model.age_years[rows]))
    return FaceResult(path, c, description)


def face_coefficients(project, model: MorphableModel, source: str | os.PathLike):
    """A face given as a training subject id or a resample.usdc / face.usdc path: (coefficients,
    label, sex, age_years)."""
    if str(source) in model.subjects:
        row = model.index_of(str(source))
        return synthesis.training_coefficients(model, row), str(source), model.sex[row], float(model.age_years[row])
    path = Path(source)
    if path.suffix.lower() in (".usdc", ".usda", ".usd") and path.is_file():
        face, projection = projected_face(model, path)
        subject = face.subject or Subject()
        return projection.coefficients, str(path), subject.sex, subject.age_years
    shown = ", ".join(model.subjects[:5]) + (", ..." if model.n_subjects > 5 else "")
    raise InputError(f"{str(source)!r} is neither a training subject ({shown}) nor a face layer file",
                     model_path(project))


def caricature(project, name: str, factor: float, of: str | os.PathLike, relative_to: str = "all") -> FaceResult:
    """Caricature (factor > 1) or anti-caricature (< 1) of a face relative to a reference mean.

    of : a training subject id or the path of a face layer (projected into the model).
    relative_to : "all" (the model mean), "female" or "male" (that group's average).
    """
    model = load_model(project)
    if of is None:
        raise InputError("a caricature needs the face to exaggerate (--of SUBJECT or a face layer path)")
    face, label, sex, age = face_coefficients(project, model, of)
    try:
        reference = synthesis.group_mean(model, relative_to)
        c = synthesis.caricature(face, reference, factor)
    except ValueError as exc:
        raise _value_error(exc, project) from None
    group = f"all {model.n_subjects} subjects" if relative_to == "all" else f"the {relative_to} subjects"
    description = f"caricature x{factor:g} of {label} relative to the mean of {group}"
    return FaceResult(write_face(project, name, model, c, description, sex, age), c, description)


def random_face(project, name: str, radius: float, seed: int) -> FaceResult:
    """A random face at Mahalanobis distance ``radius`` (shape and texture) drawn from ``seed``."""
    model = load_model(project)
    try:
        c = synthesis.random_coefficients(model, radius, seed)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    description = f"random face at Mahalanobis radius {radius:g} (seed {seed})"
    return FaceResult(write_face(project, name, model, c, description, seed=seed), c, description)


def parse_coefficients(text: str) -> dict[str, list[float]]:
    """'shape=0.5,-1.2;texture=0.3' -> {"shape": [0.5, -1.2], "texture": [0.3]} (either part optional)."""
    out: dict[str, list[float]] = {}
    for part in filter(None, (p.strip() for p in text.split(";"))):
        key, sep, values = part.partition("=")
        key = key.strip()
        if not sep or key not in ("shape", "texture"):
            raise InputError(f"--coefficients: {part!r} is not shape=c1,c2,... or texture=c1,c2,...")
        if key in out:
            raise InputError(f"--coefficients: {key} is given twice")
        try:
            out[key] = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise InputError(f"--coefficients: {values!r} is not a comma-separated list of numbers") from None
    if not out:
        raise InputError("--coefficients: give shape=c1,c2,... and/or texture=c1,c2,... (SD units)")
    return out


def from_coefficients(project, name: str, shape=(), texture=()) -> FaceResult:
    """The face with the given SD-unit coefficients (missing trailing ones are 0), eq. 2."""
    model = load_model(project)
    try:
        c = synthesis.check(model, Coefficients(list(shape), list(texture)))
    except ValueError as exc:
        raise _value_error(exc, project) from None
    fmt = lambda v: ",".join(f"{x:g}" for x in v) or "0"  # noqa: E731
    description = f"coefficients shape={fmt(shape)} texture={fmt(texture)} (SD units)"
    return FaceResult(write_face(project, name, model, c, description), c, description)


def parse_attribute(text: str) -> tuple[str, float, bool]:
    """'age=+10' -> ("age", 10.0, True) (relative change), 'sex=1' -> ("sex", 1.0, False) (target value).

    A value with an explicit sign is a change; a bare value is the target. sex also accepts
    female / male as targets.
    """
    key, sep, value = text.partition("=")
    key, value = key.strip(), value.strip()
    if not sep or key not in synthesis.ATTRIBUTES:
        raise InputError(f"--attribute: {text!r} is not age=VALUE or sex=VALUE (e.g. age=+10, sex=1)")
    if key == "sex" and value in synthesis.SEX_CODE:
        return key, synthesis.SEX_CODE[value], False
    try:
        amount = float(value)
    except ValueError:
        raise InputError(f"--attribute: {value!r} is not a number") from None
    return key, amount, value[:1] in "+-"


def attribute(project, name: str, attribute_name: str, value: float, relative: bool,
              source: str | os.PathLike) -> FaceResult:
    """``source`` moved along the regression direction of an attribute.

    relative : move by ``value`` units (age in years, sex from female 0 to male 1); otherwise
    move until the attribute equals ``value`` (needs the source's attribute to be known).
    """
    model = load_model(project)
    if source is None:
        raise InputError("an attribute edit needs the face to start from (--from SUBJECT or a face layer path)")
    face, label, sex, age = face_coefficients(project, model, source)
    current = {"sex": synthesis.SEX_CODE.get(sex), "age": age if age >= 0 else None}[attribute_name]
    if relative:
        amount = value
    elif current is None:
        raise InputError(f"the {attribute_name} of {label} is unknown: give a change instead "
                         f"(e.g. {attribute_name}=+1)")
    else:
        amount = value - current
    try:
        regression = synthesis.fit_attributes(model)
        c = synthesis.move_along(face, regression, attribute_name, amount)
    except ValueError as exc:
        raise _value_error(exc, project) from None
    unit = " years" if attribute_name == "age" else ""
    description = (f"{label} moved {amount:+g}{unit} along the {attribute_name} direction (least squares of "
                   f"coefficients on [1, {', '.join(regression.attributes)}] over {len(regression.rows)} subjects)")
    new_sex, new_age = sex, age
    if attribute_name == "sex":
        target = (current if current is not None else np.nan) + amount
        new_sex = {0.0: "female", 1.0: "male"}.get(float(target), "unknown")
    elif age >= 0:
        new_age = age + amount
    return FaceResult(write_face(project, name, model, c, description, new_sex, new_age), c, description)


def projected_face(model: MorphableModel, path: Path) -> tuple[ResampledFace, synthesis.Projection]:
    """A face layer and its projection into the model; InputError for a layout that differs."""
    face = read_face_layer(path)
    if face.layout != model.layout:
        raise InputError(f"face layout ({face.layout.n_points} points) differs from the model's "
                         f"({model.layout.n_points} points)", path)
    if not (np.isfinite(face.points).all() and np.isfinite(face.colors).all()):
        raise InputError("face holds non-finite points or colours", path)
    return face, synthesis.project(model, face.points, face.colors, scale=_normalisation_scale(model, path),
                                   filled=face.filled)


def _normalisation_scale(model: MorphableModel, path: Path) -> float | None:
    """The scale that takes a resampled face (a subject's resample.usdc, beside its normalize.usda)
    to true size for a metric or procrustes model; None for a face already in the model's frame
    (a synthesised face.usdc) or a paper-frame model."""
    from pipeline.project import NORMALIZE_LAYER
    from pipeline.usd.normalize_layer import read_normalization

    normalize_path = path.with_name(NORMALIZE_LAYER)
    if model.scale == "paper" or not normalize_path.is_file():
        return None
    record = read_normalization(normalize_path)
    if not record.metric:
        raise InputError(f"its scan's units are unknown, so it has no true size to project into this "
                         f"{model.scale} model (build a --scale paper model)", path)
    return record.scale


def project_scan(project, name: str, scan: str | os.PathLike) -> FaceResult:
    """Project a resampled face (not necessarily a training face) into the model (eq. 1) and write
    its reconstruction; the result carries the RMS reconstruction errors."""
    model = load_model(project)
    scan = Path(scan)
    face, projection = projected_face(model, scan)
    subject = face.subject or Subject()
    description = (f"projection of {scan} into the model (reconstruction error {projection.shape_rms_mm:.3f} mm "
                   f"RMS shape, {projection.texture_rms:.4f} RMS texture)")
    path = write_face(project, name, model, projection.coefficients, description, subject.sex, subject.age_years)
    return FaceResult(path, projection.coefficients, description, projection.shape_rms_mm, projection.texture_rms)
