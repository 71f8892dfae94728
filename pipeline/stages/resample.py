"""Resample stage: ``subjects/<id>/resample.usdc`` = the normalised scan resampled into the shared
90,000-point layout (paper section 4.3; :mod:`pipeline.geometry.resample`).

By default (``group_warp``) a project is resampled as a group: the mean normalised landmark
configuration of every normalised subject (:func:`group_reference`) is warped onto each face,
which gives better correspondence across faces than each face's own lattice (the paper's method,
``group_warp=False``). The reference is part of each layer's provenance, so a changed scan whose
landmarks moved reruns the whole group, while one whose landmarks stayed reruns only itself.

Each face's resampling (both passes with the dense refinement) is numpy work that may run in
forked worker processes, ``FACESTIM_JOBS`` of them (default 1: in this process; see :func:`jobs`);
the USD layers are read and written here, in subject order, so the bytes do not depend on the
number of workers.

Errors are :class:`~pipeline.errors.InputError` (one line naming the layer and the problem).
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import logging
import multiprocessing
import os
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.atomic import Staging
from pipeline.config import option
from pipeline.errors import InputError
from pipeline.geometry.lattice import LatticeRules
from pipeline.geometry.refine import GridDisplacement, RefineRules
from pipeline.geometry.layout import DEFAULT_LAYOUT, GridLayout, ResampledFace
from pipeline.geometry.warp import ReferenceFace, WarpRules, mean_reference
from pipeline.project import NORMALIZE_LAYER, SCAN_LAYER, Project
from pipeline.provenance import Provenance, digest, file_sha256, recorded_inputs
from pipeline.stages import Progress, StageReport, Timer, is_up_to_date, tick
from pipeline.tolerances import MAX_FILLED_FRACTION, MAX_MIRRORED_FRACTION
from pipeline.usd.layers import read_layer_data
from pipeline.usd.normalize_layer import read_normalized_landmarks, read_normalized_scan
from pipeline.usd.resample_layer import write_face_layer

log = logging.getLogger(__name__)

NAME = "resample"


@dataclass(frozen=True)
class Config:
    """How faces are resampled into the shared layout."""

    max_filled_fraction: float = option(MAX_FILLED_FRACTION,
                                        "fail when more than this share of a face's points must be filled "
                                        "(no scan surface under them nor under their mirror image)",
                                        flag="--max-filled", percent=True, metavar="PERCENT")
    max_mirrored_fraction: float = option(MAX_MIRRORED_FRACTION,
                                          "fail when more than this share of a face's points must be filled "
                                          "from their mirror image (hidden on the side turned away from the "
                                          "scanner)", flag="--max-mirrored", percent=True, metavar="PERCENT")
    mirror: bool = option(True, "fill points hidden on one side of the face from their mirror image on the "
                                "other; --no-mirror: fill them like other holes")
    group_warp: bool = option(True, "warp the group's mean landmarks onto each face; --no-group-warp: each "
                                    "face's own patch lattice (the paper's method)")
    refine: bool = option(True, "register each face densely to the group's mean face (geometry and texture), "
                                "so correspondence does not hinge on landmark precision; --no-refine: the "
                                "landmark warp alone")
    refine_rules: RefineRules = option(RefineRules(), "the dense refinement's constants", cli=False)
    layout: GridLayout = option(DEFAULT_LAYOUT, "the shared sample layout", cli=False)
    lattice: LatticeRules = option(LatticeRules(), "the patch-lattice rules", cli=False)
    warp: WarpRules = option(WarpRules(), "the reference warp's constants", cli=False)

    def __post_init__(self):
        if not 0.0 <= self.max_filled_fraction <= 1.0:
            raise ValueError(f"max filled share is {100 * self.max_filled_fraction:g} %; it must be in [0, 100] %")
        if not 0.0 <= self.max_mirrored_fraction <= 1.0:
            raise ValueError(f"max mirrored share is {100 * self.max_mirrored_fraction:g} %; it must be in [0, 100] %")


def group_reference(project: Project, subject_ids, warp: WarpRules | None = None) -> ReferenceFace:
    """The group's mean normalised landmark configuration (every name any subject carries; see
    :func:`pipeline.geometry.warp.mean_reference` for faces that lack some)."""
    subject_ids = list(subject_ids)
    sets = [read_normalized_landmarks(project.normalize_layer(s)).points for s in subject_ids]
    if not sets:
        raise InputError("no subjects to build a reference face from", project.subjects_dir)
    return mean_reference(sets, subject_ids, warp)


def compute(normalize_layer: Path, config: Config = Config(), reference: ReferenceFace | None = None,
            displacement: GridDisplacement | None = None) -> ResampledFace:
    """Resample one subject's normalize.usda against ``reference`` (None: its own lattice),
    refined by ``displacement`` (None: not refined); nothing written."""
    return _resample((_read(normalize_layer), normalize_layer, config, reference, displacement, None))


def _read(normalize_layer: Path):
    """The normalised scan record of a normalize.usda (USD: read in the stage's own process)."""
    if not normalize_layer.is_file():
        raise InputError("no normalisation layer (run `facestim normalize` first)", normalize_layer)
    record, _ = read_normalized_scan(normalize_layer)
    return record


def _resample(task, keep_start: bool = False):
    """task : (scan record, its normalize.usda path, config, reference, displacement, start: the
    first pass's slim resampling or None); numpy only, so it may run in a worker process.
    Returns the ResampledFace, and with ``keep_start`` also the slim resampling a second pass
    starts from (:func:`pipeline.geometry.resample.resample_scan`'s ``start``: sample positions,
    lattice and surface, ~2.6 MB a face)."""
    from pipeline.geometry.resample import resample_scan  # scipy: only when a face is resampled

    record, normalize_layer, config, reference, displacement, start = task
    layout = _canonical(config.layout)
    subject_id = record.subject_id or normalize_layer.parent.name
    try:
        res = resample_scan(record.scan, record.landmarks.points, layout, config.max_filled_fraction,
                            subject_id, config.lattice, reference, config.warp, config.max_mirrored_fraction,
                            config.mirror, displacement=displacement, start=start)
    except InputError as exc:
        raise type(exc)(exc.problem, normalize_layer) from None
    if not (np.all(np.isfinite(res.points)) and np.all(np.isfinite(res.colors))
            and np.all(np.isfinite(res.lattice_points))):
        raise RuntimeError(f"{normalize_layer}: internal error: the resampled face of {subject_id} holds NaN or inf")
    if res.filled.any():
        log.debug("%s: %.2f %% of points filled, %.2f %% mirrored", subject_id, 100 * res.filled_fraction,
                  100 * res.mirrored_fraction)
    face = ResampledFace(points=res.points, colors=res.colors, filled=res.filled, layout=layout,
                         subject_id=subject_id, lattice_names=list(res.lattice.names),
                         lattice_points=res.lattice_points, subject=record.subject, mirrored=res.mirrored)
    if not keep_start:
        return face
    none = np.zeros(0)
    return face, dataclasses.replace(res, points=res.points[:, :2].copy(), colors=none, filled=none, mirrored=none,
                                     lattice_points=none, hit_triangle=none, hit_bary=none,
                                     triangles=res.triangles.astype(np.int32))


def _features(task):
    """The first pass of one face for the refinement (task as :func:`_resample`'s): its feature
    images and weights, its median sample spacing (mm) and the slim resampling the second pass
    starts from."""
    from pipeline.geometry.refine import feature_images

    config = task[2]
    face, start = _resample(task, keep_start=True)
    f, w = feature_images(face.points, face.colors, face.filled, config.refine_rules, face.layout)
    grid = face.points[face.layout.global_to_index, :2]
    return f, w, float(np.median(np.linalg.norm(np.diff(grid, axis=1), axis=2))), start


#: One GridLayout instance per equal layout in this process, so that a layout that came pickled
#: with a task (or a worker's result) shares the cached index arrays of the first one.
_LAYOUTS = {DEFAULT_LAYOUT: DEFAULT_LAYOUT}


def _canonical(layout: GridLayout) -> GridLayout:
    return _LAYOUTS.setdefault(layout, layout)


def jobs(count: int) -> int:
    """Worker processes for ``count`` faces: ``FACESTIM_JOBS`` (default 1: in this process), never
    more than ``count``. Workers pay off only with idle cores: on the shared 2-core machine, busy
    with other sessions, 2 workers made the stage slower (20 faces: 1.01-1.06 against 0.80-0.85 s
    a face in one process), as the faces' data travel to and from them."""
    wanted = os.environ.get("FACESTIM_JOBS", "").strip() or "1"
    if not wanted.isdigit() or int(wanted) < 1:
        raise InputError(f"FACESTIM_JOBS is {wanted!r}; it must be a whole number >= 1")
    return max(1, min(int(wanted), count))


def _guarded(fn, task):
    """fn(task) in a worker: ("ok", value), or ("error", type, problem, path) for an InputError (so
    the stage raises the same one-line error as in one process)."""
    try:
        return ("ok", fn(task))
    except InputError as exc:
        return ("error", type(exc), exc.problem, exc.path)


def _in_order(fn, tasks, workers: int):
    """fn over ``tasks`` (an iterable, read lazily), the results in order. workers > 1: forked
    worker processes (the tasks are numpy work only; the USD reading stays here), at most
    2 x workers tasks in flight. Each face is resampled alone, so the results and the written
    bytes do not depend on ``workers``."""
    if workers <= 1:
        yield from map(fn, tasks)
        return
    import pipeline.geometry.resample  # noqa: F401  (imported once here, not again in each worker)

    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"))
    try:
        tasks = iter(tasks)
        pending = deque(pool.submit(_guarded, fn, t) for t in itertools.islice(tasks, 2 * workers))
        while pending:
            out = pending.popleft().result()
            for t in itertools.islice(tasks, 1):
                pending.append(pool.submit(_guarded, fn, t))
            if out[0] == "error":
                raise out[1](out[2], out[3])
            yield out[1]
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _recorded_reference(project: Project, subject_ids, reference_inputs: str) -> str | None:
    """The reference hash a layer recorded for the same group inputs (None: compute it)."""
    for subject_id in subject_ids:
        data = read_layer_data(project.resample_layer(subject_id))
        if recorded_inputs(data, "notes").get("referenceInputs") == reference_inputs:
            return recorded_inputs(data).get("reference")
    return None


def run(project: Project, config: Config = Config(), subjects=None, *, force: bool = False,
        progress: Progress = None) -> StageReport:
    """Resample the subjects (all normalised ones, or the given ids); unchanged ones are skipped;
    the layers land together, so a failing subject leaves every previous layer as it was.

    With ``config.refine`` the group is resampled twice: once by the landmark warp for every
    normalised subject (the group's mean face needs them all), then, after the dense
    registration (:mod:`pipeline.geometry.refine`), at the refined positions for the subjects
    written. Refinement couples the faces, so each layer's provenance holds the whole group's
    inputs: a changed scan reruns the group."""
    report = StageReport(NAME)
    with Timer(report):
        ids = project.select(subjects, NORMALIZE_LAYER, needed_by="normalize")
        everyone = project.subject_ids(NORMALIZE_LAYER)  # a subset is resampled against the whole group
        upstream = {s: {NORMALIZE_LAYER: file_sha256(project.normalize_layer(s)),
                        SCAN_LAYER: file_sha256(project.scan_layer(s))} for s in sorted(set(everyone) | set(ids))}
        group_inputs = digest({s: upstream[s] for s in everyone})
        reference, notes, reference_hash = None, {}, "own lattice"
        if config.group_warp:
            notes = {"referenceInputs": group_inputs}
            reference_hash = _recorded_reference(project, everyone, group_inputs)
            if reference_hash is None:
                reference = group_reference(project, everyone, config.warp)
                reference_hash = digest(reference)
        project.remove_stale_temps()
        provenance = {}
        for subject_id in ids:
            inputs = {**upstream[subject_id], "reference": reference_hash}
            if config.refine:
                inputs["group"] = group_inputs
            provenance[subject_id] = Provenance(NAME, config, inputs, notes=notes)
        stale = [s for s in ids if not is_up_to_date(project.resample_layer(s), provenance[s], force)]
        if stale and config.group_warp and reference is None:
            reference = group_reference(project, everyone, config.warp)
        fields = _refinement(project, config, everyone, reference) if stale and config.refine else {}
        tasks = ((_read(project.normalize_layer(s)), project.normalize_layer(s), config, reference,
                  *(fields[s][::2] if s in fields else (None, None))) for s in stale)
        faces = _in_order(_resample, tasks, jobs(len(stale)))
        with Staging() as batch, contextlib.closing(faces):
            for subject_id in ids:
                if subject_id not in stale:
                    report.up_to_date.append(subject_id)
                else:
                    face = next(faces)
                    face.layout = _canonical(face.layout)  # a worker's copy: share the cached arrays
                    write_face_layer(project.resample_layer(subject_id), face, provenance[subject_id], batch)
                    report.written.append(subject_id)
                    mirrored = face.mirrored_mask
                    report.details[subject_id] = {"filled_percent": 100.0 * float((face.filled & ~mirrored).mean()),
                                                  "mirrored_percent": 100.0 * float(mirrored.mean()),
                                                  "sex": face.subject.sex if face.subject else "unknown"}
                    if subject_id in fields:
                        report.details[subject_id]["refined_mm"] = fields[subject_id][1]
                tick(progress, subject_id)
    return report


def _refinement(project: Project, config: Config, everyone, reference: ReferenceFace | None) -> dict[str, tuple]:
    """subject id -> (dense refinement field, its RMS size in mm, the face's first-pass slim
    resampling) for the whole group."""
    from pipeline.geometry.refine import register_group

    tasks = ((_read(project.normalize_layer(s)), project.normalize_layer(s), config, reference, None, None)
             for s in everyone)
    feats, weights, spacing, starts = zip(*_in_order(_features, tasks, jobs(len(everyone))))
    fields = register_group(list(feats), list(weights), config.refine_rules, config.layout.grid_cols)
    return {s: (d, d.rms_cells * h, start) for s, d, h, start in zip(everyone, fields, spacing, starts)}
