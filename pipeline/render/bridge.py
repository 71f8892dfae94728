"""USD -> Mitsuba 3 bridge: render a composed ``Usd.Stage`` (issue 10 items 2-4, 9).

Mitsuba has no USD loader, so :class:`StageRenderer` reads the stage at a time code and builds
the Mitsuba scene in memory, once; :meth:`StageRenderer.update` then moves only what changed
(vertex positions and normals, the camera) through ``mi.traverse``, so a batch of expressions of
one identity reuses the scene (textures, BVH set-up, JIT kernels); :meth:`StageRenderer.retarget`
puts another stage of the same structure -- another identity on the same generic head -- into a
built scene (its blend shapes, points, texels and the lights' aim swapped in), with the image a
new scene would give. Light placements are opaque JIT values, so scenes whose lights are aimed
differently (the studio lights aim at each head) share compiled kernels.

What is read, and how (stage units are kept: the scene is in mm when metersPerUnit is 0.001):

* **Meshes**: every ``UsdGeom.Mesh`` (and ``UsdGeom.Sphere``, tessellated by :func:`sphere_mesh`) that is imageable (``ComputeVisibility`` not invisible,
  purpose default or render). Polygons are fan-triangulated; ``orientation = leftHanded`` and
  world transforms with negative determinant flip the winding. The world transform
  (``UsdGeom.XformCache``) is applied to the points in numpy, so rigid parts (the eyes) and
  skinned parts update the same way. Normals are smooth area-weighted vertex normals of the
  posed, world-space points (:func:`pipeline.geometry.mesh.vertex_normals`, on the original
  topology, so UV seams do not show as creases). UVs from ``primvars:st`` (vertex or faceVarying,
  indexed or not); vertices are split where one point has several UVs (Mitsuba stores one UV per
  vertex). USD's ``st`` has v up; Mitsuba's bitmap has v = 0 at the image's first row, so
  ``v_mitsuba = 1 - v_usd``.
* **Blend shapes**: for a skel-bound mesh, the ``skel:blendShapeTargets`` offsets (and
  ``pointIndices``) form one sparse (3n, k) matrix; the weights are the bound SkelAnimation's
  ``blendShapeWeights`` at the time code, remapped onto the mesh's ``skel:blendShapes`` order by
  UsdSkel's own mapper; posed points = points + matrix @ weights (float64; checked against
  ``UsdSkel.BlendShapeQuery.ComputeDeformedPoints`` in tests/render/test_bridge.py). Joint
  skinning is not applied (the rigs bind every point rigidly to an identity root joint);
  inbetween shapes are refused.
* **Camera**: ``UsdGeom.Camera`` (``options.camera``, else the camera of the first
  ``UsdRender.Settings``, else the first Camera prim). USD cameras look down -Z with +Y up in
  their local frame; Mitsuba's perspective sensor looks down +Z with +X to the image's left, so
  Mitsuba's ``to_world`` = camera world transform (scale removed) times diag(-1, 1, -1).
  Field of view from ``focalLength`` and the apertures (the same unit, so their ratio is unit
  free): the aperture is fitted to the image aspect by UsdRender's default
  ``aspectRatioConformPolicy = expandAperture`` (the aperture grows in the one direction needed
  to match the image aspect, the other stays); ``horizontal/verticalApertureOffset`` shift the
  principal point; ``clippingRange`` gives near and far clip. :func:`camera_projection` is the same
  model in numpy (the camera test checks it against a render to < 0.5 px).
* **Lights** (UsdLux, read through ``UsdLux.LightAPI``): the emitted radiance is
  ``L = intensity * 2**exposure * color`` (times ``UsdLux.BlackbodyTemperatureAsRgb`` when
  ``enableColorTemperature``), in the renderer's linear units (a white surface of albedo 1 lit
  by a uniform dome of L = 1 renders as 1). ``normalize`` divides the radiance of Rect, Disk
  and Sphere lights by their world-space surface area (the spec: total power stays as the size
  changes). RectLight (width x height in local XY, emits toward -Z, one-sided) -> an area-emitting
  ``rectangle``; DiskLight -> ``disk``; SphereLight -> ``sphere`` (``treatAsPoint``: a point
  light of intensity ``L * pi r**2``); DistantLight (emits along its local -Z) -> ``directional``
  of irradiance ``E = L * 2 pi (1 - cos(angle / 2))`` (the disc's solid angle), or ``E = L``
  when ``normalize`` (the spec: the illuminance of a surface facing the light); DomeLight ->
  ``envmap`` (texture file EXR/HDR/PNG in latlong, the OpenEXR convention USD names: u = 0.5
  looks down +Z, +Y up -- Mitsuba's envmap uses the same mapping, so only the dome's own
  rotation is applied) or ``constant`` without a texture. Other light types are refused
  (RenderError), as is an unreadable environment map. The ``diffuse`` / ``specular`` multipliers
  and light filters are not supported (ignored, logged). Next-event estimation picks a light in
  proportion to its estimated irradiance at the meshes' centre (Mitsuba ``sampling_weight``;
  unbiased, only less noise: :func:`_set_sampling_weights`).
* **Materials** (UsdPreviewSurface through ``UsdShade.MaterialBindingAPI``; a mesh without one
  takes its ``primvars:displayColor``, constant or per vertex, linear): ``diffuseColor``
  from a ``UsdUVTexture`` (file read by :func:`load_texture`, decoded with IEC 61966-2-1 unless
  ``sourceColorSpace = raw``; 16-bit PNGs keep their precision) or a constant; ``roughness``,
  ``metallic``; ``ior`` gives the principled ``specular`` (F0 = ((n - 1) / (n + 1))**2, Mitsuba's
  specular = F0 / 0.08), or with ``useSpecularWorkflow = 1`` F0 = the luminance of ``specularColor``
  (no tint, metallic 0). ``opacity < 1`` -> ``dielectric`` (``roughdielectric`` when roughness >
  0.01) with ``int_ior = ior`` (the cornea). ``emissiveColor`` > 0 adds an area emitter of that
  radiance. A material named ``Skin`` is skin: ``preview`` = principled with the albedo texture;
  ``photoreal`` = :mod:`pipeline.render.skin` (rough dielectric boundary, homogeneous interior
  medium, volpath). Opaque materials are two-sided.

Determinism: ``mi.render(scene, seed=options.seed, spp=options.spp)`` with the film's box filter
and ``allow_thread_reordering`` off gives bit-identical images for the same stage, options and
seed (test).
"""

from __future__ import annotations

import functools
import logging
import math
import os
import subprocess
import sys
import threading
import warnings
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from pxr import Gf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade, UsdSkel

from pipeline.errors import RenderError
from pipeline.geometry.mesh import triangulate_polygons, vertex_normals

logger = logging.getLogger(__name__)

#: USD's default time code (the default argument of every ``time``).
DEFAULT_TIME = Usd.TimeCode.Default()
#: Variants tried by :func:`choose_variant`, best first (scalar_rgb is the fallback).
VARIANTS = ("cuda_ad_rgb", "llvm_ad_rgb")
FALLBACK_VARIANT = "scalar_rgb"
#: Environment variable naming a variant to use without probing (batch workers inherit it).
VARIANT_ENV = "FACESTIM_MITSUBA_VARIANT"
QUALITIES = ("preview", "photoreal")
#: Mitsuba samplers RenderOptions.sampler may name (all seeded, so deterministic): ``independent``
#: (the default), or stratified / low-discrepancy ones, which converge much faster on smooth
#: direct light (the model figures: ``ldsampler`` at 64 spp has a third of the noise of
#: ``independent`` at 64, less than ``independent`` at 256). ``ldsampler`` and ``stratified``
#: round spp up to a power of two (stratified: a square).
SAMPLERS = ("independent", "stratified", "multijitter", "orthogonal", "ldsampler")
#: Path-tracing depth (bounces) for preview (cornea in and out, iris, light) and photoreal.
PREVIEW_MAX_DEPTH = 12
#: Below this UsdPreviewSurface roughness a dielectric is smooth (``dielectric``).
SMOOTH_ROUGHNESS = 0.01
#: The material name that marks skin (contracts: the material bound to /Rig/Head).
SKIN_MATERIAL = "Skin"
#: Mitsuba mesh attribute (and MaterialSpec.diffuse marker) of per-vertex displayColor.
VERTEX_COLOUR = "vertex_color"
#: UsdPreviewSurface fallbacks (UsdPreviewSurface specification).
PREVIEW_SURFACE_DEFAULTS = {"diffuseColor": (0.18, 0.18, 0.18), "roughness": 0.5, "metallic": 0.0,
                            "opacity": 1.0, "ior": 1.5, "emissiveColor": (0.0, 0.0, 0.0),
                            "useSpecularWorkflow": 0, "specularColor": (0.0, 0.0, 0.0)}


# --------------------------------------------------------------------------- variant


_PROBE_LOCK = threading.Lock()


def variant_usable(name: str) -> bool:
    """True when Mitsuba variant ``name`` loads and renders here. Probed in a subprocess: with an
    unusable LLVM (Debian 12's LLVM 15) the llvm variants abort the process (SIGABRT), which no
    exception handler catches. Cached per process; threads asking at once wait for one probe
    (``facestim serve`` probes in the background while it composes the first face)."""
    with _PROBE_LOCK:
        return _probe_variant(name)


@functools.cache
def _probe_variant(name: str) -> bool:
    import mitsuba as mi

    if name not in mi.variants():
        return False
    if name.startswith("cuda") and not _has_cuda_driver():
        return False
    code = (f"import mitsuba as mi; mi.set_variant({name!r}); s = mi.load_dict({{'type': 'scene', 'integrator': "
            "{'type': 'path'}, 'sensor': {'type': 'perspective', 'film': {'type': 'hdrfilm', 'width': 4, "
            "'height': 4}}, 'e': {'type': 'constant'}}); mi.render(s, spp=1); print('ok')")
    try:
        done = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=300)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0 and done.stdout.strip().endswith("ok")


def _has_cuda_driver() -> bool:
    import ctypes.util

    return ctypes.util.find_library("cuda") is not None or Path("/usr/lib/x86_64-linux-gnu/libcuda.so.1").exists()


def choose_variant(prefer: str | None = None) -> str:
    """The Mitsuba variant to render with: ``prefer`` (or ``$FACESTIM_MITSUBA_VARIANT``) when given
    (RenderError when it is not built or not usable here), else ``cuda_ad_rgb`` when a GPU works,
    ``llvm_ad_rgb`` when a usable LLVM (libLLVM >= 16; drjit finds it, or ``DRJIT_LIBLLVM_PATH``
    names it) is present, else ``scalar_rgb`` with a warning (about 2.5x slower)."""
    import mitsuba as mi

    wanted = prefer or os.environ.get(VARIANT_ENV) or None
    if wanted:
        if wanted not in mi.variants():
            raise RenderError(f"Mitsuba variant {wanted!r} is not built in this mitsuba (built: "
                              f"{', '.join(mi.variants())})")
        if wanted != FALLBACK_VARIANT and not variant_usable(wanted):
            raise RenderError(f"Mitsuba variant {wanted!r} does not run here (no GPU driver for cuda; for llvm "
                              "install libLLVM >= 16, e.g. apt-get install libllvm19, or set DRJIT_LIBLLVM_PATH)")
        return wanted
    for name in VARIANTS:
        if variant_usable(name):
            return name
    message = ("no GPU and no usable LLVM (libLLVM >= 16) for Mitsuba: rendering with scalar_rgb, about 2.5x "
               "slower (apt-get install libllvm19 enables llvm_ad_rgb)")
    logger.warning(message)
    warnings.warn(message, RuntimeWarning, stacklevel=2)
    return FALLBACK_VARIANT


def _mitsuba(variant: str):
    import mitsuba as mi

    if mi.variant() != variant:
        mi.set_variant(variant)
    return mi


# --------------------------------------------------------------------------- options


@dataclass(frozen=True)
class RenderOptions:
    """How to render a stage.

    width, height : pixels (> 0); spp : samples per pixel (> 0); seed : the sampler seed (images
    are bit-identical for the same stage, options and seed)
    quality : 'preview' (path tracer, principled skin) or 'photoreal' (volpath, subsurface skin)
    camera : prim path of the UsdGeom.Camera (None: the UsdRender.Settings camera, else the first)
    variant : Mitsuba variant (None: :func:`choose_variant`)
    max_depth : path depth (None: PREVIEW_MAX_DEPTH for preview, the skin module's for photoreal)
    skin : photoreal skin parameters, a name in :data:`pipeline.render.skin.SKIN_MEDIA`
    skin_boundary : photoreal skin boundary, 'index_matched' (default: lights are sampled from
        inside the medium, relative RMSE over the face 0.14 at 64 spp; no refraction) or
        'dielectric' (issue 10's rough dielectric: 1.4 at 64 spp, 0.8 at 256 -- it needs
        thousands of spp); both calibrated to the albedo texture (:mod:`pipeline.render.skin`)
    sampler : the Mitsuba sampler, one of :data:`SAMPLERS` (default ``independent``)
    alpha : render a coverage alpha: camera rays do not see the lights (``hide_emitters``, so the
        background is 0) and :meth:`StageRenderer.render` returns (h, w, 4) premultiplied RGBA,
        alpha = the share of a pixel's samples that hit a surface (figures composite it on white)
    """

    width: int = 512
    height: int = 512
    spp: int = 64
    seed: int = 0
    quality: str = "preview"
    camera: str | None = None
    variant: str | None = None
    max_depth: int | None = None
    skin: str = "jensen_skin1"
    skin_boundary: str = "index_matched"
    sampler: str = "independent"
    alpha: bool = False

    def __post_init__(self):
        for name in ("width", "height", "spp"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise RenderError(f"render {name} must be a positive integer, got {value!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or not 0 <= self.seed < 2**32:
            raise RenderError(f"render seed must be an integer in [0, 2**32), got {self.seed!r}")
        if self.sampler not in SAMPLERS:
            raise RenderError(f"render sampler must be one of {', '.join(SAMPLERS)}, got {self.sampler!r}")
        if self.quality not in QUALITIES:
            raise RenderError(f"render quality must be one of {', '.join(QUALITIES)}, got {self.quality!r}")
        if self.max_depth is not None and (not isinstance(self.max_depth, (int, np.integer)) or self.max_depth < 1):
            raise RenderError(f"render max_depth must be a positive integer or None, got {self.max_depth!r}")
        from pipeline.render.skin import BOUNDARIES, SKIN_MEDIA

        if self.skin not in SKIN_MEDIA:
            raise RenderError(f"unknown skin medium {self.skin!r} (known: {', '.join(SKIN_MEDIA)})")
        if self.skin_boundary not in BOUNDARIES:
            raise RenderError(f"unknown skin boundary {self.skin_boundary!r} (known: {', '.join(BOUNDARIES)})")


def options_from_settings(stage: Usd.Stage, settings: str | None = None, **overrides) -> RenderOptions:
    """RenderOptions from a ``UsdRender.Settings`` prim (``settings`` path, else the first one):
    ``resolution`` and the ``camera`` relationship; ``overrides`` (spp, seed, quality, ...) win."""
    values = {}
    prim = _settings_prim(stage, settings)
    if prim is not None:
        s = UsdRender.Settings(prim)
        resolution = s.GetResolutionAttr().Get()
        if resolution is not None:
            values["width"], values["height"] = int(resolution[0]), int(resolution[1])
        targets = s.GetCameraRel().GetTargets()
        if targets:
            values["camera"] = str(targets[0])
    values.update(overrides)
    return RenderOptions(**values)


def _settings_prim(stage: Usd.Stage, path: str | None):
    if path:
        prim = stage.GetPrimAtPath(path)
        if not prim or not prim.IsA(UsdRender.Settings):
            raise RenderError(f"{path} is not a UsdRender.Settings prim", _where(stage))
        return prim
    for prim in stage.Traverse():
        if prim.IsA(UsdRender.Settings):
            return prim
    return None


def _where(stage: Usd.Stage) -> str:
    layer = stage.GetRootLayer()
    return layer.realPath or layer.identifier


# --------------------------------------------------------------------------- camera


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A USD camera fitted to an image (module docstring).

    camera_to_world : (4, 4) float64, column-vector convention (p_world = M @ p), scale removed
    tan_half_x, tan_half_y : tangents of the half fields of view after the aperture fit
    offset_x, offset_y : principal point shift as a fraction of the fitted aperture width/height
    near, far : clipping range (stage units)
    """

    camera_to_world: np.ndarray
    tan_half_x: float
    tan_half_y: float
    offset_x: float
    offset_y: float
    near: float
    far: float
    width: int
    height: int

    def same_as(self, other: CameraModel) -> bool:
        return (np.array_equal(self.camera_to_world, other.camera_to_world)
                and (self.tan_half_x, self.tan_half_y, self.offset_x, self.offset_y, self.near, self.far,
                     self.width, self.height) == (other.tan_half_x, other.tan_half_y, other.offset_x, other.offset_y,
                                                  other.near, other.far, other.width, other.height))

    @property
    def fov_x_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.tan_half_x))

    def project(self, points) -> np.ndarray:
        """(n, 3) world points -> (n, 2) float64 pixel coordinates (x right, y down, pixel (0, 0)'s
        top-left corner at (0, 0), so pixel centres are at i + 0.5). Points behind the camera give
        NaN."""
        p = np.asarray(points, np.float64).reshape(-1, 3)
        world_to_camera = np.linalg.inv(self.camera_to_world)
        c = p @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
        depth = -c[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = c[:, 0] / depth / self.tan_half_x - 2.0 * self.offset_x
            y = c[:, 1] / depth / self.tan_half_y - 2.0 * self.offset_y
        out = np.column_stack([(x + 1.0) * 0.5 * self.width, (1.0 - y) * 0.5 * self.height])
        out[depth <= 0] = np.nan
        return out


def _matrix(gf: Gf.Matrix4d) -> np.ndarray:
    """Gf (row-vector convention) -> (4, 4) float64 column-vector matrix."""
    return np.array(gf, np.float64).T


def _camera_prim(stage: Usd.Stage, path: str | None) -> Usd.Prim:
    where = _where(stage)
    if path:
        prim = stage.GetPrimAtPath(path)
        if not prim or not prim.IsA(UsdGeom.Camera):
            raise RenderError(f"camera {path} is not a UsdGeom.Camera on the stage", where)
        return prim
    settings = _settings_prim(stage, None)
    if settings is not None:
        targets = UsdRender.Settings(settings).GetCameraRel().GetTargets()
        if targets:
            return _camera_prim(stage, str(targets[0]))
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Camera):
            return prim
    raise RenderError("the stage has no UsdGeom.Camera to render from", where)


def camera_model(stage: Usd.Stage, camera: str | None, width: int, height: int,
                 time=DEFAULT_TIME, xform_cache: UsdGeom.XformCache | None = None) -> CameraModel:
    """The :class:`CameraModel` of the camera ``camera`` (None: default, see RenderOptions) at
    ``time`` for a ``width`` x ``height`` image."""
    prim = _camera_prim(stage, camera)
    cam = UsdGeom.Camera(prim)
    where = _where(stage)
    if cam.GetProjectionAttr().Get(time) not in (None, UsdGeom.Tokens.perspective):
        raise RenderError(f"camera {prim.GetPath()} is orthographic (only perspective cameras are supported)", where)
    focal = float(cam.GetFocalLengthAttr().Get(time))
    h_ap = float(cam.GetHorizontalApertureAttr().Get(time))
    v_ap = float(cam.GetVerticalApertureAttr().Get(time))
    h_off = float(cam.GetHorizontalApertureOffsetAttr().Get(time) or 0.0)
    v_off = float(cam.GetVerticalApertureOffsetAttr().Get(time) or 0.0)
    if not (focal > 0 and h_ap > 0 and v_ap > 0):
        raise RenderError(f"camera {prim.GetPath()}: focalLength {focal}, apertures {h_ap} x {v_ap} must be > 0", where)
    near, far = cam.GetClippingRangeAttr().Get(time)
    if not 0 < near < far:
        raise RenderError(f"camera {prim.GetPath()}: clippingRange ({near}, {far}) must satisfy 0 < near < far", where)
    image_aspect = width / height
    if image_aspect >= h_ap / v_ap:          # expandAperture: widen the horizontal aperture
        h_fit, v_fit = v_ap * image_aspect, v_ap
    else:                                    # ... or heighten the vertical one
        h_fit, v_fit = h_ap, h_ap / image_aspect
    cache = xform_cache or UsdGeom.XformCache(time)
    m = _matrix(cache.GetLocalToWorldTransform(prim))
    rotation = m[:3, :3]
    u, _, vt = np.linalg.svd(rotation)     # remove scale (and shear): the nearest rotation
    r = u @ vt
    if np.linalg.det(r) < 0:
        raise RenderError(f"camera {prim.GetPath()} has a mirroring world transform", where)
    camera_to_world = np.eye(4)
    camera_to_world[:3, :3] = r
    camera_to_world[:3, 3] = m[:3, 3]
    return CameraModel(camera_to_world, h_fit / (2 * focal), v_fit / (2 * focal), h_off / h_fit, v_off / v_fit,
                       float(near), float(far), int(width), int(height))


def camera_projection(stage: Usd.Stage, camera_path: str | None, width: int, height: int,
                      time=DEFAULT_TIME):
    """A function (n, 3) world points (stage units) -> (n, 2) pixel coordinates of the camera
    ``camera_path`` in a ``width`` x ``height`` render (:meth:`CameraModel.project`)."""
    return camera_model(stage, camera_path, width, height, time).project


#: Mitsuba's camera frame from USD's: x and z flipped (USD looks down -Z, Mitsuba down +Z with +X left).
_USD_TO_MITSUBA_CAMERA = np.diag([-1.0, 1.0, -1.0, 1.0])


def _sensor_dict(mi, model: CameraModel, spp: int, alpha: bool = False, sampler: str = "independent") -> dict:
    return {"type": "perspective", "fov": model.fov_x_deg, "fov_axis": "x",
            "principal_point_offset_x": model.offset_x, "principal_point_offset_y": -model.offset_y,
            "near_clip": model.near, "far_clip": model.far,
            "to_world": mi.ScalarTransform4f(model.camera_to_world @ _USD_TO_MITSUBA_CAMERA),
            "sampler": {"type": sampler, "sample_count": spp},
            "film": {"type": "hdrfilm", "width": model.width, "height": model.height, "pixel_format": "rgba" if alpha else "rgb",
                     "rfilter": {"type": "box"}}}


# --------------------------------------------------------------------------- materials


@dataclass(frozen=True)
class TextureRef:
    """A UsdUVTexture input: resolved file, colour space ('sRGB' | 'raw' | 'auto'), channel, and
    the texture's ``inputs:scale`` / ``inputs:bias`` (RGBA, applied after decoding: UsdUVTexture)."""

    file: str
    colour_space: str = "auto"
    channel: str = "rgb"
    scale: tuple = (1.0, 1.0, 1.0, 1.0)
    bias: tuple = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class MaterialSpec:
    """The UsdPreviewSurface inputs the bridge uses (constants or :class:`TextureRef`)."""

    name: str
    diffuse: tuple | TextureRef = (0.18, 0.18, 0.18)
    roughness: float = 0.5
    metallic: float = 0.0
    opacity: float = 1.0
    ior: float = 1.5
    emissive: tuple = (0.0, 0.0, 0.0)
    specular_colour: tuple | None = None   # the specular workflow's specularColor (None: metallic workflow)

    @property
    def is_skin(self) -> bool:
        return self.name == SKIN_MATERIAL

    @property
    def is_dielectric(self) -> bool:
        return self.opacity < 1.0


def _input_value(shader: UsdShade.Shader, name: str, time, where: str):
    """The value of input ``name``: a constant, a TextureRef (connected UsdUVTexture), or the
    UsdPreviewSurface fallback."""
    inp = shader.GetInput(name)
    if inp:
        source = inp.GetConnectedSource() if inp.HasConnectedSource() else None
        if source:
            api, output, _ = source
            upstream = UsdShade.Shader(api.GetPrim())
            if upstream and upstream.GetShaderId() == "UsdUVTexture":
                file = upstream.GetInput("file")
                asset = file.Get(time) if file else None
                if asset is None or not asset.path:
                    raise RenderError(f"{upstream.GetPath()} has no inputs:file", where)
                if not asset.resolvedPath:
                    raise RenderError(f"texture {asset.path!r} of {upstream.GetPath()} does not resolve (missing file)",
                                      where)
                space = upstream.GetInput("sourceColorSpace")
                space = str(space.Get(time)) if space and space.Get(time) else "auto"
                extra = {}
                for key in ("scale", "bias"):
                    value = upstream.GetInput(key).Get(time) if upstream.GetInput(key) else None
                    if value is not None:
                        extra[key] = tuple(float(v) for v in value)
                return TextureRef(asset.resolvedPath, space, str(output), **extra)
            raise RenderError(f"{shader.GetPath()}.inputs:{name} is connected to {upstream.GetPath()} "
                              f"({upstream.GetShaderId() if upstream else 'not a shader'}); only UsdUVTexture "
                              "sources are supported", where)
        value = inp.Get(time)
        if value is not None:
            return tuple(float(v) for v in value) if hasattr(value, "__len__") else float(value)
    return PREVIEW_SURFACE_DEFAULTS[name]


def material_spec(prim: Usd.Prim, time, where: str) -> MaterialSpec:
    """The bound UsdPreviewSurface of mesh ``prim`` as a :class:`MaterialSpec` (defaults when no
    material is bound); RenderError for a surface shader that is not a UsdPreviewSurface."""
    material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    if not material:
        return MaterialSpec(name="", diffuse=_display_colour(prim, time))
    shader = material.ComputeSurfaceSource()[0]
    if not shader or shader.GetShaderId() != "UsdPreviewSurface":
        raise RenderError(f"material {material.GetPath()} (bound to {prim.GetPath()}) has no UsdPreviewSurface "
                          "surface shader", where)
    get = functools.partial(_input_value, shader, time=time, where=where)
    values = {k: get(k) for k in ("diffuseColor", "roughness", "metallic", "opacity", "ior", "emissiveColor")}
    for key in ("roughness", "metallic", "opacity", "ior"):
        if isinstance(values[key], TextureRef):
            logger.info("%s: textured %s is not supported; using its fallback", shader.GetPath(), key)
            values[key] = PREVIEW_SURFACE_DEFAULTS[key]
    if isinstance(values["emissiveColor"], TextureRef):
        values["emissiveColor"] = PREVIEW_SURFACE_DEFAULTS["emissiveColor"]
    specular = None
    if int(get("useSpecularWorkflow") or 0):
        specular = get("specularColor")
        specular = PREVIEW_SURFACE_DEFAULTS["specularColor"] if isinstance(specular, TextureRef) else tuple(specular)
    return MaterialSpec(name=material.GetPrim().GetName(), diffuse=values["diffuseColor"],
                        roughness=float(values["roughness"]), metallic=float(values["metallic"]),
                        opacity=float(values["opacity"]), ior=float(values["ior"]),
                        emissive=tuple(values["emissiveColor"]), specular_colour=specular)


@functools.lru_cache(maxsize=32)
def load_texture(file: str, colour_space: str = "auto") -> np.ndarray:
    """(h, w, 3) float32 linear texture of an image file (row 0 = the image's top row), read by
    Mitsuba's Bitmap (PNG 8/16 bit, JPEG, EXR, HDR, PFM; grey images are repeated to RGB, alpha
    is dropped). Integer images are decoded with IEC 61966-2-1 unless ``colour_space`` is 'raw';
    float images (EXR/HDR) are taken as linear. RenderError naming the file when it cannot be read."""
    import mitsuba as mi

    if mi.variant() is None:
        _mitsuba(choose_variant())
    path = Path(file)
    try:
        raw = np.array(mi.Bitmap(str(path)))
    except (RuntimeError, ValueError, OSError) as exc:  # what Mitsuba's Bitmap raises for a bad file
        raise RenderError(f"cannot read the texture: {str(exc).splitlines()[0] if str(exc) else exc}", path) from None
    if raw.ndim == 2:
        raw = raw[..., None]
    channels = raw.shape[2]
    raw = raw[..., :1] if channels in (1, 2) else raw[..., :3]
    if raw.dtype.kind in "ui":
        data = _decode_table(raw.dtype.str, colour_space != "raw")[raw] if raw.dtype.itemsize <= 2 else \
            _decode_integers(raw.astype(np.float64) / float(np.iinfo(raw.dtype).max), colour_space != "raw")
    else:
        data = raw.astype(np.float64)
    if data.shape[2] == 1:
        data = np.repeat(data, 3, axis=2)
    return np.ascontiguousarray(data, np.float32)


def _decode_integers(data: np.ndarray, srgb: bool) -> np.ndarray:
    """Integer texel values scaled to [0, 1] (float64), decoded with IEC 61966-2-1 when ``srgb``."""
    if not srgb:
        return data
    from pipeline.render.colour import srgb_decode

    return srgb_decode(data)


@functools.cache
def _decode_table(dtype: str, srgb: bool) -> np.ndarray:
    """float32 decoded value of every 8- or 16-bit texel value (indexed by the value): the
    numbers :func:`_decode_integers` gives element by element (the same float64 operations on
    the same inputs, then rounded to float32 as :func:`load_texture` returns them), for a table
    look-up instead of a power per texel and a float64 image (a 1024² albedo: ~0.2 s -> ~0.02 s)."""
    kind = np.dtype(dtype)
    values = np.arange(int(np.iinfo(kind).max) + 1, dtype=np.float64) / float(np.iinfo(kind).max)
    return _decode_integers(values, srgb).astype(np.float32)


def _display_colour(prim: Usd.Prim, time):
    """The diffuse colour of a mesh without a material: a constant ``primvars:displayColor`` as a
    tuple, a vertex / varying one as :data:`VERTEX_COLOUR` (per-vertex, linear), else the
    UsdPreviewSurface fallback."""
    primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
    if not primvar or not primvar.HasAuthoredValue():
        return PREVIEW_SURFACE_DEFAULTS["diffuseColor"]
    values = primvar.ComputeFlattened(time)
    if values is None or len(values) == 0:
        return PREVIEW_SURFACE_DEFAULTS["diffuseColor"]
    interpolation = primvar.GetInterpolation()
    if interpolation in (UsdGeom.Tokens.constant, UsdGeom.Tokens.uniform) and len(values) >= 1:
        if interpolation == UsdGeom.Tokens.uniform and len(values) > 1:
            logger.info("%s: uniform displayColor uses its first value", prim.GetPath())
        return tuple(float(v) for v in values[0])
    if interpolation in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
        return VERTEX_COLOUR
    logger.info("%s: %s displayColor is not supported (grey)", prim.GetPath(), interpolation)
    return PREVIEW_SURFACE_DEFAULTS["diffuseColor"]


def vertex_colours(prim: Usd.Prim, time) -> np.ndarray:
    """(n, 3) float32 linear per-point ``primvars:displayColor`` of a mesh."""
    return np.asarray(UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor").ComputeFlattened(time),
                      np.float32).reshape(-1, 3)


def texture_data(value: TextureRef, scale: float = 1.0) -> np.ndarray:
    """(h, w, 3) float32 texels a Mitsuba bitmap of a UsdUVTexture gets: the decoded file
    (:func:`load_texture`) with the texture's scale / bias and channel, times ``scale``."""
    data = load_texture(value.file, value.colour_space)
    if value.scale[:3] != (1.0, 1.0, 1.0) or value.bias[:3] != (0.0, 0.0, 0.0):
        data = data * np.asarray(value.scale[:3], np.float32) + np.asarray(value.bias[:3], np.float32)
    if value.channel in ("r", "g", "b"):
        data = np.repeat(data[..., "rgb".index(value.channel)][..., None], 3, -1)
    return np.ascontiguousarray(data * scale, np.float32)   # a copy: load_texture's arrays are shared (cached)


def _colour_texture(mi, value, scale: float = 1.0):
    if isinstance(value, str) and value == VERTEX_COLOUR:
        return {"type": "mesh_attribute", "name": VERTEX_COLOUR, "scale": scale}
    if isinstance(value, TextureRef):
        return {"type": "bitmap", "bitmap": mi.Bitmap(texture_data(value, scale)), "raw": True,
                "filter_type": "bilinear", "wrap_mode": "clamp"}
    return {"type": "rgb", "value": [float(v) * scale for v in value]}


def _specular_of_ior(ior: float) -> float:
    f0 = ((ior - 1.0) / (ior + 1.0)) ** 2
    return float(min(1.0, f0 / 0.08))


def preview_bsdf(mi, spec: MaterialSpec) -> dict:
    """The Mitsuba BSDF dict of a material in preview quality (module docstring)."""
    if spec.is_dielectric:
        if spec.roughness > SMOOTH_ROUGHNESS:
            return {"type": "roughdielectric", "int_ior": spec.ior, "ext_ior": 1.0, "distribution": "ggx",
                    "alpha": spec.roughness ** 2}
        return {"type": "dielectric", "int_ior": spec.ior, "ext_ior": 1.0}
    if spec.specular_colour is None:
        metallic, specular = float(np.clip(spec.metallic, 0.0, 1.0)), _specular_of_ior(spec.ior)
    else:   # specular workflow: F0 = specularColor (its luminance; Mitsuba's specular = F0 / 0.08)
        f0 = float(np.dot(spec.specular_colour, (0.2126, 0.7152, 0.0722)))
        metallic, specular = 0.0, float(np.clip(f0 / 0.08, 0.0, 1.0))
    principled = {"type": "principled", "base_color": _colour_texture(mi, spec.diffuse),
                  "roughness": float(np.clip(spec.roughness, 0.0, 1.0)), "metallic": metallic, "specular": specular}
    return {"type": "twosided", "bsdf": principled}


# --------------------------------------------------------------------------- meshes


@dataclass(eq=False)
class MeshSource:
    """One mesh of the stage, read once (topology, UV split, blend-shape matrix, material).

    triangles : (m, 3) int64 into the stage points; split : (k,) int64 stage point of each Mitsuba
    vertex; mitsuba_faces : (m, 3) uint32 into the split vertices; uv : (k, 2) float32 Mitsuba uv
    or None; shapes : (3n, s) float64 sparse blend-shape offsets (columns in the mesh's
    skel:blendShapes order) or None; skinning : the UsdSkel.SkinningQuery or None
    """

    path: str
    key: str
    triangles: np.ndarray
    split: np.ndarray
    mitsuba_faces: np.ndarray
    uv: np.ndarray | None
    material: MaterialSpec
    shapes: sp.csr_matrix | None = None
    skinning: object = None
    skeleton_query: object = None
    local_points: np.ndarray | None = None


#: Tessellation of implicit UsdGeom.Sphere prims (rings x segments).
SPHERE_RINGS, SPHERE_SEGMENTS = 48, 96


def sphere_mesh(radius: float, rings: int = SPHERE_RINGS, segments: int = SPHERE_SEGMENTS):
    """A UsdGeom.Sphere (centred, +Y poles) as a triangle mesh: (points (n, 3) float64,
    triangles (m, 3) int64 counter-clockwise from outside, uv (n, 2) float32 latlong, v up)."""
    theta = np.linspace(0.0, np.pi, rings + 1)
    phi = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    points = radius * np.stack([np.sin(t) * np.sin(p), np.cos(t), np.sin(t) * np.cos(p)], -1).reshape(-1, 3)
    uv = np.stack([p / (2 * np.pi), 1.0 - t / np.pi], -1).reshape(-1, 2).astype(np.float32)
    a = (np.arange(rings)[:, None] * (segments + 1) + np.arange(segments)[None, :]).ravel()
    b = a + segments + 1
    triangles = np.concatenate([np.stack([a, b, b + 1], 1), np.stack([a, b + 1, a + 1], 1)]).astype(np.int64)
    return points, triangles, uv


def _visible_meshes(stage: Usd.Stage, time) -> list[Usd.Prim]:
    out = []
    for prim in stage.Traverse():
        if not (prim.IsA(UsdGeom.Mesh) or prim.IsA(UsdGeom.Sphere)):
            continue
        imageable = UsdGeom.Imageable(prim)
        if imageable.ComputeVisibility(time) == UsdGeom.Tokens.invisible:
            continue
        if imageable.ComputePurpose() not in (UsdGeom.Tokens.default_, UsdGeom.Tokens.render):
            continue
        out.append(prim)
    return out


def _read_topology(prim: Usd.Prim, time, where: str):
    mesh = UsdGeom.Mesh(prim)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(time) or [], np.int64)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(time) or [], np.int64)
    points = mesh.GetPointsAttr().Get(time)
    n = 0 if points is None else len(points)
    if n == 0 or len(counts) == 0:
        raise RenderError(f"mesh {prim.GetPath()} has no points or no faces", where)
    if counts.min() < 3 or counts.sum() != len(indices) or indices.min() < 0 or indices.max() >= n:
        raise RenderError(f"mesh {prim.GetPath()}: faceVertexCounts / faceVertexIndices do not fit its {n} points",
                          where)
    triangles, _ = triangulate_polygons(counts, indices)
    corners, _ = triangulate_polygons(counts, np.arange(len(indices)))
    if mesh.GetOrientationAttr().Get(time) == UsdGeom.Tokens.leftHanded:
        triangles, corners = triangles[:, ::-1].copy(), corners[:, ::-1].copy()
    return n, triangles, corners


def _read_uv(prim: Usd.Prim, n: int, triangles, corners, time, where: str):
    """(m, 3) uv index per triangle corner and (u, 2) float32 uv values, or (None, None)."""
    st = UsdGeom.PrimvarsAPI(prim).GetPrimvar("st")
    if not st or not st.HasAuthoredValue():
        return None, None
    values = np.asarray(st.Get(time), np.float32).reshape(-1, 2)
    indices = np.asarray(st.GetIndices(time), np.int64) if st.IsIndexed() else np.arange(len(values))
    interpolation = st.GetInterpolation()
    if interpolation == UsdGeom.Tokens.faceVarying:
        if len(indices) != int(corners.max()) + 1:
            raise RenderError(f"{prim.GetPath()} primvars:st has {len(indices)} faceVarying values for "
                              f"{int(corners.max()) + 1} face corners", where)
        uv_faces = indices[corners]
    elif interpolation in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
        if len(indices) != n:
            raise RenderError(f"{prim.GetPath()} primvars:st has {len(indices)} vertex values for {n} points", where)
        uv_faces = indices[triangles]
    else:
        logger.info("%s: primvars:st interpolation %s ignored (no UVs)", prim.GetPath(), interpolation)
        return None, None
    if uv_faces.min() < 0 or uv_faces.max() >= len(values):
        raise RenderError(f"{prim.GetPath()} primvars:st indices point outside its {len(values)} values", where)
    return uv_faces, values


def _split_vertices(triangles: np.ndarray, uv_faces, uv_values):
    """Mitsuba vertices: one per distinct (point, uv) pair. Returns (split (k,), faces (m, 3), uv (k, 2))."""
    if uv_faces is None:
        n = int(triangles.max()) + 1
        return np.arange(n), triangles.astype(np.uint32), None
    pairs = np.stack([triangles.ravel(), uv_faces.ravel()], 1)
    unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
    uv = uv_values[unique[:, 1]].astype(np.float32)
    uv = np.column_stack([uv[:, 0], 1.0 - uv[:, 1]]).astype(np.float32)   # USD v up -> Mitsuba v down
    return unique[:, 0], inverse.reshape(-1, 3).astype(np.uint32), uv


def _blend_shapes(stage: Usd.Stage, prim: Usd.Prim, n: int, skel_cache: UsdSkel.Cache, where: str):
    """(sparse (3n, s) offsets, SkinningQuery, SkelQuery) of a skel-bound mesh with blend shapes, else Nones."""
    binding = UsdSkel.BindingAPI(prim)
    tokens = binding.GetBlendShapesAttr().Get() if binding.GetBlendShapesAttr() else None
    if not tokens:
        return None, None, None
    targets = binding.GetBlendShapeTargetsRel().GetTargets()
    if len(targets) != len(tokens):
        raise RenderError(f"{prim.GetPath()}: {len(tokens)} skel:blendShapes but {len(targets)} targets", where)
    rows, cols, vals = [], [], []
    for j, target in enumerate(targets):
        shape = UsdSkel.BlendShape(stage.GetPrimAtPath(target))
        if not shape:
            raise RenderError(f"{prim.GetPath()}: blend shape target {target} is not a BlendShape", where)
        if shape.GetInbetweens():
            raise RenderError(f"blend shape {target} has inbetween shapes (not supported)", where)
        offsets = np.asarray(shape.GetOffsetsAttr().Get() or [], np.float64).reshape(-1, 3)
        ids = shape.GetPointIndicesAttr()
        ids = np.asarray(ids.Get(), np.int64) if ids.HasAuthoredValue() else np.arange(len(offsets))
        if len(ids) != len(offsets) or (ids.size and (ids.min() < 0 or ids.max() >= n)):
            raise RenderError(f"blend shape {target}: {len(offsets)} offsets do not fit its pointIndices / the "
                              f"{n} points", where)
        rows.append((3 * ids[:, None] + np.arange(3)).ravel())
        cols.append(np.full(3 * len(ids), j))
        vals.append(offsets.ravel())
    matrix = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(3 * n, len(targets)))
    skinning = skel_cache.GetSkinningQuery(prim)
    skeleton = binding.GetInheritedSkeleton()
    skel_query = skel_cache.GetSkelQuery(skeleton) if skeleton else None
    if not skinning or not skel_query:
        return matrix, None, None
    return matrix, skinning, skel_query


def blend_shape_weights(source: MeshSource, time) -> np.ndarray | None:
    """(s,) float64 weights of the mesh's blend shapes (skel:blendShapes order) at ``time`` from its
    SkelAnimation (zeros when the skeleton has no animation), or None for a mesh without shapes."""
    if source.shapes is None:
        return None
    s = source.shapes.shape[1]
    if source.skeleton_query is None:
        return np.zeros(s)
    anim = source.skeleton_query.GetAnimQuery()
    if not anim:
        return np.zeros(s)
    weights = anim.ComputeBlendShapeWeights(time)
    mapper = source.skinning.GetBlendShapeMapper()
    if mapper and not mapper.IsNull():
        weights = mapper.Remap(weights)
    out = np.asarray(weights, np.float64)
    return out if out.shape == (s,) else np.zeros(s)


def posed_points(stage: Usd.Stage, source: MeshSource, time, xform_cache: UsdGeom.XformCache) -> np.ndarray:
    """(n, 3) float64 world-space points of the mesh at ``time``: points + blend shapes, then its
    world transform."""
    prim = stage.GetPrimAtPath(source.path)
    if source.local_points is not None:
        points = source.local_points
    else:
        points = np.asarray(UsdGeom.Mesh(prim).GetPointsAttr().Get(time), np.float64).reshape(-1, 3)
    weights = blend_shape_weights(source, time)
    if weights is not None and weights.any():
        points = points + (source.shapes @ weights).reshape(-1, 3)
    m = _matrix(xform_cache.GetLocalToWorldTransform(prim))
    return points @ m[:3, :3].T + m[:3, 3]


# --------------------------------------------------------------------------- lights


def _light_radiance(light: UsdLux.LightAPI, time) -> np.ndarray:
    intensity = float(light.GetIntensityAttr().Get(time))
    exposure = float(light.GetExposureAttr().Get(time) or 0.0)
    colour = np.asarray(light.GetColorAttr().Get(time), np.float64)
    if light.GetEnableColorTemperatureAttr().Get(time):
        colour = colour * np.asarray(UsdLux.BlackbodyTemperatureAsRgb(float(light.GetColorTemperatureAttr().Get(time))))
    return intensity * 2.0 ** exposure * colour


#: Rec.709 luminance weights (the emitters' sampling weights are in luminance).
_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
#: No light's sampling weight falls below this share of the strongest one's (a light the
#: estimate misjudges -- behind the subject, say -- is still sampled).
MIN_SAMPLING_SHARE = 0.01


def _irradiance_point(stage: Usd.Stage, time) -> np.ndarray | None:
    """(3,) the centre of the visible meshes' world bounding box (where :func:`_light_dicts`
    estimates each light's irradiance), or None without meshes."""
    bbox = UsdGeom.BBoxCache(time, [UsdGeom.Tokens.default_, UsdGeom.Tokens.render])
    box = Gf.Range3d()
    for prim in _visible_meshes(stage, time):
        box = Gf.Range3d.GetUnion(box, bbox.ComputeWorldBound(prim).ComputeAlignedRange())
    return None if box.IsEmpty() else np.array(box.GetMidpoint(), np.float64)


def _estimated_irradiance(entry: dict, radiance: np.ndarray, matrix: np.ndarray | None,
                          point: np.ndarray | None) -> float:
    """Luminance irradiance a light's Mitsuba ``entry`` gives at ``point`` (small-source
    approximation, capped at the full hemisphere's pi L; surface orientation ignored).
    radiance : (3,) its radiance (an environment map's mean); matrix : (4, 4) to_world of a
    rectangle or disk."""
    lum = float(_LUMINANCE @ np.asarray(radiance, np.float64))
    kind = entry["type"]
    if kind in ("constant", "envmap"):
        return math.pi * lum
    if kind == "directional":
        return float(_LUMINANCE @ np.asarray(entry["irradiance"]["value"], np.float64))
    if point is None:
        return lum
    if kind == "point":
        d2 = float(np.sum((np.asarray(entry["position"]) - point) ** 2))
        return float(_LUMINANCE @ np.asarray(entry["intensity"]["value"], np.float64)) / max(d2, 1e-12)
    if kind == "sphere":
        d2 = float(np.sum((np.asarray(entry["center"]) - point) ** 2))
        r2 = entry["radius"] ** 2
        return math.pi * lum * (1.0 if d2 <= r2 else min(1.0, r2 / d2))
    m = matrix  # rectangle / disk: local +-1 (disk: radius 1)
    area = np.linalg.norm(np.cross(m[:3, 0], m[:3, 1])) * (4.0 if kind == "rectangle" else math.pi)
    to_point = point - m[:3, 3]
    d2 = float(to_point @ to_point)
    facing = -np.cross(m[:3, 0], m[:3, 1])  # flip_normals: emits along local -Z
    cos = float(facing @ to_point) / max(np.linalg.norm(facing) * math.sqrt(d2), 1e-12)
    return math.pi * lum * min(1.0, max(cos, 0.0) * area / (math.pi * max(d2, 1e-12)))


def _set_sampling_weights(out: dict[str, dict], radiances: dict[str, np.ndarray], matrices: dict, point) -> None:
    """Set every emitter's Mitsuba ``sampling_weight`` to its estimated irradiance at ``point``
    (floored at :data:`MIN_SAMPLING_SHARE` of the largest): next-event estimation then picks a
    light in proportion to what it contributes instead of uniformly. Unbiased either way (the
    weights only shape the light-selection pdf); with the default studio lighting (a key
    RectLight, a dim fill SphereLight and an ambient dome) it cuts the relative RMSE of a 96²,
    8 spp face render from 0.38 to 0.16 -- the noise of ~6x the samples."""
    weights = {key: _estimated_irradiance(entry, radiances[key], matrices.get(key), point)
               for key, entry in out.items()}
    top = max(weights.values(), default=0.0)
    if top <= 0:
        return
    for key, entry in out.items():
        target = entry["emitter"] if "emitter" in entry else entry
        target["sampling_weight"] = float(max(weights[key], MIN_SAMPLING_SHARE * top) / top)


def _light_dicts(mi, stage: Usd.Stage, time, cache: UsdGeom.XformCache) -> dict[str, dict]:
    """Mitsuba emitter / emitting-shape dicts of every visible UsdLux light (module docstring),
    each with a sampling weight (:func:`_set_sampling_weights`)."""
    where = _where(stage)
    out = {}
    radiances, matrices = {}, {}
    supported = (UsdLux.RectLight, UsdLux.SphereLight, UsdLux.DistantLight, UsdLux.DomeLight, UsdLux.DomeLight_1,
                 UsdLux.DiskLight)
    for prim in stage.Traverse():
        if not prim.HasAPI(UsdLux.LightAPI):
            continue
        if UsdGeom.Imageable(prim) and UsdGeom.Imageable(prim).ComputeVisibility(time) == UsdGeom.Tokens.invisible:
            continue
        if not any(prim.IsA(kind) for kind in supported):
            raise RenderError(f"light {prim.GetPath()} is a {prim.GetTypeName() or 'light API'} (supported: RectLight, "
                              "DiskLight, SphereLight, DistantLight, DomeLight, DomeLight_1)", where)
        light = UsdLux.LightAPI(prim)
        radiance = _light_radiance(light, time)
        normalize = bool(light.GetNormalizeAttr().Get(time))
        m = _matrix(cache.GetLocalToWorldTransform(prim))
        key = f"light_{len(out)}"
        radiances[key] = radiance  # emitted radiance (point / sphere / rect / disk: after normalize below)
        if prim.IsA(UsdLux.RectLight):
            rect = UsdLux.RectLight(prim)
            w, h = float(rect.GetWidthAttr().Get(time)), float(rect.GetHeightAttr().Get(time))
            to_world = m @ np.diag([w / 2, h / 2, 1.0, 1.0])
            area = np.linalg.norm(np.cross(to_world[:3, 0], to_world[:3, 1])) * 4.0
            L = radiance / area if normalize else radiance
            radiances[key], matrices[key] = L, to_world
            if rect.GetTextureFileAttr().Get(time):
                logger.info("%s: RectLight texture:file is not supported (uniform emission)", prim.GetPath())
            out[key] = {"type": "rectangle", "to_world": mi.ScalarTransform4f(to_world), "flip_normals": True,
                        "bsdf": {"type": "diffuse", "reflectance": 0.0},
                        "emitter": {"type": "area", "radiance": {"type": "rgb", "value": L.tolist()}}}
        elif prim.IsA(UsdLux.DiskLight):
            r = float(UsdLux.DiskLight(prim).GetRadiusAttr().Get(time))
            to_world = m @ np.diag([r, r, 1.0, 1.0])
            area = np.linalg.norm(np.cross(to_world[:3, 0], to_world[:3, 1])) * math.pi
            L = radiance / area if normalize else radiance
            radiances[key], matrices[key] = L, to_world
            out[key] = {"type": "disk", "to_world": mi.ScalarTransform4f(to_world), "flip_normals": True,
                        "bsdf": {"type": "diffuse", "reflectance": 0.0},
                        "emitter": {"type": "area", "radiance": {"type": "rgb", "value": L.tolist()}}}
        elif prim.IsA(UsdLux.SphereLight):
            sphere = UsdLux.SphereLight(prim)
            r = float(sphere.GetRadiusAttr().Get(time)) * float(np.cbrt(abs(np.linalg.det(m[:3, :3]))))
            area = 4.0 * math.pi * r * r
            L = radiance / area if normalize else radiance
            radiances[key] = L
            if sphere.GetTreatAsPointAttr().Get(time) or r <= 0:
                out[key] = {"type": "point", "position": m[:3, 3].tolist(),
                            "intensity": {"type": "rgb", "value": (L * math.pi * r * r).tolist()}}
            else:
                out[key] = {"type": "sphere", "center": m[:3, 3].tolist(), "radius": r,
                            "bsdf": {"type": "diffuse", "reflectance": 0.0},
                            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": L.tolist()}}}
        elif prim.IsA(UsdLux.DistantLight):
            angle = math.radians(float(UsdLux.DistantLight(prim).GetAngleAttr().Get(time)))
            direction = m[:3, :3] @ np.array([0.0, 0.0, -1.0])
            direction /= np.linalg.norm(direction)
            E = radiance if normalize else radiance * 2.0 * math.pi * (1.0 - math.cos(angle / 2.0))
            out[key] = {"type": "directional", "direction": direction.tolist(),
                        "irradiance": {"type": "rgb", "value": E.tolist()}}
        else:  # DomeLight, DomeLight_1 (its poleAxis must be the stage's +Y)
            if prim.IsA(UsdLux.DomeLight_1):
                pole = UsdLux.DomeLight_1(prim).GetPoleAxisAttr().Get(time)
                if pole not in (None, "scene", "Y") or UsdGeom.GetStageUpAxis(stage) != UsdGeom.Tokens.y:
                    raise RenderError(f"DomeLight_1 {prim.GetPath()}: poleAxis {pole!r} on a "
                                      f"{UsdGeom.GetStageUpAxis(stage)}-up stage (supported: the +Y pole)", where)
                dome = UsdLux.DomeLight_1(prim)
            else:
                dome = UsdLux.DomeLight(prim)
            asset = dome.GetTextureFileAttr().Get(time)
            rotation = np.eye(4)
            u, _, vt = np.linalg.svd(m[:3, :3])
            rotation[:3, :3] = u @ vt
            if asset is not None and asset.path:
                if not asset.resolvedPath:
                    raise RenderError(f"DomeLight {prim.GetPath()}: environment map {asset.path!r} does not resolve "
                                      "(missing file)", where)
                try:
                    data = load_texture(asset.resolvedPath, "auto")
                except RenderError as exc:
                    raise RenderError(f"DomeLight {prim.GetPath()}: unreadable environment map ({exc.problem})",
                                      asset.resolvedPath) from None
                data = np.ascontiguousarray(data * radiance.astype(np.float32), np.float32)
                radiances[key] = data.reshape(-1, data.shape[-1])[:, :3].mean(axis=0)
                out[key] = {"type": "envmap", "bitmap": mi.Bitmap(data), "to_world": mi.ScalarTransform4f(rotation)}
            else:
                out[key] = {"type": "constant", "radiance": {"type": "rgb", "value": radiance.tolist()}}
    _set_sampling_weights(out, radiances, matrices, _irradiance_point(stage, time))
    return out


def _light_signature(stage: Usd.Stage, time, cache: UsdGeom.XformCache) -> tuple:
    """What the lights of ``stage`` are at ``time`` (type, inputs, visibility, world transform),
    cheap to compare: a change rebuilds the scene."""
    out = []
    for prim in stage.Traverse():
        if prim.HasAPI(UsdLux.LightAPI):
            inputs = tuple((a.GetName(), repr(a.Get(time))) for a in prim.GetAttributes()
                           if a.GetName().startswith("inputs:"))
            visible = UsdGeom.Imageable(prim).ComputeVisibility(time) if UsdGeom.Imageable(prim) else ""
            out.append((str(prim.GetPath()), prim.GetTypeName(), inputs, str(visible),
                        tuple(np.array(cache.GetLocalToWorldTransform(prim)).ravel())))
    return tuple(out)


# --------------------------------------------------------------------------- renderer


class StageRenderer:
    """Render a composed stage with Mitsuba; build once, :meth:`update` per image (module docstring).

    >>> renderer = StageRenderer(stage, RenderOptions(width=256, height=256, spp=16))  # doctest: +SKIP
    >>> image = renderer.render()                       # (256, 256, 3) float32 linear Rec.709
    >>> renderer.update(stage, Usd.TimeCode(12)); image2 = renderer.render()
    """

    def __init__(self, stage: Usd.Stage, options: RenderOptions | None = None, time=DEFAULT_TIME):
        self.options = options or RenderOptions()
        self.variant = choose_variant(self.options.variant)
        self.mi = _mitsuba(self.variant)
        self._build(stage, time)

    # -- building

    def _signature(self, stage: Usd.Stage, time):
        """What forces a rebuild: the visible meshes with their topology and material, and the lights."""
        where = _where(stage)
        meshes = []
        for prim in _visible_meshes(stage, time):
            size = (UsdGeom.Sphere(prim).GetRadiusAttr().Get(time) if prim.IsA(UsdGeom.Sphere)
                    else len(UsdGeom.Mesh(prim).GetFaceVertexIndicesAttr().Get(time) or []))
            meshes.append((str(prim.GetPath()), size, material_spec(prim, time, where)))
        return tuple(meshes)

    def _build(self, stage: Usd.Stage, time) -> None:
        mi = self.mi
        where = _where(stage)
        options = self.options
        self.stage = stage
        cache = UsdGeom.XformCache(time)
        skel_cache = _skel_cache(stage)
        self.sources: list[MeshSource] = []
        self._topology: dict[str, tuple] = {}   # mesh key -> what retarget() compares (triangles, uv)
        scene: dict = {"type": "scene"}
        photoreal = options.quality == "photoreal"
        if photoreal:
            from pipeline.render.skin import PHOTOREAL_MAX_DEPTH

            depth = options.max_depth or PHOTOREAL_MAX_DEPTH
            scene["integrator"] = {"type": "volpath", "max_depth": depth, "rr_depth": min(depth, 16)}
        else:
            scene["integrator"] = {"type": "path", "max_depth": options.max_depth or PREVIEW_MAX_DEPTH}
        self.camera = camera_model(stage, options.camera, options.width, options.height, time, cache)
        if options.alpha:
            scene["integrator"]["hide_emitters"] = True
        scene["sensor"] = _sensor_dict(mi, self.camera, options.spp, options.alpha, options.sampler)
        lights = _light_dicts(mi, stage, time, cache)
        if not lights:
            logger.warning("%s: the stage has no UsdLux lights; the image will be black", where)
        scene.update(lights)
        self._lights_signature = _light_signature(stage, time, cache)
        for i, prim in enumerate(_visible_meshes(stage, time)):
            local = None
            if prim.IsA(UsdGeom.Sphere):
                local, triangles, uv_values = sphere_mesh(float(UsdGeom.Sphere(prim).GetRadiusAttr().Get(time)))
                n, uv_faces = len(local), triangles
            else:
                n, triangles, corners = _read_topology(prim, time, where)
                uv_faces, uv_values = _read_uv(prim, n, triangles, corners, time, where)
            split, faces, uv = _split_vertices(triangles, uv_faces, uv_values)
            self._topology[f"mesh_{i}"] = (triangles, uv_faces, uv_values, local)
            material = material_spec(prim, time, where)
            shapes, skinning, skel_query = (None, None, None) if local is not None else \
                _blend_shapes(stage, prim, n, skel_cache, where)
            source = MeshSource(str(prim.GetPath()), f"mesh_{i}", triangles, split, faces, uv, material, shapes,
                                skinning, skel_query, local)
            scene[source.key] = self._mitsuba_mesh(stage, source, time, cache)
            self.sources.append(source)
        self._signature_value = self._signature(stage, time)
        self.scene = mi.load_dict(scene)
        self.params = mi.traverse(self.scene)
        if "allow_thread_reordering" in self.params:
            self.params["allow_thread_reordering"] = False
            self.params.update()
        self._lights = lights
        light_params = _light_params(mi, lights)
        self._set_light_params(light_params)
        self._prepared = OrderedDict()   # id(stage) -> _Prepared, for retarget()
        self._prepared[id(stage)] = _Prepared(stage, list(self.sources), {}, light_params, self._signature_value,
                                              self._lights_signature)

    def _refresh_skeletons(self, stage: Usd.Stage) -> None:
        """Skinning / skeleton queries of ``stage`` (another stage object, or the same after a
        variant switch, may bind another animation); blend-shape matrices are kept (same topology)."""
        skel_cache = _skel_cache(stage)
        for source in self.sources:
            if source.shapes is None:
                continue
            prim = stage.GetPrimAtPath(source.path)
            skeleton = UsdSkel.BindingAPI(prim).GetInheritedSkeleton()
            source.skinning = skel_cache.GetSkinningQuery(prim)
            source.skeleton_query = skel_cache.GetSkelQuery(skeleton) if skeleton else None

    def _bsdf_and_medium(self, source: MeshSource):
        mi = self.mi
        spec = source.material
        if spec.is_skin and self.options.quality == "photoreal":
            from pipeline.render.skin import photoreal_skin

            texture = load_texture(spec.diffuse.file, spec.diffuse.colour_space) \
                if isinstance(spec.diffuse, TextureRef) else np.asarray(spec.diffuse, np.float32).reshape(1, 1, 3)
            return photoreal_skin(mi, texture, self.options.skin, self.mm_per_unit, self.options.skin_boundary)
        return mi.load_dict(preview_bsdf(mi, spec)), None

    @property
    def mm_per_unit(self) -> float:
        return float(UsdGeom.GetStageMetersPerUnit(self.stage)) * 1000.0

    def _mitsuba_mesh(self, stage: Usd.Stage, source: MeshSource, time, cache):
        mi = self.mi
        props = mi.Properties()
        bsdf, medium = self._bsdf_and_medium(source)
        props["bsdf"] = bsdf
        if medium is not None:
            props["interior"] = medium
        if any(c > 0 for c in source.material.emissive):
            props["emitter"] = mi.load_dict({"type": "area", "radiance": {"type": "rgb",
                                                                          "value": list(source.material.emissive)}})
        k, m = len(source.split), len(source.mitsuba_faces)
        mesh = mi.Mesh(source.key, k, m, has_vertex_normals=True, has_vertex_texcoords=source.uv is not None,
                       props=props)
        params = mi.traverse(mesh)
        if source.material.diffuse == VERTEX_COLOUR:
            mesh.add_attribute(VERTEX_COLOUR, 3,
                               _buffer(params["vertex_positions"], self._vertex_colours(stage, source, time)))
            params = mi.traverse(mesh)
        positions, normals = self._geometry(stage, source, time, cache)
        for name, value in (("vertex_positions", positions), ("vertex_normals", normals),
                            ("faces", source.mitsuba_faces), ("vertex_texcoords", source.uv)):
            if value is not None:
                params[name] = _buffer(params[name], value)
        params.update()
        return mesh

    @staticmethod
    def _vertex_colours(stage: Usd.Stage, source: MeshSource, time) -> np.ndarray:
        """(k, 3) float32 per-vertex displayColor of the Mitsuba vertices at ``time``."""
        colours = vertex_colours(stage.GetPrimAtPath(source.path), time)
        points = int(source.split.max()) + 1
        if len(colours) < points:
            raise RenderError(f"{source.path}: {len(colours)} displayColor values for {points} points", _where(stage))
        return np.ascontiguousarray(colours[source.split], np.float32)

    def _geometry(self, stage, source: MeshSource, time, cache):
        """(k, 3) float32 positions and normals of the Mitsuba vertices at ``time``."""
        points = posed_points(stage, source, time, cache)
        prim = stage.GetPrimAtPath(source.path)
        triangles = source.triangles
        if np.linalg.det(_matrix(cache.GetLocalToWorldTransform(prim))[:3, :3]) < 0:
            triangles = triangles[:, ::-1]
        normals = vertex_normals(points, triangles)
        return (np.ascontiguousarray(points[source.split], np.float32),
                np.ascontiguousarray(normals[source.split], np.float32))

    # -- per image

    def update(self, stage: Usd.Stage, time=DEFAULT_TIME) -> None:
        """Pose the scene for ``stage`` at ``time``: vertex positions / normals of every mesh
        (blend shapes and world transforms), per-vertex displayColor, and the camera through
        ``mi.traverse``. When the
        meshes, their materials or the lights differ from the built scene (another identity,
        another light set-up), the scene is rebuilt instead (logged)."""
        cache = UsdGeom.XformCache(time)
        if (self._signature(stage, time) != self._signature_value
                or _light_signature(stage, time, cache) != self._lights_signature):
            logger.info("the stage's meshes, materials or lights changed: rebuilding the Mitsuba scene")
            self._build(stage, time)
            return
        self._refresh_skeletons(stage)
        self.stage = stage
        params = self.params
        for source in self.sources:
            positions, normals = self._geometry(stage, source, time, cache)
            for name, value in (("vertex_positions", positions), ("vertex_normals", normals)):
                key = f"{source.key}.{name}"
                params[key] = _buffer(params[key], value)
            if source.material.diffuse == VERTEX_COLOUR:
                key = f"{source.key}.{VERTEX_COLOUR}"
                params[key] = _buffer(params[key], self._vertex_colours(stage, source, time))
        camera = camera_model(stage, self.options.camera, self.options.width, self.options.height, time, cache)
        if not camera.same_as(self.camera):
            params["sensor.to_world"] = self.mi.ScalarTransform4f(camera.camera_to_world @ _USD_TO_MITSUBA_CAMERA)
            params["sensor.x_fov"] = camera.fov_x_deg
            params["sensor.near_clip"] = camera.near
            params["sensor.far_clip"] = camera.far
            params["sensor.principal_point_offset_x"] = camera.offset_x
            params["sensor.principal_point_offset_y"] = -camera.offset_y
            self.camera = camera
        params.update()

    # -- another stage in the same scene

    def shows(self, stage: Usd.Stage) -> bool:
        """Whether ``stage`` was built or retargeted into this scene before (and is still kept)."""
        prepared = self._prepared.get(id(stage))
        return prepared is not None and prepared.stage is stage

    def retarget(self, stage: Usd.Stage, time=DEFAULT_TIME) -> bool:
        """Show ``stage``, another composed stage of the same structure, in this built scene
        and pose it (:meth:`update`); False, with nothing changed, when the structure differs.

        Same structure: preview quality, the same visible mesh prims with the same topology, UV
        layout and materials up to the diffuse texture's file (textures of the same size), and
        the same lights -- e.g. another face rigged on the same generic head (hm08 topology).
        What differs is swapped through ``mi.traverse``: each mesh's blend shapes and points, the
        diffuse textures' texels, the lights' sampling weights (:func:`_set_sampling_weights`
        depends on the meshes' bounding box). No Mitsuba object is created, so the JIT kernels
        compiled for this scene are reused (a new scene registers new BSDFs and shapes, which
        changes the kernels: ~0.3 s of compilation, plus ~0.5 s building it). The image is the
        one a new scene of ``stage`` renders, bit for bit (tests/render/test_bridge.py). The
        last :data:`RETARGET_KEEP` stages' meshes and textures are kept, so switching back is
        cheap."""
        if stage is self.stage:
            self.update(stage, time)
            return True
        prepared = self._prepared.get(id(stage))
        if prepared is None or prepared.stage is not stage:
            prepared = self._prepare(stage, time)
            if prepared is None:
                return False
            self._prepared[id(stage)] = prepared
            while len(self._prepared) > RETARGET_KEEP:
                self._prepared.popitem(last=False)
        self._prepared.move_to_end(id(stage))
        params = self.params
        for key, value in self._texture_values(prepared).items():
            params[key] = value
        self._set_light_params(prepared.light_params, update=False)
        self.sources = list(prepared.sources)
        self._signature_value = prepared.signature
        self._lights_signature = prepared.lights_signature
        self.update(stage, time)
        return True

    def _set_light_params(self, values: dict, update: bool = True) -> None:
        """Set the lights' sampling weights and placements (:func:`_light_params`), the
        placements as opaque JIT values: Mitsuba bakes a rectangle light's ``to_world`` into the
        kernels as constants, so a key light aimed at another head would compile new kernels
        (~0.5 s); opaque, every face shares them. A new scene does the same (:meth:`_build`), so
        a built and a retargeted scene run the same kernels on the same values."""
        params = self.params
        for key, value in values.items():
            if key.endswith(".to_world") and not self.variant.startswith("scalar"):
                import drjit as dr

                value = type(params[key])(np.array(value.matrix, np.float32))
                dr.make_opaque(value)
            params[key] = value
        if update:
            params.update()

    def _texture_values(self, prepared: "_Prepared") -> dict:
        """The texture tensors of a prepared stage (those of the stage the scene was built with
        made again from its files -- :func:`load_texture` keeps them -- when it is shown again)."""
        if prepared.textures or not any(isinstance(s.material.diffuse, TextureRef) for s in prepared.sources):
            return prepared.textures
        for source in prepared.sources:
            if isinstance(source.material.diffuse, TextureRef):
                prepared.textures[self._texture_key(source)] = self.mi.TensorXf(texture_data(source.material.diffuse))
        return prepared.textures

    def _texture_key(self, source: MeshSource) -> str | None:
        """The ``mi.traverse`` key of a preview mesh's diffuse texture (None: not exactly one)."""
        keys = [k for k in self.params.keys() if k.startswith(f"{source.key}.bsdf.") and k.endswith("base_color.data")]
        return keys[0] if len(keys) == 1 else None

    def _prepare(self, stage: Usd.Stage, time) -> "_Prepared | None":
        """What :meth:`retarget` swaps in for ``stage``, or None when its structure differs."""
        mi = self.mi
        if self.options.quality != "preview":
            return None
        where = _where(stage)
        cache = UsdGeom.XformCache(time)
        lights_signature = _light_signature(stage, time, cache)
        if [entry[:4] for entry in lights_signature] != [entry[:4] for entry in self._lights_signature]:
            return None   # other lights (their transforms may differ: the studio lights aim at the head)
        prims = _visible_meshes(stage, time)
        if [str(p.GetPath()) for p in prims] != [s.path for s in self.sources]:
            return None
        skel_cache = _skel_cache(stage)
        sources, textures = [], {}
        for prim, old in zip(prims, self.sources):
            material = material_spec(prim, time, where)
            texture = isinstance(material.diffuse, TextureRef)
            if (replace(material, diffuse=None) != replace(old.material, diffuse=None)
                    or texture != isinstance(old.material.diffuse, TextureRef)
                    or (not texture and material.diffuse != old.material.diffuse)):
                return None
            triangles, uv_faces, uv_values, local = self._topology[old.key]
            if local is not None:
                if not prim.IsA(UsdGeom.Sphere):
                    return None
                mesh, _, _ = sphere_mesh(float(UsdGeom.Sphere(prim).GetRadiusAttr().Get(time)))
                if not np.array_equal(mesh, local):
                    return None
                shapes, skinning, skel_query = None, None, None
            else:
                if prim.IsA(UsdGeom.Sphere):
                    return None
                n, new_triangles, corners = _read_topology(prim, time, where)
                new_uv_faces, new_uv_values = _read_uv(prim, n, new_triangles, corners, time, where)
                if not (np.array_equal(new_triangles, triangles) and _same(new_uv_faces, uv_faces)
                        and _same(new_uv_values, uv_values)):
                    return None
                shapes, skinning, skel_query = _blend_shapes(stage, prim, n, skel_cache, where)
                if (shapes is None) != (old.shapes is None):
                    return None
            if texture:
                key = self._texture_key(old)
                data = texture_data(material.diffuse)
                if key is None or tuple(self.params[key].shape) != data.shape:
                    return None
                textures[key] = mi.TensorXf(data)
            sources.append(MeshSource(old.path, old.key, old.triangles, old.split, old.mitsuba_faces, old.uv,
                                      material, shapes, skinning, skel_query, old.local_points))
        lights = _light_dicts(mi, stage, time, cache)
        light_params = _light_params(mi, lights)
        if (_light_kinds(lights) != _light_kinds(self._lights) or set(light_params) != set(_light_params(mi, self._lights))
                or any(key not in self.params for key in light_params)):
            return None
        return _Prepared(stage, sources, textures, light_params, self._signature(stage, time), lights_signature)

    def render(self, seed: int | None = None, spp: int | None = None) -> np.ndarray:
        """(h, w, 3) float32 linear Rec.709 radiance (with ``options.alpha``: (h, w, 4), premultiplied,
        coverage alpha); ``seed`` / ``spp`` default to the options'."""
        image = self.mi.render(self.scene, seed=self.options.seed if seed is None else int(seed),
                               spp=self.options.spp if spp is None else int(spp))
        return np.array(image, np.float32)[..., :4 if self.options.alpha else 3]

    def labels(self, max_layers: int = 4) -> dict[str, np.ndarray]:
        """Per-pixel label masks, (h, w) bool each, of what the camera ray through each pixel
        centre meets first, looking through dielectric surfaces (the cornea) without refracting:

        * ``background``: nothing (or a light);
        * ``skin``: a mesh whose material is Skin (the face-region mask);
        * one mask per mesh, keyed by its prim path (``/Stimulus/Face/Head``, ...);
        * per eye, for meshes below a prim named ``Eye_L`` / ``Eye_R``: ``eye_L`` (any part),
          ``sclera_L``, ``iris_L``, ``pupil_L`` (by the mesh's prim name) and ``cornea_L``
          (a dielectric part of that eye on the ray's way).

        Needs a JIT variant (llvm / cuda): RenderError with scalar_rgb."""
        mi = self.mi
        if self.variant.startswith("scalar"):
            raise RenderError("labels need a JIT Mitsuba variant (llvm_ad_rgb or cuda_ad_rgb), not scalar_rgb")
        import drjit as dr

        w, h = self.options.width, self.options.height
        index = dr.arange(mi.UInt32, w * h)
        position = mi.Point2f((mi.Float(index % w) + 0.5) / w, (mi.Float(index // w) + 0.5) / h)
        sensor = self.scene.sensors()[0]
        rays, _ = sensor.sample_ray(mi.Float(0.0), mi.Float(0.5), position, mi.Point2f(0.5, 0.5))
        shapes = {shape.id(): shape for shape in self.scene.shapes()}
        first = np.full(w * h, -1, np.int64)                  # index into self.sources of the first opaque hit
        passed = np.zeros((len(self.sources), w * h), bool)   # dielectrics on the way
        active = mi.Bool(True)
        for _ in range(max_layers):
            si = self.scene.ray_intersect(rays, active)
            valid = np.array(si.is_valid() & active, bool)
            through = np.zeros(w * h, bool)
            for i, source in enumerate(self.sources):
                hit = valid & np.array(si.shape == mi.ShapePtr(shapes[source.key]), bool)
                if source.material.is_dielectric:
                    passed[i] |= hit
                    through |= hit
                else:
                    first[hit & (first < 0)] = i
            if not through.any():
                break
            rays = si.spawn_ray(rays.d)
            active = mi.Bool(through)
        out = {"background": first < 0, "skin": np.zeros(w * h, bool)}
        for i, source in enumerate(self.sources):
            mask = (first == i) | passed[i]
            out[source.path] = mask
            if source.material.is_skin:
                out["skin"] |= first == i
            parts = source.path.split("/")
            side = next((p[-1] for p in parts if p in ("Eye_L", "Eye_R")), None)
            if side:
                part = parts[-1].lower()
                out.setdefault(f"eye_{side}", np.zeros(w * h, bool))
                out[f"eye_{side}"] |= mask
                if part in ("sclera", "iris", "pupil", "cornea"):
                    key = f"{part}_{side}"
                    out[key] = out.get(key, np.zeros(w * h, bool)) | (passed[i] if source.material.is_dielectric
                                                                      else first == i)
        return {k: v.reshape(h, w) for k, v in out.items()}


#: Stages a :class:`StageRenderer` keeps ready to switch back to (:meth:`StageRenderer.retarget`).
RETARGET_KEEP = 8


@dataclass(eq=False)
class _Prepared:
    """A stage's meshes, textures (``mi.traverse`` key -> tensor; empty: made from the files
    when needed), light parameters (:func:`_light_params`) and signatures, for
    :meth:`StageRenderer.retarget`."""

    stage: Usd.Stage
    sources: list
    textures: dict
    light_params: dict
    signature: tuple
    lights_signature: tuple


#: Light dict entries :meth:`StageRenderer.retarget` sets through ``mi.traverse`` (by light type);
#: any other difference between two stages' lights needs a new scene.
_LIGHT_PLACEMENT = {"rectangle": ("to_world",), "disk": ("to_world",), "sphere": ("center", "radius")}


def _light_params(mi, lights: dict[str, dict]) -> dict:
    """``mi.traverse`` key -> value of what may differ between two stages' lights of one kind:
    each emitter's sampling weight, a rectangle's or disk's ``to_world``, a sphere light's
    ``to_world`` made from its centre and radius as Mitsuba's sphere does (translate * scale)."""
    out = {}
    for key, entry in lights.items():
        target, path = (entry["emitter"], f"{key}.emitter") if "emitter" in entry else (entry, key)
        if "sampling_weight" in target:
            out[f"{path}.sampling_weight"] = float(target["sampling_weight"])
        if entry["type"] in ("rectangle", "disk"):
            out[f"{key}.to_world"] = entry["to_world"]
        elif entry["type"] == "sphere":
            out[f"{key}.to_world"] = mi.ScalarTransform4f().translate(entry["center"]).scale(entry["radius"])
    return out


def _light_kinds(lights: dict[str, dict]) -> list:
    """The light dicts without what :func:`_light_params` sets, comparable with ``==``."""
    def plain(value):
        if isinstance(value, dict):
            return tuple(sorted((k, plain(v)) for k, v in value.items() if k != "sampling_weight"))
        if isinstance(value, (list, tuple)):
            return tuple(plain(v) for v in value)
        if isinstance(value, (int, float, str, bool)) or value is None:
            return value
        array = np.array(value.matrix if hasattr(value, "matrix") else value)   # a transform's matrix, a Bitmap's texels
        return (type(value).__name__, array.shape, array.tobytes())

    return [(key, plain({k: v for k, v in entry.items() if k not in _LIGHT_PLACEMENT.get(entry["type"], ())}))
            for key, entry in lights.items()]


def _same(a, b) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))


def _skel_cache(stage: Usd.Stage) -> UsdSkel.Cache:
    """A UsdSkel.Cache populated with every SkelRoot of ``stage``."""
    cache = UsdSkel.Cache()
    for root in stage.Traverse():
        if root.IsA(UsdSkel.Root):
            cache.Populate(UsdSkel.Root(root), Usd.PrimDefaultPredicate)
    return cache


def _buffer(current, values: np.ndarray):
    """A flat Mitsuba buffer of the type of ``current`` (Float / UInt32, JIT or scalar) from ``values``."""
    return type(current)(np.ascontiguousarray(np.asarray(values).ravel(), np.asarray(values).dtype))


def render_stage(stage: Usd.Stage, options: RenderOptions | None = None, time=DEFAULT_TIME) -> np.ndarray:
    """One image of ``stage`` at ``time``: (h, w, 3) float32 linear Rec.709 (builds a scene; use
    :class:`StageRenderer` to render many images of one scene)."""
    return StageRenderer(stage, options, time).render()
