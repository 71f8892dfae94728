"""Settings of the demo-data generator (light to import: the CLI builds its options from them).

:class:`CohortConfig` — what cohort :mod:`pipeline.cohort.subjects` generates;
:class:`RangeFinderConfig` — the virtual range finder of :mod:`pipeline.cohort.rangefinder`.
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import asdict, dataclass, fields

from pipeline.errors import InputError
from pipeline.records import SEXES
from pipeline.tolerances import DARK_DROPOUT_LUMINANCE, GRAZING_DROPOUT_DEG

ETHNICITIES = ("african", "asian", "caucasian")
#: The sexes a generated subject can have (every sex of pipeline.records.SEXES but "unknown").
GENERATED_SEXES = tuple(s for s in SEXES if s != "unknown")
#: Head-pose limit for the cohort's virtual scans. The range finder's own default is +-20 deg;
#: at 20 deg of yaw a frontal scanner loses enough of the far cheek that 2 of the 60 default
#: subjects exceed the resample stage's 5 % fill limit, so the cohort is scanned within +-15 deg.
COHORT_POSE_DEG = 15.0


@dataclass(frozen=True)
class CohortConfig:
    """What cohort to generate.

    groups : (sex, count) pairs, e.g. (("female", 30), ("male", 30)) as in the paper
    ethnicity : (name, share) pairs, shares summing to 1, names from ETHNICITIES
    age_years : (low, high) uniform range (the paper: people in their 20s)
    detail_sd : SD of each face-detail modifier (MakeHuman units, range [-1, 1])
    texture_size : albedo texture edge (pixels)
    seed : master seed; subject k uses default_rng((seed, k))
    """

    groups: tuple[tuple[str, int], ...] = (("female", 30), ("male", 30))
    ethnicity: tuple[tuple[str, float], ...] = (("asian", 1.0),)
    age_years: tuple[float, float] = (20.0, 29.0)
    detail_sd: float = 0.3
    texture_size: int = 1024
    seed: int = 0

    def __post_init__(self):
        for sex, count in self.groups:
            if sex not in GENERATED_SEXES:
                raise InputError(f"unknown sex {sex!r} in cohort groups (use one of {', '.join(GENERATED_SEXES)})")
            if count < 0:
                raise InputError(f"negative subject count {count} for {sex}")
        if sum(c for _, c in self.groups) == 0:
            raise InputError("the cohort has no subjects (all counts are 0)")
        for name, share in self.ethnicity:
            if name not in ETHNICITIES:
                raise InputError(f"unknown ethnicity {name!r} (use {', '.join(ETHNICITIES)})")
            if share < 0:
                raise InputError(f"negative ethnicity share {share} for {name}")
        if abs(sum(s for _, s in self.ethnicity) - 1.0) > 1e-6:
            raise InputError(f"ethnicity shares sum to {sum(s for _, s in self.ethnicity):.3f}, not 1")
        low, high = self.age_years
        if not 1.0 <= low <= high <= 90.0:
            raise InputError(f"age range {low}-{high} years is outside MakeHuman's 1-90")
        if not 0.0 <= self.detail_sd <= 1.0:
            raise InputError(f"detail_sd {self.detail_sd} is outside [0, 1]")

    @property
    def count(self) -> int:
        return sum(c for _, c in self.groups)


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


@dataclass(frozen=True)
class RangeFinderConfig:
    """Settings of the virtual range finder (see the module docstring for frames and dropouts).

    distance_mm : sensor origin to the subject's centre along the optical axis, mm, > 0
    width, height : sensor size in pixels, 1 ... 8192
    field_of_view_deg : horizontal field of view, deg, in (0, 170). The default 22 deg spans
        389 x 292 mm at 1 m (0.61 mm per pixel): a 250 mm wide head fills ~64 % of the width,
        leaving room for +-20 deg of yaw, and the ~200 mm from chin to hairline fits the height.
    noise_mm : standard deviation of Gaussian range noise along each ray, mm, >= 0
    grazing_dropout_deg : samples seen at a larger angle between ray and normal drop out, deg,
        in (0, 90]
    dark_luminance : samples with a lower albedo luminance (linear, 0-1) drop out, in [0, 1]
    pose_deg : yaw, pitch and roll are each uniform in [-pose_deg, +pose_deg], deg, in [0, 90];
        0 = frontal
    holes : number of random circular holes cut into the range image, >= 0
    hole_radius_px : radius of each hole, pixels, > 0
    landmark_jitter_mm : an annotator's click error: the reported landmark is the true one plus a
        2-D Gaussian offset in the surface's tangent plane with this standard deviation per
        tangent axis (mean offset length sqrt(pi/2) * sigma ~ 1.25 sigma), mm, >= 0; 0 = exact
    landmarks_on_scan : the annotator clicks on the scan surface (as MeshLab's point picking
        does): each jittered landmark moves to the closest point of the triangulated range image.
        Landmarks whose surface dropped out (the face contour at grazing angles) land on the
        nearest surviving surface, as a person's click would. False = report them unsnapped.
    """

    distance_mm: float = 1000.0
    width: int = 640
    height: int = 480
    field_of_view_deg: float = 22.0
    noise_mm: float = 0.2
    grazing_dropout_deg: float = GRAZING_DROPOUT_DEG
    dark_luminance: float = DARK_DROPOUT_LUMINANCE
    pose_deg: float = 20.0
    holes: int = 0
    hole_radius_px: float = 12.0
    landmark_jitter_mm: float = 0.5
    landmarks_on_scan: bool = True

    def __post_init__(self):
        def real(name, lo, hi, lo_open, hi_open, text):
            value = getattr(self, name)
            if not _is_real(value) or not math.isfinite(value):
                raise InputError(f"RangeFinderConfig.{name} is {value!r}; it must be a finite number {text}")
            if (value <= lo if lo_open else value < lo) or (value >= hi if hi_open else value > hi):
                raise InputError(f"RangeFinderConfig.{name} is {value!r}; it must be {text}")
            object.__setattr__(self, name, float(value))  # plain float (numpy scalars -> JSON)

        def integer(name, lo, hi, text):
            value = getattr(self, name)
            if not _is_int(value) or not lo <= value <= hi:
                raise InputError(f"RangeFinderConfig.{name} is {value!r}; it must be an integer {text}")
            object.__setattr__(self, name, int(value))

        inf = math.inf
        real("distance_mm", 0.0, inf, True, True, "> 0 mm")
        integer("width", 1, 8192, "in [1, 8192] pixels")
        integer("height", 1, 8192, "in [1, 8192] pixels")
        real("field_of_view_deg", 0.0, 170.0, True, True, "in (0, 170) deg")
        real("noise_mm", 0.0, inf, False, True, ">= 0 mm")
        real("grazing_dropout_deg", 0.0, 90.0, True, False, "in (0, 90] deg")
        real("dark_luminance", 0.0, 1.0, False, False, "in [0, 1]")
        real("pose_deg", 0.0, 90.0, False, False, "in [0, 90] deg")
        integer("holes", 0, 10_000, "in [0, 10000]")
        real("hole_radius_px", 0.0, inf, True, True, "> 0 pixels")
        real("landmark_jitter_mm", 0.0, inf, False, True, ">= 0 mm")
        if not isinstance(self.landmarks_on_scan, bool):
            raise InputError(f"RangeFinderConfig.landmarks_on_scan is {self.landmarks_on_scan!r}; it must be a bool")

    @property
    def focal_px(self) -> float:
        """Focal length in pixels: (width / 2) / tan(field_of_view_deg / 2)."""
        return (self.width / 2.0) / math.tan(math.radians(self.field_of_view_deg) / 2.0)

    def to_json(self) -> str:
        """Canonical JSON (sorted keys) of all fields."""
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "RangeFinderConfig":
        """Inverse of :meth:`to_json`; unknown keys are an error."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"range finder config is not valid JSON: {exc}") from None
        if not isinstance(data, dict):
            raise InputError("range finder config JSON must be an object")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"range finder config has unknown keys {unknown}")
        return cls(**data)
