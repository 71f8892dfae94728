"""Stimulus designs: a TOML file naming the levels of each factor and how they cross (pure Python).

A design is identities x expressions x gaze x head pose x viewpoint x lighting, either fully
crossed (``crossing = "factorial"``, the default) or as listed rows (``crossing = "rows"`` with
``[[rows]]``). Every level has a name (a plain word: letters, digits, ``_``, ``-``), which goes
into file names, the manifest and the stimulus stage's variant names. :func:`load_design` reads
and checks a file (DesignError naming the file and the entry); :meth:`Design.rows` lists the
images. Checks that need the project (the identity's rig exists, it has every AU an expression
uses, it has eyes for a gaze factor) are :func:`pipeline.render.batch.plan`'s.

Format (every table optional except ``identities``)::

    name = "demo"                          # default: the file's stem; renders/<name>/
    identities = ["average_female"]        # faces/<name>/rig.usdc of the project
    presets = "presets.toml"               # optional expression presets file (relative to the design)
    crossing = "factorial"                 # or "rows"

    expressions = ["neutral", "happiness"] # each name is a preset name or an expression spec, or:
    [expressions]                          #   level = spec (pipeline.model.facs syntax)
    smile = "6C+12E"

    [gaze]                                 # degrees; azimuth + = toward the SUBJECT'S left (+X),
    straight = {azimuth = 0}               #   elevation + = up; distance (mm) from the eyes'
    left15 = {azimuth = 15}                #   midpoint, default the camera distance -- all in the
                                           #   HEAD frame: they turn with a head pose; or
    point = {target = [0, 30, 600]}        #   target = [x, y, z] (mm, stage = world space: fixed
    me = {target = "camera"}               #   when the head turns), or "camera": each view's camera

    [poses]                                # head rotation about the head centre, degrees:
    upright = {}                           #   yaw + turns the face to the subject's left,
    turned = {yaw = 10, pitch = 0, roll = 0} # pitch + up, roll + tilts toward the left shoulder

    [views]                                # the camera orbits the head centre, degrees:
    frontal = {azimuth = 0}                #   azimuth + moves it to the subject's left,
    left30 = {azimuth = 30, elevation = 0} #   elevation + above; distance (mm) optional

    [lighting.studio]                      # a lighting level = named UsdLux lights
    key = {type = "RectLight", position = [350, 250, 600], size = [250, 250], intensity = 20}
    fill = {type = "SphereLight", position = [-450, 50, 500], radius = 80, intensity = 8}
    sky = {type = "DomeLight", intensity = 0.3, texture = "studio.exr"}   # texture optional
    sun = {type = "DistantLight", direction = [0, -1, -1], intensity = 2, angle = 1}

    [camera]                               # pinhole; only focal_length / aperture matters
    distance = 700                         # mm from the head centre
    focal_length = 50
    vertical_aperture = 20                 # horizontal = vertical x width / height
    clipping = [10, 10000]                 # mm
    target = [0, 20, -50]                  # optional: head centre (default: the rigs' face-based
                                           #   head centre, pipeline.usd.stimulus_layer.head_centre)

    [render]
    resolution = [256, 256]                # width, height (> 0)
    spp = 16                               # samples per pixel (> 0)
    seed = 0                               # design seed; each image's seed = f(seed, row key)
    quality = "preview"                    # or "photoreal"
    formats = ["exr", "png8"]              # any of exr, png8, png16
    labels = false                         # true: a label image per image (skin, sclera, iris, pupil;
                                           #   pipeline.render.batch.LABELS), <stem>_labels.png
    equalise = false                       # or {mean = 0.2, rms = 0.1}: SHINE-style, linear luminance,
                                           #   over the whole image; {mean = 0.2, rms = 0.1, region =
                                           #   "face"}: over each image's face region (skin + eyes of
                                           #   its label image; needs labels = true), the rest as rendered

    [[rows]]                               # with crossing = "rows": one table per image, naming a
    identity = "average_female"            #   level of each factor (a factor with one level may
    expression = "smile"                   #   be left out)
    gaze = "left15"

Morph videos (:mod:`pipeline.render.morph`) may be part of a design: each ``[morphs.NAME]`` table
holds a morph file's key frames (identity, expression -- a ``spec`` may name an expression level --,
gaze, pose, view, timing, frames, fps, easing, outputs, ``lighting = "LEVEL"``) and uses the design's
camera and render settings; ``facestim render`` renders it into ``renders/<design>/<NAME>/``.

Lights: ``type`` one of :data:`LIGHT_TYPES`; ``intensity`` and ``exposure`` (stops) and ``color``
(linear RGB) per UsdLux (radiance = intensity x 2^exposure x color); RectLight ``size`` (mm, width
x height), SphereLight ``radius`` (mm), DistantLight ``direction`` (the way the light travels) and
``angle`` (degrees), DomeLight ``texture`` (a lat-long EXR/HDR environment map, relative to the
design). RectLight, SphereLight and the camera face ``target`` (default the head centre).
Missing factors get one level: expression ``neutral``, pose ``upright``, view ``frontal``,
lighting ``studio`` (:data:`DEFAULT_LIGHTS`); a missing gaze factor leaves the rig's eyes as they are
(level ``none``). Unknown keys are errors, so a typo never becomes a silent default.
"""

from __future__ import annotations

import itertools
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import ExpressionError, InputError, read_text_file
from pipeline.model.facs import Preset, all_presets, parse_expression


class DesignError(InputError):
    """A design file cannot be used (names the file and the entry)."""


#: Factors in file-name order: (factor table key, row key).
FACTORS = (("identities", "identity"), ("expressions", "expression"), ("gaze", "gaze"), ("poses", "pose"),
           ("views", "view"), ("lighting", "lighting"))
LIGHT_TYPES = ("RectLight", "SphereLight", "DistantLight", "DomeLight")
FORMATS = ("exr", "png8", "png16")
QUALITIES = ("preview", "photoreal")
CROSSINGS = ("factorial", "rows")
ENVIRONMENT_SUFFIXES = (".exr", ".hdr")
NO_GAZE = "none"
#: A gaze level's ``target = "camera"``: the eyes look at the camera of each view.
CAMERA_TARGET = "camera"
#: render.equalise regions: the whole image, or each image's face region (skin + eyes labels).
EQUALISE_REGIONS = ("image", "face")

_LEVEL = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")
_TOP_KEYS = ("name", "identities", "presets", "crossing", "expressions", "gaze", "poses", "views", "lighting",
             "camera", "render", "rows", "morphs")


# ============================================================================ levels


@dataclass(frozen=True)
class Gaze:
    """A gaze level: angles (degrees; azimuth + toward the subject's left, elevation + up) at
    ``distance`` mm from the eyes' midpoint (None: the camera distance), in the head frame
    ("15 deg to the left of the head's straight ahead": they turn with a head pose); or a
    ``target``: (3,) mm in stage (world) space, or :data:`CAMERA_TARGET` (each view's camera
    position) -- a point in the world the eyes stay on when the head turns."""

    name: str
    azimuth: float = 0.0
    elevation: float = 0.0
    distance: float | None = None
    target: tuple[float, float, float] | str | None = None

    @property
    def at_camera(self) -> bool:
        return self.target == CAMERA_TARGET


@dataclass(frozen=True)
class Pose:
    """A head pose: degrees about the head centre (yaw + to the subject's left, pitch + up, roll +
    toward the left shoulder)."""

    name: str
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0


@dataclass(frozen=True)
class View:
    """A viewpoint: the camera orbits the head centre (degrees; azimuth + toward the subject's
    left, elevation + above); ``distance`` mm (None: the design's camera distance)."""

    name: str
    azimuth: float = 0.0
    elevation: float = 0.0
    distance: float | None = None


@dataclass(frozen=True)
class Light:
    """One UsdLux light of a lighting level (module docstring)."""

    name: str
    type: str
    intensity: float = 1.0
    exposure: float = 0.0
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    position: tuple[float, float, float] | None = None
    target: tuple[float, float, float] | None = None
    size: tuple[float, float] = (200.0, 200.0)
    radius: float = 50.0
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    angle: float = 0.53
    texture: Path | None = None


@dataclass(frozen=True)
class Lighting:
    name: str
    lights: tuple[Light, ...]


def sphere_lights_around(lights, position) -> list[Light]:
    """The SphereLights among ``lights`` (stage space, mm) whose sphere holds ``position`` (3,) mm:
    a camera there sees only the light's back-facing inside and renders black."""
    p = [float(v) for v in position]
    return [light for light in lights if light.type == "SphereLight" and light.position is not None
            and math.dist(p, light.position) <= light.radius]


@dataclass(frozen=True)
class Expression:
    """An expression level: its spec (pipeline.model.facs syntax) and the parsed AU weights
    (token -> weight, bilateral tokens where the spec gives no side)."""

    name: str
    spec: str
    weights: tuple[tuple[str, float], ...]


#: The default lighting level ``studio``: a soft key above and to the subject's right of the
#: camera, a dimmer fill on the other side and a faint uniform dome (radiance units per UsdLux).
DEFAULT_LIGHTS = (
    Light("key", "RectLight", intensity=20.0, position=(-350.0, 300.0, 650.0), size=(300.0, 300.0)),
    # the fill sits ~1 m from the head centre, outside the 700 mm camera orbit (at 450, 50, 550 a
    # camera orbiting at azimuth 35-40 deg was inside the sphere and rendered black); intensity
    # scaled by the squared distance ratio (761 -> 1000 mm) so the face gets the same fill
    Light("fill", "SphereLight", intensity=6.9, position=(590.0, 50.0, 740.0), radius=100.0),
    Light("ambient", "DomeLight", intensity=0.15),
)


@dataclass(frozen=True)
class Camera:
    distance: float = 700.0
    focal_length: float = 50.0
    vertical_aperture: float = 20.0
    clipping: tuple[float, float] = (10.0, 10000.0)
    target: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class RenderSettings:
    width: int = 256
    height: int = 256
    spp: int = 16
    seed: int = 0
    quality: str = "preview"
    formats: tuple[str, ...] = ("exr", "png8")
    labels: bool = False
    equalise: tuple[float, float] | None = None
    equalise_region: str = "image"


@dataclass(frozen=True)
class Row:
    """One image: a level name per factor (gaze ``none`` when the design has no gaze factor)."""

    identity: str
    expression: str
    gaze: str
    pose: str
    view: str
    lighting: str

    @property
    def key(self) -> str:
        """The row's identity for seeds and re-runs: the level names joined by ``/`` in
        :data:`FACTORS` order (``average_female/happiness/left15/upright/frontal/studio``)."""
        return "/".join(self.levels().values())

    @property
    def stem(self) -> str:
        """The images' file name without suffix: the level names joined by ``_`` (checked unique)."""
        return "_".join(self.levels().values())

    def levels(self) -> dict[str, str]:
        return {row_key: getattr(self, row_key) for _, row_key in FACTORS}


@dataclass(frozen=True, eq=False)
class Design:
    name: str
    path: Path | None
    identities: tuple[str, ...]
    expressions: dict[str, Expression]
    gaze: dict[str, Gaze]
    poses: dict[str, Pose]
    views: dict[str, View]
    lighting: dict[str, Lighting]
    camera: Camera = Camera()
    render: RenderSettings = RenderSettings()
    crossing: str = "factorial"
    listed: tuple[Row, ...] = ()
    presets: dict[str, Preset] = field(default_factory=dict)
    morphs: dict[str, dict] = field(default_factory=dict)   # [morphs.NAME] tables (pipeline.render.morph)

    @property
    def has_gaze(self) -> bool:
        return NO_GAZE not in self.gaze

    def rows(self) -> list[Row]:
        """The images in order: factorial (identity slowest, then expression, gaze, pose, view,
        lighting) or the listed rows."""
        if self.crossing == "rows":
            return list(self.listed)
        return [Row(*levels) for levels in itertools.product(
            self.identities, self.expressions, self.gaze, self.poses, self.views, self.lighting)]


# ============================================================================ parsing


class _Reader:
    def __init__(self, path: Path | None):
        self.path = path

    def fail(self, message: str) -> DesignError:
        return DesignError(message, self.path)

    def table(self, value, where: str, keys: tuple[str, ...]) -> dict:
        if not isinstance(value, dict):
            raise self.fail(f"{where} must be a table")
        unknown = sorted(set(value) - set(keys))
        if unknown:
            raise self.fail(f"{where}: unknown key {unknown[0]!r} (keys: {', '.join(keys)})")
        return value

    def number(self, value, where: str, positive: bool = False, integer: bool = False,
               minimum: float | None = None) -> float:
        ok = isinstance(value, int) if integer else isinstance(value, (int, float))
        if not ok or isinstance(value, bool) or not math.isfinite(value):
            raise self.fail(f"{where} {value!r} is not {'an integer' if integer else 'a finite number'}")
        if positive and value <= 0:
            raise self.fail(f"{where} must be > 0, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.fail(f"{where} must be >= {minimum:g}, got {value!r}")
        return int(value) if integer else float(value)

    def vector(self, value, where: str, n: int, positive: bool = False) -> tuple:
        if not isinstance(value, list) or len(value) != n:
            raise self.fail(f"{where} must be a list of {n} numbers, got {value!r}")
        return tuple(self.number(v, where, positive) for v in value)

    def name(self, value, where: str) -> str:
        if not isinstance(value, str) or not _LEVEL.match(value):
            raise self.fail(f"{where}: level name {value!r} must start with a letter or digit and hold only "
                            "letters, digits, '_' and '-'")
        return value

    def levels(self, data: dict, key: str, default: dict) -> dict:
        """name -> raw definition of a factor: a table, or a list of names (each its own definition)."""
        if key not in data:
            return default
        value = data[key]
        if isinstance(value, list):
            value = {self.name(v, key): v for v in value}
            if len(value) != len(data[key]):
                raise self.fail(f"{key} names a level twice")
        if not isinstance(value, dict) or not value:
            raise self.fail(f"{key} must be a non-empty table of levels (or a list of names)")
        for name in value:
            self.name(name, key)
        return value


def _expression(reader: _Reader, name: str, spec, presets) -> Expression:
    if not isinstance(spec, str):
        raise reader.fail(f"expressions.{name} must be an expression spec such as \"6C+12E\" or a preset name")
    try:
        weights = parse_expression(spec, presets)
    except ExpressionError as exc:
        raise reader.fail(f"expressions.{name}: {exc.problem}") from None
    return Expression(name, spec, tuple(weights.items()))


def _gaze(reader: _Reader, name: str, value) -> Gaze:
    where = f"gaze.{name}"
    value = reader.table(value, where, ("azimuth", "elevation", "distance", "target"))
    target = value.get("target")
    if target is not None:
        if set(value) - {"target"}:
            raise reader.fail(f"{where}: give either target or azimuth/elevation/distance, not both")
        if isinstance(target, str):
            if target != CAMERA_TARGET:
                raise reader.fail(f"{where}.target {target!r}: give [x, y, z] (mm, stage space) or \"camera\"")
        else:
            target = reader.vector(target, f"{where}.target", 3)
    distance = value.get("distance")
    return Gaze(name, reader.number(value.get("azimuth", 0.0), f"{where}.azimuth"),
                reader.number(value.get("elevation", 0.0), f"{where}.elevation"),
                None if distance is None else reader.number(distance, f"{where}.distance", positive=True), target)


def _pose(reader: _Reader, name: str, value) -> Pose:
    value = reader.table(value, f"poses.{name}", ("yaw", "pitch", "roll"))
    return Pose(name, *(reader.number(value.get(k, 0.0), f"poses.{name}.{k}") for k in ("yaw", "pitch", "roll")))


def _view(reader: _Reader, name: str, value) -> View:
    where = f"views.{name}"
    value = reader.table(value, where, ("azimuth", "elevation", "distance"))
    distance = value.get("distance")
    return View(name, reader.number(value.get("azimuth", 0.0), f"{where}.azimuth"),
                reader.number(value.get("elevation", 0.0), f"{where}.elevation"),
                None if distance is None else reader.number(distance, f"{where}.distance", positive=True))


_LIGHT_KEYS = ("type", "intensity", "exposure", "color", "position", "target", "size", "radius", "direction",
               "angle", "texture")


def _light(reader: _Reader, where: str, name: str, value, folder: Path) -> Light:
    value = reader.table(value, where, _LIGHT_KEYS)
    kind = value.get("type")
    if kind not in LIGHT_TYPES:
        raise reader.fail(f"{where}: unknown light type {kind!r} (types: {', '.join(LIGHT_TYPES)})")
    kw: dict = {}
    for key in ("intensity", "angle"):
        if key in value:
            kw[key] = reader.number(value[key], f"{where}.{key}", minimum=0.0)
    if "exposure" in value:
        kw["exposure"] = reader.number(value["exposure"], f"{where}.exposure")
    if "radius" in value:
        kw["radius"] = reader.number(value["radius"], f"{where}.radius", positive=True)
    if "color" in value:
        kw["color"] = reader.vector(value["color"], f"{where}.color", 3)
        if min(kw["color"]) < 0:
            raise reader.fail(f"{where}.color must not be negative, got {value['color']!r}")
    for key in ("position", "target", "direction"):
        if key in value:
            kw[key] = reader.vector(value[key], f"{where}.{key}", 3)
    if "size" in value:
        kw["size"] = reader.vector(value["size"], f"{where}.size", 2, positive=True)
    if kind in ("RectLight", "SphereLight") and "position" not in kw:
        raise reader.fail(f"{where}: a {kind} needs a position ([x, y, z] mm, head frame)")
    if "direction" in kw and math.hypot(*kw["direction"]) == 0:
        raise reader.fail(f"{where}.direction must not be zero")
    if "texture" in value:
        if kind != "DomeLight":
            raise reader.fail(f"{where}: only a DomeLight takes a texture")
        if not isinstance(value["texture"], str) or not value["texture"]:
            raise reader.fail(f"{where}.texture must be a file name")
        kw["texture"] = check_environment_map(folder / value["texture"])
    return Light(name, kind, **kw)


def check_environment_map(path: Path) -> Path:
    """``path`` resolved when it is a readable lat-long environment map (OpenEXR or Radiance HDR,
    checked by its header), else DesignError naming the file."""
    path = Path(path)
    if path.suffix.lower() not in ENVIRONMENT_SUFFIXES:
        raise DesignError("environment map must be an OpenEXR (.exr) or Radiance (.hdr) file", path)
    try:
        with open(path, "rb") as handle:
            head = handle.read(16)
    except FileNotFoundError:
        raise DesignError("environment map not found", path) from None
    except OSError as exc:
        raise DesignError(f"cannot read the environment map: {exc.strerror or exc}", path) from None
    if path.suffix.lower() == ".exr":
        if head[:4] != b"\x76\x2f\x31\x01":
            raise DesignError("environment map is not an OpenEXR file (bad magic number)", path)
        try:
            import OpenEXR

            with OpenEXR.File(str(path)) as exr:
                exr.header()
        except Exception as exc:  # noqa: BLE001  OpenEXR raises plain exceptions for damaged files
            raise DesignError(f"environment map is a damaged OpenEXR file ({str(exc).splitlines()[0]})",
                              path) from None
    elif not head.startswith((b"#?RADIANCE", b"#?RGBE")):
        raise DesignError("environment map is not a Radiance HDR file (no #?RADIANCE header)", path)
    return path.resolve()


def _lighting(reader: _Reader, name: str, value, folder: Path) -> Lighting:
    if not isinstance(value, dict) or not value:
        raise reader.fail(f"lighting.{name} must be a non-empty table of lights")
    lights = tuple(_light(reader, f"lighting.{name}.{reader.name(k, f'lighting.{name}')}", k, v, folder)
                   for k, v in value.items())
    return Lighting(name, lights)


def _camera(reader: _Reader, value) -> Camera:
    value = reader.table(value, "camera", ("distance", "focal_length", "vertical_aperture", "clipping", "target"))
    kw: dict = {}
    for key in ("distance", "focal_length", "vertical_aperture"):
        if key in value:
            kw[key] = reader.number(value[key], f"camera.{key}", positive=True)
    if "clipping" in value:
        near, far = reader.vector(value["clipping"], "camera.clipping", 2, positive=True)
        if near >= far:
            raise reader.fail(f"camera.clipping: near {near:g} must be below far {far:g}")
        kw["clipping"] = (near, far)
    if "target" in value:
        kw["target"] = reader.vector(value["target"], "camera.target", 3)
    return Camera(**kw)


def _render(reader: _Reader, value) -> RenderSettings:
    value = reader.table(value, "render", ("resolution", "spp", "seed", "quality", "formats", "labels", "equalise"))
    kw: dict = {}
    if "resolution" in value:
        res = value["resolution"]
        if not isinstance(res, list) or len(res) != 2:
            raise reader.fail(f"render.resolution must be [width, height], got {res!r}")
        kw["width"], kw["height"] = (reader.number(v, "render.resolution", positive=True, integer=True) for v in res)
    if "spp" in value:
        kw["spp"] = reader.number(value["spp"], "render.spp", positive=True, integer=True)
    if "seed" in value:
        kw["seed"] = reader.number(value["seed"], "render.seed", integer=True, minimum=0)
    if "quality" in value:
        if value["quality"] not in QUALITIES:
            raise reader.fail(f"render.quality {value['quality']!r} is not one of {', '.join(QUALITIES)}")
        kw["quality"] = value["quality"]
    if "formats" in value:
        formats = value["formats"]
        if not isinstance(formats, list) or not formats or any(f not in FORMATS for f in formats):
            raise reader.fail(f"render.formats {formats!r}: give a non-empty list of {', '.join(FORMATS)}")
        kw["formats"] = tuple(dict.fromkeys(formats))
    if "labels" in value:
        if not isinstance(value["labels"], bool):
            raise reader.fail("render.labels must be true or false")
        kw["labels"] = value["labels"]
    if "equalise" in value and value["equalise"] is not False:
        eq = reader.table(value["equalise"], "render.equalise", ("mean", "rms", "region"))
        if not {"mean", "rms"} <= set(eq):
            raise reader.fail("render.equalise needs mean and rms (linear luminance), or false")
        kw["equalise"] = (reader.number(eq["mean"], "render.equalise.mean", positive=True),
                          reader.number(eq["rms"], "render.equalise.rms", minimum=0.0))
        region = eq.get("region", "image")
        if region not in EQUALISE_REGIONS:
            raise reader.fail(f"render.equalise.region {region!r} is not one of {', '.join(EQUALISE_REGIONS)}")
        if region == "face" and not kw.get("labels", False):
            raise reader.fail("render.equalise.region = \"face\" measures the face in the label images: set "
                              "render.labels = true")
        kw["equalise_region"] = region
    return RenderSettings(**kw)


def _listed_rows(reader: _Reader, value, design_levels: dict[str, dict]) -> tuple[Row, ...]:
    if not isinstance(value, list) or not value:
        raise reader.fail("crossing = \"rows\" needs [[rows]] tables, one per image")
    rows = []
    for i, entry in enumerate(value, 1):
        entry = reader.table(entry, f"rows[{i}]", tuple(k for _, k in FACTORS))
        levels = {}
        for table_key, row_key in FACTORS:
            known = design_levels[row_key]
            if row_key in entry:
                level = entry[row_key]
                if level not in known:
                    what = "identity" if row_key == "identity" else f"{row_key} level"
                    raise reader.fail(f"rows[{i}]: unknown {what} {level!r} ({table_key}: {', '.join(known)})")
            elif len(known) == 1:
                level = next(iter(known))
            else:
                raise reader.fail(f"rows[{i}] names no {row_key} ({table_key} has {len(known)} levels)")
            levels[row_key] = level
        rows.append(Row(**levels))
    return tuple(rows)


def parse_design(text: str, path: str | Path | None = None, name: str | None = None) -> Design:
    """A design from its TOML text (format: module docstring); DesignError naming ``path``."""
    path = None if path is None else Path(path)
    reader = _Reader(path)
    folder = path.parent if path is not None else Path.cwd()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise reader.fail(f"not a TOML file: {str(exc).splitlines()[0]}") from None
    unknown = sorted(set(data) - set(_TOP_KEYS))
    if unknown:
        raise reader.fail(f"unknown key {unknown[0]!r} (keys: {', '.join(_TOP_KEYS)})")

    design_name = data.get("name", name or (path.stem if path is not None else "design"))
    from pipeline.project import check_name

    try:
        check_name(design_name, "design name")
    except InputError as exc:
        raise reader.fail(exc.problem) from None

    identities = data.get("identities")
    if not isinstance(identities, list) or not identities:
        raise reader.fail("identities must be a non-empty list of face names (faces/<name>/rig.usdc)")
    for identity in identities:
        try:
            check_name(identity if isinstance(identity, str) else repr(identity), "identity")
        except InputError as exc:
            raise reader.fail(exc.problem) from None
    if len(set(identities)) != len(identities):
        raise reader.fail("identities names a face twice")

    presets: dict[str, Preset]
    if "presets" in data:
        if not isinstance(data["presets"], str):
            raise reader.fail("presets must be the name of a presets file")
        try:
            presets = all_presets(folder / data["presets"])
        except ExpressionError as exc:
            raise DesignError(exc.problem, exc.path or path) from None
    else:
        presets = all_presets()

    expressions = {n: _expression(reader, n, spec, presets)
                   for n, spec in reader.levels(data, "expressions", {"neutral": "neutral"}).items()}
    gaze = {n: _gaze(reader, n, v) for n, v in reader.levels(data, "gaze", {}).items()}
    if "gaze" in data and NO_GAZE in gaze:
        raise reader.fail(f"gaze level name {NO_GAZE!r} is reserved for designs without a gaze factor")
    if not gaze:
        gaze = {NO_GAZE: Gaze(NO_GAZE)}
    poses = {n: _pose(reader, n, v) for n, v in reader.levels(data, "poses", {"upright": {}}).items()}
    views = {n: _view(reader, n, v) for n, v in reader.levels(data, "views", {"frontal": {}}).items()}
    if "lighting" in data:
        raw = data["lighting"]
        if not isinstance(raw, dict) or not raw:
            raise reader.fail("lighting must be a table of lighting levels ([lighting.NAME])")
        lighting = {reader.name(n, "lighting"): _lighting(reader, n, v, folder) for n, v in raw.items()}
    else:
        lighting = {"studio": Lighting("studio", DEFAULT_LIGHTS)}

    crossing = data.get("crossing", "factorial")
    if crossing not in CROSSINGS:
        raise reader.fail(f"crossing {crossing!r} is not one of {', '.join(CROSSINGS)}")
    levels = {"identity": dict.fromkeys(identities), "expression": expressions, "gaze": gaze, "pose": poses,
              "view": views, "lighting": lighting}
    if crossing == "rows":
        listed = _listed_rows(reader, data.get("rows"), levels)
    elif "rows" in data:
        raise reader.fail("[[rows]] given but crossing is \"factorial\" (set crossing = \"rows\")")
    else:
        listed = ()

    design = Design(design_name, path, tuple(identities), expressions, gaze, poses, views, lighting,
                    _camera(reader, data.get("camera", {})), _render(reader, data.get("render", {})), crossing,
                    listed, presets)
    if "morphs" in data:
        morphs = data["morphs"]
        if not isinstance(morphs, dict) or not morphs or not all(isinstance(v, dict) for v in morphs.values()):
            raise reader.fail("morphs must be a table of morph tables ([morphs.NAME], pipeline/render/morph.py)")
        for morph_name in morphs:
            reader.name(morph_name, "morphs")
        object.__setattr__(design, "morphs", dict(morphs))
        from pipeline.render.morph import design_morphs

        design_morphs(design)   # checks them (DesignError naming the morph)
    if design.render.equalise is not None and "exr" not in design.render.formats:
        raise reader.fail("render.equalise works from the linear EXRs: add \"exr\" to render.formats")
    seen: dict[str, Row] = {}
    for row in design.rows():
        if row.stem in seen:
            what = "the same image" if seen[row.stem] == row else "the same file name"
            raise reader.fail(f"two rows make {what} {row.stem!r} (level names joined by '_')")
        seen[row.stem] = row
    return design


def load_design(path: str | Path) -> Design:
    """Read and check a design file (:func:`parse_design`)."""
    path = Path(path)
    text = read_text_file(path, DesignError, "design file")
    return parse_design(text, path)


#: The design ``facestim demo`` renders (shipped in the package).
DEMO_DESIGN = Path(__file__).with_name("designs") / "demo.toml"


def level_table(design: Design) -> Mapping[str, dict]:
    """row key -> {level name: definition} (for the manifest and the stimulus stage)."""
    return {"identity": dict.fromkeys(design.identities), "expression": design.expressions, "gaze": design.gaze,
            "pose": design.poses, "view": design.views, "lighting": design.lighting}
