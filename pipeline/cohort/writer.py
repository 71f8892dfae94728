"""Write the default cohort as a scans folder: virtual range-finder scans of seeded subjects.

Output (a scans folder, the input of ``facestim scan``)::

    <out>/s001.ply            range image as an XYZ+RGB point cloud on the sensor grid (mm)
    <out>/s001.json           the landmark annotation (source "virtual")
    <out>/s001.truth.npz      hidden ground truth: per point the template triangle + barycentrics,
                              the pose, the exact landmarks and the ground-truth head
                              (``template_vertices`` mm, ``template_faces``): validation only
    <out>/subjects.csv        id, sex, age, ethnicity, seed, generator (read by the scan stage)
    <out>/cohort.json         the cohort and range-finder settings and each subject's modifiers

Every file is written atomically; the same config and seed give byte-identical files.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np

from pipeline import __version__
from pipeline.assets.anny import ANNY_VERSION, default_data
from pipeline.assets.makehuman import MakeHumanAssets
from pipeline.atomic import atomic_write_bytes
from pipeline.cohort.config import CohortConfig, RangeFinderConfig
from pipeline.cohort.multiview import MeshScan
from pipeline.cohort.rangefinder import RangeScan, save_truth, scan_mesh
from pipeline.cohort.subjects import generate_subject
from pipeline.geometry.mesh import TexturedMesh
from pipeline.io.landmark_files import write_landmarks_json
from pipeline.io.ply import write_ply
from pipeline.io.scans_folder import COHORT_JSON, SUBJECTS_CSV

log = logging.getLogger(__name__)

GENERATOR = f"facestim {__version__} cohort / MakeHuman hm08 (anny {ANNY_VERSION}, CC0)"
SUBJECT_COLUMNS = ("subject_id", "sex", "age_years", "ethnicity", "seed", "generator")


def ethnicity_label(shares: dict[str, float]) -> str:
    """'asian 1.00' / 'asian 0.50 caucasian 0.50'."""
    return " ".join(f"{k} {v:.2f}" for k, v in sorted(shares.items()) if v > 0)


def scan_seed(cohort_seed: int, index: int) -> int:
    """The range-finder seed of subject ``index``: independent of the shape seed, reproducible."""
    return int(np.random.SeedSequence((cohort_seed, index, 1)).generate_state(1)[0])


def write_virtual_scan(out: Path, subject_id: str, scan: RangeScan, template: TexturedMesh | None = None,
                       comments: tuple[str, ...] = ()) -> Path:
    """Write one range-finder scan as ``<id>.ply`` + ``<id>.json`` (landmarks, source "virtual")
    + ``<id>.truth.npz`` into the scans folder ``out``; returns the PLY path."""
    Path(out).mkdir(parents=True, exist_ok=True)
    stem = Path(out) / subject_id
    comments = (f"device {scan.device}", f"subject {subject_id}", f"scan_seed {scan.seed}", *comments)
    ply = write_ply(stem.with_suffix(".ply"), scan.points, scan.colors, grid_index=scan.grid_index,
                    grid_shape=scan.grid_shape, comments=comments)
    write_landmarks_json(stem.with_suffix(".json"), scan.landmarks, "virtual", units="mm")
    save_truth(Path(out) / f"{subject_id}.truth.npz", scan, template=template)
    return ply


def write_mesh_scan(out: Path, subject_id: str, scan: MeshScan, comments: tuple[str, ...] = ()) -> Path:
    """Write one full-coverage scan (:func:`pipeline.cohort.multiview.scan_all_round`) as
    ``<id>.ply`` (a coloured triangle mesh, mm) + ``<id>.json`` (landmarks, source "virtual") into
    the scans folder ``out``; returns the PLY path. (No truth file: the scan's truth stays in ``scan``.)"""
    Path(out).mkdir(parents=True, exist_ok=True)
    stem = Path(out) / subject_id
    comments = (f"device {scan.device}", f"subject {subject_id}", f"scan_seed {scan.seed}", *comments)
    ply = write_ply(stem.with_suffix(".ply"), scan.points, scan.colors, faces=scan.faces, comments=comments)
    write_landmarks_json(stem.with_suffix(".json"), scan.landmarks, "virtual", units="mm")
    return ply


def write_cohort(out: str | os.PathLike, config: CohortConfig = CohortConfig(),
                 finder: RangeFinderConfig = RangeFinderConfig(), cache: str | os.PathLike | None = None,
                 progress: Callable[[str], None] | None = None) -> list[Path]:
    """Generate and scan the cohort into the scans folder ``out``; returns the PLY paths."""
    out = Path(out)
    assets = MakeHumanAssets(default_data(cache))
    out.mkdir(parents=True, exist_ok=True)
    rows, written, details = [], [], {}
    for index in range(config.count):
        subject = generate_subject(assets, config, index)
        seed = scan_seed(config.seed, index)
        scan = scan_mesh(subject.mesh, subject.landmarks, finder, seed)
        written.append(write_virtual_scan(out, subject.subject_id, scan, subject.mesh,
                                          comments=(f"generator {GENERATOR}",)))
        details[subject.subject_id] = {"modifiers": subject.modifiers, "skin": subject.skin, "scan_seed": seed}
        rows.append({"subject_id": subject.subject_id, "sex": subject.sex,
                     "age_years": f"{subject.age_years:.2f}", "ethnicity": ethnicity_label(subject.ethnicity),
                     "seed": config.seed * 100000 + index, "generator": GENERATOR})
        log.debug("%s: %d points, drops %s", subject.subject_id, len(scan.points), scan.drop_counts)
        if progress:
            progress(subject.subject_id)
    text = io.StringIO()
    writer = csv.DictWriter(text, SUBJECT_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_bytes(out / SUBJECTS_CSV, text.getvalue().encode())
    settings = {"cohort": asdict(config), "range_finder": json.loads(finder.to_json()), "generator": GENERATOR,
                "subjects": details}
    atomic_write_bytes(out / COHORT_JSON, (json.dumps(settings, indent=2, sort_keys=True) + "\n").encode())
    return written
