"""The project directory: facestim's on-disk contract, owned here and nowhere else.

::

    <project>/subjects/<id>/scan.usdc         scan stage: points (or mesh), colours, landmarks
    <project>/subjects/<id>/normalize.usda    normalize stage: sublayers scan.usdc + the similarity xform
    <project>/subjects/<id>/resample.usdc     resample stage: the 90,000-point face in the shared layout
    <project>/model.usdc                      pca stage: the morphable model
    <project>/fit.usdc                        fit stage: generic model fitted through a sample face
    <project>/faces/<name>/face.usdc          synthesised faces (facestim face)
    <project>/faces/<name>/rig.usdc           rig stage: head, AU blendshapes, eyes
    <project>/stimuli/<design>/stimulus.usda  a design's stimulus stage (pipeline.usd.stimulus_layer)
    <project>/renders/<design>/               rendered images, manifest.csv, contact_sheet.png
    <project>/figures/                        figures of the model (facestim figures, demo)
    <project>/scans/                          the demo's virtual scans (a scans folder)

Subject ids and face names are plain folder names: a letter or digit first, then letters,
digits, ``.``, ``_`` or ``-``. Listing skips hidden files, so temporary files of an interrupted
write (:mod:`pipeline.atomic`) are never mistaken for layers.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Iterable

from pipeline.atomic import remove_stale_temps
from pipeline.errors import InputError

SCAN_LAYER = "scan.usdc"
NORMALIZE_LAYER = "normalize.usda"
RESAMPLE_LAYER = "resample.usdc"
MODEL_LAYER = "model.usdc"
FIT_LAYER = "fit.usdc"
FACE_LAYER = "face.usdc"
RIG_LAYER = "rig.usdc"
STIMULUS_LAYER = "stimulus.usda"
#: The per-subject layers, in stage order.
SUBJECT_LAYERS: tuple[str, ...] = (SCAN_LAYER, NORMALIZE_LAYER, RESAMPLE_LAYER)

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def check_name(name: str, what: str = "name") -> str:
    """``name`` when it is a plain folder name, else InputError saying why."""
    if not _NAME.match(name or ""):
        raise InputError(f"{what} {name!r} must start with a letter or digit and hold only letters, digits, "
                         "'.', '_' and '-'")
    return name


def _folder(name: str, doc: str) -> property:
    return property(lambda self: self.root / name, doc=doc)


def _subject_layer(layer: str):
    def path(self, subject_id: str) -> Path:
        return self.subject_layer(subject_id, layer)

    path.__doc__ = f"``subjects/<id>/{layer}``"
    return path


class Project:
    """A project directory and, for the scan stage, the scans folder it imports from.

    root : the project directory (created by the first stage that writes); scans : the scans
    folder (``facestim build SCANS`` / ``facestim scan SCANS``), None when only later stages run.
    """

    def __init__(self, root: str | os.PathLike, scans: str | os.PathLike | None = None):
        self.root = Path(root)
        self.scans = None if scans is None else Path(scans)

    def __repr__(self) -> str:
        return f"Project({str(self.root)!r}, scans={None if self.scans is None else str(self.scans)!r})"

    # ------------------------------------------------------------------ folders and layers
    subjects_dir = _folder("subjects", "<project>/subjects: one folder per subject")
    faces_dir = _folder("faces", "<project>/faces: synthesised faces and their rigs")
    stimuli_dir = _folder("stimuli", "<project>/stimuli: stimulus designs")
    renders_dir = _folder("renders", "<project>/renders: rendered images")
    figures_dir = _folder("figures", "<project>/figures: figures of the model")
    demo_scans_dir = _folder("scans", "<project>/scans: the demo's virtual scans (a scans folder)")

    def subject_dir(self, subject_id: str) -> Path:
        return self.subjects_dir / check_name(subject_id, "subject id")

    def subject_layer(self, subject_id: str, layer: str) -> Path:
        """``subjects/<id>/<layer>`` for one of SUBJECT_LAYERS."""
        if layer not in SUBJECT_LAYERS:
            raise ValueError(f"{layer!r} is not a subject layer ({', '.join(SUBJECT_LAYERS)})")
        return self.subject_dir(subject_id) / layer

    scan_layer = _subject_layer(SCAN_LAYER)
    normalize_layer = _subject_layer(NORMALIZE_LAYER)
    resample_layer = _subject_layer(RESAMPLE_LAYER)

    @property
    def model_layer(self) -> Path:
        return self.root / MODEL_LAYER

    @property
    def fit_layer(self) -> Path:
        return self.root / FIT_LAYER

    def face_dir(self, name: str) -> Path:
        return self.faces_dir / check_name(name, "face name")

    def face_layer(self, name: str) -> Path:
        return self.face_dir(name) / FACE_LAYER

    def rig_layer(self, name: str) -> Path:
        return self.face_dir(name) / RIG_LAYER

    def stimulus_layer(self, design: str) -> Path:
        return self.stimuli_dir / check_name(design, "design name") / STIMULUS_LAYER

    def render_dir(self, design: str) -> Path:
        return self.renders_dir / check_name(design, "design name")

    # ------------------------------------------------------------------ listing
    def subject_ids(self, layer: str = SCAN_LAYER) -> list[str]:
        """Ids of the subjects that have ``layer``, sorted (plain string order)."""
        if layer not in SUBJECT_LAYERS:
            raise ValueError(f"{layer!r} is not a subject layer ({', '.join(SUBJECT_LAYERS)})")
        if not self.subjects_dir.is_dir():
            return []
        return sorted(d.name for d in self.subjects_dir.iterdir()
                      if _NAME.match(d.name) and (d / layer).is_file())

    def select(self, subjects: Iterable[str] | str | None, layer: str, needed_by: str = "") -> list[str]:
        """The given subject ids (or all that have ``layer``), each checked to have ``layer``.

        subjects : ids, a comma-separated string of ids, or None for all. InputError naming the
        missing layer when a given subject lacks it, or when no subject has it.
        """
        hint = f" (run `facestim {needed_by}` first)" if needed_by else ""
        if subjects is None:
            ids = self.subject_ids(layer)
            if not ids:
                raise InputError(f"no subjects with {layer}{hint}", self.subjects_dir)
            return ids
        if isinstance(subjects, str):
            subjects = [s.strip() for s in subjects.split(",") if s.strip()]
        ids = list(dict.fromkeys(subjects))
        if not ids:
            raise InputError("no subject ids given", self.subjects_dir)
        for subject_id in ids:
            path = self.subject_layer(subject_id, layer)
            if not path.is_file():
                raise InputError(f"no {layer}{hint}", path)
        return ids

    def face_names(self) -> list[str]:
        """Names of the synthesised faces (folders of faces/ holding face.usdc), sorted."""
        if not self.faces_dir.is_dir():
            return []
        return sorted(d.name for d in self.faces_dir.iterdir() if _NAME.match(d.name) and (d / FACE_LAYER).is_file())

    # ------------------------------------------------------------------ upkeep
    def remove_stale_temps(self) -> list[Path]:
        """Delete temporary files of interrupted runs and subject folders they left empty."""
        removed = remove_stale_temps(self.root)
        for path in removed:
            folder = path.parent
            if folder.parent == self.subjects_dir and not any(folder.iterdir()):
                folder.rmdir()
        return removed
