"""Morph videos: key-framed identity, expression, gaze, head pose and camera rendered frame by frame
through the Mitsuba bridge, encoded as MP4 (H.264, exact frame rate) and optionally GIF, with every
frame's recipe in manifest.csv (issue 11 item 1; the maths: :mod:`pipeline.model.morph`).

A **morph file** (TOML; the ``camera``, ``lighting`` and ``render`` tables are those of a design
file, :mod:`pipeline.render.design`, read by the same code)::

    name = "female_to_male"          # renders/<name>/ (default: the file's stem)
    frames = 60                      # number of frames (>= 1)
    fps = 30                         # exact rate: an integer, a decimal or "30000/1001"
    easing = "smoothstep"            # default easing of every track (pipeline.model.morph.EASINGS)
    outputs = ["mp4", "png"]         # any of mp4, gif, png (png: every frame, frames/frame_0000.png);
                                     # the default is ["mp4", "png"]
    presets = "presets.toml"         # optional expression presets (relative to this file)

    identity = [{t = 0, face = "average_female"}, {t = 1, face = "average_male"}]
    # shape = [...] / texture = [...]: the same keys for shape or texture alone (default: identity);
    # a strength key: {t = 0, face = "alice", strength = -1, reference = "mean"} (anti-face), where
    # "mean" is the model mean (made from zero coefficients when faces/mean/ has no rig); a point of the
    # model: {t = 1, face = "pc1plus", coefficients = {shape = [2.0], texture = [1.0]}} (SD units):
    # faces/pc1plus/ is made by the face and rig stages before rendering (make_coefficient_rigs)
    expression = [{t = 0, spec = "neutral"}, {t = 1, spec = "happiness", easing = "cubic"}]
    gaze = [{t = 0, azimuth = 0}, {t = 1, azimuth = 15, elevation = 5}]   # degrees; distance mm
    # or gaze points: [{t = 0, target = [0, 30, 700]}, {t = 1, target = [200, 30, 300]}] (mm, head frame)
    pose = [{t = 0, yaw = 0}, {t = 1, yaw = 20}]                          # degrees (design poses)
    view = [{t = 0, azimuth = 0}, {t = 1, azimuth = 30}]                  # camera orbit (design views)

    [timing]                         # per-region / per-AU clocks of the expression (start, end)
    brows = [0.0, 0.6]
    mouth = [0.3, 1.0]

    [camera]   distance = 700 ...    # as in a design
    [lighting.studio]  key = {...}   # one lighting level, as in a design (default: studio)
    [render]   resolution = [256, 256], spp = 16, seed = 0, quality = "preview"

Every key takes ``t`` (normalised time, 0 = first frame, 1 = last) and optionally ``easing`` (of
the segment starting there). Tracks left out hold still: identity the first face, neutral
expression, the rig's own eye pose, upright head, frontal view. A gaze track needs rigs with eyes.

**Identity in the rig.** All rigs of a project share the generic head topology, so a frame's head
is the affine mix of the sources' rigs (:func:`pipeline.model.morph.mix_arrays`) -- neutral
vertices and AU offsets (posed: ``sum_j w_j evaluate_rig(rig_j, weights)``, the same by
linearity), eye rotation centres and eye meshes by the shape weights, the albedo texture (linear
values, clipped to [0, 1]) by the texture weights. The face's identity itself lives in the model
(exact: :mod:`pipeline.model.morph`); the rig mix approximates the rig of the mixed face, because
the rig stage is not linear in its face (the head fit, AU deformation transfer, the eye and lid
fit): benchmarks/bench_morph.py --midpoint measures 0.08 mm RMS / 0.7 mm max on the neutral head
and up to 0.14 mm RMS per AU (AU45) for the demo's two averages. Faces given by coefficients
get a real rig each (:func:`make_coefficient_rigs`), as do continuum steps (:func:`continuum_faces`).

**Rendering.** The stimulus stage (:func:`pipeline.usd.stimulus_layer.build_stimulus_stage`, the
first source's rig) is built once, unsaved; per frame the head's points (posed, with the stage's
blend-shape weights set to 0), the eyes' translate / orient / mesh points, the face's and the
camera's transforms are authored as defaults in the session layer, and
:meth:`pipeline.render.bridge.StageRenderer.update` moves the scene (no rebuild); the texture
is set in the scene's parameters. Every frame uses the same seed (no noise flicker). Frames are
kept in memory (15 bytes per pixel: the float32 render and its 8-bit encoding; 60 frames at 256^2
~59 MB) and encoded at the end; all files land together
(:class:`pipeline.atomic.Staging`) so a failure leaves the folder as it was.

**Video.** MP4: H.264 (libx264, yuv420p, so width and height must be even) through the ffmpeg that
the ``imageio-ffmpeg`` wheel ships, the rate passed as an exact fraction; GIF (Pillow): per-frame
durations in GIF's 10 ms units, rounded so their running sum stays within 5 ms of ``k / fps``.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import time
import tomllib
from dataclasses import dataclass, field, replace
from fractions import Fraction
from pathlib import Path

import numpy as np

from pipeline.errors import ExpressionError, InputError, read_text_file
from pipeline.model import morph as mm
from pipeline.model.facs import all_presets, parse_expression, parse_fps

logger = logging.getLogger(__name__)

OUTPUTS = ("mp4", "gif", "png")
#: What a morph writes unless its file says otherwise: the frames (PNG) and the MP4.
DEFAULT_OUTPUTS = ("mp4", "png")
#: The face name of the model mean: a strength key's default reference; made from zero coefficients
#: when the project has no faces/mean/rig.usdc.
MEAN = "mean"
MANIFEST = "manifest.csv"
FRAME_TRACKS = ("gaze", "pose", "view")
_TOP_KEYS = ("name", "frames", "fps", "easing", "outputs", "presets", "identity", "shape", "texture", "expression",
             "gaze", "pose", "view", "timing", "camera", "lighting", "render")
_VECTOR_KEYS = {"gaze": ("azimuth", "elevation", "distance"), "pose": ("yaw", "pitch", "roll"),
                "view": ("azimuth", "elevation", "distance")}
_RENDER_KEYS = ("resolution", "spp", "seed", "quality")


class MorphSpecError(mm.MorphError):
    """A morph file that cannot be used (names the file and the entry)."""


@dataclass(frozen=True, eq=False)
class MorphSpec:
    """A parsed morph file (module docstring)."""

    name: str
    path: Path | None
    frames: int
    fps: Fraction
    outputs: tuple[str, ...]
    sources: tuple[str, ...]              # face names, shape and texture sources together
    shape: mm.Track                       # (n_sources,) affine weights
    texture: mm.Track
    expression: mm.ExpressionTrack | None
    tracks: dict = field(default_factory=dict)   # gaze / pose / view -> Track of (3,) values
    design: object = None                 # pipeline.render.design.Design (camera, lighting, render)
    folder: str = ""                      # below <project>/renders/ (default: the name)
    recipe: dict = field(default_factory=dict)   # what the frames depend on, for the recipe hash
    coefficients: dict = field(default_factory=dict)   # face -> (shape, texture) SD-unit coefficients to make
    gaze_by_target: bool = False          # gaze keys are points [x, y, z] (mm, head frame), not angles

    @property
    def times(self) -> np.ndarray:
        return mm.frame_times(self.frames)


def _fail(path, message: str) -> MorphSpecError:
    return MorphSpecError(message, path)


def _keys_list(path, data: dict, name: str) -> list[dict]:
    value = data[name]
    if not isinstance(value, list) or not value or not all(isinstance(v, dict) for v in value):
        raise _fail(path, f"{name} must be a list of key-frame tables, e.g. [{{t = 0, ...}}, {{t = 1, ...}}]")
    times = []
    for i, key in enumerate(value, 1):
        if "t" not in key:
            raise _fail(path, f"{name}: key {i} has no t (normalised time in [0, 1])")
        times.append(key["t"])
    try:
        mm.check_times(times, name)
    except mm.MorphError as exc:
        raise _fail(path, exc.problem) from None
    return value


def _check_key(path, name: str, i: int, key: dict, allowed: tuple[str, ...]) -> None:
    unknown = sorted(set(key) - set(allowed) - {"t", "easing"})
    if unknown:
        raise _fail(path, f"{name}: key {i}: unknown entry {unknown[0]!r} (entries: t, easing, {', '.join(allowed)})")


def _number(path, value, where: str) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise _fail(path, f"{where} {value!r} is not a finite number")
    return float(value)


def parse_morph(text: str, path: str | os.PathLike | None = None, name: str | None = None) -> MorphSpec:
    """A morph spec from its TOML text (format: module docstring); MorphSpecError naming ``path``."""
    path = None if path is None else Path(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise _fail(path, f"not a TOML file: {str(exc).splitlines()[0]}") from None
    return parse_morph_data(data, path, name)


def design_morphs(design) -> list[MorphSpec]:
    """The ``[morphs.NAME]`` tables of a design (:class:`pipeline.render.design.Design`), each a
    morph file's keys without name, presets, camera and render (the design's are used; ``lighting``
    names one of its lighting levels, default the first; an expression key's ``spec`` may name one
    of its expression levels). Rendered into ``renders/<design>/<NAME>/``. DesignError naming the
    design file and the morph."""
    from pipeline.render.design import DesignError

    out = []
    for name, table in design.morphs.items():
        try:
            out.append(parse_morph_data(dict(table), design.path, name, design))
        except mm.MorphError as exc:
            raise DesignError(f"morphs.{name}: {exc.problem}", design.path) from None
    return out


#: Keys of a design's [morphs.NAME] table (the others come from the design).
DESIGN_MORPH_KEYS = ("frames", "fps", "easing", "outputs", "identity", "shape", "texture", "expression", "gaze",
                     "pose", "view", "timing", "lighting")


def _coefficient_table(path, value, where: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(shape, texture) of ``{shape = [...], texture = [...]}`` (SD units; either may be left out)."""
    if not isinstance(value, dict) or not value or set(value) - {"shape", "texture"}:
        raise _fail(path, f"{where} must be a table {{shape = [c1, c2, ...], texture = [...]}} (SD units)")
    out = []
    for part in ("shape", "texture"):
        numbers = value.get(part, [])
        if not isinstance(numbers, list):
            raise _fail(path, f"{where}.{part} must be a list of numbers")
        out.append(tuple(_number(path, v, f"{where}.{part}[{j}]") for j, v in enumerate(numbers)))
    return out[0], out[1]


def _design_tables(path: Path | None, data: dict, folder: Path):
    """(Camera, RenderSettings, {level: Lighting}) of a morph file's camera / render / lighting
    tables, read by the design's own readers (:mod:`pipeline.render.design`)."""
    from pipeline.render import design as dz

    reader = dz._Reader(path)
    try:
        camera = dz._camera(reader, data.get("camera", {}))
        render = data.get("render", {})
        if not isinstance(render, dict):
            raise _fail(path, "render must be a table")
        bad = sorted(set(render) - set(_RENDER_KEYS))
        if bad:
            raise _fail(path, f"render: unknown key {bad[0]!r} (keys: {', '.join(_RENDER_KEYS)})")
        render = dz._render(reader, render)
        if "lighting" in data:
            raw = data["lighting"]
            if not isinstance(raw, dict) or len(raw) != 1:
                raise _fail(path, "lighting must hold one lighting level ([lighting.NAME])")
            (level, lights), = raw.items()
            lighting = {reader.name(level, "lighting"): dz._lighting(reader, level, lights, folder)}
        else:
            lighting = {"studio": dz.Lighting("studio", dz.DEFAULT_LIGHTS)}
    except dz.DesignError as exc:
        raise MorphSpecError(exc.problem, path) from None
    return camera, render, lighting


def parse_morph_data(data: dict, path: Path | None, name: str | None = None, base=None) -> MorphSpec:
    """A morph spec from its parsed TOML tables; ``base``: the design it is part of (:func:`design_morphs`)."""
    from pipeline.project import check_name
    from pipeline.render import design as dz

    folder = path.parent if path is not None else Path.cwd()
    allowed = DESIGN_MORPH_KEYS if base is not None else _TOP_KEYS
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise _fail(path, f"unknown key {unknown[0]!r} (keys: {', '.join(allowed)})")
    spec_name = data.get("name", name or (path.stem if path is not None else "morph"))
    try:
        check_name(spec_name, "morph name")
    except InputError as exc:
        raise _fail(path, exc.problem) from None
    frames = data.get("frames", 60)
    if not isinstance(frames, int) or isinstance(frames, bool) or not 1 <= frames <= 100_000:
        raise _fail(path, f"frames must be an integer from 1 to 100000, got {frames!r}")
    try:
        fps = parse_fps(data.get("fps", 30))
    except ExpressionError as exc:
        raise _fail(path, f"fps: {exc.problem}") from None
    easing = data.get("easing", "linear")
    try:
        mm.check_easing(easing, "easing")
    except mm.MorphError as exc:
        raise _fail(path, exc.problem) from None
    outputs = data.get("outputs", list(DEFAULT_OUTPUTS))
    if not isinstance(outputs, list) or not outputs or any(o not in OUTPUTS for o in outputs):
        raise _fail(path, f"outputs {outputs!r}: give a non-empty list of {', '.join(OUTPUTS)}")

    # identity: shape and texture tracks of affine source weights
    if "identity" not in data and not ("shape" in data and "texture" in data):
        raise _fail(path, "no identity: give identity = [{t = 0, face = \"NAME\"}, ...] (or both shape and texture)")
    raw_keys = {}
    coefficients: dict[str, tuple] = {}
    for part in ("identity", "shape", "texture"):
        if part in data:
            keys = []
            for i, key in enumerate(_keys_list(path, data, part), 1):
                _check_key(path, part, i, key, ("face", "strength", "reference", "coefficients"))
                face = key.get("face")
                if "coefficients" in key:
                    given = _coefficient_table(path, key["coefficients"], f"{part}: key {i} coefficients")
                    if coefficients.setdefault(face, given) != given:
                        raise _fail(path, f"{part}: key {i} gives face {face!r} other coefficients than an earlier key")
                for what, value in (("face", face), ("reference", key.get("reference", "mean"))):
                    try:
                        check_name(value if isinstance(value, str) else repr(value), f"{part}: key {i} {what}")
                    except InputError as exc:
                        raise _fail(path, exc.problem) from None
                strength = _number(path, key.get("strength", 1.0), f"{part}: key {i} strength")
                keys.append(mm.IdentityKey(float(key["t"]), face, strength,
                                           key.get("reference", MEAN if strength != 1.0 else None),
                                           key.get("easing")))
            raw_keys[part] = keys
    built = {}
    try:
        for part in ("shape", "texture"):
            built[part] = mm.identity_track(part, raw_keys.get(part, raw_keys.get("identity")), easing)
    except mm.MorphError as exc:
        raise _fail(path, exc.problem) from None
    sources = tuple(dict.fromkeys(built["shape"][0] + built["texture"][0]))

    def widen(part):   # weights over all sources
        names, track = built[part]
        index = [sources.index(n) for n in names]
        keys = []
        for k in track.keys:
            w = np.zeros(len(sources))
            w[index] = k.value
            keys.append(mm.Key(k.t, w, k.easing))
        return mm.Track(part, tuple(keys), easing)

    # expression
    expression = None
    if "presets" in data:
        if not isinstance(data["presets"], str):
            raise _fail(path, "presets must be the name of a presets file")
        try:
            presets = all_presets(folder / data["presets"])
        except ExpressionError as exc:
            raise MorphSpecError(exc.problem, exc.path or path) from None
    else:
        presets = base.presets if base is not None else all_presets()
    levels = {n: level.spec for n, level in base.expressions.items()} if base is not None else {}
    timing = {}
    if "timing" in data:
        if not isinstance(data["timing"], dict):
            raise _fail(path, "timing must be a table: region or AU = [start, end]")
        for key, value in data["timing"].items():
            if not (isinstance(value, list) and len(value) == 2):
                raise _fail(path, f"timing.{key} must be [start, end] (normalised times)")
            try:
                timing[key] = mm.Window(*(_number(path, v, f"timing.{key}") for v in value))
            except mm.MorphError as exc:
                raise _fail(path, f"timing.{key}: {exc.problem}") from None
    if "expression" in data:
        keys = _keys_list(path, data, "expression")
        weights = []
        for i, key in enumerate(keys, 1):
            _check_key(path, "expression", i, key, ("spec",))
            if not isinstance(key.get("spec"), str):
                raise _fail(path, f"expression: key {i} needs spec = \"6C+12E\" or a preset name")
            try:
                weights.append(parse_expression(levels.get(key["spec"], key["spec"]), presets))
            except ExpressionError as exc:
                raise _fail(path, f"expression: key {i}: {exc.problem}") from None
        try:
            expression = mm.ExpressionTrack.from_weights([float(k["t"]) for k in keys], weights, easing,
                                                         [k.get("easing") for k in keys], timing)
        except mm.MorphError as exc:
            raise _fail(path, exc.problem) from None
    elif timing:
        raise _fail(path, "timing is given but there is no expression track")

    # design tables: camera, lighting, render
    if base is not None:
        level = data.get("lighting", next(iter(base.lighting)))
        if level not in base.lighting:
            raise _fail(path, f"lighting {level!r} is not a lighting level of the design ({', '.join(base.lighting)})")
        camera, render, lighting = base.camera, base.render, {level: base.lighting[level]}
    else:
        camera, render, lighting = _design_tables(path, data, folder)

    tracks = {}
    gaze_by_target = False
    defaults = {"gaze": (0.0, 0.0, camera.distance), "pose": (0.0, 0.0, 0.0), "view": (0.0, 0.0, camera.distance)}
    for track_name in FRAME_TRACKS:
        if track_name not in data:
            continue
        fields = _VECTOR_KEYS[track_name]
        raw = _keys_list(path, data, track_name)
        by_target = track_name == "gaze" and any("target" in k for k in raw)
        keys = []
        for i, key in enumerate(raw, 1):
            if by_target:   # a gaze point [x, y, z] mm, head frame, at every key
                target = key.get("target")
                if not (isinstance(target, list) and len(target) == 3):
                    raise _fail(path, f"gaze: key {i} needs target = [x, y, z] (mm, head frame): the gaze keys give "
                                      "target points or angles, not both")
                _check_key(path, track_name, i, key, ("target",))
                value = [_number(path, v, f"gaze: key {i} target") for v in target]
                keys.append(mm.Key(float(key["t"]), value, key.get("easing")))
                continue
            _check_key(path, track_name, i, key, fields)
            value = [_number(path, key.get(f, d), f"{track_name}: key {i} {f}")
                     for f, d in zip(fields, defaults[track_name])]
            if fields[-1] == "distance" and value[-1] <= 0:
                raise _fail(path, f"{track_name}: key {i} distance must be > 0 mm, got {value[-1]:g}")
            keys.append(mm.Key(float(key["t"]), value, key.get("easing")))
        if by_target:
            gaze_by_target = True
        try:
            tracks[track_name] = mm.Track(track_name, tuple(keys), easing)
        except mm.MorphError as exc:
            raise _fail(path, exc.problem) from None
    if "mp4" in outputs and (render.width % 2 or render.height % 2):
        raise _fail(path, f"an H.264 MP4 needs an even width and height, got {render.width} x {render.height}")
    try:
        shape, texture = widen("shape"), widen("texture")
    except mm.MorphError as exc:
        raise _fail(path, exc.problem) from None
    design = dz.Design(spec_name, path, (sources[0],), {"neutral": dz.Expression("neutral", "neutral", ())},
                       {dz.NO_GAZE: dz.Gaze(dz.NO_GAZE)}, {"upright": dz.Pose("upright")},
                       {"frontal": dz.View("frontal")}, lighting, camera, render, presets=presets)
    recipe = {"gaze_by_target": gaze_by_target, "data": data, "camera": camera, "render": render, "lighting": lighting,
              "expression": None if expression is None else [expression.tokens, [k.value.tolist() for k in
                                                                                 expression.track.keys]]}
    return MorphSpec(spec_name, path, frames, fps, tuple(dict.fromkeys(outputs)), sources, shape, texture,
                     expression, tracks, design, f"{base.name}/{spec_name}" if base is not None else spec_name, recipe,
                     coefficients, gaze_by_target)


def load_morph(path: str | os.PathLike) -> MorphSpec:
    """Read and check a morph file (:func:`parse_morph`)."""
    path = Path(path)
    text = read_text_file(path, MorphSpecError, "morph file")
    return parse_morph(text, path)


def simple_morph(source: str, target: str, frames: int = 60, fps="30", name: str | None = None,
                 expression: tuple[str, str] | None = None, easing: str = "smoothstep",
                 outputs=DEFAULT_OUTPUTS, resolution=(256, 256), spp: int = 16, quality: str = "preview") -> MorphSpec:
    """The spec of ``facestim morph --from A --to B``: identity A -> B (and optionally expression
    from -> to) over ``frames`` frames."""
    lines = [f'name = "{name or f"{source}_to_{target}"}"', f"frames = {int(frames)}", f'fps = "{fps}"',
             f'easing = "{easing}"', f"outputs = {json.dumps(list(outputs))}",
             f'identity = [{{t = 0, face = "{source}"}}, {{t = 1, face = "{target}"}}]']
    if expression:
        lines.append(f'expression = [{{t = 0, spec = {json.dumps(expression[0])}}}, '
                     f'{{t = 1, spec = {json.dumps(expression[1])}}}]')
    lines += ["[render]", f"resolution = [{int(resolution[0])}, {int(resolution[1])}]", f"spp = {int(spp)}",
              f'quality = "{quality}"']
    return parse_morph("\n".join(lines) + "\n")


# ============================================================================ frame recipes


@dataclass(frozen=True)
class FrameRecipe:
    """What one frame shows: shape / texture source weights, the expression's AU weights (before
    the gaze's lid weights; ``aus``: the blend-shape weights posed, on the rigs' tokens with the
    lids combined in, filled in by :func:`render_frames`), gaze (azimuth, elevation deg, distance mm) or None, pose (yaw, pitch,
    roll deg), view (azimuth, elevation deg, distance mm)."""

    frame: int
    t: float
    seconds: Fraction
    shape: np.ndarray
    texture: np.ndarray
    expression: dict
    gaze: tuple | None
    pose: tuple
    view: tuple
    aus: dict = field(default_factory=dict)


def recipes(spec: MorphSpec) -> list[FrameRecipe]:
    """Every frame's recipe (pure maths: :mod:`pipeline.model.morph`)."""
    out = []
    d = spec.design.camera.distance
    for k, t in enumerate(spec.times):
        tracks = {n: tuple(float(v) for v in spec.tracks[n](t)) for n in spec.tracks}
        out.append(FrameRecipe(k, float(t), Fraction(k) / spec.fps, spec.shape(t), spec.texture(t),
                               spec.expression(t) if spec.expression is not None else {},
                               tracks.get("gaze"), tracks.get("pose", (0.0, 0.0, 0.0)),
                               tracks.get("view", (0.0, 0.0, d))))
    return out


# ============================================================================ sources


@dataclass(eq=False)
class Source:
    """A face's rig as the morph mixes it: head (RigHead), eye centres {'L','R'} (3,) or None, the
    eye meshes' points {relative prim path: (k, 3) float64} (eye-local), albedo (h, w, 3) linear."""

    name: str
    head: object
    eye_centres: dict | None
    eye_points: dict
    albedo: np.ndarray | None


def load_sources(project, names) -> dict[str, Source]:
    """Read the sources' rigs; MorphError naming the rig for a missing rig or rigs that cannot be
    mixed (other vertex counts, AU tokens, eye meshes or texture sizes)."""
    from pxr import Usd, UsdGeom

    from pipeline.render.bridge import load_texture
    from pipeline.usd.layers import open_stage
    from pipeline.usd.rig_layer import read_rig_layer
    from pipeline.usd.stimulus_layer import RIG_EYES, eye_centre

    out = {}
    first = None
    for name in names:
        path = project.rig_layer(name)
        if not path.is_file():
            raise mm.MorphError(f"unknown face {name!r}: no {path} (make it with `facestim rig --face {name}`)")
        rig = read_rig_layer(path)
        stage = open_stage(path)
        eyes = all(stage.GetPrimAtPath(p).IsValid() for p in RIG_EYES)
        centres = {s: eye_centre(stage, path, p) for s, p in zip("LR", RIG_EYES)} if eyes else None
        eye_points = {}
        if eyes:
            for prim in Usd.PrimRange(stage.GetPrimAtPath("/Rig/Eyes")):
                if prim.IsA(UsdGeom.Mesh):
                    eye_points[str(prim.GetPath())[len("/Rig/"):]] = np.asarray(
                        UsdGeom.Mesh(prim).GetPointsAttr().Get(), np.float64)
        albedo = load_texture(str(rig.texture)) if rig.texture is not None else None
        source = Source(name, rig.head, centres, eye_points, albedo)
        if first is None:
            first = source
        else:
            problems = []
            if source.head.n_vertices != first.head.n_vertices or source.head.tokens != first.head.tokens:
                problems.append("another head topology or other AU blend shapes")
            if (centres is None) != (first.eye_centres is None):
                problems.append("eyes where the other has none (or none where it has)")
            elif {k: v.shape for k, v in eye_points.items()} != {k: v.shape for k, v in first.eye_points.items()}:
                problems.append("other eye meshes")
            if (albedo is None) != (first.albedo is None) or (
                    albedo is not None and albedo.shape != first.albedo.shape):
                problems.append("an albedo texture of another size")
            if problems:
                raise mm.MorphError(f"cannot morph {first.name!r} into {name!r}: {name} has {problems[0]}", path)
        out[name] = source
    return out


def make_coefficient_rigs(spec: MorphSpec, project) -> float:
    """For every key face given by model coefficients (and for :data:`MEAN` when a key refers to it
    and the project has no such rig: the model mean): ``faces/<face>/face.usdc`` (face stage) and
    its rig (rig stage; skipped when the face is unchanged). Returns the seconds spent. A real rig per
    such key, since a rig is not linear in its face (benchmarks/bench_morph.py --midpoint)."""
    todo = dict(spec.coefficients)
    if MEAN in spec.sources and MEAN not in todo and not project.rig_layer(MEAN).is_file():
        todo[MEAN] = ((), ())     # the model mean, zero coefficients
    if not todo:
        return 0.0
    from pipeline.stages import face as face_stage
    from pipeline.stages import rig as rig_stage

    start = time.perf_counter()
    for name, (shape, texture) in todo.items():
        face_stage.from_coefficients(project.root, name, shape, texture)
        rig_stage.run(project, name)
    return time.perf_counter() - start


def mixed_head(sources: list[Source], weights: np.ndarray, au_weights: dict) -> np.ndarray:
    """(n, 3) float64 mm: ``sum_j w_j evaluate_rig(head_j, au_weights)`` (sources of weight 0 skipped)."""
    from pipeline.model.rig import evaluate_rig

    return mm.mix_arrays(weights, [evaluate_rig(s.head, au_weights) if w != 0 else s.head.vertices
                                   for s, w in zip(sources, weights)])


# ============================================================================ rendering


@dataclass
class MorphReport:
    folder: Path
    frames: int
    fps: Fraction
    files: list[Path]
    seconds: dict           # load, build, compose, evaluate, render, encode (s, totals over the frames)
    variant: str = ""
    skipped: bool = False

    def summary(self) -> str:
        if self.skipped:
            return f"{self.folder}: up to date, nothing rendered (--force renders it again)"
        total = sum(self.seconds.values())
        split = ", ".join(f"{k} {v:.2f} s" for k, v in self.seconds.items())
        return (f"{self.frames} frames at {self.fps} fps in {self.folder} ({total:.1f} s: {split}; "
                f"{self.frames / max(total, 1e-9):.2f} frames/s, Mitsuba {self.variant})")


def _texture_keys(renderer, source_key: str, shape) -> list[str]:
    keys = []
    for key in renderer.params.keys():  # noqa: SIM118  (mi.SceneParameters iterates items, not keys)
        if key.startswith(source_key + ".") and key.endswith(".data"):
            value = renderer.params[key]
            if tuple(value.shape) == tuple(shape):
                keys.append(key)
    return keys


def render_frames(spec: MorphSpec, project, on_frame=None,
                  make_rigs: bool = True) -> tuple[list[np.ndarray], list[FrameRecipe], dict, str, list[Source]]:
    """Render every frame: (frames (h, w, 3) float32 linear, recipes, seconds, Mitsuba variant, the
    sources in spec order). seconds: rig (faces given by coefficients made and rigged first when
    ``make_rigs``, :func:`make_coefficient_rigs`), load (the rigs, textures and stimulus stage),
    build (the Mitsuba scene, once), compose (session-layer overrides), evaluate (rig mix, gaze,
    texture mix in numpy), render (StageRenderer.update + render). MorphError before anything
    renders for a missing rig, rigs that cannot be mixed, a gaze track on rigs without eyes or an
    expression the rigs cannot show."""
    from pxr import Usd

    import pipeline.usd  # noqa: F401  (registers the schema plugin first)
    from pipeline.geometry.viewpoint import look_at, orbit_position, pose_about
    from pipeline.model.facs import resolve
    from pipeline.model.gaze import GazeError, combine_lids, gaze, target_from_angles
    from pipeline.project import Project
    from pipeline.render.bridge import RenderOptions, StageRenderer
    from pipeline.render.design import sphere_lights_around
    from pipeline.usd import stimulus_layer as sl

    project = project if isinstance(project, Project) else Project(project)
    loading = time.perf_counter()
    rigging = make_coefficient_rigs(spec, project) if make_rigs else 0.0
    sources_by_name = load_sources(project, spec.sources)
    sources = [sources_by_name[n] for n in spec.sources]
    tokens = sources[0].head.tokens
    has_eyes = sources[0].eye_centres is not None
    if "gaze" in spec.tracks and not has_eyes:
        raise MorphSpecError(f"a gaze track needs rigs with eyes ({project.rig_layer(spec.sources[0])} has none)",
                             spec.path)
    frame_recipes = recipes(spec)
    resolved = []
    for r in frame_recipes:
        try:
            resolved.append(resolve(r.expression, tokens) if r.expression else {})
        except ExpressionError as exc:
            raise MorphSpecError(f"expression: {exc.problem} ({project.rig_layer(spec.sources[0])})",
                                 spec.path) from None
    rigs = sl.inspect_rigs({n: project.rig_layer(n) for n in spec.sources}, spec.path)
    centre = sl.head_centre(spec.design, rigs)
    lights = next(iter(spec.design.lighting.values())).lights
    for r in frame_recipes:
        inside = sphere_lights_around(lights, orbit_position(centre, *r.view))
        if inside:
            raise MorphSpecError(f"view at frame {r.frame}: the camera is inside the sphere light {inside[0].name!r}, "
                                 "which renders black; change the view's azimuth or distance", spec.path)
    stimulus_path = project.renders_dir / spec.folder / "stimulus.usda"
    stage = sl.build_stimulus_stage(spec.design, rigs, stimulus_path)
    texture_varies = sources[0].albedo is not None and any(
        not np.array_equal(spec.texture.keys[0].value, k.value) for k in spec.texture.keys)
    eye_varies = has_eyes and len(sources) > 1
    seconds = {"rig": rigging, "load": time.perf_counter() - loading - rigging, "build": 0.0, "compose": 0.0,
               "evaluate": 0.0, "render": 0.0}
    zeros = Usd.TimeCode.Default()
    options = RenderOptions(width=spec.design.render.width, height=spec.design.render.height,
                            spp=spec.design.render.spp, seed=spec.design.render.seed,
                            quality=spec.design.render.quality)
    renderer = None
    previous = None
    images = []
    applied = []   # per frame: the blend-shape weights posed (rig tokens, gaze lids combined in)
    texture_keys = []
    for r, au in zip(frame_recipes, resolved):
        start = time.perf_counter()
        weights = dict(au)
        rotations = None
        if r.gaze is not None:
            centres = {s: mm.mix_arrays(r.shape, [src.eye_centres[s] for src in sources]) for s in "LR"}
            try:
                target = (np.asarray(r.gaze, np.float64) if spec.gaze_by_target
                          else target_from_angles(r.gaze[0], r.gaze[1], r.gaze[2], origin=centres))
                solution = gaze(centres, target)
            except GazeError as exc:
                raise MorphSpecError(f"gaze at frame {r.frame}: {exc.problem}", spec.path) from None
            rotations = solution.rotations
            lids = {k: v for k, v in solution.lid_weights.items() if k in tokens}
            if any(lids.values()):
                weights = {k: float(v) for k, v in combine_lids(lids, weights).items() if k in tokens}
        applied.append({k: float(v) for k, v in weights.items() if v})
        points = mixed_head(sources, r.shape, weights)
        eye_centres = ({s: mm.mix_arrays(r.shape, [src.eye_centres[s] for src in sources]) for s in "LR"}
                       if eye_varies else None)
        eye_points = ({k: mm.mix_arrays(r.shape, [src.eye_points[k] for src in sources])
                       for k in sources[0].eye_points} if eye_varies else {})
        albedo = None
        if texture_varies and (previous is None or not np.array_equal(r.texture, previous)):
            albedo, previous = _mix_float32(r.texture, [s.albedo for s in sources]), r.texture
        evaluated = time.perf_counter()
        position = orbit_position(centre, r.view[0], r.view[1], r.view[2])
        sl.author_overrides(stage, points=points, weights=np.zeros(len(tokens), np.float32),
                            eye_centres=eye_centres, eye_points=eye_points,
                            eye_orients=None if rotations is None else {s: rotations[s].quaternion for s in "LR"},
                            face_transform=pose_about(centre, *r.pose), camera=look_at(position, centre))
        composed = time.perf_counter()
        if renderer is None:
            renderer = StageRenderer(stage, options, zeros)
            built = time.perf_counter()
            seconds["build"] = built - composed
            composed = built
            if texture_varies:
                head_source = next(s for s in renderer.sources if s.path == str(sl.HEAD))
                texture_keys = _texture_keys(renderer, head_source.key, sources[0].albedo.shape)
                if not texture_keys:
                    raise MorphSpecError(f"cannot morph the texture in {options.quality} quality (no albedo "
                                         "texture in the scene's parameters)", spec.path)
        else:
            renderer.update(stage, zeros)
        if albedo is not None:
            for key in texture_keys:
                renderer.params[key] = type(renderer.params[key])(albedo)
            renderer.params.update()
        image = renderer.render()
        done = time.perf_counter()
        seconds["evaluate"] += evaluated - start
        seconds["compose"] += composed - evaluated
        seconds["render"] += done - composed
        images.append(image)
        if on_frame is not None:
            on_frame(r.frame)
    frame_recipes = [replace(r, aus=dict(sorted(a.items()))) for r, a in zip(frame_recipes, applied)]
    return images, frame_recipes, seconds, renderer.variant, sources


def _mix_float32(weights: np.ndarray, arrays) -> np.ndarray:
    """``sum_j w_j a_j`` in float32, clipped to [0, 1] (an extrapolating mix -- anti-face,
    caricature -- can leave the albedo range, and the face stage clips a face's colours the same
    way); 1024 x 1024 x 3 in ~10 ms, 7x less than float64."""
    out = np.zeros(arrays[0].shape, np.float32)
    scratch = np.empty_like(out)
    for w, a in zip(weights, arrays):
        if w != 0.0:
            np.multiply(a, np.float32(w), out=scratch)
            out += scratch
    return np.clip(out, 0.0, 1.0, out=out)


def _gif_durations(frames: int, fps: Fraction) -> list[int]:
    """Per-frame GIF durations (ms, multiples of 10) whose running sum tracks k / fps."""
    ends = [round(Fraction(1000 * (k + 1)) / fps / 10) * 10 for k in range(frames)]
    return [max(10, b - a) for a, b in zip([0] + ends[:-1], ends)]


def encode_mp4(path: Path, frames: list[np.ndarray], fps: Fraction) -> None:
    """Write (h, w, 3) uint8 sRGB frames as H.264 MP4 at exactly ``fps`` (imageio-ffmpeg)."""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise InputError("MP4 output needs imageio-ffmpeg: pip install 'facestim[video]' (or imageio-ffmpeg)") from None
    h, w = frames[0].shape[:2]
    writer = imageio_ffmpeg.write_frames(str(path), (w, h), fps=Fraction(fps), codec="libx264", pix_fmt_out="yuv420p",
                                         macro_block_size=2, quality=8, ffmpeg_log_level="error",
                                         output_params=["-f", "mp4"])
    writer.send(None)
    for frame in frames:
        writer.send(np.ascontiguousarray(frame))
    writer.close()


def read_video_info(path: str | os.PathLike) -> dict:
    """{"frames": int (decoded), "fps": float, "size": (w, h)} of a video, read back through
    imageio-ffmpeg (every frame decoded and counted)."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    count = sum(1 for _ in reader)
    return {"frames": count, "fps": float(meta["fps"]), "size": tuple(meta["size"])}


MANIFEST_COLUMNS = ("frame", "file", "time_s", "t", "shape", "texture", "shape_coefficients", "texture_coefficients",
                    "expression", "aus", "gaze_azimuth", "gaze_elevation", "gaze_distance", "gaze_target", "yaw", "pitch",
                    "roll",
                    "view_azimuth", "view_elevation", "view_distance", "width", "height", "spp", "seed", "quality",
                    "variant", "clipped_high", "recipe_hash")


def _coefficients(sources: list, weights: np.ndarray, what: str) -> str:
    vectors = [np.asarray(getattr(s.head, f"{what}_coefficients"), np.float64) for s in sources]
    if not vectors or any(v.size == 0 or v.shape != vectors[0].shape for v in vectors):
        return ""
    return json.dumps([round(float(v), 6) for v in mm.mix_arrays(weights, vectors)])


def manifest_text(spec: MorphSpec, frame_recipes: list[FrameRecipe], files: list[str], variant: str,
                  sources: list | None = None, clipped: list | None = None, recipe_hash: str = "") -> str:
    """manifest.csv: one row per frame, its full recipe (source weights as JSON {face: weight}, the
    mixed model coefficients when every rig records them, AU weights as JSON)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(MANIFEST_COLUMNS)
    render = spec.design.render

    def weights_json(w):
        return json.dumps({n: round(float(x), 9) for n, x in zip(spec.sources, w) if x != 0})

    clipped = clipped or [""] * len(files)
    for r, file, clip in zip(frame_recipes, files, clipped):
        if r.gaze is None:
            g = ("", "", "", "")
        elif spec.gaze_by_target:
            g = ("", "", "", json.dumps([round(v, 6) for v in r.gaze]))
        else:
            g = (*r.gaze, "")
        writer.writerow([r.frame, file, f"{float(r.seconds):.6f}", f"{r.t:.9f}", weights_json(r.shape),
                         weights_json(r.texture),
                         _coefficients(sources, r.shape, "shape") if sources else "",
                         _coefficients(sources, r.texture, "texture") if sources else "",
                         json.dumps({k: round(v, 6) for k, v in r.expression.items()}),
                         json.dumps({k: round(v, 6) for k, v in r.aus.items()}), *g, *r.pose, *r.view,
                         render.width, render.height, render.spp, render.seed, render.quality, variant,
                         clip if clip == "" else f"{clip:.6f}", recipe_hash])
    return buffer.getvalue()


def recipe_hash(spec: MorphSpec, project) -> str:
    """SHA-256 of what the frames depend on: the spec (its tables and the design's camera, render
    and lighting), every source's rig.usdc and texture files, and the software versions."""
    from pipeline.provenance import file_sha256
    from pipeline.render.batch import json_sha256, software_versions

    files = {}
    for name in spec.sources:
        rig = project.rig_layer(name)
        if rig.is_file():
            files[str(rig.relative_to(project.root))] = file_sha256(rig)
        textures = rig.parent / "textures"
        if textures.is_dir():
            for texture in sorted(textures.iterdir()):
                files[str(texture.relative_to(project.root))] = file_sha256(texture)
    return json_sha256({"spec": spec.recipe, "frames": spec.frames, "fps": str(spec.fps), "outputs": spec.outputs,
                  "files": files, "software": software_versions()})


def _up_to_date(spec: MorphSpec, folder: Path, digest: str) -> bool:
    manifest = folder / MANIFEST
    if not manifest.is_file():
        return False
    with open(manifest, newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    wanted = [folder / f"{spec.name}.{o}" for o in ("mp4", "gif") if o in spec.outputs]
    wanted += [folder / r["file"] for r in rows if r.get("file")]
    return (len(rows) == spec.frames and all(r.get("recipe_hash") == digest for r in rows)
            and ("png" not in spec.outputs or all(r.get("file") for r in rows)) and all(p.is_file() for p in wanted))


def render_morph(spec: MorphSpec, project, on_frame=None, force: bool = False) -> MorphReport:
    """Render ``spec`` into ``<project>/renders/<folder>/``: frames/frame_NNNN.png (output png),
    <name>.mp4, <name>.gif, manifest.csv -- all moved into place together. Skipped (report.skipped)
    when the manifest's recipe hash (:func:`recipe_hash`) is unchanged and every file is there,
    unless ``force``."""
    from PIL import Image

    from pipeline.atomic import Staging
    from pipeline.project import Project
    from pipeline.render.colour import encode_png, expose, srgb_encode

    project = project if isinstance(project, Project) else Project(project)
    folder = project.renders_dir / spec.folder
    rigging = make_coefficient_rigs(spec, project)
    digest = recipe_hash(spec, project)
    if not force and _up_to_date(spec, folder, digest):
        logger.info("%s: up to date (recipe %s), nothing rendered", folder, digest[:12])
        return MorphReport(folder, spec.frames, spec.fps, [], {"rig": rigging}, "", skipped=True)
    images, frame_recipes, seconds, variant, sources = render_frames(spec, project, on_frame, make_rigs=False)
    seconds["rig"] = rigging
    start = time.perf_counter()
    exposed = [expose(im) for im in images]
    encoded = [np.round(srgb_encode(e.image) * 255).astype(np.uint8) for e in exposed]
    files = []
    with Staging() as staging:
        names = []
        for k, e in enumerate(exposed):
            name = f"frames/frame_{k:04d}.png"
            names.append(name if "png" in spec.outputs else "")
            if "png" in spec.outputs:
                data = encode_png(e.image)
                files.append(staging.write(folder / name, lambda tmp, data=data: tmp.write_bytes(data)))
        if "mp4" in spec.outputs:
            files.append(staging.write(folder / f"{spec.name}.mp4", lambda tmp: encode_mp4(tmp, encoded, spec.fps)))
        if "gif" in spec.outputs:
            def gif(tmp):
                pictures = [Image.fromarray(f) for f in encoded]
                pictures[0].save(tmp, format="GIF", save_all=True, append_images=pictures[1:], loop=0,
                                 duration=_gif_durations(len(pictures), spec.fps), optimize=False)
            files.append(staging.write(folder / f"{spec.name}.gif", gif))
        text = manifest_text(spec, frame_recipes, names, variant, sources, [e.clipped_high for e in exposed], digest)
        files.append(staging.write(folder / MANIFEST, lambda tmp: tmp.write_text(text, encoding="utf-8")))
    seconds["encode"] = time.perf_counter() - start
    return MorphReport(folder, spec.frames, spec.fps, files, seconds, variant)


# ============================================================================ identity continua


@dataclass(frozen=True)
class ContinuumStep:
    """One face of an identity-strength continuum: its name (faces/<name>/), strength, model
    distance from the reference (SD units, shape and texture together, and each), seconds spent
    on its face and rig."""

    name: str
    strength: float
    distance: float
    shape_distance: float
    texture_distance: float
    seconds: float


def _strength_label(value: float) -> str:
    return f"{value:g}".replace("-", "m").replace(".", "p")


def continuum_faces(project, face: str, values, reference: str = "all", rig: bool = True,
                    rig_config=None) -> list[ContinuumStep]:
    """Write the faces ``reference + s (face - reference)`` for each strength ``s`` in ``values``
    as ``faces/<face>_s<s>/face.usdc`` (``-1`` -> ``_sm1``, ``1.5`` -> ``_s1p5``) through the face
    stage, and, with ``rig``, their rigs through the rig stage (a real rig per step: ~20 s each here
    with eyes). face : a project face (faces/<face>/face.usdc, projected into the model) or a
    training subject id; reference : "all" (the model mean), "female" or "male". Equally spaced
    strengths give equal Mahalanobis steps (:func:`pipeline.model.morph.continuum`)."""
    from pipeline.model import synthesis
    from pipeline.project import Project
    from pipeline.stages import face as face_stage

    project = project if isinstance(project, Project) else Project(project)
    model = face_stage.load_model(project.root)
    of = face if face in model.subjects else project.face_layer(face)
    if not (face in model.subjects or Path(of).is_file()):
        raise mm.MorphError(f"unknown face {face!r}: neither a training subject nor {of}")
    coefficients, label, sex, age = face_stage.face_coefficients(project.root, model, of)
    try:
        ref = synthesis.group_mean(model, reference)
    except ValueError as exc:
        raise mm.MorphError(str(exc)) from None
    values = [float(v) for v in values]
    steps = mm.continuum(coefficients, ref, values)
    out = []
    for s, c in zip(values, steps.faces):
        start = time.perf_counter()
        name = f"{face}_s{_strength_label(s)}"
        face_stage.write_face(project.root, name, model, c,
                              f"identity strength {s:g} of {label} relative to the {reference} mean", sex, age)
        if rig:
            from pipeline.stages import rig as rig_stage

            rig_stage.run(project, name, rig_config or rig_stage.Config())
        out.append(ContinuumStep(name, s, mm.mahalanobis(c, ref), mm.mahalanobis(c, ref, "shape"),
                                 mm.mahalanobis(c, ref, "texture"), time.perf_counter() - start))
    return out


def continuum_morph(steps: list[ContinuumStep], frames_per_step: int = 15, fps="30", name: str = "continuum",
                    outputs=DEFAULT_OUTPUTS, resolution=(256, 256), spp: int = 16) -> MorphSpec:
    """A morph through the continuum's rigs, key frames equally spaced in time (linear easing, so
    the model distance covered per frame is constant between real rigs)."""
    m = len(steps)
    keys = ", ".join(f'{{t = {i / (m - 1)!r}, face = "{s.name}"}}' for i, s in enumerate(steps))
    text = (f'name = "{name}"\nframes = {(m - 1) * frames_per_step + 1}\nfps = "{fps}"\neasing = "linear"\n'
            f"outputs = {json.dumps(list(outputs))}\nidentity = [{keys}]\n[render]\n"
            f"resolution = [{int(resolution[0])}, {int(resolution[1])}]\nspp = {int(spp)}\n")
    return parse_morph(text)
