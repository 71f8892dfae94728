"""Rig stage (``facestim rig``): ``<project>/faces/<name>/rig.usdc``, the FACS rig of one face of the
morphable model (issue 8 item 3) -- the generic expression model's whole head fitted to the face,
its Action Units carried onto that identity, and the face's albedo baked into the head's UV map.

**The face** ``name`` is ``faces/<name>/face.usdc`` (a synthesised face, ``facestim face``), or, when
there is no such face, a resampled subject's ``subjects/<name>/resample.usdc``.

**Frame and units**: the rig lies in the frame of its face layer. A subject's resample.usdc and the
faces of a ``--scale paper`` model are in the paper's normalised frame (the fit's frame); the faces
of a ``--scale metric`` model (the default) are at true size, mm, so they are brought into the
fit's frame by the sample face's normalisation scale (fit.usdc ``sampleScale``: normalised = true x
scale), the head is fitted there (:func:`pipeline.model.fit.fitted_head`) and divided by the same
scale again, offsets included. A ``procrustes`` model's faces (unit centroid size) are refused.

**AU offsets** (a per-vertex deformation transfer, :func:`pipeline.model.rig.deformation_gradients`):
the generic AU offsets are taken into the fit's frame by the linear part of the landmark similarity
``generic_to_fit``, then each vertex's offset is mapped by the least-squares linear map of its
one-ring from the similarity-aligned generic neutral to this identity's fitted head (smoothed over
neighbours). A wider mouth stretches the mouth-corner pull of AU12 with it; the sample face gets
its generic offsets back up to the registration's local distortion. The jaw opening (AUs moving
more than half a mouth width, :func:`pipeline.model.rig.large_motion_aus`) is then carried by its
triangles instead (:func:`pipeline.model.rig.transfer_by_triangles`: each triangle of the
identity turns as the generic's does, the per-vertex result as a soft positional prior), so the
lower lip's small triangles rotate with the jaw instead of folding.

**Untangling**: where the fitted head (after the scan conform) pierces itself around the mouth and
nose, the deformation there is re-interpolated from around it before the AUs are transferred
(:func:`pipeline.model.fit.untangled_head`), and so is the pose at weight 1 of each AU that opens
the mouth (:func:`pipeline.model.rig.mouth_opening_aus`: the jaw opening and AU25/26/27) against
the generic's own pose (:func:`pipeline.model.rig.untangled_poses`). The report's
``untangled`` (also the layer's provenance note ``untangled``, JSON) gives, for the neutral head and
each such AU, the piercing pairs before and after and the vertices moved.

**Texture**: each inside vertex of the fit (on the resampled surface) gets the (row, col) of its
barycentric point on the layout's global grid, the others NaN; the face's colours are baked at
``texture_size`` (:func:`pipeline.render.bake.bake_albedo`) with the face's filled points left out
and the eye openings (the model's textureExcludedPoints, or for a subject without a model the
ellipses of :func:`pipeline.model.pca.eye_region_mask` from its lattice) filled from the skin.

**Eyes** (issue 9; ``--no-eyes`` keeps the helpers): the generic model's eyeball helpers (region
``eyes``) are removed from the head and anatomical eyes go in their sockets, concentric with the
fitted helpers, sized by them within anthropometric limits; the lid and socket vertices that would
touch an eyeball anywhere in the gaze range are pushed outward in the neutral head, and the lid
AUs' offsets (AU5, AU7, AU43, AU45) moved outward where their poses still touch
(:mod:`pipeline.model.eye_socket`); the eyes look straight ahead at 1 m
(:func:`pipeline.usd.gaze_layer.author_gaze`). The albedo is baked before, on the full topology (the
helpers' UV islands stay in the map unused); the eye openings were filled from the skin there, so
no scanned eye colour is in the skin texture.

**Identity coefficients**: the face projected into model.usdc (exact for a synthesised face), when
the project has a model; empty otherwise.

**Scan conform** (a scanned subject, default; ``--no-scan-conform`` turns it off): beyond the resampled
region the fitted head is the generic model's shape, extrapolated smoothly (3-5 mm off the true
jaw line and chin of ICT identities, ``benchmarks/bench_ict_expressions.py``). For a subject with a
scan, the head's skin beyond the resampled region is registered to the subject's own scan,
normalised as the normalize stage does (:func:`conform_head`, :mod:`pipeline.model.conform`): only
where the scan has surface (distance, normal and scan-edge rejection), the inside vertices held (no
seam), the unseen parts following smoothly; then the AUs are transferred onto that head. The share
conformed and the residual are in the report (``scan_conform``) and the layer's provenance notes
(``scanConform``). Synthesised faces (averages, caricatures, ...) have no scan and are unchanged.

Provenance: fit.usdc, the face layer, model.usdc (when read), the generic model's content, and for a
conformed subject its normalize.usda and scan.usdc; the rig is skipped when they and the options are
unchanged. Errors: InputError, one line naming the file.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.config import option
from pipeline.errors import InputError
from pipeline.project import FACE_LAYER, FIT_LAYER, MODEL_LAYER, NORMALIZE_LAYER, SCAN_LAYER, Project
from pipeline.provenance import Provenance, file_sha256
from pipeline.render.bake import DEFAULT_SIZE, MIN_SIZE
from pipeline.stages import StageReport, Timer, is_up_to_date

log = logging.getLogger(__name__)

NAME = "rig"


@dataclass(frozen=True)
class Config:
    """How the rig of one face is made."""

    texture_size: int = option(DEFAULT_SIZE, "albedo texture edge in texels (a power of two >= 64)", metavar="N")
    model: str | None = option(None, "the generic expression model fit.usdc was fitted with (default: the CC0 "
                                     "MakeHuman model)", metavar="PATH")
    eyes: bool = option(True, "replace the generic model's eyeball helpers by anatomical eyes looking straight "
                              "ahead at 1 m (issue 9; needs the model's 'eyes' region)")
    scan_conform: bool = option(True, "a scanned subject's head beyond the resampled region is conformed to the "
                                      "subject's own normalised scan (where the scan has surface); "
                                      "--no-scan-conform: the fit's smooth extrapolation, as for synthesised faces")

    def __post_init__(self):
        size = self.texture_size
        if not (isinstance(size, int) and size >= MIN_SIZE and size & (size - 1) == 0):
            raise ValueError(f"texture size must be a power of two >= {MIN_SIZE}, got {size}")


@dataclass(frozen=True)
class RigSource:
    """The face a rig is made from: its layer, the face, whether it is a project face (faces/) and
    the factor that takes its points into the fit's frame."""

    layer: Path
    face: object
    synthesised: bool
    to_fit: float


def face_source(project: Project, name: str) -> tuple[Path, bool]:
    """The face layer for ``name``: (faces/<name>/face.usdc, True), else (subjects/<name>/resample.usdc,
    False); InputError when neither exists."""
    layer = project.face_layer(name)
    if layer.is_file():
        return layer, True
    try:
        subject = project.resample_layer(name)
    except (ValueError, InputError):
        subject = None
    if subject is not None and subject.is_file():
        return subject, False
    known = project.face_names()
    shown = ", ".join(known[:5]) + (", ..." if len(known) > 5 else "") if known else "none yet"
    raise InputError(f"no face {name!r} (no {FACE_LAYER} and no resampled subject of that name; faces: {shown}; "
                     f"make one with `facestim face`)", layer)


def vertex_grid(correspondence, layout) -> np.ndarray:
    """(n_vertices, 2) float64 (row, col) on the layout's global grid of every inside vertex's
    barycentric point; NaN for the other vertices."""
    c = correspondence
    grid = np.full((c.n_vertices, 2), np.nan)
    corners = layout.index_to_global[layout.faces[c.triangles]].astype(np.float64)     # (k, 3, 2)
    grid[c.inside] = np.einsum("kj,kjd->kd", c.barycentric, corners)
    return grid


def rig_eyes(generic, rig, where: Path):
    """The rig's eyeball helpers replaced by anatomical eyes (:func:`pipeline.model.eye_socket.fit_rig_eyes`):
    (the head without helpers, lids conformed; RigEyes; report details: ipd_mm, eye_scale {L, R},
    eye_scale_requested, min_clearance_mm, max_lid_push_mm, eye_poses, eye_seconds). InputError
    naming ``where`` when the generic model has no 'eyes' region or the eyes cannot be placed."""
    import time

    from pipeline.model.eye_socket import EyePlacementError, fit_rig_eyes, socket_spheres

    mask = generic.regions.get("eyes")
    if mask is None or not mask.any():
        raise InputError(f"the generic model {generic.name or generic.source!r} has no 'eyes' region to replace by "
                         "anatomical eyes (give --no-eyes)", where)
    start = time.perf_counter()
    try:
        reference = socket_spheres(generic.vertices, mask)
        radius = 0.5 * (reference["L"].radius + reference["R"].radius)
        head, eyes = fit_rig_eyes(rig, mask, generic.landmark_ids, radius)
    except EyePlacementError as exc:
        raise InputError(exc.problem, where) from None
    details = {"ipd_mm": eyes.interpupillary_mm, "eye_scale": dict(eyes.scale_applied),
               "eye_scale_requested": dict(eyes.scale_requested), "min_clearance_mm": eyes.min_clearance_mm,
               "max_lid_push_mm": eyes.max_lid_push_mm, "max_offset_change_mm": eyes.max_offset_change_mm,
               "corrected_aus": list(eyes.corrected_aus), "eye_poses": eyes.poses,
               "eye_seconds": time.perf_counter() - start}
    log.info("eyes: IPD %.2f mm, scale L %.3f R %.3f (asked %.3f, %.3f), lid clearance >= %.3f mm after neutral "
             "pushes up to %.2f mm and AU offset changes up to %.2f mm over %d poses, %.1f s", details["ipd_mm"],
             eyes.scale_applied["L"], eyes.scale_applied["R"], eyes.scale_requested["L"], eyes.scale_requested["R"],
             eyes.min_clearance_mm, eyes.max_lid_push_mm, eyes.max_offset_change_mm, eyes.poses,
             details["eye_seconds"])
    return head, eyes, details


def conform_head(c, generic, head: np.ndarray, face_points: np.ndarray, normalize_layer: Path, rules=None):
    """The fitted head of a scanned subject with its skin beyond the resampled region conformed to
    the subject's scan (:mod:`pipeline.model.conform`): the scan of ``normalize_layer`` in the
    normalised frame (as the normalize and resample stages read it; a mesh, range grid or cloud:
    :func:`pipeline.geometry.resample.scan_triangles`). Returns (head, details: conformed_share,
    conformed_vertices, candidates, residual_mean_mm, residual_p95_mm, before_mean_mm,
    shift_max_mm, shift_mean_mm, seconds). InputError naming the layer when the scan cannot be read
    or triangulated."""
    import time

    from pipeline.geometry.registration import Surface
    from pipeline.geometry.resample import scan_triangles
    from pipeline.model.conform import ConformRules, beyond, conform_to_scan, outside_skin, scan_surface
    from pipeline.model.fit import grid_border
    from pipeline.usd.normalize_layer import read_normalized_scan

    rules = ConformRules() if rules is None else rules
    start = time.perf_counter()
    record, _ = read_normalized_scan(normalize_layer)
    points = np.asarray(record.scan.points, np.float64)
    low = head[:, :2].min(axis=0) - rules.capture_mm
    high = head[:, :2].max(axis=0) + rules.capture_mm
    try:
        triangles = scan_triangles(record.scan, points, region=(low, high), subject_id=record.subject_id)
    except InputError as exc:
        raise InputError(exc.problem, normalize_layer) from None
    n = len(head)
    excluded = np.zeros(n, bool)
    for region in ("eyes", "mouth_interior"):
        if region in generic.regions:
            excluded |= generic.regions[region]
    resampled = Surface(face_points, c.layout.faces, grid_border(c.layout))
    excluded |= ~beyond(head, resampled, rules.capture_mm)
    free, data = outside_skin(n, c.inside, c.groups, c.shell, excluded)
    result = conform_to_scan(head, c.faces, scan_surface(points, triangles), free, data, rules)
    details = {**result.summary(), "seconds": time.perf_counter() - start}
    log.info("scan conform: %d of %d skin vertices beyond the resampled region conformed to the scan (%.0f%%), "
             "%.2f mm from it before, %.3f mm after (p95 %.3f), largest shift %.2f mm, %.1f s",
             details["conformed_vertices"], details["candidates"], 100 * details["conformed_share"],
             details["before_mean_mm"], details["residual_mean_mm"], details["residual_p95_mm"],
             details["shift_max_mm"], details["seconds"])
    return result.head, details


def run(project: Project, name: str, config: Config = Config(), *, force: bool = False) -> StageReport:
    """Write ``faces/<name>/rig.usdc`` (module docstring); skipped when up to date unless ``force``.
    report.details[<rig path>]: seconds, seam_percent, aus, vertices, texture_size, face layer, and
    with eyes (:func:`rig_eyes`) ipd_mm, eye_scale, min_clearance_mm, max_lid_push_mm, ..."""
    from pipeline.assets.expression import load_expression_model
    from pipeline.model.fit import UNTANGLE_RINGS, fitted_head, untangled_head
    from pipeline.model.pca import eye_region_mask
    from pipeline.model.rig import (RigHead, deformation_gradients, large_motion_aus, mouth_opening_aus,
                                    mouth_triangles, transfer_by_triangles, transfer_offsets, untangled_poses)
    from pipeline.render.bake import bake_albedo, seam_step, to_png
    from pipeline.stages.face import projected_face
    from pipeline.stages.fit import model_digest
    from pipeline.usd.fit_layer import model_sha256, read_fit_info, read_fit_layer
    from pipeline.usd.model_layer import read_model_layer
    from pipeline.usd.resample_layer import read_face_layer

    project = project if isinstance(project, Project) else Project(project)
    report = StageReport(NAME)
    with Timer(report):
        if not project.fit_layer.is_file():
            raise InputError(f"no {FIT_LAYER} (run `facestim fit` first)", project.fit_layer)
        layer, synthesised = face_source(project, name)
        out = project.rig_layer(name)
        model_path = project.model_layer
        has_model = model_path.is_file()
        if synthesised and not has_model:
            raise InputError(f"no {MODEL_LAYER}: a face's frame and scale come from its model "
                             "(run `facestim pca` first)", model_path)
        generic = load_expression_model(config.model)
        inputs = {FIT_LAYER: file_sha256(project.fit_layer), "face": file_sha256(layer), "model": model_digest(generic)}
        if has_model:
            inputs[MODEL_LAYER] = file_sha256(model_path)
        scanned = None   # a subject's normalize.usda: its scan conforms the head beyond the resampled region
        if config.scan_conform and not synthesised:
            scanned = project.normalize_layer(name)
            scan_file = project.scan_layer(name)
            if scanned.is_file() and scan_file.is_file():
                inputs[NORMALIZE_LAYER] = file_sha256(scanned)
                inputs[SCAN_LAYER] = file_sha256(scan_file)
            else:
                log.info("%s: no scan (%s) to conform the head to; the fit's extrapolation is kept", name, scanned)
                scanned = None
        provenance = Provenance(NAME, config, inputs)
        if is_up_to_date(out, provenance, force):
            report.up_to_date.append(str(out))
            return report
        info = read_fit_info(project.fit_layer)
        if info["modelSha256"] and info["modelSha256"] != model_sha256(generic.vertices, generic.faces):
            raise InputError("fit.usdc was fitted with another generic model than this one (give the fit's --model, "
                             "or refit)", project.fit_layer)
        c = read_fit_layer(project.fit_layer)
        model = read_model_layer(model_path) if has_model else None
        face = read_face_layer(layer)
        if face.layout != c.layout:
            raise InputError(f"face layout ({face.layout.n_points} points) differs from the fit's "
                             f"({c.layout.n_points} points)", layer)

        # the face in the fit's frame
        to_fit = 1.0
        if synthesised and model.scale == "procrustes":
            raise InputError("a procrustes model's faces have no size in mm to rig (build a --scale metric or "
                             "paper model)", layer)
        if synthesised and model.scale == "metric":
            to_fit = float(info["sampleScale"] or 1.0)
        head_fit = fitted_head(c, face.points * to_fit)
        conform_details = {}
        if scanned is not None:
            head_fit, conform_details = conform_head(c, generic, head_fit, face.points * to_fit, scanned)
            recorded = {k: v for k, v in conform_details.items() if k != "seconds"}   # the layer's bytes: no timing
            provenance = dataclasses.replace(provenance, notes={**provenance.notes, "scanConform": json.dumps(recorded)})
        tangle = untangled_head(c, generic, head_fit)   # where the head pierces itself at the mouth and nose
        head_fit = tangle.vertices
        generic_fit = (generic.vertices.astype(np.float64) @ c.generic_to_fit[:3, :3].T) + c.generic_to_fit[:3, 3]
        gradients = deformation_gradients(generic_fit, head_fit, generic.faces)
        linear = c.generic_to_fit[:3, :3]
        aus = transfer_offsets(generic.aus, gradients, linear)
        large = large_motion_aus(generic)   # the jaw opening: its triangles' rotation, not mapped offsets
        opening = mouth_opening_aus(generic)   # their poses at weight 1 must not pierce either
        mapped = {k: generic.aus[k].astype(np.float64) @ linear.T for k in {*large, *opening}}
        if large:
            aus.update(transfer_by_triangles(generic_fit, head_fit, generic.faces, {k: mapped[k] for k in large},
                                             {k: aus[k] for k in large}))
        opened, pose_tangles = untangled_poses(generic_fit, head_fit, generic.faces,
                                               mouth_triangles(head_fit, generic.faces, generic),
                                               {k: mapped[k] for k in opening}, {k: aus[k] for k in opening},
                                               c.groups < 0, UNTANGLE_RINGS)
        aus.update(opened)
        untangle_details = {}
        if tangle.pairs_before or pose_tangles:
            untangle_details = {"neutral": [tangle.pairs_before, tangle.pairs_after, int(tangle.moved.sum())],
                                **{k: list(v) for k, v in pose_tangles.items()}}
            provenance = dataclasses.replace(provenance, notes={**provenance.notes,
                                                                "untangled": json.dumps(untangle_details)})
        head = head_fit / to_fit
        aus = {k: (v / np.float32(to_fit)).astype(np.float32) for k, v in aus.items()}

        # identity coefficients
        shape = texture = np.zeros(0, np.float32)
        if model is not None and model.layout == face.layout:
            try:
                _, projection = projected_face(model, layer)
                shape, texture = projection.coefficients.shape, projection.coefficients.texture
            except InputError as exc:
                log.info("%s: no identity coefficients (%s)", name, exc)

        # texture
        if model is not None and model.layout == face.layout:
            eyes = model.texture_excluded
        else:
            eyes = eye_region_mask(face.points, face.lattice_names, face.lattice_points)
        try:
            baked = bake_albedo(generic.uv, generic.uv_faces, generic.faces, vertex_grid(c, face.layout),
                                face.colors, inside_mask=~np.asarray(face.filled, bool), eye_mask=eyes,
                                size=config.texture_size, layout=face.layout)
        except ValueError as exc:
            raise InputError(str(exc), layer) from None
        png = to_png(baked)
        rig = RigHead.from_expression_model(generic, vertices=head, aus=aus,
                                            shape_coefficients=np.asarray(shape, np.float32),
                                            texture_coefficients=np.asarray(texture, np.float32))
        eyes, eye_details = None, {}
        if config.eyes:
            rig, eyes, eye_details = rig_eyes(generic, rig, layer)
        from pipeline.usd.rig_layer import write_rig_layer

        project.remove_stale_temps()
        write_rig_layer(out, rig, png, provenance=provenance, eyes=eyes)
        report.written.append(str(out))
        report.details[str(out)] = {"face": str(layer), "synthesised": synthesised, "aus": len(aus),
                                    "vertices": rig.n_vertices, "texture_size": config.texture_size,
                                    "seam_percent": 100 * seam_step(baked), "to_fit": to_fit, **eye_details}
        if conform_details:
            report.details[str(out)]["scan_conform"] = conform_details
        if untangle_details:
            report.details[str(out)]["untangled"] = untangle_details
    report.details[str(out)]["seconds"] = report.seconds
    return report
