"""The rig's eyes in USD (issue 9 items 4-8): the eye prims and their meshes and materials, gaze
authored as time-sampled xform ops with ``FaceStimGazeAPI``, lids that follow gaze written into
the SkelAnimation, and the read-back of eye poses.

Layout (inside a rig, :mod:`pipeline.usd.rig_layer`; prim names are stable)::

    /Rig/Eyes                  Xform, no ops; FaceStimEyesAPI (IPD, clearance, vergence, lid weights)
    /Rig/Eyes/Eye_L, Eye_R     Xform: xformOp:translate (the rotation centre, head frame, mm,
                               constant), xformOp:orient (quatf, time-sampled; identity = the
                               optical axis along the head's +Z); FaceStimEyeAPI (anatomy) and
                               FaceStimGazeAPI (target, angles). Local frame: origin the rotation
                               centre, +Z the optical axis (pipeline.model.eye).
    /Rig/Eyes/Eye_L/Sclera     Mesh, primvars:st, primvars:limbus (the limbus blend weight)
    /Rig/Eyes/Eye_L/Iris       Mesh, primvars:st -> the iris texture
    /Rig/Eyes/Eye_L/Pupil      Mesh (dark disc behind the iris)
    /Rig/Eyes/Eye_L/Cornea     Mesh (closed: cap + cylinder + back face; iris and pupil inside)
    /Rig/Looks/Sclera          UsdPreviewSurface: white-ish diffuse, roughness 0.25 (slightly glossy)
    /Rig/Looks/Iris_L, Iris_R  UsdPreviewSurface, diffuseColor <- UsdUVTexture
                               @./textures/<layer stem>_iris_L.png@ (sRGB, written beside the layer)
    /Rig/Looks/Pupil           UsdPreviewSurface, near-black diffuse, roughness 0.5
    /Rig/Looks/Cornea          (both eyes) UsdPreviewSurface: opacity 0, ior = the anatomy's (1.376),
                               roughness 0, useSpecularWorkflow 0 (a clear dielectric)

**Frames.** The *head frame* is the local frame of the Eyes prim (= the rig's frame: /Rig/Eyes
has no ops); *stage space* is world space of the composed stage. Head-space inputs (targets,
angles) are turned into stage space with the Eyes prim's local-to-world transform at each time
code (``UsdGeom.XformCache``), so a rig referenced under a posed head still looks at the point
asked for; ``faceStim:gaze:target`` always holds the stage-space point.

**Angles** (``--angles az,el,dist``): :func:`pipeline.model.gaze.target_from_angles` from the
*cyclopean point* (midway between the rotation centres), head frame: azimuth positive toward the
subject's left (+X), elevation positive up, distance in mm. "Straight ahead at 1 m" is
``angles=(0, 0, 1000)``: the target ``cyclopean + (0, 0, 1000)`` (:data:`STRAIGHT_AHEAD`).

**Lids** (issue 9 items 5-6). The gaze's lid weights (:func:`pipeline.model.gaze.lid_weights`,
AU05_L ... AU64_R by default) are combined with the SkelAnimation's own weights by
:func:`pipeline.model.gaze.combine_lids` (blinks on top) on the union of the animation's time codes
and the gaze's, so AU curves and gaze share one timeline. The change this makes per time code
(for every token it changes) is recorded in ``faceStim:eyes:lidTokens`` / ``lidWeights``; a later
:func:`author_gaze` subtracts it first, so authoring gaze twice does not add lids twice.

Errors: InputError (one line naming the file, or the stage's root layer) for a stage without
exactly one set of eyes, a missing camera, targets behind the eyes (GazeError from the maths),
a rig whose animation lacks the lid tokens is not an error (lids are left alone, logged).
"""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel

from pipeline.errors import InputError
from pipeline.usd import convert
from pipeline.usd.layers import open_stage, save_stage, set_uniform
from pipeline.usd.plugin import EYE_API, EYES_API, GAZE_API
from pipeline.usd.rig_layer import connect_texture, preview_material

log = logging.getLogger(__name__)

SIDES = ("L", "R")
EYES = "Eyes"
EYE_PRIMS = {"L": "Eye_L", "R": "Eye_R"}
PART_PRIMS = {"sclera": "Sclera", "iris": "Iris", "pupil": "Pupil", "cornea": "Cornea"}
#: "Straight ahead at 1 m" (the demo rigs' gaze): angles (az, el, distance mm) from the cyclopean point.
STRAIGHT_AHEAD = (0.0, 0.0, 1000.0)

SCLERA_COLOUR = (0.80, 0.77, 0.72)   # linear; a slightly warm white (sclera is not paper white)
SCLERA_ROUGHNESS = 0.25
PUPIL_COLOUR = (0.005, 0.005, 0.005)
CORNEA_ROUGHNESS = 0.0

_EYES_NS = "faceStim:eyes:"
IPD = _EYES_NS + "interpupillaryDistance"
MIN_CLEARANCE = _EYES_NS + "minClearance"
MAX_LID_PUSH = _EYES_NS + "maxLidPush"
VERGENCE = _EYES_NS + "vergence"
LID_TOKENS = _EYES_NS + "lidTokens"
LID_WEIGHTS = _EYES_NS + "lidWeights"
_EYE_NS = "faceStim:eye:"
_GAZE_NS = "faceStim:gaze:"
TARGET = _GAZE_NS + "target"
AZIMUTH = _GAZE_NS + "azimuth"
ELEVATION = _GAZE_NS + "elevation"
TORSION = _GAZE_NS + "torsion"
CLAMPED = _GAZE_NS + "clamped"
KAPPA = _GAZE_NS + "kappa"
LISTING = _GAZE_NS + "listing"


class GazeLayerError(InputError):
    """A stage, camera or gaze request that cannot be authored (one line naming the file)."""


def iris_texture_path(layer_path: str | os.PathLike, side: str) -> Path:
    """Where the rig writer puts the iris texture of eye ``side``: ``<folder>/textures/<stem>_iris_<side>.png``."""
    layer_path = Path(layer_path)
    return layer_path.parent / "textures" / f"{layer_path.stem}_iris_{side}.png"


# --------------------------------------------------------------------------- defining the eyes


def _eye_mesh(stage: Usd.Stage, path: Sdf.Path, mesh) -> UsdGeom.Mesh:
    from pipeline.usd.expression_layer import define_mesh

    faces = np.asarray(mesh.faces, np.int64)
    prim = define_mesh(stage, path, np.asarray(mesh.vertices, np.float32), faces,
                       None if mesh.uv is None else np.asarray(mesh.uv, np.float32),
                       None if mesh.uv is None else faces, vertex_st_when_seamless=True)
    prim.CreateNormalsAttr(convert.vec3f_array(mesh.normals))
    prim.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    if mesh.limbus is not None:
        UsdGeom.PrimvarsAPI(prim).CreatePrimvar("limbus", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex).Set(
            convert.float_array(mesh.limbus))
    return prim


def define_eyes(stage: Usd.Stage, root: Sdf.Path, looks: Sdf.Path, eyes, iris_assets: Mapping[str, str],
                segments: int = 64) -> UsdGeom.Xform:
    """Define ``<root>/Eyes`` with both eyes (layout: module docstring) in primary position.

    eyes : :class:`pipeline.model.eye_socket.RigEyes`; iris_assets : side -> the iris PNG's asset
    path relative to the layer (``./textures/rig_iris_L.png``); looks : the materials' parent."""
    from pipeline.model.eye import eye_meshes

    t = Sdf.ValueTypeNames
    group = UsdGeom.Xform.Define(stage, root.AppendChild(EYES))
    gp = group.GetPrim()
    gp.ApplyAPI(EYES_API)
    set_uniform(gp, IPD, t.Double, float(eyes.interpupillary_mm))
    set_uniform(gp, MIN_CLEARANCE, t.Double, float(eyes.min_clearance_mm))
    set_uniform(gp, MAX_LID_PUSH, t.Double, float(eyes.max_lid_push_mm))
    set_uniform(gp, _EYES_NS + "maxOffsetChange", t.Double, float(eyes.max_offset_change_mm))
    set_uniform(gp, _EYES_NS + "correctedActionUnits", t.TokenArray, convert.token_array(eyes.corrected_aus))

    sclera, _ = preview_material(stage, looks.AppendChild("Sclera"), {
        "diffuseColor": (t.Color3f, Gf.Vec3f(*SCLERA_COLOUR)), "roughness": (t.Float, SCLERA_ROUGHNESS)})
    pupil, _ = preview_material(stage, looks.AppendChild("Pupil"), {
        "diffuseColor": (t.Color3f, Gf.Vec3f(*PUPIL_COLOUR)), "roughness": (t.Float, 0.5)})
    iors = {float(eyes.anatomy[s].cornea_ior) for s in SIDES}
    if len(iors) != 1:
        raise GazeLayerError(f"the two corneas have different refractive indices {sorted(iors)} (one Cornea material)")
    cornea, _ = preview_material(stage, looks.AppendChild("Cornea"), {
        "opacity": (t.Float, 0.0), "ior": (t.Float, iors.pop()), "roughness": (t.Float, CORNEA_ROUGHNESS),
        "useSpecularWorkflow": (t.Int, 0), "diffuseColor": (t.Color3f, Gf.Vec3f(0.0, 0.0, 0.0))})
    for side in SIDES:
        anatomy = eyes.anatomy[side]
        eye = UsdGeom.Xform.Define(stage, group.GetPath().AppendChild(EYE_PRIMS[side]))
        eye.AddTranslateOp().Set(Gf.Vec3d(*map(float, eyes.centres[side])))
        eye.AddOrientOp().Set(Gf.Quatf(1.0))
        prim = eye.GetPrim()
        prim.ApplyAPI(EYE_API)
        prim.ApplyAPI(GAZE_API)
        set_uniform(prim, _EYE_NS + "side", t.Token, side)
        for name, value in (("scleraDiameter", anatomy.sclera_diameter_mm), ("corneaRadius", anatomy.cornea_radius_mm),
                            ("corneaIor", anatomy.cornea_ior), ("irisDiameter", anatomy.iris_diameter_mm),
                            ("pupilDiameter", anatomy.pupil_diameter_mm),
                            ("apexToRotationCentre", anatomy.apex_to_rotation_centre_mm),
                            ("scale", eyes.scale_applied[side]), ("scaleRequested", eyes.scale_requested[side])):
            set_uniform(prim, _EYE_NS + name, t.Double, float(value))
        iris_path = looks.AppendChild(f"Iris_{side}")
        iris, surface = preview_material(stage, iris_path, {"roughness": (t.Float, 0.4)})
        connect_texture(stage, surface, iris_path.AppendChild("Texture"), iris_path.AppendChild("StReader"),
                        iris_assets[side])
        meshes = eye_meshes(anatomy, segments)
        for part, name in PART_PRIMS.items():
            mesh = _eye_mesh(stage, eye.GetPath().AppendChild(name), meshes[part])
            material = {"sclera": sclera, "iris": iris, "pupil": pupil, "cornea": cornea}[part]
            UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    return group


# --------------------------------------------------------------------------- finding the eyes


@dataclass(frozen=True)
class EyePrims:
    """The eyes of one rig in a composed stage: group (the Eyes prim), eyes side -> Eye prim,
    animation the rig's SkelAnimation prim (or None), centres side -> (3,) mm head frame."""

    group: Usd.Prim
    eyes: dict[str, Usd.Prim]
    animation: Usd.Prim | None
    centres: dict[str, np.ndarray]


def _where(stage: Usd.Stage) -> Path:
    return Path(stage.GetRootLayer().realPath or stage.GetRootLayer().identifier)


def find_eyes(stage: Usd.Stage, rig: str | Sdf.Path | None = None) -> EyePrims:
    """The prims of the one set of eyes under ``rig`` (a prim path; default: the whole stage).
    GazeLayerError when there is none or more than one (name the rig then)."""
    where = _where(stage)
    start = stage.GetPrimAtPath(Sdf.Path(str(rig))) if rig is not None else stage.GetPseudoRoot()
    if not start:
        raise GazeLayerError(f"no prim {rig} in the stage", where)
    groups = [p for p in Usd.PrimRange(start) if p.HasAPI(EYES_API)]
    if len(groups) != 1:
        hint = "" if not groups else f" ({', '.join(str(g.GetPath()) for g in groups[:4])}); name one with rig="
        raise GazeLayerError(f"{len(groups)} sets of eyes ({EYES_API}) under {start.GetPath()}{hint}"
                             + ("" if groups else " (a rig without eyes: rewrite it with `facestim rig`)"), where)
    group = groups[0]
    eyes, centres = {}, {}
    for side in SIDES:
        prim = group.GetChild(EYE_PRIMS[side])
        if not prim or not prim.HasAPI(GAZE_API):
            raise GazeLayerError(f"{group.GetPath()} has no {EYE_PRIMS[side]} with {GAZE_API}", where)
        eyes[side] = prim
        translate = prim.GetAttribute("xformOp:translate").Get()
        if translate is None:
            raise GazeLayerError(f"{prim.GetPath()} has no xformOp:translate (its rotation centre)", where)
        centres[side] = np.array(translate, np.float64)
    parent = group.GetParent()
    animations = [p for p in Usd.PrimRange(parent) if p.IsA(UsdSkel.Animation)]
    return EyePrims(group, eyes, animations[0] if len(animations) == 1 else None, centres)


def _matrix(cache: UsdGeom.XformCache, prim: Usd.Prim) -> np.ndarray:
    """(4, 4) float64 local-to-world, row-vector convention (p_world = [p, 1] @ M)."""
    return np.array(cache.GetLocalToWorldTransform(prim), np.float64)


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.append(p, 1.0) @ m[:, :3] if p.ndim == 1 else np.c_[p, np.ones(len(p))] @ m[:, :3]


def _time(t) -> Usd.TimeCode:
    return t if isinstance(t, Usd.TimeCode) else Usd.TimeCode(float(t))


# --------------------------------------------------------------------------- authoring


@dataclass(frozen=True, eq=False)
class GazeAuthored:
    """What :func:`author_gaze` wrote: times (k,) float64 time codes; targets (k, 3) stage space;
    azimuth_deg / elevation_deg / torsion_deg side -> (k,); vergence_deg (k,); clamped (k,) bool;
    lid_tokens the tokens whose animation weights it changed; path the file saved (or None)."""

    times: np.ndarray
    targets: np.ndarray
    azimuth_deg: dict[str, np.ndarray]
    elevation_deg: dict[str, np.ndarray]
    torsion_deg: dict[str, np.ndarray]
    vergence_deg: np.ndarray
    clamped: np.ndarray
    lid_tokens: tuple[str, ...]
    path: Path | None


def _camera_position(stage: Usd.Stage, camera: str | Sdf.Path | None, time: Usd.TimeCode) -> np.ndarray:
    where = _where(stage)
    if camera is None:
        cams = [p for p in stage.Traverse() if p.IsA(UsdGeom.Camera)]
        if not cams:
            raise GazeLayerError("no camera in the stage to look at (give the target or --camera-prim PATH)", where)
        prim = cams[0]
    else:
        prim = stage.GetPrimAtPath(Sdf.Path(str(camera)))
        if not prim or not prim.IsA(UsdGeom.Camera):
            raise GazeLayerError(f"no camera prim {camera} in the stage", where)
    return _apply(_matrix(UsdGeom.XformCache(time), prim), np.zeros(3))


def _torsion(quaternion: np.ndarray, side: str, rules) -> float:
    """Twist (deg) about the head's +Z of the rotation from the primary position: q K^-1."""
    from pipeline.model.gaze import primary_orientation, quat_multiply

    k = primary_orientation(side, rules)
    q = quat_multiply(quaternion, np.array([k[0], -k[1], -k[2], -k[3]]))
    return float(np.degrees(2.0 * np.arctan2(q[3], q[0])))


def _clear(attr: Usd.Attribute) -> None:
    if attr and attr.HasAuthoredValue():
        attr.Clear()


def author_gaze(stage_or_path: Usd.Stage | str | os.PathLike, *, target: Sequence[float] | None = None,
                angles: Sequence[float] | None = None, camera: bool | str | Sdf.Path | None = None,
                fixations: Sequence[tuple[float, Sequence[float]]] | None = None, fps=None,
                times: Sequence[float] | None = None, space: str = "head", rules=None,
                rig: str | Sdf.Path | None = None, save: bool = True) -> GazeAuthored:
    """Aim both eyes of a rig and write it as time samples (module docstring), replacing any gaze
    authored before in the stage's current edit target.

    stage_or_path : a composed ``Usd.Stage`` (authored in its edit target, e.g. a variant's edit
        context; not saved) or a USD file (opened, authored in its root layer and saved atomically,
        validated, unless ``save`` is False)
    Exactly one of:
      target : (3,) mm, a point in ``space`` ('head': the rig's head frame; 'stage': world)
      angles : (az, el) or (az, el, distance): degrees from the cyclopean point, head frame,
          distance mm (default 1000)
      camera : True (the stage's first Camera) or a camera prim path: its position at each time
      fixations : [(time_s, (3,) target in ``space``)] with ``fps``: a fixation sequence with
          main-sequence saccades (:func:`pipeline.model.gaze.fixation_sequence`); frame k is time
          code ``times[0] + k * timeCodesPerSecond / fps`` (``times`` default [0]); targets in
          'stage' space are taken into the head frame at the first time code
    times : the time codes to write (default: [the stage's start time code]; the gaze holds before
        the first and after the last sample, as USD holds samples)
    rules : :class:`pipeline.model.gaze.GazeRules` (kappa, Listing, limits, lid coupling, clamp)
    rig : the rig's prim path when the stage holds several (default: the one set of eyes)

    Gaze variants (the stimulus layer): select the variant, then author inside its edit context::

        variants.SetVariantSelection("down")
        with variants.GetVariantEditContext():
            author_gaze(stage, angles=(0, -25, 600), times=[0])

    (the lids are combined with the *composed* animation weights, so the selection must be the
    variant being authored).

    Returns :class:`GazeAuthored`. GazeLayerError / GazeError (InputError, one line naming the
    file) for a bad request: no eyes, no camera, two kinds of target, a target behind the eyes.
    Nothing is written on error (a path is saved only after everything was computed).
    """
    from pipeline.model.gaze import (
        DEFAULT_RULES,
        GazeError,
        combine_lids,
        fixation_sequence,
        gaze,
        target_from_angles,
    )

    rules = DEFAULT_RULES if rules is None else rules
    path = None
    if isinstance(stage_or_path, Usd.Stage):
        stage = stage_or_path
    else:
        path = Path(stage_or_path)
        if not path.is_file():
            raise GazeLayerError("no such rig or stage file", path)
        stage = open_stage(path)
    where = path or _where(stage)
    given = [name for name, v in (("target", target), ("angles", angles), ("camera", camera),
                                  ("fixations", fixations)) if v is not None and v is not False]
    if len(given) != 1:
        raise GazeLayerError(f"give exactly one of target, angles, camera, fixations (got {', '.join(given) or 'none'})",
                             where)
    if space not in ("head", "stage"):
        raise GazeLayerError(f"space {space!r} must be 'head' or 'stage'", where)
    found = find_eyes(stage, rig)
    centres = found.centres
    codes = [float(stage.GetStartTimeCode())] if times is None else [float(t) for t in times]
    if not codes or any(not np.isfinite(t) for t in codes) or len(set(codes)) != len(codes):
        raise GazeLayerError(f"time codes {codes!r} must be finite, distinct and at least one", where)

    try:
        # per time code: the head-to-world matrix and the head-frame target
        sequence = None
        if fixations is not None:
            if fps is None:
                raise GazeLayerError("a fixation sequence needs fps (frames per second)", where)
            m0 = _matrix(UsdGeom.XformCache(_time(codes[0])), found.group)
            inv0 = np.linalg.inv(m0)
            fix = [(t, _apply(inv0, np.asarray(p, np.float64)) if space == "stage" else p) for t, p in fixations]
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                sequence = fixation_sequence(fix, fps, rules, centres)
            for w in caught:
                log.warning("%s: %s", where, w.message)
            step = float(stage.GetTimeCodesPerSecond()) / float(sequence.fps)
            codes = [codes[0] + k * step for k in range(len(sequence.times))]
        k = len(codes)
        heads = [_matrix(UsdGeom.XformCache(_time(t)), found.group) for t in codes]
        rows = {s: {"q": np.zeros((k, 4)), "az": np.zeros(k), "el": np.zeros(k), "tor": np.zeros(k)} for s in SIDES}
        clamped = np.zeros(k, bool)
        vergence = np.zeros(k)
        targets = np.zeros((k, 3))
        lids_per_time = []
        for i, t in enumerate(codes):
            m = heads[i]
            if sequence is not None:
                head_target = sequence.targets[i]
                for s in SIDES:
                    rows[s]["q"][i] = sequence.quaternions[s][i]
                    rows[s]["az"][i] = sequence.azimuth_deg[s][i]
                    rows[s]["el"][i] = sequence.elevation_deg[s][i]
                    rows[s]["tor"][i] = _torsion(sequence.quaternions[s][i], s, rules)
                vergence[i] = sequence.vergence_deg[i]
                lids_per_time.append(dict(zip(sequence.tokens, sequence.lid_weights[i])))
                targets[i] = _apply(m, head_target)
                continue
            if target is not None:
                p = np.asarray(target, np.float64)
                if p.shape != (3,) or not np.isfinite(p).all():
                    raise GazeLayerError(f"gaze target {target!r} is not three finite numbers (x, y, z mm)", where)
                head_target = p if space == "head" else _apply(np.linalg.inv(m), p)
            elif angles is not None:
                a = [float(x) for x in angles]
                if len(a) not in (2, 3):
                    raise GazeLayerError(f"gaze angles {angles!r} must be az,el or az,el,distance", where)
                head_target = target_from_angles(a[0], a[1], a[2] if len(a) == 3 else STRAIGHT_AHEAD[2], centres)
            else:
                world = _camera_position(stage, None if camera is True else camera, _time(t))
                head_target = _apply(np.linalg.inv(m), world)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                g = gaze(centres, head_target, rules)
            for w in caught:
                log.warning("%s: time code %g: %s", where, t, w.message)
            for s in SIDES:
                r = g.rotations[s]
                rows[s]["q"][i], rows[s]["az"][i], rows[s]["el"][i] = r.quaternion, r.azimuth_deg, r.elevation_deg
                rows[s]["tor"][i] = r.torsion_deg
                clamped[i] |= r.clamped
            vergence[i] = g.vergence_deg
            lids_per_time.append(dict(g.lid_weights))
            targets[i] = _apply(m, g.target)
    except GazeError as exc:
        raise GazeError(exc.problem, where) from None

    # ---- author the eyes
    t_ = Sdf.ValueTypeNames
    for s in SIDES:
        prim = found.eyes[s]
        orient = prim.GetAttribute("xformOp:orient")
        if not orient:
            raise GazeLayerError(f"{prim.GetPath()} has no xformOp:orient", where)
        attrs = {name: prim.CreateAttribute(name, kind) for name, kind in
                 ((TARGET, t_.Point3f), (AZIMUTH, t_.Double), (ELEVATION, t_.Double), (TORSION, t_.Double),
                  (CLAMPED, t_.Bool))}
        for a in (orient, *attrs.values()):
            _clear(a)
        set_uniform(prim, KAPPA, t_.Double, float(rules.kappa_deg))
        set_uniform(prim, LISTING, t_.Bool, bool(rules.listing))
        for i, t in enumerate(codes):
            tc = Usd.TimeCode(t)
            w, x, y, z = rows[s]["q"][i]
            orient.Set(Gf.Quatf(float(w), float(x), float(y), float(z)), tc)
            attrs[TARGET].Set(Gf.Vec3f(*map(float, targets[i])), tc)
            attrs[AZIMUTH].Set(float(rows[s]["az"][i]), tc)
            attrs[ELEVATION].Set(float(rows[s]["el"][i]), tc)
            attrs[TORSION].Set(float(rows[s]["tor"][i]), tc)
            attrs[CLAMPED].Set(bool(clamped[i]), tc)
    verg = found.group.CreateAttribute(VERGENCE, t_.Double)
    _clear(verg)
    for i, t in enumerate(codes):
        verg.Set(float(vergence[i]), Usd.TimeCode(t))
    lid_tokens = _author_lids(found, codes, lids_per_time, combine_lids, where)

    if stage.GetEditTarget().GetLayer() == stage.GetRootLayer():
        root = stage.GetRootLayer()
        start = min(codes[0], stage.GetStartTimeCode()) if root.HasStartTimeCode() else codes[0]
        end = max(codes[-1], stage.GetEndTimeCode()) if root.HasEndTimeCode() else codes[-1]
        stage.SetStartTimeCode(start)
        stage.SetEndTimeCode(end)
    if path is not None and save:
        save_stage(stage, path, validate=True)
    return GazeAuthored(np.array(codes), targets, {s: rows[s]["az"] for s in SIDES}, {s: rows[s]["el"] for s in SIDES},
                        {s: rows[s]["tor"] for s in SIDES}, vergence, clamped, lid_tokens,
                        path if (path is not None and save) else None)


def _author_lids(found: EyePrims, codes: list[float], lids_per_time: list[dict], combine_lids, where) -> tuple[str, ...]:
    """Combine the gaze's lid weights with the SkelAnimation's on one timeline (module docstring);
    returns the tokens whose weights changed."""
    t_ = Sdf.ValueTypeNames
    group = found.group
    tokens_attr = group.CreateAttribute(LID_TOKENS, t_.TokenArray, variability=Sdf.VariabilityUniform)
    weights_attr = group.CreateAttribute(LID_WEIGHTS, t_.FloatArray)
    if found.animation is None:
        log.warning("%s: no SkelAnimation beside %s; the lids do not follow the gaze", where, group.GetPath())
        return ()
    anim = UsdSkel.Animation(found.animation)
    names = [str(t) for t in (anim.GetBlendShapesAttr().Get() or [])]
    column = {t: j for j, t in enumerate(names)}
    gaze_tokens = sorted({t for lids in lids_per_time for t in lids})
    missing = [t for t in gaze_tokens if t not in column]
    if missing:
        log.warning("%s: the animation has no %s; lids follow the gaze only with the tokens it has", where,
                    ", ".join(missing))
    attr = anim.GetBlendShapeWeightsAttr()
    # the previous gaze's change, to take off first
    old_tokens = [str(t) for t in (tokens_attr.Get() or [])]
    old_times = weights_attr.GetTimeSamples()
    anim_times = [float(t) for t in attr.GetTimeSamples()]
    union = sorted(set(anim_times) | set(codes) | {float(t) for t in old_times})

    def old_delta(t: float) -> np.ndarray:
        d = np.zeros(len(names))
        if old_tokens and old_times:
            value = np.asarray(weights_attr.Get(Usd.TimeCode(t)) or [], np.float64)
            for tok, w in zip(old_tokens, value):
                if tok in column:
                    d[column[tok]] = w
        return d

    base = {}
    for t in union:
        value = attr.Get(Usd.TimeCode(t))
        w = np.zeros(len(names)) if value is None else np.asarray(value, np.float64)
        if w.shape != (len(names),):
            raise GazeLayerError(f"{anim.GetPath()} has {w.size} blendShapeWeights at time code {t:g} for "
                                 f"{len(names)} blendShapes", where)
        base[t] = np.clip(w - old_delta(t), 0.0, 1.0)
    # gaze lid weights on every time code of the union (linear between gaze samples, held outside)
    gaze_codes = np.asarray(codes)
    have = [t for t in gaze_tokens if t in column]
    series = {t: np.array([lids.get(t, 0.0) for lids in lids_per_time]) for t in have}
    new, delta = {}, {}
    for t in union:
        lids = {tok: float(np.interp(t, gaze_codes, series[tok])) for tok in have}
        expr = {names[j]: base[t][j] for j in np.flatnonzero(base[t])}
        combined = combine_lids(lids, expr)
        w = np.zeros(len(names))
        for tok, x in combined.items():
            if tok in column:
                w[column[tok]] = x
        new[t] = w
        delta[t] = w - base[t]
    changed = [names[j] for j in range(len(names)) if any(abs(delta[t][j]) > 0 for t in union)]
    _clear(attr)
    for t in union:
        attr.Set(convert.float_array(new[t]), Usd.TimeCode(t))
    _clear(weights_attr)
    tokens_attr.Set(convert.token_array(changed))
    idx = [column[c] for c in changed]
    for t in union:
        weights_attr.Set(convert.float_array(delta[t][idx]), Usd.TimeCode(t))
    return tuple(changed)


# --------------------------------------------------------------------------- reading


@dataclass(frozen=True, eq=False)
class EyePose:
    """One eye at one time code: centre (3,) mm and world (4, 4) its local-to-world matrix
    (row-vector convention, stage space); quaternion (4,) w, x, y, z the authored orient (eye-local
    -> head frame); optical_axis, visual_axis (3,) unit stage-space directions; target (3,) the
    authored faceStim:gaze:target (stage space) or None; azimuth_deg, elevation_deg, torsion_deg,
    kappa_deg as authored."""

    centre: np.ndarray
    world: np.ndarray
    quaternion: np.ndarray
    optical_axis: np.ndarray
    visual_axis: np.ndarray
    target: np.ndarray | None
    azimuth_deg: float
    elevation_deg: float
    torsion_deg: float
    kappa_deg: float


def read_gaze(stage_or_path: Usd.Stage | str | os.PathLike, time: float | Usd.TimeCode | None = None,
              rig: str | Sdf.Path | None = None) -> dict[str, EyePose]:
    """Both eyes' poses at time code ``time`` (default: the earliest; side -> :class:`EyePose`)
    from the composed stage, world transforms by ``UsdGeom.XformCache``."""
    from pipeline.model.gaze import GazeRules, visual_axis

    stage = stage_or_path if isinstance(stage_or_path, Usd.Stage) else open_stage(stage_or_path)
    found = find_eyes(stage, rig)
    tc = Usd.TimeCode.EarliestTime() if time is None else _time(time)
    cache = UsdGeom.XformCache(tc)
    out = {}
    for s, prim in found.eyes.items():
        m = _matrix(cache, prim)
        q = prim.GetAttribute("xformOp:orient").Get(tc)
        quat = np.array([q.GetReal(), *q.GetImaginary()], np.float64)
        kappa = prim.GetAttribute(KAPPA).Get()
        kappa = 0.0 if kappa is None else float(kappa)
        local_visual = visual_axis(s, GazeRules(kappa_deg=kappa))
        opt = np.array([0.0, 0.0, 1.0]) @ m[:3, :3]
        vis = local_visual @ m[:3, :3]
        target = prim.GetAttribute(TARGET).Get(tc)
        values = [prim.GetAttribute(name).Get(tc) for name in (AZIMUTH, ELEVATION, TORSION)]
        az, el, tor = (float("nan") if v is None else float(v) for v in values)
        out[s] = EyePose(_apply(m, np.zeros(3)), m, quat, opt / np.linalg.norm(opt), vis / np.linalg.norm(vis),
                         None if target is None or not prim.GetAttribute(TARGET).HasAuthoredValue()
                         else np.array(target, np.float64), az, el, tor, kappa)
    return out
