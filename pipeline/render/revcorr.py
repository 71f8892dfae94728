"""Reverse-correlation studies of a project (``facestim revcorr``): stimuli, images, analysis.

The maths is :mod:`pipeline.model.revcorr`; this module ties it to a project and draws faces.

On disk, a study ``NAME`` lives in ``<project>/revcorr/NAME/``::

    stimuli.npz, stimuli.csv     the study and its table (pipeline.model.revcorr)
    images/trial0001_plus.png    one PNG per stimulus (or trial0001.png for single images)
    analysis/ci.csv, ci.npz      the classification image (label, ci, z) from a responses file
    analysis/ci_face.png         base - k CI | base | base + k CI
    analysis/ci_heatmap.png      the CI as a per-vertex heat map on the base face, with a colour bar
    design.toml                  AU studies: every stimulus as an expression level of a design, for
                                 the photoreal path (``facestim render revcorr/NAME/design.toml``)

**Bases.** Shape and texture studies start from a face in model space: ``average`` (or ``mean``:
the model mean, zero coefficients), a training subject id, or a face name whose
``faces/NAME/face.usdc`` is projected into the model. Only the first ``n_components`` of the
chosen space get noise; the base face's other coefficients are kept (recorded in the study).
AU studies start from a rig, ``faces/NAME/rig.usdc`` (``average`` is not a rig: name one), at a
base expression (default neutral); the noise goes on the chosen AU tokens (default: the rig's
bilateral tokens, e.g. ``AU12`` not ``AU12_L``), other tokens keep the base expression's weight.

**Rendering** (the fast path, :func:`render_vector`): faces are synthesised in numpy
(:func:`pipeline.model.synthesis.synthesize`, or :func:`pipeline.model.rig.evaluate_rig` for AU
studies) and drawn by the figure rasteriser (:mod:`pipeline.render.raster`: orthographic front
view, Lambert shading, sRGB PNG), all images of a study with one framing (the base face plus a
margin). An AU study's vertex colours are the rig's albedo texture sampled at each vertex's UV
(nearest texel; one UV per vertex, so seams blur by a texel). About 0.25 s per 256^2 stimulus on
the 90,000-point layout here. The photoreal path is the existing one: a coefficient vector is a
face (:func:`write_ci_face_layer` writes ``faces/NAME/face.usdc``), then ``facestim rig`` and a
design render. An AU study's stimuli are expressions of its rig, so :func:`au_design` lists them
as a design (one identity, one expression level per image, named after the image's stem, with the
exact weights of every token that is not 0), and ``facestim render`` renders them through the
stimulus stage and Mitsuba with a manifest; its file names contain the stem
(``face_a_trial0001_plus_none_upright_frontal_studio.png``), which a responses file may give.

**CI face and heat map.** The CI is drawn at ``base +/- k CI`` with ``k`` such that ``||k CI|| =
2 sigma`` (unless a scale is given): the CI face is the base moved two noise SDs along the CI's
direction (2 SD of the training faces for ``sigma`` 1, as in the model's component figures),
the three panels framed together. The heat map colours each vertex of
the base face by the change from base to ``base + k CI``: shape and AU studies the displacement
along the base face's vertex normal (mm, + outward), texture studies the change of linear
luminance ``Y = 0.2126 R + 0.7152 G + 0.0722 B`` (Rec. 709); a diverging blue-white-red map
symmetric about 0 (limit: the largest absolute value), with a colour bar.
"""

from __future__ import annotations

import csv
import io
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from pipeline.atomic import Staging
from pipeline.errors import InputError
from pipeline.geometry.mesh import vertex_normals
from pipeline.model import facs
from pipeline.model import revcorr as rc
from pipeline.model import synthesis
from pipeline.model.synthesis import Coefficients
from pipeline.project import Project, check_name
from pipeline.render.figures import draw_text, panel_grid
from pipeline.render.raster import DEFAULT_AMBIENT, TEXTURE_AMBIENT, fit_view, render_srgb

log = logging.getLogger(__name__)

BACKGROUND = (1.0, 1.0, 1.0)
#: Framing margin (share of the image) around the base face, room for the noise.
MARGIN = 0.12
#: Ambient share for heat maps (flat shading so the colours read).
HEAT_AMBIENT = 0.65
#: Rec. 709 luminance weights of linear RGB.
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
#: Diverging colour map anchors (sRGB 0-255): blue, white, red.
COLD, NEUTRAL, HOT = np.array([33, 102, 172]), np.array([247, 247, 247]), np.array([178, 24, 43])
#: Smallest colour-bar height (pixels; the bar keeps room for its ticks and label beside small faces).
MIN_BAR = 160
#: Default noise SD: SD units for shape/texture, weight units for AU studies.
DEFAULT_SIGMA = {"shape": 1.0, "texture": 1.0, "au": 0.25}


def study_dir(project, name: str) -> Path:
    """``<project>/revcorr/<name>``."""
    project = project if isinstance(project, Project) else Project(project)
    return project.root / "revcorr" / check_name(name, "study name")


# ----------------------------------------------------------------------------- faces of a study


@dataclass(frozen=True, eq=False)
class FaceSource:
    """How a study's vectors become meshes: ``mesh(vector)`` -> (points (n, 3) mm, colors (n, 3)
    linear), faces (m, 3) int64, the base mesh's view and ambient."""

    stimuli: rc.StimulusSet
    faces: np.ndarray
    synth: object
    ambient: float

    def mesh(self, vector: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.synth(np.asarray(vector, np.float64))

    def view(self, size: int, extra=()):
        """One framing: the base face (and the (n, 3) point sets ``extra``) with :data:`MARGIN`."""
        points, _ = self.mesh(self.stimuli.base)
        return fit_view(np.concatenate([points, *extra]), size, size, margin=MARGIN)


def _floats(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split()], np.float64)


def _model_base(project, base: str):
    """(model, Coefficients, description) of a shape/texture base."""
    from pipeline.stages.face import face_coefficients, load_model

    model = load_model(project)
    if base in ("average", "mean"):
        return model, synthesis.zeros(model), f"the model mean ({model.n_subjects} subjects)"
    project = project if isinstance(project, Project) else Project(project)
    layer = project.face_layer(check_name(base, "base face")) if base not in model.subjects else None
    if layer is not None and not layer.is_file():
        raise InputError(f"base {base!r} is neither average, a training subject nor a face "
                         f"(faces/{base}/face.usdc)", layer)
    coefficients, label, _, _ = face_coefficients(project, model, base if layer is None else layer)
    return model, synthesis.check(model, coefficients), f"{label}"


def _rig_colours(head, texture: Path | None) -> np.ndarray:
    """(n, 3) float64 linear per-vertex colours: the albedo texture at each vertex's UV (nearest
    texel), mid grey without a texture."""
    from pipeline.render.colour import srgb_decode

    if texture is None or head.uv is None or head.uv_faces is None:
        return np.full((head.n_vertices, 3), 0.5)
    rgb = srgb_decode(np.asarray(Image.open(texture).convert("RGB"), np.float64) / 255.0)
    uv_of_vertex = np.zeros(head.n_vertices, np.int64)
    uv_of_vertex[head.faces.reshape(-1)] = head.uv_faces.reshape(-1)
    uv = head.uv[uv_of_vertex].astype(np.float64)
    h, w = rgb.shape[:2]
    col = np.clip((uv[:, 0] * w).astype(np.int64), 0, w - 1)
    row = np.clip(((1.0 - uv[:, 1]) * h).astype(np.int64), 0, h - 1)
    return rgb[row, col]


def _rig_file(project, base: str):
    from pipeline.usd.rig_layer import read_rig_layer

    project = project if isinstance(project, Project) else Project(project)
    path = project.rig_layer(check_name(base, "base face"))
    if not path.is_file():
        raise InputError(f"an AU study needs a rig as its base: no faces/{base}/rig.usdc (run `facestim rig "
                         f"--face {base}`)", path)
    return path, read_rig_layer(path)


def face_source(project, stimuli: rc.StimulusSet) -> FaceSource:
    """The meshes of ``stimuli``, from the project's model or the base rig (module docstring)."""
    from pipeline.model.rig import evaluate_rig

    if stimuli.space == "au":
        _, rig = _rig_file(project, stimuli.meta["base"])
        head = rig.head
        full = facs.weight_vector(stimuli.meta.get("expression") or "neutral", head.tokens)
        columns = [head.tokens.index(t) for t in stimuli.labels]
        colours = _rig_colours(head, rig.texture)

        def synth(vector):
            w = full.copy()
            w[columns] = vector
            return evaluate_rig(head, w), colours

        return FaceSource(stimuli, np.asarray(head.faces, np.int64), synth, DEFAULT_AMBIENT)
    from pipeline.stages.face import load_model

    model = load_model(project)
    base = Coefficients(_floats(stimuli.meta["base_shape"]), _floats(stimuli.meta["base_texture"]))
    k = len(stimuli.labels)

    def synth(vector):
        c = base.shape.copy(), base.texture.copy()
        c[0 if stimuli.space == "shape" else 1][:k] = vector
        points, colours = synthesis.synthesize(model, Coefficients(*c))
        return points, np.clip(colours, 0.0, 1.0)

    ambient = TEXTURE_AMBIENT if stimuli.space == "texture" else DEFAULT_AMBIENT
    return FaceSource(stimuli, model.layout.faces, synth, ambient)


def render_vector(source: FaceSource, vector: np.ndarray, view) -> np.ndarray:
    """(H, W, 3) uint8 sRGB image of the face at ``vector`` (the fast path, module docstring)."""
    points, colours = source.mesh(vector)
    return render_srgb(points, source.faces, colours, view, source.ambient, BACKGROUND)


def _png(image: np.ndarray | Image.Image):
    image = image if isinstance(image, Image.Image) else Image.fromarray(image)
    return lambda tmp: image.save(tmp, format="PNG")


# ----------------------------------------------------------------------------- stimuli


@dataclass(frozen=True)
class StimuliReport:
    """folder : the study folder; stimuli : the study; images : PNGs written; seconds_per_image :
    mean render + write time per stimulus (0 when not rendered)."""

    folder: Path
    stimuli: rc.StimulusSet
    images: int
    seconds_per_image: float


def make_study(project, space: str, base: str = "average", n_trials: int = 100, seed: int = 0,
               pairs: bool = False, sigma: float | None = None, n_components: int | None = None,
               aus=None, expression: str | None = None) -> rc.StimulusSet:
    """The stimulus set of a study (nothing written). n_components : shape/texture dimensions with
    noise (default: all the model has); aus : AU tokens with noise (default the rig's bilateral
    ones); expression : the AU study's base expression (default neutral)."""

    if space not in rc.SPACES:
        raise InputError(f"--space must be one of {', '.join(rc.SPACES)}, got {space!r}")
    sigma = DEFAULT_SIGMA[space] if sigma is None else sigma
    if space == "au":
        if n_components is not None:
            raise InputError("--components applies to shape and texture studies (AU studies take --aus)")
        path, rig = _rig_file(project, base)
        tokens = rig.head.tokens
        chosen = [facs.parse_au(a) for a in aus] if aus else [t for t in tokens if not t.endswith(("_L", "_R"))]
        missing = [t for t in chosen if t not in tokens]
        if missing:
            raise InputError(f"{missing[0]} is not among the rig's {len(tokens)} blend shapes", path)
        full = facs.weight_vector(expression or "neutral", tokens)
        base_vector = full[[tokens.index(t) for t in chosen]]
        meta = {"base": base, "rig": str(path), "expression": expression or "neutral"}
        return rc.make_stimuli("au", base_vector, chosen, n_trials, sigma, seed, pairs, meta)
    if aus or expression:
        raise InputError("--aus and --expression apply to AU studies (--space au)")
    model, coefficients, label = _model_base(project, base)
    pca = model.shape if space == "shape" else model.texture
    k = pca.n_components if n_components is None else int(n_components)
    if not 1 <= k <= pca.n_components:
        raise InputError(f"--components {k}: the model has {pca.n_components} {space} components")
    vector = (coefficients.shape if space == "shape" else coefficients.texture)[:k]
    meta = {"base": base, "base_label": label, "base_shape": " ".join(repr(float(v)) for v in coefficients.shape),
            "base_texture": " ".join(repr(float(v)) for v in coefficients.texture),
            "model": f"{model.n_subjects} subjects, {model.shape.n_components} shape / "
                     f"{model.texture.n_components} texture components"}
    return rc.make_stimuli(space, vector, [f"{space}_pc{i + 1}" for i in range(k)], n_trials, sigma, seed, pairs,
                           meta)


def write_study(project, name: str, stimuli: rc.StimulusSet, size: int = 256, render: bool = True,
                limit: int | None = None, force: bool = False) -> StimuliReport:
    """Write the study ``name``: its table and (``render``) one PNG per stimulus, ``size``^2 pixels,
    the first ``limit`` trials only when given. Files appear together or not at all. An existing
    study is an InputError unless ``force``; then its images that the new study does not have are
    removed after the new files are in place."""

    if size < 16:
        raise InputError(f"--size must be at least 16 pixels, got {size}")
    folder = study_dir(project, name)
    if (folder / "stimuli.npz").exists() and not force:
        raise InputError(f"study {name!r} exists (give --force to replace it)", folder / "stimuli.npz")
    source = face_source(project, stimuli) if render else None
    view = source.view(size) if render else None
    count, start = 0, time.perf_counter()
    with Staging() as staging:
        if render:
            trials = stimuli.trials if limit is None else stimuli.trials[:limit]
            for side in range(len(stimuli.sides)):
                vectors = stimuli.vectors(side)
                for t in trials:
                    staging.write(folder / "images" / stimuli.images[t - 1, side],
                                  _png(render_vector(source, vectors[t - 1], view)))
                    count += 1
        seconds = (time.perf_counter() - start) / count if count else 0.0
        rc.write_stimulus_table(folder, stimuli, staging)
        if stimuli.space == "au":
            text = au_design(stimuli, name, size).encode("utf-8")
            staging.write(folder / "design.toml", lambda tmp: tmp.write_bytes(text))
        keep = set(staging.targets)
    for old in (folder / "images").glob("*.png") if force else ():
        if old not in keep:
            old.unlink()
    return StimuliReport(folder, stimuli, count, seconds)


def au_spec(stimuli: rc.StimulusSet, trial: int, side: int) -> str:
    """The expression spec (pipeline.model.facs syntax) of an AU study's stimulus: the base
    expression with the noise tokens at the stimulus's weights (exact repr), zeros left out."""

    weights = dict(facs.parse_expression(stimuli.meta.get("expression") or "neutral"))
    weights.update(zip(stimuli.labels.tolist(), stimuli.vectors(side)[trial - 1].tolist()))
    terms = [f"{token}:{weight!r}" for token, weight in weights.items() if weight > 0]
    return " + ".join(terms) or "neutral"


def au_design(stimuli: rc.StimulusSet, name: str, size: int = 256, spp: int = 16, trials=None) -> str:
    """A design TOML (pipeline.render.design) of an AU study's stimuli (``trials``: 1-based, default
    all) on its base rig: ``revcorr_<name>``, one expression level per image."""
    trials = stimuli.trials if trials is None else trials
    lines = [f'name = "revcorr_{name}"', f'identities = ["{stimuli.meta["base"]}"]', "", "[expressions]"]
    for t in trials:
        for side in range(len(stimuli.sides)):
            lines.append(f'{Path(stimuli.images[t - 1, side]).stem} = "{au_spec(stimuli, int(t), side)}"')
    lines += ["", "[render]", f"resolution = [{size}, {size}]", f"spp = {spp}", 'formats = ["png8"]', ""]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- analysis


#: ||k CI|| of the CI face, in noise SDs (module docstring).
CI_DISTANCE = 2.0


def ci_scale(stimuli: rc.StimulusSet, ci: np.ndarray) -> float:
    """k with ``||k CI|| = CI_DISTANCE sigma`` (module docstring); 0 for a zero CI."""
    norm = float(np.linalg.norm(ci))
    return CI_DISTANCE * stimuli.sigma / norm if norm > 0 else 0.0


def diverging(values: np.ndarray, limit: float) -> np.ndarray:
    """(n,) values -> (n, 3) float64 linear colours: blue (-limit) - white (0) - red (+limit)."""
    from pipeline.render.colour import srgb_decode

    x = np.clip(np.asarray(values, np.float64) / (limit if limit > 0 else 1.0), -1.0, 1.0)[:, None]
    srgb = np.where(x < 0, NEUTRAL + (COLD - NEUTRAL) * -x, NEUTRAL + (HOT - NEUTRAL) * x) / 255.0
    return srgb_decode(np.clip(srgb, 0, 1))


def heat_values(source: FaceSource, vector: np.ndarray) -> tuple[np.ndarray, str]:
    """(n,) float64 per-vertex change base -> ``vector`` and its label (module docstring)."""
    points0, colours0 = source.mesh(source.stimuli.base)
    points1, colours1 = source.mesh(vector)
    if source.stimuli.space == "texture":
        return (colours1 - colours0) @ LUMINANCE, "luminance change (linear Y)"
    normals = vertex_normals(points0, source.faces)
    return ((points1 - points0) * normals).sum(1), "displacement along the normal (mm)"


def colour_bar(height: int, limit: float, label: str, width: int = 130) -> Image.Image:
    """A vertical colour bar (top +limit, bottom -limit) with three ticks and ``label``."""
    from pipeline.render.raster import linear_to_srgb

    image = Image.new("RGB", (width, height), (255, 255, 255))
    top, bottom, x0, x1 = 40, height - 40, 14, 34
    ramp = np.linspace(1.0, -1.0, bottom - top)
    colours = linear_to_srgb(diverging(ramp * limit, limit))
    image.paste(Image.fromarray(np.repeat(colours[:, None, :], x1 - x0, axis=1)), (x0, top))
    draw = ImageDraw.Draw(image)
    draw.rectangle([x0, top, x1, bottom - 1], outline=(30, 30, 30))
    for frac, value in ((0.0, limit), (0.5, 0.0), (1.0, -limit)):
        y = top + frac * (bottom - top - 1)
        draw.line([(x1, y), (x1 + 5, y)], fill=(30, 30, 30))
        draw_text(draw, (x1 + 8, y), f"{value:+.3g}" if value else "0", 12, "lm")
    for i, line in enumerate(_wrap(label, 18)):
        draw_text(draw, (4, 4 + 14 * i), line, 11)
    return image


def _wrap(text: str, width: int) -> list[str]:
    lines, current = [], ""
    for word in text.split():
        if current and len(current) + 1 + len(word) > width:
            lines.append(current)
            current = word
        else:
            current = f"{current} {word}".strip()
    return lines + [current] if current else lines


def heat_map(source: FaceSource, vector: np.ndarray, size: int, title: str) -> tuple[Image.Image, float]:
    """The heat map figure of ``vector`` on the base face with a colour bar; returns (image, limit)."""
    values, label = heat_values(source, vector)
    limit = float(np.abs(values).max())
    points, _ = source.mesh(source.stimuli.base)
    view = source.view(size)
    face = render_srgb(points, source.faces, diverging(values, limit), view, HEAT_AMBIENT, BACKGROUND)
    bar = colour_bar(max(size, MIN_BAR), limit, label)
    image = Image.new("RGB", (size + bar.width, max(size, bar.height) + 28), (255, 255, 255))
    image.paste(Image.fromarray(face), (0, 28))
    image.paste(bar, (size, 28))
    draw_text(ImageDraw.Draw(image), ((size + bar.width) // 2, 6), title, 13, "ma")
    return image, limit


@dataclass(frozen=True)
class AnalysisReport:
    """folder : analysis folder; ci : the classification image; scale : k of the CI face;
    heat_limit : the heat map's colour-bar limit; files : written paths."""

    folder: Path
    ci: rc.ClassificationImage
    scale: float
    heat_limit: float
    files: list[Path]


def ci_table(ci: rc.ClassificationImage) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["label", "ci", "z"])
    for label, value, z in zip(ci.labels, ci.ci, ci.z):
        writer.writerow([label, repr(float(value)), repr(float(z))])
    return buffer.getvalue()


def analyse(project, name: str, responses: str | os.PathLike, method: str = "difference", size: int = 256,
            scale: float | None = None, allow_missing: bool = False) -> AnalysisReport:
    """The classification image of ``responses`` to study ``name``, its face (base -/+ k CI) and
    heat map, written into ``<study>/analysis/`` together."""
    folder = study_dir(project, name)
    stimuli = rc.read_stimulus_table(folder / "stimuli.npz")
    trials, answers = rc.read_responses(responses, stimuli, allow_missing)
    ci = rc.classification_image(stimuli, answers, trials, method)
    k = ci_scale(stimuli, ci.ci) if scale is None else float(scale)
    source = face_source(project, stimuli)
    lo, hi = np.clip(stimuli.base - k * ci.ci, *stimuli.bounds), np.clip(stimuli.base + k * ci.ci, *stimuli.bounds)
    view = source.view(size, [source.mesh(v)[0] for v in (lo, hi)])
    panels = [[render_vector(source, v, view) for v in (lo, stimuli.base, hi)]]
    face = panel_grid(panels, [""], [f"base - {k:.3g} CI", "base", f"base + {k:.3g} CI"],
                      f"Classification image ({stimuli.space}, {ci.n_trials} trials, {method})", label_width=0)
    heat, limit = heat_map(source, hi, size, f"base + {k:.3g} CI")
    out = folder / "analysis"
    with Staging() as staging:
        staging.write(out / "ci.csv", lambda tmp: tmp.write_text(ci_table(ci), encoding="utf-8"))
        staging.write(out / "ci.npz", lambda tmp: _save_ci(tmp, ci, k))
        staging.write(out / "ci_face.png", _png(face))
        staging.write(out / "ci_heatmap.png", _png(heat))
        files = staging.targets
    return AnalysisReport(out, ci, k, limit, files)


def _save_ci(tmp: Path, ci: rc.ClassificationImage, k: float) -> None:
    with open(tmp, "wb") as handle:
        np.savez(handle, ci=ci.ci, z=ci.z, labels=ci.labels, method=np.array(ci.method),
                 n_trials=np.int64(ci.n_trials), scale=np.float64(k))


def write_ci_face_layer(project, name: str, stimuli: rc.StimulusSet, vector: np.ndarray, description: str) -> Path:
    """``faces/<name>/face.usdc`` of a shape/texture study's vector (e.g. base + k CI), for the
    photoreal path (``facestim rig --face NAME`` then a design render)."""
    from pipeline.stages.face import load_model, write_face

    if stimuli.space == "au":
        raise InputError("an AU study's CI is an expression, not a face: use its weights as a preset")
    model = load_model(project)
    shape, texture = _floats(stimuli.meta["base_shape"]), _floats(stimuli.meta["base_texture"])
    target = shape if stimuli.space == "shape" else texture
    target[:len(vector)] = vector
    return write_face(project, name, model, Coefficients(shape, texture), description)
