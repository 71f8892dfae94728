"""rig.usdc: one identity's FACS rig -- the identity-fitted head, its AU blend shapes, the albedo
texture and an AU animation -- as a UsdSkel rig that usdview, Blender and the renderer read.

:func:`write_rig_layer` writes a :class:`~pipeline.model.rig.RigHead` (however it was fitted),
:func:`read_rig_layer` reads it back (:class:`RigFile`); the maths is
:func:`pipeline.model.rig.evaluate_rig`. Layout (prim paths are stable; scripts use them)::

    /Rig                         SkelRoot, the defaultPrim
    /Rig/Skeleton                Skeleton, one joint "root" (identity bind and rest transforms; the
                                 eyes are Xforms under /Rig/Eyes, not joints);
                                 SkelBindingAPI skel:animationSource -> Animation
    /Rig/Skeleton/Animation      SkelAnimation: blendShapes = the AU tokens, blendShapeWeights time
                                 sampled (0-1; default 0 = neutral; with no animation given, one
                                 all-zero sample at time code 0); the root joint at rest
    /Rig/Head                    Mesh: the neutral identity head (triangles, mm, normalised frame);
                                 normals (vertex, unit, of the neutral head); primvars:st
                                 (texCoord2f: vertex when the UVs have no seams, else faceVarying
                                 and indexed); SkelBindingAPI (skel:skeleton, skel:blendShapes,
                                 skel:blendShapeTargets, a rigid binding to "root");
                                 MaterialBindingAPI -> /Rig/Looks/Skin; FaceStimRigAPI
                                 (actionUnits, intensityScale, sourceModel, shape and texture
                                 coefficients)
    /Rig/Head/AU01 ...           BlendShape per AU, named as its token: offsets (mm at weight 1) and
                                 normalOffsets (change of the unit normal at weight 1) at
                                 pointIndices, the vertices the AU moves and their one-ring
                                 (``normal_offsets=False``: offsets of the moved vertices only)
    /Rig/Looks/Skin              Material; outputs:surface <- PreviewSurface
    /Rig/Looks/Skin/PreviewSurface   UsdPreviewSurface, diffuseColor <- Albedo.outputs:rgb
    /Rig/Looks/Skin/Albedo       UsdUVTexture, inputs:file = @./textures/<layer stem>_albedo.png@
                                 (written beside the layer), sourceColorSpace sRGB, st <- StReader
    /Rig/Looks/Skin/StReader     UsdPrimvarReader_float2, varname "st"
    /Rig/Eyes ...                with ``eyes``: the anatomical eyes, their materials under /Rig/Looks
                                 and iris textures beside the albedo (pipeline.usd.gaze_layer); the
                                 head then has no eyeball helpers

Normals are the neutral head's; UsdSkel adds ``w * normalOffsets`` to them as it adds
``w * offsets`` to the points (``UsdSkel.BakeSkinning`` does; Blender's importer recomputes its
own; viewers that ignore normalOffsets shade a posed face with the neutral normals). Without
normalOffsets the blend shapes take about half the bytes.

Stage metadata: metersPerUnit 0.001, upAxis Y, timeCodesPerSecond = framesPerSecond = fps,
startTimeCode / endTimeCode = the first and last animation sample. Time code k is frame k of
:meth:`pipeline.model.facs.Samples.usd_time_samples`.

Writing order: every input is checked first (InputError naming the file, nothing written); then
the texture is written atomically (unchanged bytes are not rewritten), then the layer is validated
and saved atomically (:func:`pipeline.usd.layers.save_stage`). The texture lands before the layer
because validation resolves the layer's asset paths; with ``staging`` the layer waits for the
batch, the texture does not.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt

from pipeline.atomic import Staging, atomic_write_bytes
from pipeline.errors import ExpressionError, InputError
from pipeline.model.expression import ActionUnitError, au_token
from pipeline.model.facs import Samples, parse_fps
from pipeline.model.rig import (RigError, RigHead, animation_weights, check_rig_head, intensity_scale_of,
                                intensity_values, neutral_animation, sparse_shapes)
from pipeline.provenance import Provenance
from pipeline.usd import convert
from pipeline.usd.expression_layer import (bind_blend_shapes, define_mesh, meters_per_unit, read_blend_shapes,
                                           read_mesh_triangles, read_uv)
from pipeline.usd.layers import earliest_value, new_stage, open_stage, save_stage, set_default_prim, set_uniform
from pipeline.usd.plugin import RIG_API
from pipeline.usd.skel import define_skeleton

ROOT = Sdf.Path("/Rig")
SKELETON = ROOT.AppendChild("Skeleton")
ANIMATION = SKELETON.AppendChild("Animation")
HEAD = ROOT.AppendChild("Head")
LOOKS = ROOT.AppendChild("Looks")
MATERIAL = LOOKS.AppendChild("Skin")
SURFACE = MATERIAL.AppendChild("PreviewSurface")
ALBEDO = MATERIAL.AppendChild("Albedo")
ST_READER = MATERIAL.AppendChild("StReader")
TEXTURE_FOLDER = "textures"

_NS = "faceStim:rig:"
ACTION_UNITS = _NS + "actionUnits"
INTENSITY_SCALE = _NS + "intensityScale"
SOURCE_MODEL = _NS + "sourceModel"
SHAPE_COEFFICIENTS = _NS + "shapeCoefficients"
TEXTURE_COEFFICIENTS = _NS + "textureCoefficients"

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True, eq=False)
class RigFile:
    """What :func:`read_rig_layer` returns.

    head : the rig (offsets as written, float32, in the file's blend-shape order)
    animation : time code -> (n_aus,) float32 weights in ``head.tokens`` order (empty when the
        SkelAnimation has no time samples)
    fps : the stage's timeCodesPerSecond; texture : the albedo PNG's resolved path (None when the
        material has no texture file or it does not resolve)
    """

    head: RigHead
    animation: dict[float, np.ndarray]
    fps: float
    texture: Path | None


def texture_path(layer_path: str | os.PathLike) -> Path:
    """Where :func:`write_rig_layer` puts the albedo of the layer at ``layer_path``:
    ``<folder>/textures/<stem>_albedo.png`` (so two rigs in one folder keep their own)."""
    layer_path = Path(layer_path)
    return layer_path.parent / TEXTURE_FOLDER / f"{layer_path.stem}_albedo.png"


def _png_bytes(texture: bytes | str | os.PathLike, path: Path) -> bytes:
    """The texture's bytes, checked to be a whole PNG; InputError naming the texture file (or, for
    bytes, the layer)."""
    if isinstance(texture, (bytes, bytearray, memoryview)):
        data, where, what = bytes(texture), path, "the texture bytes are"
    else:
        where, what = Path(texture), "the texture is"
        try:
            data = where.read_bytes()
        except FileNotFoundError:
            raise InputError("texture file not found", where) from None
        except OSError as exc:
            raise InputError(f"cannot read the texture: {exc.strerror or exc}", where) from None
    if not data.startswith(PNG_SIGNATURE):
        raise InputError(f"{what} not a PNG (they start {data[:8]!r}, not the PNG signature); give the "
                         "albedo as an sRGB PNG", where)
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as image:
            image.verify()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise InputError(f"{what} a damaged PNG ({exc})", where) from None
    return data


def _checked_fps(fps, path: Path) -> Fraction:
    try:
        return parse_fps(fps)
    except ExpressionError as exc:
        raise InputError(exc.problem, path) from None


def connect_texture(stage: Usd.Stage, surface: UsdShade.Shader, texture_path: Sdf.Path, reader_path: Sdf.Path,
                    asset: str) -> UsdShade.Shader:
    """Drive ``surface``'s diffuseColor by a UsdUVTexture at ``texture_path`` (file ``asset``, sRGB)
    read at primvars:st through a UsdPrimvarReader_float2 at ``reader_path``."""
    texture = UsdShade.Shader.Define(stage, texture_path)
    texture.CreateIdAttr("UsdUVTexture")
    texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(asset))
    texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
    reader = UsdShade.Shader.Define(stage, reader_path)
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        reader.CreateOutput("result", Sdf.ValueTypeNames.Float2))
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
        texture.CreateOutput("rgb", Sdf.ValueTypeNames.Float3))
    return texture


def preview_material(stage: Usd.Stage, path: Sdf.Path, inputs: dict | None = None
                     ) -> tuple[UsdShade.Material, UsdShade.Shader]:
    """A Material at ``path`` whose surface is a UsdPreviewSurface ``<path>/PreviewSurface`` with
    ``inputs`` (name -> (Sdf type, value))."""
    material = UsdShade.Material.Define(stage, path)
    surface = UsdShade.Shader.Define(stage, path.AppendChild("PreviewSurface"))
    surface.CreateIdAttr("UsdPreviewSurface")
    for name, (kind, value) in (inputs or {}).items():
        surface.CreateInput(name, kind).Set(value)
    material.CreateSurfaceOutput().ConnectToSource(surface.CreateOutput("surface", Sdf.ValueTypeNames.Token))
    return material, surface


def _define_material(stage: Usd.Stage, mesh: UsdGeom.Mesh, texture_asset: str) -> UsdShade.Material:
    material, surface = preview_material(stage, MATERIAL)
    connect_texture(stage, surface, ALBEDO, ST_READER, texture_asset)
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    return material


def build_rig_stage(head: RigHead, animation: dict[float, np.ndarray], fps: Fraction, texture_asset: str,
                    path: str | os.PathLike | None = None, normal_offsets: bool = True, eyes=None,
                    iris_assets: dict[str, str] | None = None) -> Usd.Stage:
    """The rig as an unsaved in-memory stage (layout: module docstring) from a checked head and
    checked weights (:func:`pipeline.model.rig.animation_weights`); with ``eyes``
    (:class:`pipeline.model.eye_socket.RigEyes`) and their iris textures' asset paths, /Rig/Eyes
    in primary position (:func:`pipeline.usd.gaze_layer.define_eyes`)."""
    stage = new_stage(path)
    root = UsdSkel.Root.Define(stage, ROOT)
    set_default_prim(stage, root.GetPrim())
    tokens = list(head.tokens)
    times = sorted(animation)
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))
    stage.SetStartTimeCode(times[0])
    stage.SetEndTimeCode(times[-1])

    _, anim = define_skeleton(stage, SKELETON, ANIMATION, tokens)
    weights = anim.GetBlendShapeWeightsAttr()
    for t in times:
        weights.Set(convert.float_array(animation[t]), Usd.TimeCode(t))

    sparse = sparse_shapes(head, normal_offsets)
    mesh = define_mesh(stage, HEAD, head.vertices, head.faces, head.uv, head.uv_faces, vertex_st_when_seamless=True)
    mesh.CreateNormalsAttr(convert.vec3f_array(sparse.normals))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    bind_blend_shapes(stage, mesh, SKELETON, head.aus, sparse.shapes)
    _define_material(stage, mesh, texture_asset)

    prim = mesh.GetPrim()
    prim.ApplyAPI(RIG_API)
    t = Sdf.ValueTypeNames
    set_uniform(prim, ACTION_UNITS, t.TokenArray, convert.token_array(tokens))
    set_uniform(prim, INTENSITY_SCALE, t.DoubleArray, Vt.DoubleArray(intensity_values(head.intensity_scale)))
    set_uniform(prim, SOURCE_MODEL, t.String, head.source_model)
    set_uniform(prim, SHAPE_COEFFICIENTS, t.FloatArray, convert.float_array(head.shape_coefficients))
    set_uniform(prim, TEXTURE_COEFFICIENTS, t.FloatArray, convert.float_array(head.texture_coefficients))
    if eyes is not None:
        from pipeline.usd.gaze_layer import define_eyes

        define_eyes(stage, ROOT, LOOKS, eyes, iris_assets)
    return stage


def write_rig_layer(path: str | os.PathLike, head: RigHead, texture_png: bytes | str | os.PathLike,
                    animation=None, fps: int | float | str | Fraction = 30, provenance: Provenance | None = None,
                    staging: Staging | None = None, normal_offsets: bool = True, eyes=None,
                    gaze_angles: tuple[float, float, float] | None = None) -> Path:
    """Write the rig of ``head`` to ``path`` (``.usdc``; ``.usda`` reads well for small heads) and
    its albedo beside it (:func:`texture_path`); returns ``path``.

    texture_png : the albedo as PNG bytes or a PNG file (sRGB, addressed by ``head.uv``)
    animation : time code -> weights (:func:`pipeline.model.rig.animation_weights`: mappings AU ->
        weight or vectors in ``head.tokens`` order, weights 0-1), a facs ``Samples`` (frame k at
        time code k; its rate must be ``fps``), or None for the neutral pose at time code 0
    fps : time codes per second (:func:`pipeline.model.facs.parse_fps`: 30, "29.97", "30000/1001")

    normal_offsets : write each AU's normalOffsets (module docstring; False: smaller files)
    eyes : :class:`pipeline.model.eye_socket.RigEyes` (the head then has no eyeball helpers): the
        eyes under /Rig/Eyes, their iris textures beside the albedo
        (:func:`pipeline.usd.gaze_layer.iris_texture_path`), and the gaze ``gaze_angles`` (az, el,
        distance mm from the cyclopean point; default straight ahead at 1 m) authored through
        :func:`pipeline.usd.gaze_layer.author_gaze` at the animation's first time code

    Validated and saved atomically; ``provenance`` goes to customLayerData, ``staging`` holds the
    layer back for a batch (module docstring). InputError (one line naming the file) for a bad
    head (offsets of the wrong point count, a token that is not an AU, ...), an animation naming an
    AU the rig lacks or a weight outside [0, 1], a bad frame rate, a texture that is not a PNG.
    """
    path = Path(path)
    try:
        check_rig_head(head)
        weights = neutral_animation(head) if animation is None else animation_weights(head, animation)
    except RigError as exc:
        raise RigError(exc.problem, path) from None
    rate = _checked_fps(fps, path)
    if isinstance(animation, Samples) and animation.fps != rate:
        raise InputError(f"the animation is sampled at {animation.fps} fps but fps is {rate} (time code k is frame k)",
                         path)
    data = _png_bytes(texture_png, path)
    texture = texture_path(path)
    irises, iris_assets = {}, None
    if eyes is not None:
        from pipeline.render.bake import to_png
        from pipeline.usd.gaze_layer import STRAIGHT_AHEAD, author_gaze, iris_texture_path

        irises = {iris_texture_path(path, s): to_png(eyes.iris[s]) for s in ("L", "R")}
        iris_assets = {s: f"./{TEXTURE_FOLDER}/{iris_texture_path(path, s).name}" for s in ("L", "R")}
    stage = build_rig_stage(head, weights, rate, f"./{TEXTURE_FOLDER}/{texture.name}", path, normal_offsets,
                            eyes, iris_assets)
    if eyes is not None:
        author_gaze(stage, angles=STRAIGHT_AHEAD if gaze_angles is None else gaze_angles, times=[min(weights)])
    for file, png in {texture: data, **irises}.items():
        if not (file.is_file() and file.stat().st_size == len(png) and file.read_bytes() == png):
            atomic_write_bytes(file, png)
    return save_stage(stage, path, validate=True, provenance=provenance, staging=staging)


# --------------------------------------------------------------------------- reading


def _rig_mesh(stage: Usd.Stage, path: Path) -> Usd.Prim:
    found = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh) and p.HasAPI(RIG_API)]
    if len(found) != 1:
        raise InputError(f"{len(found)} meshes with {RIG_API} (a rig file holds one: the head)", path)
    return found[0]


def _animation(stage: Usd.Stage, prim: Usd.Prim, tokens: tuple[str, ...], path: Path) -> dict[float, np.ndarray]:
    skeletons = UsdSkel.BindingAPI(prim).GetSkeletonRel().GetTargets()
    skeleton = stage.GetPrimAtPath(skeletons[0]) if skeletons else None
    sources = UsdSkel.BindingAPI(skeleton).GetAnimationSourceRel().GetTargets() if skeleton else []
    anim = UsdSkel.Animation(stage.GetPrimAtPath(sources[0])) if sources else None
    if not anim:
        raise InputError(f"{prim.GetPath()} has no SkelAnimation (skel:skeleton -> skel:animationSource)", path)
    names = [str(t) for t in (anim.GetBlendShapesAttr().Get() or [])]
    try:
        canonical = [au_token(t) for t in names]
    except ActionUnitError as exc:
        raise InputError(f"{anim.GetPath()} blendShapes: {exc.problem}", path) from None
    missing = sorted(set(canonical) - set(tokens))
    if missing:
        raise InputError(f"{anim.GetPath()} animates {missing[0]}, which the head has no blend shape for", path)
    column = np.array([tokens.index(t) for t in canonical], np.int64)
    attr = anim.GetBlendShapeWeightsAttr()
    out = {}
    for t in attr.GetTimeSamples():
        value = np.asarray(attr.Get(t), np.float32)
        if value.shape != (len(names),):
            raise InputError(f"{anim.GetPath()} has {value.size} blendShapeWeights at time code {t:g} for "
                             f"{len(names)} blendShapes", path)
        weights = np.zeros(len(tokens), np.float32)
        weights[column] = value
        out[float(t)] = weights
    return out


def _texture(prim: Usd.Prim) -> Path | None:
    material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    if not material:
        return None
    for shader_prim in Usd.PrimRange(material.GetPrim()):
        shader = UsdShade.Shader(shader_prim)
        if shader and shader.GetShaderId() == "UsdUVTexture":
            value = shader.GetInput("file").Get() if shader.GetInput("file") else None
            if value is not None and value.resolvedPath:
                return Path(value.resolvedPath)
    return None


def read_rig_layer(path: str | os.PathLike) -> RigFile:
    """Read a rig written by :func:`write_rig_layer`; InputError naming the file when it is not one
    (no head with FaceStimRigAPI, faceStim:rig:actionUnits unlike skel:blendShapes, blend shapes
    that do not fit the points, an animation of AUs the head lacks, a bad intensity scale)."""
    path = Path(path)
    stage = open_stage(path)
    mm_per_unit = meters_per_unit(stage, path) * 1000.0
    prim = _rig_mesh(stage, path)
    points, triangles, corners = read_mesh_triangles(prim, path)
    n = len(points)
    by_number = read_blend_shapes(stage, prim, n, path)
    order = [au_token(str(t)) for t in UsdSkel.BindingAPI(prim).GetBlendShapesAttr().Get()]
    recorded = [str(t) for t in (earliest_value(prim.GetAttribute(ACTION_UNITS)) or [])]
    if recorded != order:
        raise InputError(f"{ACTION_UNITS} ({', '.join(recorded) or 'empty'}) differs from skel:blendShapes "
                         f"({', '.join(order)})", path)
    aus = {t: by_number[t] for t in order}
    if abs(mm_per_unit - 1.0) > 1e-12:
        points = points * mm_per_unit
        aus = {k: v * mm_per_unit for k, v in aus.items()}
    uv, uv_faces = read_uv(prim, triangles, corners, n, path)
    try:
        scale = intensity_scale_of(earliest_value(prim.GetAttribute(INTENSITY_SCALE)) or [])
    except RigError as exc:
        raise InputError(f"{INTENSITY_SCALE}: {exc.problem}", path) from None
    head = RigHead(vertices=points.astype(np.float32), faces=triangles.astype(np.int64),
                   aus={k: v.astype(np.float32) for k, v in aus.items()}, uv=uv,
                   uv_faces=None if uv_faces is None else uv_faces.astype(np.int64), intensity_scale=scale,
                   source_model=str(earliest_value(prim.GetAttribute(SOURCE_MODEL)) or ""),
                   shape_coefficients=np.asarray(earliest_value(prim.GetAttribute(SHAPE_COEFFICIENTS)) or [], np.float32),
                   texture_coefficients=np.asarray(earliest_value(prim.GetAttribute(TEXTURE_COEFFICIENTS)) or [], np.float32))
    animation = _animation(stage, prim, head.tokens, path)
    return RigFile(head, animation, float(stage.GetTimeCodesPerSecond()), _texture(prim))
