"""Render one requested stimulus fast: a warm Mitsuba scene per face, only updated between requests.

The online-rendering core behind ``facestim serve`` (:mod:`pipeline.serve.server`), usable
without HTTP (tests, benchmarks, an experiment that renders in its own process).

A request (:class:`RenderRequest`, from JSON or query parameters by :func:`parse_request`) names

* ``face``: a rig of the project, ``faces/<face>/rig.usdc``;
* ``expression``: a spec in :mod:`pipeline.model.facs` syntax (``"happiness"``, ``"6C+12E"``,
  ``"12_L:0.4"``; presets from the built-ins and the project's ``presets.toml`` when it exists)
  or a mapping AU name -> weight (0-1); default ``neutral``;
* ``gaze``: None (the rig's eyes as they are), ``"camera"`` (both eyes fixate the camera), angles
  ``{azimuth, elevation, distance}`` (degrees, + toward the subject's left / up; distance mm from
  the eyes' midpoint, default the camera distance) or ``{target: [x, y, z]}`` (mm, head frame) --
  as a design's ``[gaze]`` level (:mod:`pipeline.render.design`);
* ``view``: ``{azimuth, elevation, distance}``, the camera's orbit about the head centre (as a
  design's ``[views]`` level; distance default 700 mm);
* ``blend``: an identity mix, ``{other_face: weight}`` (weights in [-1, 2]): the head's neutral
  shape and the eyes' rotation centres become ``face + sum_i w_i (other_i - face)`` vertex by
  vertex (every rig of a project has the generic head's topology); the AU blend shapes and the
  albedo texture stay ``face``'s (a live approximation: a real new identity needs its own rig,
  ``facestim face`` + ``facestim rig``, ~15 s with eyes);
* ``identity``: a new identity from the project's rig basis (:mod:`pipeline.model.rig_basis`,
  built by :func:`pipeline.stages.basis.build_basis`, ``facestim serve --basis K``),
  ``{"shape": [c1, ..., ck], "sex": x, "age": y}`` (SD units for the first k shape components,
  each in :data:`SHAPE_RANGE`; ``sex`` a change from female 0 toward male 1, ``age`` a change in
  years, along the attribute regression's directions): the head's neutral shape and the eye
  centres become the basis's ``mean + sum_i c_i delta_i`` (applied like ``blend``, in the session
  layer; the AU offsets and the albedo stay ``face``'s -- the explorer's sliders); not with
  ``blend``;
* ``quality`` ``preview`` (default) or ``photoreal``; ``width`` x ``height`` (default 256 x
  256, at most :data:`MAX_SIZE`); ``spp`` (default :data:`PREVIEW_SPP` for preview,
  :data:`PHOTOREAL_SPP` for photoreal); ``seed`` (default 0).

How an image is made: per face, the stimulus stage of a one-row design
(:func:`pipeline.usd.stimulus_layer.build_stimulus_stage`: the rig referenced as in
``facestim render``, the default camera and the ``studio`` lighting of
:data:`pipeline.render.design.DEFAULT_LIGHTS`) is composed once and kept in memory (never
written). A request authors its AU weights (with the gaze's lid weights combined in, as in a
design), its eye orientations and its camera transform as defaults in that stage's *session*
layer, and a :class:`~pipeline.render.bridge.StageRenderer` of that size and quality updates vertex
positions, eye transforms and the camera through ``mi.traverse`` before ``mi.render``. Faces share
scenes: every rig of a project is the generic head's topology, so a face new to a preview scene
of its size is swapped into it (:meth:`~pipeline.render.bridge.StageRenderer.retarget`: its blend
shapes, points and textures, the lights' aim) instead of building a Mitsuba scene and compiling
its kernels again -- the same pixels, bit for bit; a scene keeps the last
:data:`~pipeline.render.bridge.RETARGET_KEEP` faces ready to switch back to. A new scene is built
only for a new size or quality (photoreal: one per face), or a face of another structure (no
eyes, other materials); :data:`MAX_SCENES` kept, least recently used dropped.
:meth:`Engine.start_warm_up` (``facestim serve`` does it by default) prepares the project's
faces in a background thread while requests are answered. Renders are serialised
(one lock: one Mitsuba scene renders at a time, so requests never compete for the cores), and an
image depends only on its request: the same request gives the same pixels (the seed is the
request's, the scene state is fully re-authored per request).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from pipeline.errors import ExpressionError, InputError
from pipeline.project import Project

log = logging.getLogger(__name__)

#: Samples per pixel of a preview request without ``spp``. benchmarks/bench_serve.py, 256², warm
#: scene, new expression + gaze + view per request, the 2 shared cores: median 0.16 / 0.20 / 0.29 s
#: at 4 / 8 / 16 spp under a load average of ~4-5, 0.41 / 0.59 / 0.79 s at ~9 -- 4 spp keeps the
#: issue's <= 0.3 s warm target under the usual load here. Relative RMSE over the face (96², the
#: demo rig, studio lights): 0.20 at 4 spp, 0.15 at 8; 64 spp is clean.
PREVIEW_SPP = 4
#: Samples per pixel of a photoreal request without ``spp``.
PHOTOREAL_SPP = 64
DEFAULT_SIZE = 256
#: Largest width / height a request may ask for (a typo of 25600 should not take the server down).
MAX_SIZE = 4096
MAX_SPP = 4096
#: Scenes (face x size x quality) kept warm; the least recently used is dropped beyond this.
MAX_SCENES = 4
QUALITIES = ("preview", "photoreal")
REQUEST_KEYS = ("face", "expression", "gaze", "view", "blend", "identity", "quality", "width", "height", "size", "spp", "seed", "format")
FORMATS = ("png", "path")


class RequestError(InputError):
    """A render request that cannot be rendered (one line naming the field and the value)."""

    #: HTTP status the server answers with.
    status = 400


class UnknownFaceError(RequestError):
    status = 404


@dataclass(frozen=True)
class RenderRequest:
    """One image to render (module docstring); build with :func:`parse_request`.

    gaze : None, "camera", or a tuple of (key, value) pairs of a design gaze level;
    view : (azimuth_deg, elevation_deg, distance_mm or None)."""

    face: str
    expression: str | tuple = "neutral"
    gaze: object = None
    view: tuple[float, float, float | None] = (0.0, 0.0, None)
    quality: str = "preview"
    width: int = DEFAULT_SIZE
    height: int = DEFAULT_SIZE
    spp: int = PREVIEW_SPP
    seed: int = 0
    format: str = "png"
    blend: tuple = ()
    identity: tuple = ()

    def recipe(self) -> dict:
        """The request as plain JSON data (echoed in responses; the key of a saved image)."""
        out = asdict(self)
        out["expression"] = self.expression if isinstance(self.expression, str) else dict(self.expression)
        out["gaze"] = self.gaze if self.gaze is None or isinstance(self.gaze, str) else dict(self.gaze)
        out["view"] = dict(zip(("azimuth", "elevation", "distance"), self.view))
        out["blend"] = dict(self.blend)
        if not self.blend:
            del out["blend"]
        out["identity"] = identity_recipe(self.identity)
        if not self.identity:
            del out["identity"]
        del out["format"]
        return out

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.recipe(), sort_keys=True).encode()).hexdigest()[:16]


def _number(value, where: str, *, integer: bool = False, low: float | None = None, high: float | None = None,
            positive: bool = False):
    raw = value
    if isinstance(value, str):  # query parameters arrive as text
        try:
            value = int(value) if integer else float(value)
        except ValueError:
            raise RequestError(f"{where} {value!r} is not {'an integer' if integer else 'a number'}") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not float(value).is_integer()):
        raise RequestError(f"{where} {value!r} is not {'an integer' if integer else 'a number'}")
    if not math.isfinite(value):
        raise RequestError(f"{where} {raw!r} is not a finite number")
    if positive and value <= 0:
        raise RequestError(f"{where} must be > 0, got {raw!r}")
    if low is not None and value < low or high is not None and value > high:
        raise RequestError(f"{where} must be in [{low:g}, {high:g}], got {raw!r}")
    return int(value) if integer else float(value)


def _table(value, where: str, keys: tuple[str, ...]) -> dict:
    if not isinstance(value, Mapping):
        raise RequestError(f"{where} must be an object with {', '.join(keys)}, got {value!r}")
    unknown = sorted(set(value) - set(keys))
    if unknown:
        raise RequestError(f"{where}: unknown key {unknown[0]!r} (keys: {', '.join(keys)})")
    return dict(value)


def _gaze(value):
    if value is None or value == "none":
        return None
    if value == "camera":
        return "camera"
    g = _table(value, "gaze", ("azimuth", "elevation", "distance", "target"))
    if "target" in g:
        if set(g) - {"target"}:
            raise RequestError("gaze: give either target or azimuth/elevation/distance, not both")
        target = g["target"]
        if not isinstance(target, (list, tuple)) or len(target) != 3:
            raise RequestError(f"gaze.target must be [x, y, z] (mm, head frame), got {target!r}")
        return (("target", tuple(_number(v, "gaze.target") for v in target)),)
    out = [("azimuth", _number(g.get("azimuth", 0.0), "gaze.azimuth", low=-90, high=90)),
           ("elevation", _number(g.get("elevation", 0.0), "gaze.elevation", low=-90, high=90))]
    if g.get("distance") is not None:
        out.append(("distance", _number(g["distance"], "gaze.distance", positive=True)))
    return tuple(out)


def _view(value) -> tuple:
    v = _table(value or {}, "view", ("azimuth", "elevation", "distance"))
    distance = v.get("distance")
    return (_number(v.get("azimuth", 0.0), "view.azimuth", low=-360, high=360),
            _number(v.get("elevation", 0.0), "view.elevation", low=-89, high=89),
            None if distance is None else _number(distance, "view.distance", positive=True))


def _expression(value):
    if value is None:
        return "neutral"
    if isinstance(value, str):
        if not value.strip():
            raise RequestError("expression is empty (give a preset such as happiness or AU codes such as 6C+12E)")
        return value.strip()
    if isinstance(value, Mapping):
        return tuple(sorted((str(k), _number(w, f"expression.{k}", low=0, high=1)) for k, w in value.items()))
    raise RequestError(f"expression must be a spec string or an object AU -> weight, got {value!r}")


#: Range of an identity-mix weight (beyond [0, 1]: away from the other face, or past it).
BLEND_RANGE = (-1.0, 2.0)


def _blend(value, face: str) -> tuple:
    if value is None:
        return ()
    if not isinstance(value, Mapping):
        raise RequestError(f"blend must be an object other_face -> weight, got {value!r}")
    out = []
    for other, weight in value.items():
        if other == face:
            raise RequestError(f"blend names the request's own face {face!r}")
        w = _number(weight, f"blend.{other}", low=BLEND_RANGE[0], high=BLEND_RANGE[1])
        if w:
            out.append((str(other), w))
    return tuple(sorted(out))


#: Range of an identity's shape coefficients (SD units), sex change and age change (years).
SHAPE_RANGE = (-4.0, 4.0)
SEX_RANGE = (-2.0, 2.0)
AGE_RANGE = (-80.0, 80.0)


def _identity(value) -> tuple:
    """((shape tuple), sex, age) or () for no identity (all zero counts as one: the basis mean)."""
    if value is None:
        return ()
    v = _table(value, "identity", ("shape", "sex", "age"))
    shape = v.get("shape", [])
    if not isinstance(shape, (list, tuple)):
        raise RequestError(f"identity.shape must be a list of SD-unit coefficients, got {shape!r}")
    shape = tuple(_number(c, f"identity.shape[{i}]", low=SHAPE_RANGE[0], high=SHAPE_RANGE[1])
                  for i, c in enumerate(shape))
    while shape and shape[-1] == 0:
        shape = shape[:-1]
    return (shape, _number(v.get("sex", 0.0), "identity.sex", low=SEX_RANGE[0], high=SEX_RANGE[1]),
            _number(v.get("age", 0.0), "identity.age", low=AGE_RANGE[0], high=AGE_RANGE[1]))


def identity_recipe(identity: tuple) -> dict:
    """The JSON form of a parsed identity ({} for none)."""
    if not identity:
        return {}
    shape, sex, age = identity
    return {"shape": list(shape), "sex": sex, "age": age}


def parse_request(data: Mapping) -> RenderRequest:
    """A :class:`RenderRequest` from JSON data (module docstring); RequestError (one line naming
    the field) for a missing face, an unknown key, a bad number. Whether the face, the preset
    and the AUs exist is checked when rendering (it needs the project)."""
    if not isinstance(data, Mapping):
        raise RequestError(f"a render request must be a JSON object, got {type(data).__name__}")
    unknown = sorted(set(data) - set(REQUEST_KEYS))
    if unknown:
        raise RequestError(f"unknown request key {unknown[0]!r} (keys: {', '.join(REQUEST_KEYS)})")
    face = data.get("face")
    if not isinstance(face, str) or not face:
        raise RequestError("the request names no face (\"face\": a name in faces/<name>/rig.usdc)")
    quality = data.get("quality", "preview")
    if quality not in QUALITIES:
        raise RequestError(f"quality {quality!r} is not one of {', '.join(QUALITIES)}")
    size = data.get("size")
    if isinstance(size, (list, tuple)) and len(size) == 2:
        width, height = size
    elif size is not None:
        width = height = size
    else:
        width, height = DEFAULT_SIZE, DEFAULT_SIZE
    width = _number(data.get("width", width), "width", integer=True, low=1, high=MAX_SIZE)
    height = _number(data.get("height", height), "height", integer=True, low=1, high=MAX_SIZE)
    spp_default = PREVIEW_SPP if quality == "preview" else PHOTOREAL_SPP
    spp = _number(data.get("spp", spp_default), "spp", integer=True, low=1, high=MAX_SPP)
    seed = _number(data.get("seed", 0), "seed", integer=True, low=0, high=2**32 - 1)
    fmt = data.get("format", "png")
    if fmt not in FORMATS:
        raise RequestError(f"format {fmt!r} is not one of {', '.join(FORMATS)}")
    blend, identity = _blend(data.get("blend"), face), _identity(data.get("identity"))
    if blend and identity:
        raise RequestError("give blend (a mix of rigs) or identity (the rig basis), not both")
    return RenderRequest(face, _expression(data.get("expression")), _gaze(data.get("gaze")), _view(data.get("view")),
                         quality, width, height, spp, seed, fmt, blend, identity)


@dataclass
class Result:
    """A rendered request: ``image`` (h, w, 3) float32 linear Rec.709, ``png`` its 8-bit sRGB PNG
    bytes (exposure 0, clipped), ``seconds`` {compose, render, encode, total}, ``scene``:
    ``"built"`` (this request built a Mitsuba scene), ``"reused"`` (the face was swapped into a
    scene built for another face: its meshes and textures read) or ``"warm"`` (the scene had the
    face ready); ``info`` (the AU weights on the rig's tokens, the eyes' angles, the Mitsuba
    variant)."""

    request: RenderRequest
    image: np.ndarray
    png: bytes
    seconds: dict
    scene: str
    info: dict = field(default_factory=dict)


@dataclass(eq=False)
class _Face:
    """What a face keeps between requests: its one-row design, rigs record and composed stage."""

    name: str
    design: object
    rigs: object
    stage: object
    stamp: tuple


class Engine:
    """Render requests against a project's rigs, keeping scenes warm (module docstring).

    project : the project folder; variant : Mitsuba variant (None: :func:`choose_variant`);
    max_scenes : scenes kept warm; basis : the project's :class:`~pipeline.model.rig_basis.RigBasis`
    (None: ``identity`` requests are refused)."""

    def __init__(self, project: Project | str, variant: str | None = None, max_scenes: int = MAX_SCENES,
                 basis=None):
        self.project = project if isinstance(project, Project) else Project(project)
        self.basis = basis
        self.variant = variant
        self.max_scenes = max_scenes
        self.lock = threading.RLock()  # one render (and one stage edit) at a time
        self._faces: dict[str, _Face] = {}
        self._shapes: dict[str, tuple] = {}
        self._scenes: OrderedDict = OrderedDict()   # (width, height, quality, serial) -> StageRenderer
        self._serial = 0
        self._waiting = 0                            # requests waiting for the lock (the warm-up lets them go first)
        self._waiting_lock = threading.Lock()
        #: The :class:`WarmUp` started by :meth:`start_warm_up` (None: none).
        self.warming: WarmUp | None = None

    # ------------------------------------------------------------------ catalogue

    def faces(self) -> list[str]:
        """Names of the project's faces that have a rig, sorted."""
        folder = self.project.faces_dir
        if not folder.is_dir():
            return []
        return sorted(d.name for d in folder.iterdir() if (d / "rig.usdc").is_file())

    def presets(self) -> dict:
        """name -> Preset: the built-ins and the project's presets.toml (if present)."""
        from pipeline.model.facs import all_presets

        path = self.presets_path
        try:
            return all_presets(path if path.is_file() else None)
        except ExpressionError as exc:
            raise RequestError(exc.problem, exc.path) from None

    @property
    def presets_path(self) -> Path:
        return self.project.root / "presets.toml"

    def face_info(self, name: str) -> dict:
        """The face's AU tokens, whether it has eyes, its head centre and eye centres (mm)."""
        from pipeline.model.facs import describe

        with self.lock:
            face = self._face(name)
        rigs = face.rigs
        labels = {}
        for token in rigs.tokens:
            try:
                labels[token] = describe(token)
            except ExpressionError:
                labels[token] = token
        return {"face": name, "tokens": list(rigs.tokens), "labels": labels, "eyes": bool(rigs.eyes),
                "centre": [round(float(v), 3) for v in rigs.centre],
                "eye_centres": {s: [round(float(v), 3) for v in c] for s, c in
                                (rigs.eye_centres or {}).get(name, {}).items()}}

    def resolve(self, name: str, expression) -> dict:
        """An expression (spec or mapping) on a face: ``weights`` on its rig tokens (what a
        render uses) and ``sides`` (every sided AU as ``_L`` / ``_R``, the explorer's sliders)."""
        from pipeline.model.facs import resolve, split_sides

        with self.lock:
            face = self._face(name)
        spec = _expression(expression)
        spec = spec if isinstance(spec, str) else dict(spec)
        presets = self.presets()
        try:
            return {"weights": resolve(spec, face.rigs.tokens, presets=presets),
                    "sides": split_sides(spec, presets)}
        except ExpressionError as exc:
            raise RequestError(f"expression {_short(spec)}: {exc.problem}") from None

    # ------------------------------------------------------------------ faces and scenes

    def _face(self, name: str) -> _Face:
        """The face's composed stage (composed on first use; again when rig.usdc changed)."""
        from pipeline.project import check_name
        from pipeline.render.design import DEFAULT_LIGHTS, Camera, Design, Expression, Gaze, Lighting, Pose, View
        from pipeline.usd import stimulus_layer as sl

        try:
            check_name(name, "face")
        except InputError as exc:
            raise RequestError(exc.problem) from None
        path = self.project.rig_layer(name)
        if not path.is_file():
            known = ", ".join(self.faces()) or "none"
            raise UnknownFaceError(f"unknown face {name!r}: no faces/{name}/rig.usdc in {self.project.root} "
                                   f"(faces: {known})")
        stamp = (path.stat().st_mtime_ns, path.stat().st_size)
        cached = self._faces.get(name)
        if cached is not None and cached.stamp == stamp:
            return cached
        rigs = sl.inspect_rigs({name: path})
        design = Design("serve", None, (name,), {"neutral": Expression("neutral", "neutral", ())},
                        {"none": Gaze("none")}, {"upright": Pose("upright")}, {"frontal": View("frontal")},
                        {"studio": Lighting("studio", DEFAULT_LIGHTS)}, Camera())
        stage = sl.build_stimulus_stage(design, rigs, self.project.stimulus_layer("serve"))
        face = _Face(name, design, rigs, stage, stamp)
        self._faces[name] = face   # a changed rig: a new stage, which the scenes take as a new face
        return face

    def _shape(self, name: str) -> tuple:
        """(points (n, 3) float64 mm, eye centres {'L', 'R'} or None) of a face's neutral rig head."""
        from pipeline.usd.serve_layer import neutral_head_points

        face = self._face(name)
        cached = self._shapes.get(name)
        if cached is not None and cached[0] == face.stamp:
            return cached[1:]
        points = neutral_head_points(face.rigs.paths[name])
        centres = (face.rigs.eye_centres or {}).get(name)
        self._shapes[name] = (face.stamp, points, centres)
        return points, centres

    def _mix(self, face: _Face, blend: tuple):
        """The mixed neutral head points and eye centres (module docstring, ``blend``): the shown
        face plus ``w * (other - shown)`` per other face (:func:`pipeline.model.morph.mix_arrays`
        with the shown face weighted ``1 - sum(w)``)."""
        from pipeline.model.morph import mix_arrays

        base, base_centres = self._shape(face.name)
        shapes = [self._shape(other) for other, _ in blend]
        for (other, _), (other_points, _) in zip(blend, shapes):
            if other_points.shape != base.shape:
                raise RequestError(f"blend: face {other!r} has {len(other_points)} head vertices, {face.name!r} "
                                   f"{len(base)} (a mix needs rigs of one generic head)")
        weights = np.array([1.0 - sum(w for _, w in blend)] + [w for _, w in blend])
        points = mix_arrays(weights, [base] + [p for p, _ in shapes])
        if base_centres is None:
            return points, None
        centres = {side: mix_arrays(weights, [base_centres[side]] + [c[side] if c is not None else base_centres[side]
                                                                     for _, c in shapes])
                   for side in base_centres}
        return points, centres

    def basis_info(self) -> dict:
        """What the explorer needs for identity sliders: {"k", "sex", "age" (whether each has a
        direction), ranges} or {"k": 0} without a basis."""
        b = self.basis
        if b is None:
            return {"k": 0}
        return {"k": b.k, "sex": b.sex_direction is not None, "age": b.age_direction is not None,
                "central": b.central, "key": b.key, "shape_range": list(SHAPE_RANGE), "sex_range": list(SEX_RANGE),
                "age_range": list(AGE_RANGE)}

    def _identity(self, face: _Face, identity: tuple):
        """The basis's head points and eye centres of a parsed identity (module docstring)."""
        if self.basis is None:
            raise RequestError("identity needs the project's rig basis: start the server with --basis K "
                               "(facestim serve --basis 10)")
        shape, sex, age = identity
        try:
            c = self.basis.coefficients(shape, sex, age)
        except ValueError as exc:
            raise RequestError(f"identity: {exc}") from None
        points, centres = self.basis.evaluate(c)
        if not face.rigs.eyes:
            centres = None
        base, _ = self._shape(face.name)
        if points.shape != base.shape:
            raise RequestError(f"identity: the rig basis has {len(points)} head vertices, face {face.name!r} "
                               f"{len(base)} (rebuild the basis, or show it on a rig of the same generic head)")
        return points, centres

    def _author(self, face: _Face, request: RenderRequest) -> dict:
        """Author the request into the face stage's session layer (cleared first); returns info."""
        from pipeline.model.facs import resolve
        from pipeline.model.gaze import combine_lids
        from pipeline.render.design import Gaze, View, sphere_lights_around
        from pipeline.usd import stimulus_layer as sl
        from pipeline.usd.serve_layer import author_request

        rigs, design, stage = face.rigs, face.design, face.stage
        info: dict = {}
        mixed = None
        if request.blend or request.identity:
            mixed = self._mix(face, request.blend) if request.blend else self._identity(face, request.identity)
            if mixed[1] is not None:
                rigs = replace(rigs, eye_centres={face.name: mixed[1]})
        spec = request.expression if isinstance(request.expression, str) else dict(request.expression)
        try:
            weights = resolve(spec, rigs.tokens, presets=self.presets())
        except ExpressionError as exc:
            raise RequestError(f"expression {_short(spec)}: {exc.problem}") from None
        camera = sl.camera_matrix(design, View("request", *request.view), rigs)
        inside = sphere_lights_around([light for level in design.lighting.values() for light in level.lights],
                                      camera[3, :3])
        if inside:  # e.g. a view far out toward the studio fill (1 m from the head)
            info["warning"] = (f"the camera is inside the {inside[0].name!r} sphere light: the image is black; "
                               "change the view azimuth or distance")
        eyes = {}
        if request.gaze is not None:
            if not rigs.eyes:
                raise RequestError(f"face {face.name!r} has no eyes (its rig has no /Rig/Eyes): send no gaze, or "
                                   f"rebuild the rig with eyes (facestim rig --face {face.name})")
            if request.gaze == "camera":
                level = Gaze("request", target=tuple(float(v) for v in camera[3, :3]))
            else:
                level = Gaze("request", **dict(request.gaze))
            try:
                aimed = sl.gaze_of(design, level, rigs, face.name)
            except InputError as exc:
                raise RequestError(exc.problem.replace("gaze.request: ", "")) from None
            solution = aimed.solution
            lids = {k: v for k, v in solution.lid_weights.items() if k in rigs.tokens}
            if any(lids.values()):
                weights = {k: float(v) for k, v in combine_lids(lids, weights).items() if k in rigs.tokens}
            for side in "LR":
                q = solution.rotations[side]
                eyes[side] = q
                info[f"eye_{side}"] = {"azimuth_deg": round(float(q.azimuth_deg), 4),
                                       "elevation_deg": round(float(q.elevation_deg), 4),
                                       "clamped": bool(q.clamped)}
            info["vergence_deg"] = round(float(solution.vergence_deg), 4)
            info["gaze_target"] = [round(float(v), 3) for v in aimed.target]   # stage space
        info["aus"] = {t: round(float(w), 6) for t, w in weights.items() if w}
        vector = np.array([weights.get(t, 0.0) for t in rigs.tokens], np.float32)
        author_request(stage, vector, {side: rotation.quaternion for side, rotation in eyes.items()}, camera,
                       design.camera.vertical_aperture * request.width / request.height,
                       None if mixed is None else mixed[0], None if mixed is None else mixed[1])
        return info

    def _renderer(self, face: _Face, request: RenderRequest):
        """A StageRenderer of the request's size and quality posed for the face's authored stage,
        and how it was had: ``"warm"`` (it had the face), ``"reused"`` (the face was swapped into
        a scene of another face, :meth:`~pipeline.render.bridge.StageRenderer.retarget`) or
        ``"built"``."""
        from pipeline.render.bridge import RenderOptions, StageRenderer
        from pipeline.usd.serve_layer import TIME

        size = (request.width, request.height, request.quality)
        found = self._scene_of(face, size)
        if found is not None:
            return found
        options = RenderOptions(width=request.width, height=request.height, spp=request.spp, seed=request.seed,
                                quality=request.quality, variant=self.variant)
        renderer = StageRenderer(face.stage, options, TIME)
        self._serial += 1
        self._scenes[size + (self._serial,)] = renderer
        while len(self._scenes) > self.max_scenes:
            dropped, _ = self._scenes.popitem(last=False)
            log.info("dropped a warm scene of %dx%d %s", *dropped[:3])
        return renderer, "built"

    def _scene_of(self, face: _Face, size: tuple):
        """(renderer, ``"warm"`` / ``"reused"``) of a kept scene of ``size`` (width, height,
        quality) posed for the face's stage -- one that has the face, else one that takes it
        (:meth:`~pipeline.render.bridge.StageRenderer.retarget`) -- or None."""
        from pipeline.usd.serve_layer import TIME

        slots = [slot for slot in reversed(self._scenes) if slot[:3] == size]   # most recently used first
        for how, wanted in (("warm", True), ("reused", False)):
            for slot in slots:
                renderer = self._scenes[slot]
                if renderer.shows(face.stage) == wanted and renderer.retarget(face.stage, TIME):
                    self._scenes.move_to_end(slot)
                    return renderer, how
        return None

    # ------------------------------------------------------------------ warm-up

    def warm(self, name: str, size: int = DEFAULT_SIZE) -> str:
        """Make face ``name``'s first ``size``² preview request warm: compose its stage, then
        swap it into a kept preview scene of that size (its meshes and textures read; the kernels
        are the scene's), or, without one, render it once (neutral, default spp, seed 0; the image
        is dropped): the scene built and its kernels compiled. Returns ``"warm"`` (a scene had the
        face), ``"reused"`` or ``"built"``."""
        with self.lock:
            self._face(name)             # compose (or read) the stage
        self.yield_to_requests()     # composing the stage was a step: waiting requests go first
        with self.lock:
            found = self._scene_of(self._face(name), (size, size, "preview"))
            if found is not None:
                return found[1]
            return self.render({"face": name, "size": size}).scene

    def start_warm_up(self, faces=None, size: int = DEFAULT_SIZE, on_done=None) -> WarmUp:
        """Prepare ``faces`` (default: all the project's) at ``size``² preview in a background
        thread (:class:`WarmUp`, also kept as :attr:`warming`; ``on_done(warm_up)`` called at its
        end); requests are answered meanwhile."""
        warming = WarmUp(self, self.faces() if faces is None else faces, size, on_done)
        self.warming = warming
        warming.thread.start()
        return warming

    def yield_to_requests(self, poll: float = 0.005) -> None:
        """Return once no request is waiting for the render lock (the warm-up calls it between faces)."""
        while self._waiting:
            time.sleep(poll)

    # ------------------------------------------------------------------ rendering

    def render(self, request: RenderRequest | Mapping) -> Result:
        """Render one request (serialised: one at a time); RequestError for an unknown face,
        preset or AU, a gaze the eyes cannot make, a face without eyes asked for a gaze."""
        from pipeline.render.colour import encode_png, expose

        if not isinstance(request, RenderRequest):
            request = parse_request(request)
        with self._waiting_lock:
            self._waiting += 1
        try:
            self.lock.acquire()
        finally:
            with self._waiting_lock:
                self._waiting -= 1
        try:
            start = time.perf_counter()
            face = self._face(request.face)
            info = self._author(face, request)
            renderer, scene = self._renderer(face, request)
            composed = time.perf_counter()
            image = renderer.render(seed=request.seed, spp=request.spp)
            rendered = time.perf_counter()
        finally:
            self.lock.release()
        exposed = expose(image)
        png = encode_png(exposed.image)
        done = time.perf_counter()
        info["mitsuba_variant"] = renderer.variant
        info["clipped_share"] = round(exposed.clipped_high, 6)
        seconds = {"compose": composed - start, "render": rendered - composed, "encode": done - rendered,
                   "total": done - start}
        return Result(request, image, png, seconds, scene, info)


def _short(spec) -> str:
    text = spec if isinstance(spec, str) else json.dumps(spec)
    return repr(text if len(text) <= 60 else text[:57] + "...")


# ---------------------------------------------------------------------------- warm-up


class WarmUp:
    """Faces' preview scenes prepared in a background thread (:meth:`Engine.start_warm_up`).

    One face at a time, each under the engine's lock, letting waiting requests go first between
    faces: a request for a face being prepared waits for it and then finds it warm (nothing is
    done twice); a request for another face waits at most for the face in progress. The first
    face builds the Mitsuba scene (and pays the process's one-off costs: importing Mitsuba,
    probing the variant, compiling the kernels); the others are swapped into it.
    ``seconds`` face -> seconds it took, ``scenes`` face -> how (:meth:`Engine.warm`), ``errors``
    face -> message (a face that fails is logged and skipped), ``ready`` (set when every face is
    done, after ``on_done(warm_up)`` when given)."""

    def __init__(self, engine: Engine, faces, size: int = DEFAULT_SIZE, on_done=None):
        self.engine = engine
        self.on_done = on_done
        self.faces = list(faces)
        self.size = int(size)
        self.seconds: dict[str, float] = {}
        self.scenes: dict[str, str] = {}
        self.errors: dict[str, str] = {}
        self.started = time.perf_counter()
        self.finished: float | None = None
        self.ready = threading.Event()
        self.thread = threading.Thread(target=self._run, name="facestim-warm-up", daemon=True)

    def _run(self) -> None:
        from pipeline.render.bridge import choose_variant

        # the Mitsuba variant probe (a subprocess, ~0.5 s) and import run while the first face is composed
        probe = threading.Thread(target=lambda: choose_variant(self.engine.variant), name="facestim-probe",
                                 daemon=True)
        probe.start()
        try:
            for face in self.faces:
                self.engine.yield_to_requests()
                start = time.perf_counter()
                try:
                    self.scenes[face] = self.engine.warm(face, self.size)
                except Exception as exc:  # noqa: BLE001  a bad rig must not stop the others (it errors on request)
                    self.errors[face] = " ".join(str(exc).split()) or type(exc).__name__
                    log.warning("warm-up of %s failed: %s", face, self.errors[face])
                else:
                    self.seconds[face] = time.perf_counter() - start
                    log.info("warm scene of %s ready in %.2f s", face, self.seconds[face])
        finally:
            self.finished = time.perf_counter()
            try:
                if self.on_done is not None:
                    self.on_done(self)
            finally:
                self.ready.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the warm-up to finish; whether it did."""
        return self.ready.wait(timeout)

    def status(self) -> dict:
        """JSON status: faces, warm (done), scenes (face -> built / reused / warm: how it was
        prepared), failed, done, seconds (since the start or in all)."""
        end = self.finished if self.finished is not None else time.perf_counter()
        return {"faces": self.faces, "size": self.size, "warm": sorted(self.seconds), "scenes": dict(self.scenes),
                "failed": dict(self.errors), "done": self.ready.is_set(), "seconds": round(end - self.started, 3)}
