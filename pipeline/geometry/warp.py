"""The reference warp of a group resampling (see :mod:`pipeline.geometry.resample`), pure numpy:
the group's mean landmark configuration (:class:`ReferenceFace`), which landmarks steer the warp
(:func:`is_warp_control`) and the warp itself (:class:`LandmarkWarp`, affine + Gaussian RBF)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np


@dataclass(frozen=True, eq=False)
class ReferenceFace:
    """A reference landmark configuration (normally a group's mean), normalised frame.

    names : (k,) landmark names; xy : (k, 2) float64, mm; count : faces averaged into it
    """

    names: tuple[str, ...]
    xy: np.ndarray
    count: int = 1

    def __post_init__(self):
        xy = np.asarray(self.xy, np.float64).reshape(-1, 2)
        if len(xy) != len(self.names) or not np.all(np.isfinite(xy)):
            raise ValueError("ReferenceFace needs one finite (x, y) per name")
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "names", tuple(self.names))

    def landmarks(self) -> dict[str, np.ndarray]:
        return {n: self.xy[i].copy() for i, n in enumerate(self.names)}


def mean_reference(landmark_sets: Iterable[dict[str, np.ndarray]]) -> ReferenceFace:
    """The mean x-y of the landmarks every set has. Sets : name -> (3,) or (2,) mm, normalised."""
    sets = [dict(s) for s in landmark_sets]
    if not sets:
        raise ValueError("mean_reference needs at least one landmark set")
    names = sorted(set.intersection(*(set(s) for s in sets)))
    xy = np.array([[np.asarray(s[n], np.float64)[:2] for n in names] for s in sets]).mean(axis=0)
    return ReferenceFace(tuple(names), xy.reshape(-1, 2), len(sets))


#: The iBUG jaw points that steer the warp: the chin's part of the jaw line (ibug:8 is stored as
#: ``chin``), which faces the scanner, unlike the rest of the jaw line.
CHIN_JAW_POINTS = range(6, 11)


def is_warp_control(name: str) -> bool:
    """Landmarks that steer the reference warp: all but the face contour (``contour_*``) and the
    iBUG jaw line from the ears to the chin (``ibug:0`` - ``ibug:5``, ``ibug:11`` - ``ibug:16``),
    which lies on the silhouette, where scans and annotations are least reliable. The jaw points
    round the chin (``ibug:6`` - ``ibug:10``, :data:`CHIN_JAW_POINTS`; ibug:8 is ``chin``) face a
    frontal scanner and are kept: with only the chin point, the chin patches of iBUG-annotated
    faces followed the lower lip and the chin point alone (ICT-FaceKit p95 there 3.4-4.3 mm,
    2.0-2.6 mm with them). Using the whole jaw line is worse (the silhouette points)."""
    if name.startswith("contour_"):
        return False
    if name.startswith("ibug:"):
        k = int(name[5:])
        return k > 16 or k in CHIN_JAW_POINTS
    return True


@dataclass(frozen=True)
class WarpRules:
    """sigma_mm : width of the Gaussian radial basis functions (mm, normalised frame; about 0.6 x
    the normalised mouth width); smoothing : ridge added to the unit-diagonal kernel matrix (the
    warp then follows the landmarks closely but not exactly, which keeps it smooth where
    landmarks crowd and averages out annotation jitter).

    Defaults chosen on the default cohort and a *tuning* set of ICT-FaceKit identities (seed 1,
    not the seed-0 identities the tests measure): (25 mm, 0.1) gave cohort 1.15 / 2.87 mm and
    tuning ICT 1.43 / 3.62 mm (mean / p95); (30 mm, 0.5) gives 1.14 / 2.84 and, with the chin
    jaw points (:func:`is_warp_control`), 1.25 / 3.21. Wider (35 mm) helps ICT a little more but
    makes the cohort worse; much less smoothing (0.01) overfits the jitter on both."""

    sigma_mm: float = 30.0
    smoothing: float = 0.5

    def __post_init__(self):
        if not self.sigma_mm > 0 or not self.smoothing >= 0:
            raise ValueError(f"WarpRules needs sigma_mm > 0 and smoothing >= 0, got {self}")


class LandmarkWarp:
    """A smooth map of the plane with f(src_k) ~= dst_k: least-squares affine plus Gaussian RBFs.

    src, dst : (k, 2) float64, mm, k >= 3 points not all collinear.
    """

    def __init__(self, src: np.ndarray, dst: np.ndarray, rules: WarpRules = WarpRules()):
        self.src = np.asarray(src, np.float64).reshape(-1, 2)
        dst = np.asarray(dst, np.float64).reshape(-1, 2)
        if len(self.src) < 3 or len(dst) != len(self.src):
            raise ValueError("LandmarkWarp needs k >= 3 matching point pairs")
        self.sigma = float(rules.sigma_mm)
        p = np.column_stack([np.ones(len(self.src)), self.src])
        self.affine, *_ = np.linalg.lstsq(p, dst, rcond=None)
        kernel = self._kernel(self.src) + rules.smoothing * np.eye(len(self.src))
        self.weights = np.linalg.solve(kernel, dst - p @ self.affine)

    def _kernel(self, q: np.ndarray) -> np.ndarray:
        d2 = (q**2).sum(axis=1)[:, None] + (self.src**2).sum(axis=1)[None, :] - 2.0 * q @ self.src.T
        return np.exp(-np.maximum(d2, 0.0) / self.sigma**2)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """points : (n, 2) -> (n, 2) float64."""
        q = np.asarray(points, np.float64).reshape(-1, 2)
        out = self.affine[0] + q @ self.affine[1:]
        for s in range(0, len(q), 8192):  # bounds the (chunk, k) kernel matrix
            out[s:s + 8192] += self._kernel(q[s:s + 8192]) @ self.weights
        return out
