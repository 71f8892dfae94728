"""The reference warp of a group resampling (see :mod:`pipeline.geometry.resample`), pure numpy:
the group's mean landmark configuration (:class:`ReferenceFace`, :func:`mean_reference`), which
landmarks steer the warp (:func:`is_warp_control`) and the warp itself (:class:`LandmarkWarp`,
affine + Gaussian RBF).

Partial landmark sets. Faces of one group may carry different landmarks (any set holding the four
normalisation points, :data:`~pipeline.geometry.landmarks.REQUIRED_LANDMARKS`, is usable). The
reference then holds *every* name that some face carries, and its position for each name is the
mean over *all* faces of the face's own landmark where the face has it and, where it has not, the
position the face's warp predicts for it (the reference's point carried onto the face by the
:class:`LandmarkWarp` fitted to the landmarks the face shares with the reference) -- iterated to a
fixed point from the mean over the faces that carry the name (:func:`mean_reference`). Each face
is then warped by the controls it shares with the reference (``resample._warped``), so a face that
has more landmarks uses them all and one with the four normalisation points only is warped by
those four. Why not the intersection (the names every face has, the former rule): with subjects
annotated differently it shrinks to the four points and the whole group loses its landmarks. Why
not each name's plain mean over the faces that carry it: a name carried by few faces then sits
where *those* faces have it, which pulls the other faces' samples there off their anatomy.
Correspondence (mean / p95 mm, 20 faces, each landmark kept with p = 0.5 / 0.2, seed 0;
benchmarks/bench_landmarks.py ``--alternatives``):

=====================  ===========================  ===========================
reference              default cohort               ICT-FaceKit
=====================  ===========================  ===========================
intersection           1.66 / 4.11, 1.66 / 4.11     2.16 / 5.12, 2.16 / 5.12
per-name mean          1.46 / 3.50, 1.86 / 4.70     1.35 / 3.24, 1.72 / 4.08
imputed (this)         1.32 / 3.26, 1.48 / 3.57     1.26 / 2.95, 1.54 / 3.54
=====================  ===========================  ===========================

(full sets: cohort 1.14 / 2.84, ICT 1.14 / 2.79; the four points alone: 1.66 / 4.11, 2.16 / 5.12).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.errors import InputError
from pipeline.geometry.landmarks import REQUIRED_LANDMARKS
from pipeline.geometry.lattice import LatticeError, xy_of

#: Fixed-point iteration of :func:`mean_reference`: stop when no reference point moves more than
#: this (mm, normalised frame) in one step, or after MAX_REFERENCE_ITERATIONS steps. A name that c
#: of n faces carry converges about like ((n - c) / n) ** steps, slowly for rare names, but the
#: correspondence does not hang on the last digits: on 20 faces with p = 0.2 subsets, stopping
#: after 50 steps instead of at 1e-6 mm changed it by <= 0.004 / 0.014 mm (mean / p95).
REFERENCE_TOLERANCE_MM = 1e-3
MAX_REFERENCE_ITERATIONS = 100


class GroupReferenceError(InputError):
    """A landmark set cannot enter the group reference; the message names the subject and landmark."""


@dataclass(frozen=True, eq=False)
class ReferenceFace:
    """A reference landmark configuration (normally a group's mean), normalised frame.

    names : (k,) landmark names; xy : (k, 2) float64, mm; count : faces averaged into it;
    carried : (k,) int, how many of those faces carry each name themselves (empty: not recorded,
    e.g. a reference built by hand); the rest of the ``count`` faces entered it imputed
    (:func:`mean_reference`).
    """

    names: tuple[str, ...]
    xy: np.ndarray
    count: int = 1
    carried: tuple[int, ...] = ()

    def __post_init__(self):
        xy = np.asarray(self.xy, np.float64).reshape(-1, 2)
        if len(xy) != len(self.names) or not np.all(np.isfinite(xy)):
            raise ValueError("ReferenceFace needs one finite (x, y) per name")
        carried = tuple(int(c) for c in self.carried)
        if carried and len(carried) != len(self.names):
            raise ValueError(f"ReferenceFace.carried has {len(carried)} counts for {len(self.names)} names")
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "carried", carried)

    def landmarks(self) -> dict[str, np.ndarray]:
        return {n: self.xy[i].copy() for i, n in enumerate(self.names)}


def _checked_xy(landmarks: dict[str, np.ndarray], who: str) -> dict[str, np.ndarray]:
    """name -> (2,) float64 x-y of a set, checked: finite, with the four normalisation points."""
    try:
        out = xy_of(landmarks)
    except LatticeError as exc:
        raise GroupReferenceError(f"{who}: {exc.problem}") from None
    missing = [n for n in REQUIRED_LANDMARKS if n not in out]
    if missing:
        raise GroupReferenceError(f"{who}: missing landmark {missing[0]!r} needed for the group reference")
    return out


def mean_reference(landmark_sets: Iterable[dict[str, np.ndarray]], subject_ids: Sequence[str] | None = None,
                   warp: WarpRules | None = None) -> ReferenceFace:
    """The group's mean landmark configuration, from sets that may each lack different landmarks.

    landmark_sets : per face, name -> (3,) or (2,) float64, mm, normalised frame; each must hold
        the four normalisation points (:data:`~pipeline.geometry.landmarks.REQUIRED_LANDMARKS`).
    subject_ids : (faces,) str, named in error messages (default ``landmark set <i>``)
    warp : the constants of the warps that impute a face's missing landmarks (default
        :class:`WarpRules`; the resampling's own warp should use the same).
    Returns a :class:`ReferenceFace` with every name some face carries (sorted), each at the mean
    over all faces of the face's landmark or, where the face lacks it, the reference point carried
    onto the face by the :class:`LandmarkWarp` fitted (reference -> face) to the warp controls
    (:func:`is_warp_control`) they share; iterated from the mean over the carrying faces until no
    point moves more than :data:`REFERENCE_TOLERANCE_MM`. When every face carries every name this
    is the plain mean. Raises :class:`GroupReferenceError` naming the subject and the missing
    normalisation point or non-finite landmark.
    """
    raw = [dict(s) for s in landmark_sets]
    if not raw:
        raise ValueError("mean_reference needs at least one landmark set")
    if subject_ids is not None and len(subject_ids) != len(raw):
        raise ValueError(f"mean_reference got {len(subject_ids)} subject ids for {len(raw)} landmark sets")
    who = [str(subject_ids[i]) if subject_ids is not None else f"landmark set {i}" for i in range(len(raw))]
    sets = [_checked_xy(s, w) for s, w in zip(raw, who)]
    names = sorted(set().union(*sets))
    index = {n: i for i, n in enumerate(names)}
    has = np.array([[n in s for n in names] for s in sets])              # (faces, k) bool
    obs = np.zeros((len(sets), len(names), 2))                           # (faces, k, 2) mm
    for f, s in enumerate(sets):
        for n, v in s.items():
            obs[f, index[n]] = v
    carried = has.sum(axis=0)
    xy = (obs * has[..., None]).sum(axis=0) / carried[:, None]
    if has.all():
        return ReferenceFace(tuple(names), xy, len(sets), tuple(int(c) for c in carried))
    rules = WarpRules() if warp is None else warp
    controls = np.array([is_warp_control(n) for n in names])
    for _ in range(MAX_REFERENCE_ITERATIONS):
        total = np.zeros_like(xy)
        for f in range(len(sets)):
            if has[f].all():
                total += obs[f]
                continue
            use = has[f] & controls
            predicted = LandmarkWarp(xy[use], obs[f, use], rules)(xy)
            total += np.where(has[f][:, None], obs[f], predicted)
        new = total / len(sets)
        step = float(np.abs(new - xy).max())
        xy = new
        if step <= REFERENCE_TOLERANCE_MM:
            break
    return ReferenceFace(tuple(names), xy, len(sets), tuple(int(c) for c in carried))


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
