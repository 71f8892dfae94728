"""stimulus.usda: a design's scene -- the identities' rigs, the expressions, gaze directions, head
poses, viewpoints and lightings as variantSets -- that any USD tool opens and shows as facestim
renders it (``<project>/stimuli/<design>/stimulus.usda``; the design: :mod:`pipeline.render.design`).

Layout (prim paths are stable; the batch and scripts use them)::

    /Stimulus                   Xform, the defaultPrim; variantSets pose, view, lighting, identity
                                (strongest first), one variant per level, named as the level; gaze
                                is nested in each identity variant (the eyes' rotation centres are
                                the identity's) and expression in each gaze variant (the lids
                                follow the gaze on top of the expression), so every selection is
                                set on /Stimulus as for flat variantSets
    /Stimulus/Face              variant identity=<name> adds a reference to
                                @../../faces/<name>/rig.usdc@ (its defaultPrim /Rig, so the rig's
                                /Rig/Head is /Stimulus/Face/Head; Face is typeless here so the rig's
                                SkelRoot type comes through); variant pose=<name> authors
                                xformOp:transform (the head rotated about the head centre)
    /Stimulus/Face/Eyes/Eye_L, Eye_R    {identity}{gaze}[{pose}][{view}] (rigs with eyes):
                                xformOp:orient aiming the eye's visual axis at the level's target
                                (pipeline.model.gaze.gaze: kappa, Listing's law) and FaceStimGazeAPI
                                azimuth, elevation, torsion (head frame), clamped and target (stage
                                space); see "Gaze" below for the optional nested pose / view sets
    /Stimulus/Face/Skeleton/Animation   {identity}{gaze}[{pose}][{view}]{expression}: blendShapeWeights, the level's
                                AU weights resolved onto the rigs' tokens (pipeline.model.facs.resolve:
                                a bilateral AU goes to the bilateral token when the rig has it, else to
                                both sides) with the gaze's lid weights combined in
                                (pipeline.model.gaze.combine_lids)
    Every override is a default value: a stronger opinion's default beats the rig's time samples
    at every time code (value resolution goes by strength first).
    /Stimulus/Camera            Camera: focalLength, vertical/horizontalAperture (only their ratio
                                matters: a pinhole), clippingRange (mm); variant view=<name>
                                authors xformOp:transform (orbit about the head centre, looking at it)
    /Stimulus/Lights            Xform; variant lighting=<name> defines its lights below it
                                (UsdLux RectLight, SphereLight, DistantLight, DomeLight with
                                inputs:texture:file), placed by xformOp:transform
    /Render/Settings            UsdRender.Settings: resolution, camera -> /Stimulus/Camera;
                                FaceStimRenderSettingsAPI: spp, seed, quality

The head centre (orbit and pose pivot, default camera and light target) is the design's
``camera.target`` or the mean over the identities of :func:`pipeline.geometry.viewpoint.head_centre`
(the centre of the head's bounding box from the chin to the crown: the neck below the chin is
left out, so the camera frames the head, not head and neck).

Gaze: a level in angles is relative to the head ("15 deg left of the head's straight ahead"): it
turns with a head pose. A level's target point and ``target = "camera"`` are in the world (stage
space): the eyes stay on that point whatever the pose, so their rotation in the head depends on
the pose (and, for the camera, on the view). Where a level depends on a factor with more than one
level, the eyes (and, as the lids follow the eyes, the expressions) are authored per level of it
in a nested variantSet of the same name -- ``pose`` and/or ``view`` inside the gaze variant --
whose selection is the one set on /Stimulus (Pcp resolves a variantSet's selection by name on the
prim), so a tool that selects pose / view / gaze on /Stimulus still sees one consistent scene.
Angle levels nest ``pose`` for the eyes only (their ``faceStim:gaze:target`` is the stage-space
point, which turns with the head). ``faceStim:gaze:target`` is the stage-space point in every case;
azimuth / elevation / torsion are the eye's angles in the head frame.

The layer is small (.usda) and references the rigs by relative paths, so a project folder can be
moved whole. :func:`select` picks one row's variants in the session layer (the file is never
changed by rendering).
"""

from __future__ import annotations

import itertools
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdSkel, Vt

from pipeline.atomic import temp_path
from pipeline.errors import ExpressionError, InputError
from pipeline.geometry.viewpoint import aim, look_at, orbit_position, pose_about
from pipeline.geometry.viewpoint import head_centre as head_centre_of
from pipeline.model.facs import resolve
from pipeline.usd import convert
from pipeline.usd.layers import (
    METERS_PER_UNIT,
    UP_AXIS,
    open_stage,
    relative_asset_path,
    save_stage,
    set_default_prim,
    set_uniform,
)
from pipeline.usd.plugin import RENDER_SETTINGS_API

log = logging.getLogger(__name__)

ROOT = Sdf.Path("/Stimulus")
FACE = ROOT.AppendChild("Face")
ANIMATION = FACE.AppendPath("Skeleton/Animation")
HEAD = FACE.AppendChild("Head")
EYES = FACE.AppendChild("Eyes")
CAMERA = ROOT.AppendChild("Camera")
LIGHTS = ROOT.AppendChild("Lights")
RENDER = Sdf.Path("/Render")
SETTINGS = RENDER.AppendChild("Settings")
#: variantSet names (row keys of pipeline.render.design.FACTORS).
VARIANT_SETS = ("identity", "expression", "gaze", "pose", "view", "lighting")
#: The variantSets declared on /Stimulus, strongest first; gaze is nested in each identity variant
#: and expression in each gaze variant (module docstring). Identity is last: the rig it
#: references comes in under that variant, and a sibling variantSet authored before it would be
#: weaker than the rig's own opinions on its prims; the nested ones are stronger than the reference.
TOP_LEVEL_SETS = ("pose", "view", "lighting", "identity")

_NS = "faceStim:render:"
SPP = _NS + "spp"
SEED = _NS + "seed"
QUALITY = _NS + "quality"

RIG_ROOT = Sdf.Path("/Rig")
RIG_ANIMATION = Sdf.Path("/Rig/Skeleton/Animation")
RIG_HEAD = Sdf.Path("/Rig/Head")
RIG_EYES = ("/Rig/Eyes/Eye_L", "/Rig/Eyes/Eye_R")


class StimulusError(InputError):
    """A design cannot be composed from the project's rigs (names the file and the problem)."""


@dataclass(frozen=True, eq=False)
class Rigs:
    """The identities' rig files as the stimulus stage needs them.

    paths : identity -> rig.usdc; tokens : the AU tokens (skel:blendShapes order, the same in
    every rig); centre : (3,) float64 mm, the head centre (mean over the identities of
    :func:`pipeline.geometry.viewpoint.head_centre`); eyes : whether every rig has eyes."""

    paths: dict[str, Path]
    tokens: tuple[str, ...]
    centre: np.ndarray
    eyes: bool
    fps: float = 30.0
    eye_centres: dict = None  # identity -> {'L': (3,), 'R': (3,)} float64 mm (rigs with eyes)


def inspect_rigs(paths: dict[str, Path], design_path: Path | None = None) -> Rigs:
    """Read what the stage needs from each rig (tokens, bounding box, eyes); StimulusError naming
    the design (or rig) for a missing rig or rigs whose AU tokens differ."""
    tokens = None
    centres, eyes, fps, eye_centres = [], True, 30.0, {}
    first = None
    for identity, path in paths.items():
        if not Path(path).is_file():
            raise StimulusError(f"unknown identity {identity!r}: no {path} (make it with `facestim rig --face "
                                f"{identity}`)", design_path)
        stage = open_stage(path)
        anim = UsdSkel.Animation(stage.GetPrimAtPath(RIG_ANIMATION))
        head = UsdGeom.Mesh(stage.GetPrimAtPath(RIG_HEAD))
        if not anim or not head:
            raise StimulusError(f"not a facestim rig (no {RIG_ANIMATION} SkelAnimation or {RIG_HEAD} Mesh)", path)
        names = tuple(str(t) for t in anim.GetBlendShapesAttr().Get() or ())
        if tokens is None:
            tokens, first, fps = names, identity, float(stage.GetTimeCodesPerSecond())
        elif names != tokens:
            raise StimulusError(f"identity {identity!r} has other AU blend shapes than {first!r} (one stimulus "
                                "stage needs rigs of one generic model)", path)
        points = np.asarray(head.GetPointsAttr().Get(Usd.TimeCode.EarliestTime()), np.float64)
        has_eyes = all(stage.GetPrimAtPath(p).IsValid() for p in RIG_EYES)
        eyes = eyes and has_eyes
        if has_eyes:
            eye_centres[identity] = {side: eye_centre(stage, path, p) for side, p in zip("LR", RIG_EYES)}
        centres.append(head_centre_of(points, eye_centres.get(identity)))
    return Rigs({k: Path(v) for k, v in paths.items()}, tokens or (), np.mean(centres, axis=0), eyes, fps,
                eye_centres)


def eye_centre(stage: Usd.Stage, path: Path, eye: str) -> np.ndarray:
    """(3,) float64 mm: an eye's rotation centre, its xformOp:translate (the rig contract)."""
    attr = stage.GetPrimAtPath(eye).GetAttribute("xformOp:translate")
    value = attr.Get(Usd.TimeCode.EarliestTime()) if attr else None
    if value is None:
        raise StimulusError(f"{eye} has no xformOp:translate (its rotation centre)", path)
    return np.asarray(value, np.float64)


@dataclass(frozen=True, eq=False)
class GazeAt:
    """A gaze level solved for one identity, pose and view: ``solution`` the
    :class:`pipeline.model.gaze.Gaze` in the head frame (rotations and their angles, vergence, lid
    weights, ``solution.target`` the head-frame point); ``target`` (3,) float64 mm, the same point
    in stage space (through the pose)."""

    solution: object
    target: np.ndarray


def pose_matrix(design, pose, rigs: Rigs) -> np.ndarray:
    """(4, 4) row-vector head-to-stage transform of a pose level (rotation about the head centre)."""
    return pose_about(head_centre(design, rigs), pose.yaw, pose.pitch, pose.roll)


def gaze_of(design, level, rigs: Rigs, identity: str, pose=None, view=None) -> GazeAt:
    """The eyes of ``identity`` aimed for a gaze level (:func:`pipeline.model.gaze.gaze`) under a
    pose and view level (default: the design's first): angles give a head-frame target (at the
    level's distance, else the camera distance, from the eyes' cyclopean point); a target point or
    ``"camera"`` (this view's camera position) is in stage space and is brought into the head
    frame through the pose (module docstring, Gaze). StimulusError naming the design for a target
    the eyes cannot fixate."""
    from pipeline.model.gaze import GazeError, gaze, target_from_angles

    centres = rigs.eye_centres[identity]
    pose = pose if pose is not None else next(iter(design.poses.values()))
    view = view if view is not None else next(iter(design.views.values()))
    to_stage = pose_matrix(design, pose, rigs)
    try:
        if level.target is None:
            distance = level.distance if level.distance is not None else design.camera.distance
            head_target = target_from_angles(level.azimuth, level.elevation, distance, origin=centres)
        else:
            point = camera_matrix(design, view, rigs)[3, :3] if level.at_camera else level.target
            head_target = np.append(np.asarray(point, np.float64), 1.0) @ np.linalg.inv(to_stage)
            head_target = head_target[:3]
        solution = gaze(centres, head_target)
    except GazeError as exc:
        where = f" (pose {pose.name}, view {view.name})" if level.target is not None else ""
        raise StimulusError(f"gaze.{level.name}: {exc.problem}{where}", design.path) from None
    return GazeAt(solution, (np.append(solution.target, 1.0) @ to_stage)[:3])


def gaze_dependencies(design, level) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(factors the eyes depend on, factors the lids depend on) of a gaze level, among ``pose`` and
    ``view`` and only those with more than one level (module docstring, Gaze): the eyes' stage-space
    target always turns with the pose; a world target's rotation in the head depends on the pose,
    the camera's also on the view; lids follow the rotation."""
    eyes = ["pose"] if len(design.poses) > 1 else []
    if level.at_camera and len(design.views) > 1:
        eyes.append("view")
    lids = eyes if level.target is not None else []
    return tuple(eyes), tuple(lids)


def _dependent_sites(design, site: Sdf.Path, factors: tuple[str, ...]):
    """Yield (site, pose level, view level) for each combination of the ``factors``' levels, the
    site nested below ``site`` as {pose=..}{view=..}; a factor not in ``factors`` gives the design's
    first level."""
    tables = {"pose": design.poses, "view": design.views}
    choices = [list(tables[f]) if f in factors else [next(iter(tables[f]))] for f in ("pose", "view")]
    for pose_name, view_name in itertools.product(*choices):
        nested = site
        for factor, name in (("pose", pose_name), ("view", view_name)):
            if factor in factors:
                nested = nested.AppendVariantSelection(factor, name)
        yield nested, design.poses[pose_name], design.views[view_name]


def head_centre(design, rigs: Rigs) -> np.ndarray:
    """(3,) float64 mm: the design's camera.target, else the rigs' head centre."""
    return np.asarray(design.camera.target if design.camera.target is not None else rigs.centre, np.float64)


def camera_matrix(design, view, rigs: Rigs) -> np.ndarray:
    """(4, 4) row-vector transform of the camera for a view level (orbit, looking at the centre)."""
    centre = head_centre(design, rigs)
    distance = view.distance if view.distance is not None else design.camera.distance
    return look_at(orbit_position(centre, view.azimuth, view.elevation, distance), centre)


def expression_weights(design, level, rigs: Rigs) -> np.ndarray:
    """(n_tokens,) float32 blendShapeWeights of an expression level on the rigs' tokens;
    StimulusError naming the design when the rigs cannot show one of its AUs."""
    try:
        resolved = resolve(dict(level.weights), rigs.tokens)
    except ExpressionError as exc:
        rig = next(iter(rigs.paths.values()))
        raise StimulusError(f"expressions.{level.name}: {exc.problem} ({rig})", design.path) from None
    return np.array([resolved.get(t, 0.0) for t in rigs.tokens], np.float32)


def gf_matrix(m: np.ndarray) -> Gf.Matrix4d:
    return Gf.Matrix4d(*(float(v) for v in np.asarray(m, np.float64).ravel()))


def _set_transform(prim: Usd.Prim, m: np.ndarray) -> None:
    """Author ``xformOp:transform`` and the op order as plain attributes (the Face prim is typeless
    in this layer: its type, SkelRoot, comes from the referenced rig)."""
    prim.CreateAttribute("xformOp:transform", Sdf.ValueTypeNames.Matrix4d).Set(gf_matrix(m))
    prim.CreateAttribute("xformOpOrder", Sdf.ValueTypeNames.TokenArray, variability=Sdf.VariabilityUniform).Set(
        Vt.TokenArray(["xformOp:transform"]))


def _define_light(stage: Usd.Stage, path: Sdf.Path, light, centre: np.ndarray, layer_path: Path) -> None:
    kinds = {"RectLight": UsdLux.RectLight, "SphereLight": UsdLux.SphereLight,
             "DistantLight": UsdLux.DistantLight, "DomeLight": UsdLux.DomeLight}
    lux = kinds[light.type].Define(stage, path)
    lux.CreateIntensityAttr(float(light.intensity))
    lux.CreateExposureAttr(float(light.exposure))
    lux.CreateColorAttr(Gf.Vec3f(*light.color))
    target = centre if light.target is None else np.asarray(light.target, np.float64)
    if light.type == "RectLight":
        lux.CreateWidthAttr(float(light.size[0]))
        lux.CreateHeightAttr(float(light.size[1]))
        _set_transform(lux.GetPrim(), look_at(light.position, target))
    elif light.type == "SphereLight":
        lux.CreateRadiusAttr(float(light.radius))
        m = np.eye(4)
        m[3, :3] = light.position
        _set_transform(lux.GetPrim(), m)
    elif light.type == "DistantLight":
        lux.CreateAngleAttr(float(light.angle))
        _set_transform(lux.GetPrim(), aim(light.direction))
    elif light.texture is not None:
        lux.CreateTextureFileAttr(Sdf.AssetPath(relative_asset_path(light.texture, layer_path)))
        lux.CreateTextureFormatAttr(UsdLux.Tokens.latlong)


def _stage_beside(path: Path) -> Usd.Stage:
    """An unsaved stage whose root layer is named as a hidden file beside ``path``, so the rigs'
    relative references resolve (and compose) while it is built; nothing is written."""
    layer = Sdf.Layer.New(Sdf.FileFormat.FindByExtension("usda"), str(temp_path(path)))
    stage = Usd.Stage.Open(layer)
    UsdGeom.SetStageMetersPerUnit(stage, METERS_PER_UNIT)
    UsdGeom.SetStageUpAxis(stage, UP_AXIS)
    return stage


def build_stimulus_stage(design, rigs: Rigs, path: str | os.PathLike) -> Usd.Stage:
    """The stimulus stage of ``design`` (layout: module docstring), unsaved; ``path`` is the file
    it will be saved to (the rigs' references are relative to it). StimulusError for an
    expression the rigs cannot show, or a gaze factor on rigs without eyes."""
    path = Path(path)
    if design.has_gaze and not rigs.eyes:
        raise StimulusError(f"the design has a gaze factor ({', '.join(design.gaze)}) but this rig has no eyes "
                            f"({next(iter(rigs.paths.values()))} has no {RIG_EYES[0]}); drop [gaze] or rebuild "
                            "the rigs with eyes", design.path)
    weights = {name: expression_weights(design, level, rigs) for name, level in design.expressions.items()}
    centre = head_centre(design, rigs)
    if design.has_gaze:
        for identity in design.identities:  # errors (a target behind the eyes) before anything is built
            for level in design.gaze.values():
                for _, pose, view in _dependent_sites(design, ROOT, gaze_dependencies(design, level)[0]):
                    gaze_of(design, level, rigs, identity, pose, view)

    stage = _stage_beside(path)
    stage.SetTimeCodesPerSecond(rigs.fps)  # the rigs' rate: their time codes map 1:1
    stage.SetFramesPerSecond(rigs.fps)
    root = UsdGeom.Xform.Define(stage, ROOT)
    set_default_prim(stage, root.GetPrim())
    # Face stays typeless here: the rig's SkelRoot type must come through the reference (a type
    # authored here would be stronger and hide the rig's UsdSkel binding from its root).
    face = stage.DefinePrim(FACE)
    camera = UsdGeom.Camera.Define(stage, CAMERA)
    UsdGeom.Xform.Define(stage, LIGHTS)
    width, height = design.render.width, design.render.height
    camera.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    camera.CreateFocalLengthAttr(float(design.camera.focal_length))
    camera.CreateVerticalApertureAttr(float(design.camera.vertical_aperture))
    camera.CreateHorizontalApertureAttr(float(design.camera.vertical_aperture * width / height))
    camera.CreateClippingRangeAttr(Gf.Vec2f(*design.camera.clipping))

    sets = root.GetPrim().GetVariantSets()
    for set_name in TOP_LEVEL_SETS:
        sets.AddVariantSet(set_name)

    def each(set_name: str, levels):
        vset = sets.GetVariantSet(set_name)
        for name in levels:
            vset.AddVariant(name)
            vset.SetVariantSelection(name)
            with vset.GetVariantEditContext():
                yield name

    for name in each("pose", design.poses):
        pose = design.poses[name]
        _set_transform(face, pose_about(centre, pose.yaw, pose.pitch, pose.roll))
    for name in each("view", design.views):
        _set_transform(camera.GetPrim(), camera_matrix(design, design.views[name], rigs))
    for name in each("lighting", design.lighting):
        for light in design.lighting[name].lights:
            _define_light(stage, LIGHTS.AppendChild(light.name), light, centre, path)
    for identity in each("identity", design.identities):
        face.GetReferences().AddReference(relative_asset_path(rigs.paths[identity], path))
    for identity in design.identities:
        _author_gaze_and_expressions(stage, design, rigs, identity, weights)
    first = design.rows()[0]
    for set_name, level in first.levels().items():
        sets.GetVariantSet(set_name).SetVariantSelection(level)
    stage.GetRootLayer().GetPrimAtPath(ROOT).variantSetNameList.prependedItems = list(TOP_LEVEL_SETS)

    render_scope = stage.DefinePrim(RENDER, "Scope")
    del render_scope
    settings = UsdRender.Settings.Define(stage, SETTINGS)
    settings.CreateResolutionAttr(Gf.Vec2i(width, height))
    settings.CreatePixelAspectRatioAttr(1.0)
    settings.CreateCameraRel().SetTargets([CAMERA])
    prim = settings.GetPrim()
    prim.ApplyAPI(RENDER_SETTINGS_API)
    t = Sdf.ValueTypeNames
    set_uniform(prim, SPP, t.Int, int(design.render.spp))
    set_uniform(prim, SEED, t.Int, int(design.render.seed))
    set_uniform(prim, QUALITY, t.Token, design.render.quality)
    return stage


def _nest(layer: Sdf.Layer, site: Sdf.Path, set_name: str) -> None:
    """Declare the variantSet ``set_name`` on the prim spec at ``site`` (a variant's prim)."""
    spec = layer.GetPrimAtPath(site) or Sdf.CreatePrimInLayer(layer, site)
    if set_name not in spec.variantSetNameList.prependedItems:
        spec.variantSetNameList.prependedItems.append(set_name)


def _override(layer: Sdf.Layer, prim_path: Sdf.Path, name: str, kind, value) -> None:
    """An over at ``prim_path`` with attribute ``name``'s default = ``value`` (stronger than the
    rig, so it wins over the rig's time samples at every time code)."""
    spec = Sdf.CreatePrimInLayer(layer, prim_path)
    attr = spec.attributes.get(name) or Sdf.AttributeSpec(spec, name, kind)
    attr.default = value


def _nest_path(layer: Sdf.Layer, site: Sdf.Path, below: Sdf.Path) -> None:
    """Declare the variantSets of the selections between ``below`` and ``site`` (nested pose / view)."""
    while site != below:
        parent = site.GetParentPath()
        _nest(layer, parent, site.GetVariantSelection()[0])
        site = parent


def _author_gaze_and_expressions(stage: Usd.Stage, design, rigs: Rigs, identity: str, weights: dict) -> None:
    """Inside identity=<identity>: the gaze variantSet, inside each gaze variant the nested pose /
    view variantSets the level depends on (:func:`gaze_dependencies`) and the expression
    variantSet (module docstring). Per site each eye's xformOp:orient and FaceStimGazeAPI angles
    and stage-space target (:func:`gaze_of`, this identity's rotation centres); per expression the
    blendShapeWeights with the gaze's lid weights combined in
    (:func:`pipeline.model.gaze.combine_lids`: blinks on top)."""
    from pipeline.model.gaze import combine_lids
    from pipeline.usd.gaze_layer import AZIMUTH, CLAMPED, ELEVATION, TARGET, TORSION

    layer = stage.GetRootLayer()
    t = Sdf.ValueTypeNames
    site_i = ROOT.AppendVariantSelection("identity", identity)
    _nest(layer, site_i, "gaze")
    column = {token: j for j, token in enumerate(rigs.tokens)}

    def expressions(site: Sdf.Path, lids: dict) -> None:
        _nest(layer, site, "expression")
        for expression_name in design.expressions:
            vector = weights[expression_name]
            if any(lids.values()):
                combined = combine_lids(lids, {tok: float(w) for tok, w in zip(rigs.tokens, vector) if w})
                vector = np.zeros(len(rigs.tokens), np.float32)
                for tok, w in combined.items():
                    if tok in column:
                        vector[column[tok]] = w
            site_e = site.AppendVariantSelection("expression", expression_name)
            _override(layer, site_e.AppendPath("Face/Skeleton/Animation"), "blendShapeWeights", t.FloatArray,
                      convert.float_array(vector))

    for gaze_name, level in design.gaze.items():
        site_g = site_i.AppendVariantSelection("gaze", gaze_name)
        if not design.has_gaze:
            expressions(site_g, {})
            continue
        eye_factors, lid_factors = gaze_dependencies(design, level)
        for site, pose, view in _dependent_sites(design, site_g, eye_factors):
            _nest_path(layer, site, site_g)
            at = gaze_of(design, level, rigs, identity, pose, view)
            for side in "LR":
                eye = site.AppendPath(f"Face/Eyes/Eye_{side}")
                rotation = at.solution.rotations[side]
                w, x, y, z = (float(v) for v in rotation.quaternion)
                _override(layer, eye, "xformOp:orient", t.Quatf, Gf.Quatf(w, x, y, z))
                _override(layer, eye, AZIMUTH, t.Double, float(rotation.azimuth_deg))
                _override(layer, eye, ELEVATION, t.Double, float(rotation.elevation_deg))
                _override(layer, eye, TORSION, t.Double, float(rotation.torsion_deg))
                _override(layer, eye, CLAMPED, t.Bool, bool(rotation.clamped))
                _override(layer, eye, TARGET, t.Point3f, Gf.Vec3f(*(float(v) for v in at.target)))
        for site, pose, view in _dependent_sites(design, site_g, lid_factors):
            _nest_path(layer, site, site_g)
            at = gaze_of(design, level, rigs, identity, pose, view)
            expressions(site, {k: v for k, v in at.solution.lid_weights.items() if k in column})


def write_stimulus_layer(path: str | os.PathLike, design, rigs: Rigs, staging=None) -> Path:
    """Build, validate and save (atomically) the stimulus stage of ``design``; returns ``path``."""
    stage = build_stimulus_stage(design, rigs, path)
    return save_stage(stage, path, validate=True, staging=staging)


def select(stage: Usd.Stage, row) -> None:
    """Select one row's variants (:class:`pipeline.render.design.Row`) in the stage's session
    layer, so the stimulus file is never modified by rendering."""
    sets = stage.GetPrimAtPath(ROOT).GetVariantSets()
    with Usd.EditContext(stage, stage.GetSessionLayer()):
        for set_name, level in row.levels().items():
            sets.GetVariantSet(set_name).SetVariantSelection(level)


def author_overrides(stage: Usd.Stage, *, weights=None, points=None, eye_centres=None, eye_points=None,
                     eye_orients=None, face_transform=None, camera=None, horizontal_aperture=None) -> None:
    """Author one frame's overrides as defaults in the stage's session layer (the strongest
    opinions: they win over the rig's time samples at every time code; the stimulus file is never
    changed). Only what is given is authored; the caller clears the session layer when a frame must
    not inherit an earlier one. Used by ``facestim morph`` and ``facestim serve``.

    weights : (n_tokens,) AU weights in the rig's token order; points : (n, 3) mm head points;
    eye_centres : {'L', 'R'} -> (3,) mm rotation centres; eye_points : {path below /Stimulus/Face
    -> (n, 3) mm} eye-part points; eye_orients : {'L', 'R'} -> (4,) quaternion (w, x, y, z);
    face_transform, camera : (4, 4) row-vector transforms (mm); horizontal_aperture : mm."""
    def vec3f(array):
        return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(array, np.float32))

    def eye(side):
        return stage.GetPrimAtPath(EYES.AppendChild(f"Eye_{side}"))

    with Usd.EditContext(stage, stage.GetSessionLayer()):
        if points is not None:
            stage.GetPrimAtPath(HEAD).GetAttribute("points").Set(vec3f(points))
        if weights is not None:
            stage.GetPrimAtPath(ANIMATION).GetAttribute("blendShapeWeights").Set(
                Vt.FloatArray.FromNumpy(np.ascontiguousarray(weights, np.float32)))
        for side, centre in (eye_centres or {}).items():
            eye(side).GetAttribute("xformOp:translate").Set(Gf.Vec3d(*(float(v) for v in centre)))
        for rel, value in (eye_points or {}).items():
            stage.GetPrimAtPath(FACE.AppendPath(rel)).GetAttribute("points").Set(vec3f(value))
        for side, quaternion in (eye_orients or {}).items():
            w, x, y, z = (float(v) for v in quaternion)
            eye(side).GetAttribute("xformOp:orient").Set(Gf.Quatf(w, x, y, z))
        if face_transform is not None:
            stage.GetPrimAtPath(FACE).GetAttribute("xformOp:transform").Set(gf_matrix(face_transform))
        if camera is not None:
            stage.GetPrimAtPath(CAMERA).GetAttribute("xformOp:transform").Set(gf_matrix(camera))
        if horizontal_aperture is not None:
            stage.GetPrimAtPath(CAMERA).GetAttribute("horizontalAperture").Set(float(horizontal_aperture))


def render_settings(stage: Usd.Stage) -> dict:
    """resolution (width, height), camera path, spp, seed and quality of /Render/Settings."""
    prim = stage.GetPrimAtPath(SETTINGS)
    settings = UsdRender.Settings(prim)
    if not settings:
        raise InputError(f"no {SETTINGS} UsdRender.Settings prim", stage.GetRootLayer().realPath or None)
    res = settings.GetResolutionAttr().Get()
    cameras = settings.GetCameraRel().GetTargets()
    return {"width": int(res[0]), "height": int(res[1]), "camera": str(cameras[0]) if cameras else None,
            "spp": int(prim.GetAttribute(SPP).Get()), "seed": int(prim.GetAttribute(SEED).Get()),
            "quality": str(prim.GetAttribute(QUALITY).Get())}
