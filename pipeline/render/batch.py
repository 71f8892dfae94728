"""Render a design: every image an independent task, run by a local process pool or Dask, written
to ``<project>/renders/<design>/`` with ``manifest.csv`` and a contact sheet.

Steps of :func:`render_design` (the design: :mod:`pipeline.render.design`):

1. **Plan** (:func:`plan`): read the rigs, compose the stimulus stage in memory (every bad input
   -- unknown identity, an AU the rigs lack, a gaze factor on rigs without eyes -- is an
   InputError here, before anything is written), and give each
   row its seed, recipe and recipe hash.
2. Write ``stimuli/<design>/stimulus.usda`` (validated, atomic).
3. **Render** the rows whose files are missing or whose recipe hash differs from the manifest's
   (all with ``force``): each task (:func:`render_task`) opens the stimulus stage, selects the
   row's variants in the session layer and renders with the row's own seed
   (:func:`image_seed`), so an image is the same whichever executor, worker or order renders it.
   A worker keeps its stage and its :class:`~pipeline.render.bridge.StageRenderer` between tasks
   (the scene is updated, not rebuilt, between expressions of one identity). Tasks return the
   pixels; this process writes the files (atomically), so workers need to read the project but
   never write to it.
   With ``render.labels`` a label image per image (:func:`label_image` of the bridge's masks:
   skin, sclera, iris and pupil of each eye, :data:`LABELS`; seen through the cornea without its
   refraction).
4. Write ``manifest.csv`` (:data:`MANIFEST_COLUMNS`) and ``contact_sheet.png``, also when a render
   fails half way (then with the images finished so far, so a re-run renders only the rest).

Executors: ``jobs = 1`` renders in this process (the default: Mitsuba's LLVM backend already
uses every core; on the 2 shared cores here 12 images at 512², 32 spp took 37.7 s with 1 job and
46.2 s with 2); ``jobs = N`` a process pool of N (spawned processes, as Mitsuba's JIT state must
not be forked, so a script that calls :func:`render_design` with ``jobs > 1`` needs the usual
``if __name__ == "__main__":`` guard); ``scheduler`` a Dask distributed scheduler
address (``tcp://host:port``), a ``dask.distributed`` cluster (``LocalCluster``, a job-queue
cluster) or ``Client`` (``pip install 'facestim[dask]'``); the workers must see the project folder
at the same path.

Seed of an image: the first 4 bytes (little endian) of SHA-256 of ``"<design seed>/<row key>"``
-- a function of the design's seed and the row's level names only, so a changed level definition
keeps the seed and adding rows does not reseed the others. Recipe: the row's level definitions
(expression weights on the rig tokens, gaze, pose, camera matrix, lights, environment map
hashes), render settings, the seed, the rig and albedo file hashes and the software versions;
its SHA-256 is the ``recipe_hash`` column and part of the EXR header (``faceStimRecipe``).

``manifest.csv`` is plain CSV (UTF-8, comma, header row, no index column, one row per image, in
design order); the column names are valid Python identifiers, as PsychoPy's
``data.importConditions`` requires, and ``file`` is the PNG (or EXR when no PNG is written)
relative to the manifest.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from importlib import metadata
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.atomic import atomic_write_bytes
from pipeline.errors import InputError
from pipeline.project import Project
from pipeline.provenance import file_sha256, plain
from pipeline.render.design import Design, DesignError, Row, level_table, sphere_lights_around

log = logging.getLogger(__name__)

MANIFEST = "manifest.csv"
#: Seconds per image of the last run (file, compose_seconds, render_seconds): kept out of the
#: manifest, so the same design gives the same manifest bytes.
TIMINGS = "timings.csv"
#: Sub-folder that ``prune`` moves stale files into.
STALE = "stale"
CONTACT_SHEET = "contact_sheet.png"
#: File suffix of each format.
SUFFIXES = {"exr": ".exr", "png8": ".png", "png16": "_16bit.png"}
#: manifest.csv columns, in order (every name a Python identifier: PsychoPy importConditions).
MANIFEST_COLUMNS = (
    "file", "exr", "png16", "labels", "identity", "expression", "expression_spec", "aus", "gaze", "gaze_azimuth_deg",
    "gaze_elevation_deg", "gaze_distance_mm", "gaze_target", "gaze_target_kind", "eye_l_azimuth_deg", "eye_l_elevation_deg",
    "eye_r_azimuth_deg", "eye_r_elevation_deg", "vergence_deg", "pose", "head_yaw_deg", "head_pitch_deg",
    "head_roll_deg", "view", "camera_azimuth_deg", "camera_elevation_deg", "camera_distance_mm",
    "camera_position", "camera_target", "focal_length", "vertical_aperture", "lighting", "lights", "width",
    "height", "spp", "quality", "seed", "mitsuba_variant", "clipped_share", "equalised",
    "recipe_hash", "facestim_version", "mitsuba_version", "usd_version",
)


# ============================================================================ seeds and recipes


def image_seed(design_seed: int, row_key: str) -> int:
    """The seed of one image, in [0, 2**32): SHA-256 of ``"<design_seed>/<row_key>"`` (module
    docstring)."""
    digest = hashlib.sha256(f"{int(design_seed)}/{row_key}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


def software_versions() -> dict[str, str]:
    """facestim, mitsuba, drjit and usd-core versions (package metadata: mitsuba is not imported)."""
    out = {"facestim": __version__}
    for name in ("mitsuba", "drjit", "usd-core"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = ""
    return out


def json_sha256(data) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


@dataclass(frozen=True)
class ImageTask:
    """One image, as sent to a worker (picklable).

    stimulus : the stimulus.usda path; row : its variants; seed : its seed; width, height, spp,
    quality : render options; labels : whether to return the label image (:func:`label_image`)."""

    stimulus: str
    row: Row
    seed: int
    width: int
    height: int
    spp: int
    quality: str
    labels: bool = False


@dataclass(frozen=True, eq=False)
class PlannedImage:
    row: Row
    task: ImageTask
    recipe: dict
    recipe_hash: str
    files: dict[str, Path]
    info: dict
    todo: bool = True


@dataclass(frozen=True, eq=False)
class Plan:
    design: Design
    project: Project
    stimulus: Path
    stage: object  # the composed Usd.Stage, unsaved
    images: list[PlannedImage]
    folder: Path

    @property
    def todo(self) -> list[PlannedImage]:
        return [image for image in self.images if image.todo]


@dataclass(frozen=True, eq=False)
class TaskResult:
    """What a worker returns: the image (h, w, 3) float32 linear, the label image ((h, w) uint8
    :data:`LABELS` ids, or None), the Mitsuba variant and seconds spent (compose, render)."""

    key: str
    image: np.ndarray
    labels: np.ndarray | None
    variant: str
    seconds: dict


@dataclass
class BatchReport:
    design: str
    folder: Path
    rendered: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    stale: list[str] = field(default_factory=list)
    seconds: dict = field(default_factory=dict)
    render_seconds: list[float] = field(default_factory=list)
    compose_seconds: list[float] = field(default_factory=list)

    def summary(self) -> str:
        per = ""
        if self.render_seconds:
            compose = np.mean(self.compose_seconds)
            per = (f", {np.mean(self.render_seconds):.2f} s per image in the workers ({compose:.2f} s variant "
                   f"selection and scene update, {np.mean(self.render_seconds) - compose:.2f} s mi.render)")
        stale = f", {len(self.stale)} stale (see the warning)" if self.stale else ""
        return (f"{self.design}: {len(self.rendered)} rendered, {len(self.skipped)} up to date{stale} in "
                f"{self.seconds.get('total', 0.0):.1f} s{per} -> {self.folder}")


# ============================================================================ planning


def _read_manifest(path: Path) -> dict[str, dict]:
    """file stem -> manifest row of an existing manifest (empty when absent or unreadable)."""
    if not path.is_file():
        return {}
    try:
        with open(path, newline="", encoding="utf-8") as handle:
            return {Path(r["file"]).name: r for r in csv.DictReader(handle) if r.get("file")}
    except (OSError, csv.Error, KeyError, UnicodeDecodeError):
        log.warning("%s is unreadable; every image is rendered again", path)
        return {}


def plan(design: Design, project: Project | str | os.PathLike, force: bool = False) -> Plan:
    """Check the design against the project and plan every image (module docstring, step 1).
    Nothing is written. InputError (one line) for an unknown identity, an AU the rigs lack, a
    gaze factor on rigs without eyes."""
    from pipeline.geometry.viewpoint import orbit_position
    from pipeline.usd import stimulus_layer as sl
    from pipeline.usd.rig_layer import texture_path

    project = project if isinstance(project, Project) else Project(project)
    rig_paths = {identity: project.rig_layer(identity) for identity in design.identities}
    rigs = sl.inspect_rigs(rig_paths, design.path)
    stimulus = project.stimulus_layer(design.name)
    stage = sl.build_stimulus_stage(design, rigs, stimulus)
    folder = project.render_dir(design.name)
    previous = _read_manifest(folder / MANIFEST)
    versions = software_versions()
    centre = sl.head_centre(design, rigs)
    rig_hashes = {}
    for identity, path in rig_paths.items():
        texture = texture_path(path)
        rig_hashes[identity] = {"rig": file_sha256(path), "albedo": file_sha256(texture) if texture.is_file() else ""}
    weights = {name: sl.expression_weights(design, level, rigs) for name, level in design.expressions.items()}
    r = design.render
    images = []
    for row in design.rows():
        expression, gaze, pose = design.expressions[row.expression], design.gaze[row.gaze], design.poses[row.pose]
        view, lighting = design.views[row.view], design.lighting[row.lighting]
        distance = view.distance if view.distance is not None else design.camera.distance
        camera = sl.camera_matrix(design, view, rigs)
        inside = sphere_lights_around(lighting.lights, camera[3, :3])
        if inside:
            light = inside[0]
            raise DesignError(f"views.{row.view} with lighting.{row.lighting}: the camera at "
                              f"({', '.join(f'{v:.0f}' for v in camera[3, :3])}) mm is inside the sphere light "
                              f"{light.name!r} (radius {light.radius:g} mm), which renders black; change the "
                              "view's azimuth or distance, or move the light", design.path)
        seed = image_seed(r.seed, row.key)
        lights = [{**plain(light), "texture_sha256": file_sha256(light.texture) if light.texture else ""}
                  for light in lighting.lights]
        aus = {t: float(w) for t, w in zip(rigs.tokens, weights[row.expression]) if w}
        recipe = {
            "design": design.name, "row": row.levels(), "seed": seed,
            "expression": {"spec": expression.spec, "weights": aus}, "gaze": plain(gaze), "pose": plain(pose),
            "view": plain(view), "camera": {**plain(design.camera), "matrix": camera.round(9).tolist()},
            "centre": np.round(centre, 9).tolist(), "lighting": lights,
            "render": {"width": r.width, "height": r.height, "spp": r.spp, "quality": r.quality,
                       "formats": list(r.formats), "labels": r.labels, "equalise": r.equalise},
            "inputs": rig_hashes[row.identity], "versions": versions,
        }
        target, eyes = None, {}
        if design.has_gaze:
            at = sl.gaze_of(design, gaze, rigs, row.identity, pose, view)
            solution = at.solution
            target = at.target.tolist()  # stage space (world), whatever the pose
            for side in "LR":
                rotation = solution.rotations[side]
                eyes[f"eye_{side.lower()}_azimuth_deg"] = f"{rotation.azimuth_deg:.4f}"
                eyes[f"eye_{side.lower()}_elevation_deg"] = f"{rotation.elevation_deg:.4f}"
            eyes["vergence_deg"] = f"{solution.vergence_deg:.4f}"
            recipe["gaze"]["target"] = np.round(at.target, 9).tolist()
            recipe["gaze"]["head_target"] = np.round(solution.target, 9).tolist()
            recipe["eyes"] = {side: np.round(rigs.eye_centres[row.identity][side], 9).tolist() for side in "LR"}
        digest = json_sha256(recipe)
        files = {fmt: folder / f"{row.stem}{SUFFIXES[fmt]}" for fmt in r.formats}
        if r.labels:
            files["labels"] = folder / f"{row.stem}_labels.png"
        primary = files.get("png8", files.get("png16", files.get("exr")))
        old = previous.get(primary.name)
        up_to_date = (not force and old is not None and old.get("recipe_hash") == digest
                      and all(p.is_file() for p in files.values()))
        task = ImageTask(str(stimulus), row, seed, r.width, r.height, r.spp, r.quality, r.labels)
        camera_gaze = design.has_gaze and gaze.at_camera
        info = {**eyes, 
            "identity": row.identity, "expression": row.expression, "expression_spec": expression.spec,
            "aus": " ".join(f"{t}={w:g}" for t, w in aus.items()), "gaze": row.gaze,
            "gaze_azimuth_deg": "" if gaze.target is not None or not design.has_gaze else gaze.azimuth,
            "gaze_elevation_deg": "" if gaze.target is not None or not design.has_gaze else gaze.elevation,
            "gaze_distance_mm": "" if not design.has_gaze or gaze.target is not None else
            (gaze.distance if gaze.distance is not None else design.camera.distance),
            "gaze_target": "" if target is None else " ".join(f"{v:.3f}" for v in target),
            "gaze_target_kind": "" if not design.has_gaze else
            ("camera" if camera_gaze else "point" if gaze.target is not None else "angles"),
            "pose": row.pose, "head_yaw_deg": pose.yaw, "head_pitch_deg": pose.pitch, "head_roll_deg": pose.roll,
            "view": row.view, "camera_azimuth_deg": view.azimuth, "camera_elevation_deg": view.elevation,
            "camera_distance_mm": distance,
            "camera_position": " ".join(f"{v:.3f}" for v in orbit_position(centre, view.azimuth, view.elevation,
                                                                            distance)),
            "camera_target": " ".join(f"{v:.3f}" for v in centre), "focal_length": design.camera.focal_length,
            "vertical_aperture": design.camera.vertical_aperture, "lighting": row.lighting,
            "lights": " ".join(f"{light.name}:{light.type}" for light in lighting.lights),
            "width": r.width, "height": r.height, "spp": r.spp, "quality": r.quality, "seed": seed,
            "recipe_hash": digest, "facestim_version": versions["facestim"],
            "mitsuba_version": versions["mitsuba"], "usd_version": versions["usd-core"],
        }
        if up_to_date:
            for key in ("mitsuba_variant", "clipped_share", "equalised"):
                info[key] = old.get(key, "")
        images.append(PlannedImage(row, task, recipe, digest, files, info, not up_to_date))
    return Plan(design, project, stimulus, stage, images, folder)


# ============================================================================ the task (runs in workers)

_WORKER: dict = {}


def _worker_stage(path: str):
    """The worker's stage of ``path`` (reopened when the file changed)."""
    from pxr import Usd

    import pipeline.usd  # noqa: F401  (registers the schema plugin first)

    stamp = (path, os.stat(path).st_mtime_ns)
    if _WORKER.get("stamp") != stamp:
        _WORKER.clear()
        _WORKER["stamp"] = stamp
        _WORKER["stage"] = Usd.Stage.Open(path)
    return _WORKER["stage"]


def render_task(task: ImageTask) -> TaskResult:
    """Render one image (module docstring, step 3); runs in any process that sees the project."""
    from pxr import Usd

    from pipeline.render.bridge import RenderOptions, StageRenderer
    from pipeline.usd.stimulus_layer import select

    start = time.perf_counter()
    stage = _worker_stage(task.stimulus)
    select(stage, task.row)
    timecode = Usd.TimeCode(0)
    options = RenderOptions(width=task.width, height=task.height, spp=task.spp, seed=task.seed, quality=task.quality)
    renderer = _WORKER.get("renderer")
    if renderer is not None and replace(renderer.options, seed=task.seed) == options:
        renderer.update(stage, timecode)  # rebuilds by itself when the identity or lighting changed
    else:
        renderer = StageRenderer(stage, options, timecode)
        _WORKER["renderer"] = renderer
    composed = time.perf_counter()
    image = renderer.render(seed=task.seed, spp=task.spp)
    labels = label_image(renderer.labels()) if task.labels else None
    done = time.perf_counter()
    return TaskResult(task.row.key, image, labels, renderer.variant,
                      {"compose": composed - start, "render": done - composed})


#: Label ids of the label images (8-bit PNG, one id per pixel) from the bridge's label masks
#: (:meth:`pipeline.render.bridge.StageRenderer.labels`: what the ray through each pixel centre
#: meets first, through the cornea without refracting); ``other`` is any other mesh.
LABELS = {"background": 0, "skin": 1, "sclera_L": 2, "sclera_R": 3, "iris_L": 4, "iris_R": 5, "pupil_L": 6,
          "pupil_R": 7, "other": 8}


def label_image(masks: dict) -> np.ndarray:
    """(h, w) uint8 :data:`LABELS` ids from the bridge's masks (name -> (h, w) bool)."""
    shape = np.asarray(masks["background"]).shape
    out = np.full(shape, LABELS["other"], np.uint8)
    for name, value in LABELS.items():
        if name in masks and name != "other":
            out[np.asarray(masks[name], bool)] = value
    return out


# ============================================================================ executors


def _executor_results(tasks: list[ImageTask], jobs: int, scheduler):
    """Yield TaskResults as they complete (order not guaranteed)."""
    if scheduler is not None:
        yield from _dask_results(tasks, scheduler)
    elif jobs <= 1:
        for task in tasks:
            yield render_task(task)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(render_task, task) for task in _interleave(tasks, jobs)]
            for future in as_completed(futures):
                yield future.result()


def _interleave(tasks: list[ImageTask], jobs: int) -> list[ImageTask]:
    """Tasks in design order (the pool hands them out in turn; neighbours share an identity, so
    each worker mostly updates its scene instead of rebuilding it)."""
    return tasks


def _dask_client(scheduler):
    try:
        from distributed import Client
    except ImportError as exc:  # habit 11
        raise InputError("--scheduler needs Dask distributed: pip install 'facestim[dask]'") from exc
    if isinstance(scheduler, Client):
        return scheduler, False
    if isinstance(scheduler, str):
        try:
            return Client(scheduler, timeout="20s"), True
        except (OSError, TimeoutError) as exc:
            raise InputError(f"cannot reach the Dask scheduler {scheduler!r}: {exc}") from None
    return Client(scheduler), True


def _dask_results(tasks: list[ImageTask], scheduler):
    from distributed import as_completed

    client, own = _dask_client(scheduler)
    try:
        futures = client.map(render_task, tasks, pure=False, key=[f"facestim-{t.row.stem}-{t.seed}" for t in tasks])
        for future in as_completed(futures):
            yield future.result()
    finally:
        if own:
            client.close()


# ============================================================================ writing


def _recipe_header(image: PlannedImage, variant: str) -> dict:
    return {**image.recipe, "recipe_hash": image.recipe_hash, "mitsuba_variant": variant}


def _write_image(image: PlannedImage, result: TaskResult) -> dict:
    """Write one image's files atomically; returns the manifest fields the render adds."""
    from pipeline.render.colour import write_exr, write_png

    clipped = ""
    for fmt, path in image.files.items():
        if fmt == "exr":
            write_exr(path, result.image, _recipe_header(image, result.variant))
        elif fmt in ("png8", "png16"):
            exposed = write_png(path, result.image, bits=8 if fmt == "png8" else 16)
            clipped = f"{exposed.clipped_high:.6f}"
        elif fmt == "labels" and result.labels is not None:
            _write_labels(path, result.labels)
    return {"mitsuba_variant": result.variant, "clipped_share": clipped, "equalised": ""}


def _write_labels(path: Path, labels: np.ndarray) -> None:
    """A label image (:data:`LABELS` ids) as an 8-bit greyscale PNG."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.asarray(labels, np.uint8), "L").save(buffer, "PNG")
    atomic_write_bytes(path, buffer.getvalue())


def _relative(path: Path | None, folder: Path) -> str:
    return "" if path is None else path.relative_to(folder).as_posix()


def manifest_text(plan_: Plan, done: dict[str, dict]) -> str:
    """manifest.csv text: one row per image that exists (rendered now or up to date), design order."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=MANIFEST_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for image in plan_.images:
        if image.todo and image.row.key not in done:
            continue
        files = image.files
        primary = files.get("png8", files.get("png16", files.get("exr")))
        row = {**image.info, **done.get(image.row.key, {}), "file": _relative(primary, plan_.folder),
               "exr": _relative(files.get("exr"), plan_.folder), "png16": _relative(files.get("png16"), plan_.folder),
               "labels": _relative(files.get("labels"), plan_.folder)}
        writer.writerow({k: row.get(k, "") for k in MANIFEST_COLUMNS})
    return buffer.getvalue()


def contact_sheet(plan_: Plan, thumb: int = 128) -> bytes | None:
    """PNG bytes of a labelled grid of the design's PNGs: one column per expression, one row per
    combination of the other factors (None when no PNG exists)."""
    from PIL import Image, ImageDraw, ImageFont

    images = [i for i in plan_.images if (i.files.get("png8") or i.files.get("png16"))]
    images = [i for i in images if (i.files.get("png8") or i.files.get("png16")).is_file()]
    if not images:
        return None
    columns = list(plan_.design.expressions)

    def group(row: Row) -> str:
        parts = [row.identity, row.gaze, row.pose, row.view, row.lighting]
        return " ".join(p for p, single in zip(parts, _single_levels(plan_.design)) if not single) or row.identity

    groups = list(dict.fromkeys(group(i.row) for i in images))
    font = ImageFont.load_default()
    label_w, head_h, pad = 190, 18, 2
    aspect = plan_.design.render.height / plan_.design.render.width
    tw, th = thumb, max(1, round(thumb * aspect))
    sheet = Image.new("RGB", (label_w + len(columns) * (tw + pad), head_h + len(groups) * (th + pad)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for c, name in enumerate(columns):
        draw.text((label_w + c * (tw + pad) + 4, 3), name, fill=(0, 0, 0), font=font)
    for g, name in enumerate(groups):
        draw.text((4, head_h + g * (th + pad) + th // 2 - 6), name, fill=(0, 0, 0), font=font)
    for image in images:
        path = image.files.get("png8") or image.files.get("png16")
        with Image.open(path) as picture:
            small = picture.convert("RGB").resize((tw, th), Image.LANCZOS)
        c, g = columns.index(image.row.expression), groups.index(group(image.row))
        sheet.paste(small, (label_w + c * (tw + pad), head_h + g * (th + pad)))
    buffer = io.BytesIO()
    sheet.save(buffer, "PNG")
    return buffer.getvalue()


def _single_levels(design: Design) -> list[bool]:
    tables = level_table(design)
    return [len(tables[k]) == 1 for k in ("identity", "gaze", "pose", "view", "lighting")]


#: Label ids of the face region (render.equalise region "face"): skin and both eyes' parts.
FACE_LABELS = tuple(LABELS[k] for k in ("skin", "sclera_L", "sclera_R", "iris_L", "iris_R", "pupil_L", "pupil_R"))


def face_mask(labels: np.ndarray) -> np.ndarray:
    """(h, w) bool: the face region (:data:`FACE_LABELS`) of a label image ((h, w) uint8 ids)."""
    return np.isin(np.asarray(labels), FACE_LABELS)


def _equalise(plan_: Plan, done: dict[str, dict]) -> None:
    """Rewrite every PNG from its EXR with mean luminance and RMS contrast matched (design
    render.equalise) over the whole image, or with region "face" over each image's face region
    (:func:`face_mask` of its label image; the background keeps its rendered values); the EXRs
    stay as rendered."""
    from PIL import Image

    from pipeline.render.colour import equalise, read_exr, write_png

    mean, rms = plan_.design.render.equalise
    by_face = plan_.design.render.equalise_region == "face"
    images = [i for i in plan_.images if i.files["exr"].is_file()]
    pixels = [read_exr(i.files["exr"])[0][..., :3] for i in images]
    try:
        if by_face:
            results = []
            for image, rgb in zip(images, pixels):
                with Image.open(image.files["labels"]) as png:
                    mask = face_mask(np.asarray(png))
                if not mask.any():
                    raise ValueError(f"{image.row.stem} shows no face (its label image has no skin or eye pixels)")
                results.extend(equalise([rgb], mean, rms, mask=mask))
        else:
            results = equalise(pixels, mean, rms)
    except ValueError as exc:
        raise DesignError(f"render.equalise: {exc}", plan_.design.path) from None
    for image, result in zip(images, results):
        for fmt in ("png8", "png16"):
            if fmt in image.files:
                write_png(image.files[fmt], result.image, bits=8 if fmt == "png8" else 16)
        done.setdefault(image.row.key, {})["equalised"] = (f"mean {result.mean:.6g} rms {result.rms:.6g}"
                                                           + (" face" if by_face else ""))


def stale_files(plan_: Plan) -> list[Path]:
    """Files in the design's render folder that the design no longer makes (images of removed
    levels or rows, old formats), sorted; the manifest, contact sheet, timings, hidden temporary
    files and sub-folders (``stale/``) are not stale."""
    if not plan_.folder.is_dir():
        return []
    expected = {MANIFEST, CONTACT_SHEET, TIMINGS} | {p.name for i in plan_.images for p in i.files.values()}
    return sorted(p for p in plan_.folder.iterdir()
                  if p.is_file() and p.name not in expected and not p.name.startswith("."))


def _handle_stale(plan_: Plan, prune: bool) -> list[str]:
    """Warn about :func:`stale_files` (or, with ``prune``, move them into ``stale/``); their names."""
    stale = stale_files(plan_)
    if not stale:
        return []
    names = [p.name for p in stale]
    shown = ", ".join(names[:8]) + (f" and {len(names) - 8} more" if len(names) > 8 else "")
    if prune:
        target = plan_.folder / STALE
        target.mkdir(exist_ok=True)
        for path in stale:
            os.replace(path, target / path.name)
        log.warning("%s: moved %d file(s) the design no longer makes into %s: %s", plan_.design.name, len(names),
                    target, shown)
    else:
        log.warning("%s: %d file(s) in %s are not in the design (not in manifest.csv): %s; "
                    "`facestim render --prune` moves them into %s/", plan_.design.name, len(names), plan_.folder,
                    shown, STALE)
    return names


def timings_text(plan_: Plan, seconds: dict[str, dict]) -> str:
    """timings.csv text: file, compose_seconds, render_seconds of the images rendered in this run."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(("file", "compose_seconds", "render_seconds"))
    for image in plan_.images:
        if image.row.key in seconds:
            files = image.files
            primary = files.get("png8", files.get("png16", files.get("exr")))
            t = seconds[image.row.key]
            writer.writerow((_relative(primary, plan_.folder), f"{t['compose']:.3f}", f"{t['render']:.3f}"))
    return buffer.getvalue()


# ============================================================================ the batch


def demo_design(project: Project | str | os.PathLike) -> Design:
    """The shipped demo design (:data:`pipeline.render.design.DEMO_DESIGN`); when the project's
    rigs have no eyes (rigs made before the eye rig), without its gaze factor, with a warning."""
    from dataclasses import replace as replace_fields

    from pipeline.render.design import DEMO_DESIGN, NO_GAZE, Gaze, load_design
    from pipeline.usd.stimulus_layer import inspect_rigs

    design = load_design(DEMO_DESIGN)
    project = project if isinstance(project, Project) else Project(project)
    rigs = inspect_rigs({i: project.rig_layer(i) for i in design.identities}, design.path)
    if not rigs.eyes:
        log.warning("the demo rigs have no eyes: rendering the demo without its gaze factor (%d images, not %d)",
                    len(design.rows()) // len(design.gaze), len(design.rows()))
        design = replace_fields(design, gaze={NO_GAZE: Gaze(NO_GAZE)})
    return design


def render_design(design: Design, project: Project | str | os.PathLike, *, jobs: int = 1, scheduler=None,
                  force: bool = False, progress: Callable[[str], None] | None = None,
                  on_plan: Callable[[Plan], None] | None = None, prune: bool = False) -> BatchReport:
    """Render ``design`` into ``<project>/renders/<design>/`` (module docstring); returns what was
    rendered and skipped, and seconds spent (plan, render, write, total).

    jobs : local processes (1: this process); scheduler : a Dask scheduler address, cluster or
    Client (overrides ``jobs``); force : render every image again; progress : called with each
    image's file stem as it is written; on_plan : called with the plan before rendering (the CLI
    sizes its progress bar from ``len(plan.todo)``); prune : move files of the render folder that
    the design no longer makes into ``stale/`` (without it they are listed in a warning and kept;
    :func:`stale_files`). Seconds per image go to ``timings.csv`` and the log, not the manifest."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise InputError(f"jobs must be a positive integer, got {jobs!r}")
    from pipeline.usd.layers import save_stage

    start = time.perf_counter()
    plan_ = plan(design, project, force)
    planned = time.perf_counter()
    save_stage(plan_.stage, plan_.stimulus, validate=True)
    report = BatchReport(design.name, plan_.folder, skipped=[i.row.stem for i in plan_.images if not i.todo])
    if on_plan is not None:
        on_plan(plan_)
    todo = {image.row.key: image for image in plan_.todo}
    done: dict[str, dict] = {}
    timings: dict[str, dict] = {}
    write_seconds = 0.0
    try:
        for result in _executor_results([image.task for image in todo.values()], jobs, scheduler):
            image = todo[result.key]
            t = time.perf_counter()
            done[result.key] = _write_image(image, result)
            timings[result.key] = result.seconds
            log.info("%s: %.3f s compose, %.3f s render", image.row.stem, result.seconds["compose"],
                     result.seconds["render"])
            write_seconds += time.perf_counter() - t
            report.rendered.append(image.row.stem)
            report.render_seconds.append(result.seconds["compose"] + result.seconds["render"])
            report.compose_seconds.append(result.seconds["compose"])
            if progress is not None:
                progress(image.row.stem)
    finally:
        rendered = time.perf_counter()
        if done or report.skipped:
            if design.render.equalise is not None and done and len(done) == len(todo):
                _equalise(plan_, done)
            atomic_write_bytes(plan_.folder / MANIFEST, manifest_text(plan_, done).encode("utf-8"))
            if timings:
                atomic_write_bytes(plan_.folder / TIMINGS, timings_text(plan_, timings).encode("utf-8"))
            sheet = contact_sheet(plan_)
            if sheet is not None:
                atomic_write_bytes(plan_.folder / CONTACT_SHEET, sheet)
            report.stale = _handle_stale(plan_, prune)
    end = time.perf_counter()
    report.seconds = {"plan": planned - start, "render": rendered - planned - write_seconds, "write": write_seconds
                      + end - rendered, "total": end - start}
    return report
