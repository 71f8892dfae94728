"""Typed records for what crosses stages (pure Python + numpy; no pxr).

* :class:`Subject` — who a face belongs to (FaceStimSubjectAPI on /Subject of every subject layer);
* :class:`Landmarks` — named 3D points with their source (FaceStimLandmarksAPI on the scan prim);
* :class:`ScanRecord` — everything the scan layer holds (the scan, its landmarks, the subject).

The resampled face is :class:`pipeline.geometry.layout.ResampledFace` (its ``subject`` is a
:class:`Subject`); the morphable model is :class:`pipeline.model.pca.MorphableModel`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Callable

import numpy as np

from pipeline.geometry.landmarks import LANDMARK_SOURCES
from pipeline.geometry.mesh import ScanData

#: Tokens allowed for a subject's sex (FaceStimSubjectAPI faceStim:subject:sex). The one definition.
SEXES: tuple[str, ...] = ("female", "male", "unknown")


@dataclass(frozen=True)
class Subject:
    """Subject metadata; every field has the schema's "unknown" default.

    sex : one of SEXES; age_years : float, years (-1 unknown); ethnicity : free text;
    seed : int, the seed of a synthetic subject (-1 for real people); generator : the software
    and recipe that made a synthetic subject ('' for real people).
    """

    sex: str = "unknown"
    age_years: float = -1.0
    ethnicity: str = ""
    seed: int = -1
    generator: str = ""

    def __post_init__(self):
        if self.sex not in SEXES:
            raise ValueError(f"subject sex {self.sex!r} is not one of {', '.join(SEXES)}")
        object.__setattr__(self, "age_years", float(self.age_years))
        object.__setattr__(self, "seed", int(self.seed))
        object.__setattr__(self, "ethnicity", str(self.ethnicity))
        object.__setattr__(self, "generator", str(self.generator))

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @property
    def age_known(self) -> bool:
        return self.age_years >= 0


@dataclass(frozen=True)
class Landmarks:
    """Named landmarks in one frame and unit (the scan's, or the normalised frame in mm).

    points : {name: (3,) float64}; source : one of pipeline.geometry.landmarks.LANDMARK_SOURCES.
    """

    points: dict[str, np.ndarray]
    source: str = "manual"

    def __post_init__(self):
        if self.source not in LANDMARK_SOURCES:
            raise ValueError(f"landmark source {self.source!r} is not one of {', '.join(LANDMARK_SOURCES)}")
        clean = {}
        for name in sorted(self.points):
            value = np.asarray(self.points[name], dtype=np.float64)
            if value.shape != (3,) or not np.isfinite(value).all():
                raise ValueError(f"landmark {name!r} must be 3 finite numbers, got {value!r}")
            clean[name] = value
        object.__setattr__(self, "points", clean)

    @property
    def names(self) -> list[str]:
        """Sorted names."""
        return list(self.points)

    def array(self, names=None) -> np.ndarray:
        """(k, 3) float64 positions of ``names`` (default: all, sorted)."""
        names = self.names if names is None else list(names)
        return np.array([self.points[n] for n in names], dtype=np.float64).reshape(-1, 3)

    def mapped(self, transform: Callable[[np.ndarray], np.ndarray]) -> "Landmarks":
        """The landmarks with every point passed through ``transform((3,)) -> (3,)``."""
        return replace(self, points={n: transform(p) for n, p in self.points.items()})

    def __contains__(self, name: str) -> bool:
        return name in self.points

    def __getitem__(self, name: str) -> np.ndarray:
        return self.points[name]

    def __len__(self) -> int:
        return len(self.points)

    def __iter__(self):
        return iter(self.points)


@dataclass
class ScanRecord:
    """The content of a scan layer.

    subject_id : the subject's id (the scans folder stem); scan : the points/mesh and colours;
    landmarks : in the scan's frame and units; subject : metadata or None when unknown;
    source_sha256 : hex SHA-256 of the source file ('' when synthesised);
    source_file : absolute path of the imported file as recorded ('' when none).
    """

    subject_id: str
    scan: ScanData
    landmarks: Landmarks
    subject: Subject | None = None
    source_sha256: str = ""
    source_file: str = field(default="")
