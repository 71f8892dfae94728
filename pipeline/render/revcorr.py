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

A **dynamic** study (AU time curves, :func:`make_dynamic_study`) holds instead::

    stimuli.npz, stimuli.csv     the study and one row per clip with its AU curves' recipe
    curves.csv                   every frame's AU weights (pipeline.model.revcorr.curves_csv)
    videos/trial0001_plus.mp4    one clip per stimulus (H.264), and / or
    videos/frames/trial0001_plus/frame_0000.png
    analysis/ci.csv, ci.npy, ci.npz   the CI per time bin and AU (label, token, bin, start_s, end_s, ci, z)
    analysis/ci_heatmap.png      AU rows x time-bin columns, diverging, with a colour bar
    analysis/ci_expression.mp4, ci_frames.png, ci_curves.csv   base + k CI on the rig (:func:`ci_curves`)

Its clips are rendered by :class:`ClipRenderer` through the stimulus stage and Mitsuba (preview
quality), not by the fast rasteriser: a clip is the rig animated by ``blendShapeWeights`` time
samples, the path a photoreal clip would take too.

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


def _rig_aus(project, base: str, aus) -> tuple[Path, list[str], list[str]]:
    """(rig path, the rig's tokens, the study's AU tokens: ``aus`` or the rig's bilateral ones)."""
    path, rig = _rig_file(project, base)
    tokens = list(rig.head.tokens)
    chosen = [facs.parse_au(a) for a in aus] if aus else [t for t in tokens if not t.endswith(("_L", "_R"))]
    missing = [t for t in chosen if t not in tokens]
    if missing:
        raise InputError(f"{missing[0]} is not among the rig's {len(tokens)} blend shapes", path)
    return path, tokens, chosen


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
        path, tokens, chosen = _rig_aus(project, base, aus)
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


# ----------------------------------------------------------------------------- dynamic studies


#: Defaults of a dynamic study (``facestim revcorr stimuli --dynamic``): small enough to run here.
DYNAMIC_SIZE, DYNAMIC_SPP, DYNAMIC_FPS, DYNAMIC_DURATION, DYNAMIC_BINS = 256, 8, "12", 1.0, 4
#: CI method of a dynamic study unless one is asked for: pulse noise correlates across bins and AUs.
DYNAMIC_METHOD = "whitened"
#: Video outputs of a dynamic study: MP4 (H.264), PNG frame folders, or both.
VIDEO_OUTPUTS = {"mp4": ("mp4",), "png": ("png",), "both": ("mp4", "png")}
#: Cell size (pixels) of the dynamic CI heat map.
HEAT_CELL = 40


def make_dynamic_study(project, base: str, n_trials: int, seed: int = 0, pairs: bool = True, kind: str = "pulses",
                       aus=None, expression: str | None = None, duration=DYNAMIC_DURATION, fps=DYNAMIC_FPS,
                       n_bins: int = DYNAMIC_BINS, sigma: float | None = None, max_aus: int | None = None,
                       min_peak: float = rc.PULSE_MIN_PEAK) -> rc.DynamicStimulusSet:
    """A dynamic AU study on the rig ``faces/<base>/rig.usdc`` (nothing written; module
    :mod:`pipeline.model.revcorr`, "Dynamic variant" and "Pulses"): ``duration`` s at ``fps``, the
    base expression held constant, ``n_bins`` time bins. kind ``pulses`` (random AU curves per
    image, ``max_aus``, ``min_peak``) or ``bins`` (white noise per bin, ``sigma``, default 0.25)."""
    if kind not in rc.DYNAMIC_KINDS:
        raise InputError(f"--curves must be one of {', '.join(rc.DYNAMIC_KINDS)}, got {kind!r}")
    if kind == "pulses" and sigma is not None:
        raise InputError("--sigma applies to --curves bins (pulses take --max-aus and --min-peak)")
    if kind == "bins" and max_aus is not None:
        raise InputError("--max-aus applies to --curves pulses")
    path, tokens, chosen = _rig_aus(project, base, aus)
    frames = facs.frame_count(fps, duration)
    if frames < 2:
        raise InputError(f"a clip of {duration!r} s at {fps} fps has {frames} frame (need at least 2)")
    full = facs.weight_vector(expression or "neutral", tokens)
    base_curves = np.tile(full[[tokens.index(t) for t in chosen]], (frames, 1))
    meta = {"base": base, "rig": str(path), "expression": expression or "neutral", "duration": repr(float(duration))}
    if kind == "bins":
        return rc.make_dynamic_stimuli(chosen, base_curves, n_bins, n_trials, DEFAULT_SIGMA["au"] if sigma is None
                                       else sigma, seed, pairs, str(fps), meta)
    return rc.make_pulse_stimuli(chosen, base_curves, n_bins, n_trials, seed, pairs, str(fps), max_aus, min_peak, meta)


class ClipRenderer:
    """Renders AU curves on a study's base rig through the stimulus stage and Mitsuba (preview):
    the stage is built once (the rig referenced, default camera and studio lights, no gaze);
    per clip the study's tokens' weights (the other tokens at the base expression's weights) are
    authored as ``blendShapeWeights`` time samples (time code = frame) in the session layer (at the
    stage's time-code rate, so USD does not rescale them), and
    each frame is ``StageRenderer.update`` at its time code and a render (one scene build per
    study). Frames: (h, w, 3) uint8 sRGB, exposure 0 EV, clipped."""

    def __init__(self, project, stimuli: rc.DynamicStimulusSet, folder: Path, size: int, spp: int):
        from pipeline.render.design import (DEFAULT_LIGHTS, Camera, Design, Expression, Gaze, Lighting, Pose,
                                            RenderSettings, View)
        from pipeline.usd import stimulus_layer as sl

        if size < 16 or size % 2:
            raise InputError(f"--size must be an even number of pixels >= 16 (H.264 needs even sizes), got {size}")
        if spp < 1:
            raise InputError(f"--spp must be >= 1, got {spp}")
        base = stimuli.meta["base"]
        path, rig = _rig_file(project, base)
        self.head = rig.head
        self.stimuli = stimuli
        tokens = list(self.head.tokens)
        missing = [t for t in stimuli.tokens.tolist() if t not in tokens]
        if missing:
            raise InputError(f"{missing[0]} of the study is not among the rig's blend shapes", path)
        self.full = facs.weight_vector(stimuli.meta.get("expression") or "neutral", tokens)
        self.columns = [tokens.index(t) for t in stimuli.tokens.tolist()]
        design = Design(f"revcorr_{base}", None, (base,), {"neutral": Expression("neutral", "neutral", ())},
                        {"none": Gaze("none")}, {"upright": Pose("upright")}, {"frontal": View("frontal")},
                        {"studio": Lighting("studio", DEFAULT_LIGHTS)}, Camera(),
                        RenderSettings(size, size, spp, 0, "preview"))
        self.animation = sl.ANIMATION
        self.stage = sl.build_stimulus_stage(design, sl.inspect_rigs({base: path}), folder / "stimulus.usda")
        self.options = (size, spp)
        self.renderer = None
        self.build_seconds = 0.0

    def weights(self, curves: np.ndarray) -> np.ndarray:
        """(f, m) study-token curves -> (f, n_tokens) rig weights (other tokens: the base expression)."""
        out = np.tile(self.full, (len(curves), 1))
        out[:, self.columns] = curves
        return out

    def frames(self, curves: np.ndarray) -> list[np.ndarray]:
        """The clip of ``curves`` (f, m) weights of the study's tokens per frame."""
        from pxr import Usd, Vt

        from pipeline.model.rig import animation_weights
        from pipeline.render.bridge import RenderOptions, StageRenderer
        from pipeline.render.colour import expose, srgb_encode

        samples = facs.Samples(facs.parse_fps(self.stimuli.fps), tuple(self.head.tokens), self.weights(curves))
        session = self.stage.GetSessionLayer()
        session.Clear()
        # the session layer's own rate must be the stage's, or USD rescales its time codes (24 -> the rigs' rate)
        session.timeCodesPerSecond = self.stage.GetTimeCodesPerSecond()
        with Usd.EditContext(self.stage, session):
            attr = self.stage.GetPrimAtPath(self.animation).GetAttribute("blendShapeWeights")
            for code, w in animation_weights(self.head, samples).items():
                attr.Set(Vt.FloatArray.FromNumpy(np.ascontiguousarray(w, np.float32)), Usd.TimeCode(code))
        out = []
        for k in range(len(curves)):
            time_code = Usd.TimeCode(float(k))
            if self.renderer is None:
                start = time.perf_counter()
                size, spp = self.options
                self.renderer = StageRenderer(self.stage, RenderOptions(width=size, height=size, spp=spp,
                                                                        quality="preview"), time_code)
                self.build_seconds = time.perf_counter() - start
            else:
                self.renderer.update(self.stage, time_code)
            image = expose(self.renderer.render()).image
            out.append(np.round(srgb_encode(image) * 255).astype(np.uint8))
        return out


def _write_clip(staging: Staging, folder: Path, name: str, frames: list[np.ndarray], fps, outputs) -> list[Path]:
    """``folder/<name>`` (MP4) and / or ``folder/frames/<stem>/frame_NNNN.png``."""
    from pipeline.render.morph import encode_mp4

    files = []
    if "mp4" in outputs:
        rate = facs.parse_fps(fps)
        files.append(staging.write(folder / name, lambda tmp: encode_mp4(tmp, frames, rate)))
    if "png" in outputs:
        stem = Path(name).stem
        for k, frame in enumerate(frames):
            files.append(staging.write(folder / "frames" / stem / f"frame_{k:04d}.png", _png(frame)))
    return files


@dataclass(frozen=True)
class DynamicStimuliReport:
    """folder; stimuli; videos : clips rendered; frames : frames rendered; build_seconds : the
    Mitsuba scene build (once); seconds_per_trial : mean render + encode time per trial (both
    clips of a pair), the build excluded (0 when nothing rendered)."""

    folder: Path
    stimuli: rc.DynamicStimulusSet
    videos: int
    frames: int
    build_seconds: float
    seconds_per_trial: float


def write_dynamic_study(project, name: str, stimuli: rc.DynamicStimulusSet, size: int = DYNAMIC_SIZE,
                        spp: int = DYNAMIC_SPP, outputs=("mp4",), render: bool = True, limit: int | None = None,
                        force: bool = False) -> DynamicStimuliReport:
    """Write the dynamic study ``name``: stimuli.npz, stimuli.csv (one row per clip with its AU
    curves' recipe), curves.csv (every frame's weights) and, with ``render``, one clip per image
    (``videos/trial0001_plus.mp4`` and / or ``videos/frames/trial0001_plus/frame_0000.png``), the
    first ``limit`` trials only when given. Files appear together or not at all; an existing study
    is an InputError unless ``force`` (then its old videos and frame folders are replaced)."""
    bad = [o for o in outputs if o not in ("mp4", "png")]
    if bad or not outputs:
        raise InputError(f"video outputs must be mp4 and / or png, got {', '.join(outputs) or 'none'}")
    folder = study_dir(project, name)
    if (folder / "stimuli.npz").exists() and not force:
        raise InputError(f"study {name!r} exists (give --force to replace it)", folder / "stimuli.npz")
    clips = ClipRenderer(project, stimuli, folder, size, spp) if render else None
    trials = (stimuli.trials if limit is None else stimuli.trials[:limit]) if render else []
    videos = frames = 0
    start = time.perf_counter()
    with Staging() as staging:
        for t in trials:
            for side in range(len(stimuli.sides)):
                clip = clips.frames(stimuli.curves(int(t), side))
                _write_clip(staging, folder / "videos", stimuli.images[t - 1, side], clip, stimuli.fps, outputs)
                videos += 1
                frames += len(clip)
        build = clips.build_seconds if clips is not None else 0.0
        seconds = (time.perf_counter() - start - build) / len(trials) if len(trials) else 0.0
        rc.write_stimulus_table(folder, stimuli, staging)
        keep = set(staging.targets)
    if force and (folder / "videos").is_dir():
        for path in sorted((folder / "videos").rglob("*"), reverse=True):   # files before their folders
            if path.is_file() and path not in keep:
                path.unlink()
            elif path.is_dir() and not any(path.iterdir()):
                path.rmdir()
    return DynamicStimuliReport(folder, stimuli, videos, frames, build, seconds)


def dynamic_template(text: str, stimuli: rc.DynamicStimulusSet) -> np.ndarray:
    """A planted template over (bin, token), flattened: ``"AU12@bin2=1,AU04@bin0-1=-0.5,AU01=0.3"``
    (``TOKEN@binK``, ``TOKEN@binA-B`` a range of bins, ``TOKEN`` every bin; others 0)."""
    tokens = stimuli.tokens.tolist()
    template = np.zeros((stimuli.n_bins, len(tokens)))
    for part in filter(None, (p.strip() for p in text.split(","))):
        label, sep, weight = part.partition("=")
        token, at, bins = label.strip().partition("@")
        try:
            value = float(weight)
            token = facs.parse_au(token) if token else token
        except (ValueError, InputError):
            value = None
        if not sep or value is None or token not in tokens:
            raise InputError(f"--template: {part!r} is not TOKEN[@binK or @binA-B]=WEIGHT with an AU of the study "
                             f"({', '.join(tokens)})")
        if at:
            first, dash, last = bins.removeprefix("bin").partition("-")
            try:
                lo, hi = int(first), int(last) if dash else int(first)
            except ValueError:
                lo, hi = -1, -1
            if not 0 <= lo <= hi < stimuli.n_bins:
                raise InputError(f"--template: {part!r}: the study has bins 0-{stimuli.n_bins - 1}")
            template[lo:hi + 1, tokens.index(token)] = value
        else:
            template[:, tokens.index(token)] = value
    return template.ravel()


def ci_curves(stimuli: rc.DynamicStimulusSet, ci: np.ndarray, scale: float | None = None) -> tuple[np.ndarray, float]:
    """((f, m) weights, k): the CI expression ``clip(base + k CI)`` per frame, CI constant within
    each bin; k (default) puts the CI's largest absolute value at weight 1 (the strongest AU x
    time cell is a full action)."""
    peak = float(np.abs(ci).max())
    k = (1.0 / peak if peak > 0 else 0.0) if scale is None else float(scale)
    return np.clip(stimuli.base_curves + k * stimuli.frame_curves(ci), 0.0, 1.0), k


def dynamic_heat_map(stimuli: rc.DynamicStimulusSet, values: np.ndarray, title: str,
                     label: str = "CI (AU weight)") -> tuple[Image.Image, float]:
    """(n_bins, m) values as a heat map: AU rows x time-bin columns (labelled with their frame
    times), diverging blue-white-red symmetric about 0, with a colour bar; returns (image, limit)."""
    from pipeline.render.raster import linear_to_srgb

    values = np.asarray(values, np.float64).reshape(stimuli.n_bins, len(stimuli.tokens))
    limit = float(np.abs(values).max())
    rows, cols = len(stimuli.tokens), stimuli.n_bins
    cells = linear_to_srgb(diverging(values.T.ravel(), limit)).reshape(rows, cols, 3)
    grid = np.repeat(np.repeat(cells, HEAT_CELL, 0), HEAT_CELL, 1)
    left, top, bottom = 64, 34, 44
    bar = colour_bar(max(MIN_BAR, rows * HEAT_CELL), limit, label)
    width = left + cols * HEAT_CELL + 10 + bar.width
    image = Image.new("RGB", (max(width, 260), top + max(rows * HEAT_CELL + bottom, bar.height)), (255, 255, 255))
    image.paste(Image.fromarray(grid.astype(np.uint8)), (left, top))
    image.paste(bar, (left + cols * HEAT_CELL + 10, top))
    draw = ImageDraw.Draw(image)
    draw.rectangle([left - 1, top - 1, left + cols * HEAT_CELL, top + rows * HEAT_CELL], outline=(30, 30, 30))
    for i, token in enumerate(stimuli.tokens.tolist()):
        draw_text(draw, (left - 6, top + i * HEAT_CELL + HEAT_CELL // 2), token, 12, "rm")
    for j, (a, b) in enumerate(stimuli.bin_edges()):
        draw_text(draw, (left + j * HEAT_CELL + HEAT_CELL // 2, top + rows * HEAT_CELL + 4), f"{a:.2f}", 10, "ma")
    draw_text(draw, (left + cols * HEAT_CELL // 2, top + rows * HEAT_CELL + 20), "time bin start (s)", 11, "ma")
    draw_text(draw, (image.width // 2, 6), title, 13, "ma")
    return image, limit


def dynamic_ci_table(stimuli: rc.DynamicStimulusSet, ci: rc.ClassificationImage) -> str:
    """``label,token,bin,start_s,end_s,ci,z``, one row per (bin, token) in flattened order."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["label", "token", "bin", "start_s", "end_s", "ci", "z"])
    edges = stimuli.bin_edges()
    m = len(stimuli.tokens)
    for i, (label, value, z) in enumerate(zip(ci.labels, ci.ci, ci.z)):
        b, token = divmod(i, m)
        writer.writerow([label, stimuli.tokens[token], b, repr(float(edges[b, 0])), repr(float(edges[b, 1])),
                         repr(float(value)), repr(float(z))])
    return buffer.getvalue()


def analyse_dynamic(project, name: str, responses: str | os.PathLike, method: str = DYNAMIC_METHOD,
                    size: int = DYNAMIC_SIZE, spp: int = DYNAMIC_SPP, scale: float | None = None,
                    allow_missing: bool = False, video: bool = True) -> AnalysisReport:
    """The per-bin classification image of ``responses`` to the dynamic study ``name``, written to
    ``<study>/analysis/`` together: ci.csv (label, token, bin, start_s, end_s, ci, z), ci.npy
    ((n_bins, m) CI), ci.npz (ci, z per bin, tokens, bin edges, method, trials, k),
    ci_heatmap.png (AU rows x time bins, colour bar), ci_curves.csv (the CI expression's weights per
    frame) and, with ``video``, ci_expression.mp4 and ci_frames.png (the CI expression on the base
    rig, :func:`ci_curves`; the panels: the middle frame of every bin). report.scale is k,
    report.heat_limit the heat map's limit."""
    folder = study_dir(project, name)
    stimuli = rc.read_stimulus_table(folder / "stimuli.npz")
    if not isinstance(stimuli, rc.DynamicStimulusSet):
        raise InputError(f"study {name!r} is a static study (analyse it without --dynamic)", folder / "stimuli.npz")
    trials, answers = rc.read_responses(responses, stimuli, allow_missing)
    ci = rc.classification_image(stimuli, answers, trials, method)
    per_bin = stimuli.per_bin(ci.ci)
    curves, k = ci_curves(stimuli, ci.ci, scale)
    heat, limit = dynamic_heat_map(stimuli, per_bin, f"Classification image ({stimuli.kind}, {ci.n_trials} trials, "
                                                     f"{method})")
    out = folder / "analysis"
    frames = ClipRenderer(project, stimuli, out, size, spp).frames(curves) if video else []
    with Staging() as staging:
        staging.write(out / "ci.csv", lambda tmp: tmp.write_text(dynamic_ci_table(stimuli, ci), encoding="utf-8"))
        staging.write(out / "ci.npy", lambda tmp: _save_npy(tmp, per_bin))
        staging.write(out / "ci.npz", lambda tmp: _save_dynamic_ci(tmp, stimuli, ci, k))
        staging.write(out / "ci_heatmap.png", _png(heat))
        table = facs.Samples(facs.parse_fps(stimuli.fps), tuple(stimuli.tokens.tolist()), curves).to_csv()
        staging.write(out / "ci_curves.csv", lambda tmp: tmp.write_text(table, encoding="utf-8"))
        if frames:
            _write_clip(staging, out, "ci_expression.mp4", frames, stimuli.fps, ("mp4",))
            middle = [frames[int(np.flatnonzero(stimuli.bins == b)[len(np.flatnonzero(stimuli.bins == b)) // 2])]
                      for b in range(stimuli.n_bins)]
            strip = panel_grid([middle], [""], [f"{a:.2f}-{b:.2f} s" for a, b in stimuli.bin_edges()],
                               f"CI expression: base + {k:.3g} CI", label_width=0)
            staging.write(out / "ci_frames.png", _png(strip))
        files = staging.targets
    if not frames:   # an earlier analysis's clip would not show this CI
        for stale in ("ci_expression.mp4", "ci_frames.png"):
            (out / stale).unlink(missing_ok=True)
    return AnalysisReport(out, ci, k, limit, files)


def _save_npy(tmp: Path, array: np.ndarray) -> None:
    with open(tmp, "wb") as handle:
        np.save(handle, array)


def _save_dynamic_ci(tmp: Path, stimuli: rc.DynamicStimulusSet, ci: rc.ClassificationImage, k: float) -> None:
    with open(tmp, "wb") as handle:
        np.savez(handle, ci=stimuli.per_bin(ci.ci), z=stimuli.per_bin(ci.z), tokens=stimuli.tokens,
                 bin_edges=stimuli.bin_edges(), method=np.array(ci.method), n_trials=np.int64(ci.n_trials),
                 scale=np.float64(k))
