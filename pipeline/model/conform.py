"""Conforming a subject's fitted head to the subject's own scan beyond the resampled region
(issue 8, the ICT ground truth), numpy/scipy.

:func:`pipeline.model.fit.fitted_head` places the generic head's *inside* vertices on the resampled
face (the 90,000-point layout) and lets every other vertex follow them by a similarity plus a
thin-plate residual that fades over ``decay_mm``: beyond the resampled region -- the lower cheeks,
the jaw line and its underside, the chin, the sides of the face -- the head is the generic model's
shape, extrapolated. A scanned subject's scan usually shows much of that skin; this module pulls
it onto the scan:

1. **What may move** (``free``): every deformable vertex of the fit (not an eyeball or other rigid
   part) that is not an inside vertex. The inside vertices are held where the fit put them, so the
   resampled region is unchanged and the displacement field starts at zero across its border (the
   thin-plate energy is C1 there: no seam).
2. **What pairs with the scan** (``data``): of those, the *skin beyond the resampled region*
   (:func:`beyond`) -- not the mouth interior, the eyes, the vertices under the skin (the fit's
   shell: the lip lining, the nasal cavity, the socket behind the lids) or those over the resampled
   face that the fit left off it (the lid margins in the eye openings). Each pairs with its closest point on the scan surface only when it is
   nearer than ``capture_mm``, the normals differ by less than ``max_normal_deg`` and the closest
   point is not on a triangle at the scan's edge (its silhouette, a dropout hole): only surface the
   scan truly has pulls. The back of the head, the ears or the jaw's underside pair only where the
   scan saw them.
3. **How** (:func:`pipeline.geometry.registration.register`, no affine stage): the non-rigid ICP of
   the fit -- the displacement of the free vertices minimises the area-weighted squared distance
   of the paired vertices to their scan points plus ``l^4`` times its thin-plate energy, ``l``
   stepped from stiff to supple (``stiffness_mm``), with a decay term that fades the field to zero
   over about ``decay_mm`` away from the paired skin: the unseen parts follow smoothly.

:func:`conform_to_scan` returns the head and what happened (:class:`ScanConform`: the share of
the skin candidates that paired, their residual, the largest shift). Frames: the head and the scan
in one frame, mm (the rig stage gives the subject's normalised scan, ``normalize.usda``, with the
resampled face's head).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pipeline.geometry.registration import RegistrationRules, Surface, register

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ConformRules:
    """Constants of :func:`conform_to_scan` (lengths in mm).

    stiffness_mm : the thin-plate levels, stiff to supple (:class:`RegistrationRules`); iterations :
    ICP iterations per level at most; capture_mm : a vertex pairs with the scan only nearer than
    this; max_normal_deg : and only when its normal and the scan's differ by less than this;
    decay_mm : the displacement fades over about this far from the paired skin into unseen parts;
    min_pairs : fewer paired vertices than this leave the head as it is (nothing to conform to).
    """

    stiffness_mm: tuple[float, ...] = (16.0, 8.0, 4.0)
    iterations: int = 6
    capture_mm: float = 10.0
    max_normal_deg: float = 45.0
    decay_mm: float = 40.0
    min_pairs: int = 20

    def __post_init__(self):
        if not self.stiffness_mm or any(not s > 0 for s in self.stiffness_mm):
            raise ValueError(f"stiffness lengths must be > 0 mm, got {self.stiffness_mm}")
        for name in ("capture_mm", "decay_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.max_normal_deg < 90:
            raise ValueError(f"max_normal_deg must be in (0, 90), got {self.max_normal_deg}")

    @property
    def registration(self) -> RegistrationRules:
        return RegistrationRules(stiffness_mm=tuple(self.stiffness_mm), affine_iterations=0,
                                 iterations=self.iterations, capture_mm=self.capture_mm,
                                 max_normal_deg=self.max_normal_deg, decay_mm=self.decay_mm)


@dataclass(frozen=True)
class ScanConform:
    """The result of :func:`conform_to_scan`.

    head : (n, 3) float64 mm; paired : (n,) bool, the skin vertices that paired with the scan at
    the end; candidates : how many skin vertices could have (``data``); residual_mean_mm /
    residual_p95_mm : distance of the paired vertices to the scan after conforming; before_mean_mm :
    the same vertices' distance before; shift_max_mm / shift_mean_mm : how far vertices moved (max
    over all, mean over the paired).
    """

    head: np.ndarray
    paired: np.ndarray
    candidates: int
    residual_mean_mm: float
    residual_p95_mm: float
    before_mean_mm: float
    shift_max_mm: float
    shift_mean_mm: float

    @property
    def share(self) -> float:
        """The share of the skin candidates conformed to the scan."""
        return int(self.paired.sum()) / max(self.candidates, 1)

    def summary(self) -> dict:
        """Plain figures for a report or provenance notes."""
        return {"conformed_vertices": int(self.paired.sum()), "candidates": self.candidates,
                "conformed_share": self.share, "residual_mean_mm": self.residual_mean_mm,
                "residual_p95_mm": self.residual_p95_mm, "before_mean_mm": self.before_mean_mm,
                "shift_max_mm": self.shift_max_mm, "shift_mean_mm": self.shift_mean_mm}


def outside_skin(n: int, inside: np.ndarray, groups: np.ndarray, shell: np.ndarray,
                 excluded: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(free, data) (n,) bool for :func:`conform_to_scan` from a fit's correspondence (module
    docstring, steps 1-2): free = deformable (``groups < 0``) and not inside; data = free, not in
    ``shell`` and not ``excluded`` (e.g. the model's mouth interior and eyes)."""
    free = np.asarray(groups) < 0
    free[np.asarray(inside, np.int64)] = False
    data = free.copy()
    data[np.asarray(shell, np.int64)] = False
    if excluded is not None:
        data &= ~np.asarray(excluded, bool)
    return free, data


def beyond(head: np.ndarray, surface: Surface, capture_mm: float) -> np.ndarray:
    """(n,) bool: the vertices whose closest point on ``surface`` (the resampled face, its grid's
    outer ring as border) lies on its edge or farther than ``capture_mm``: the skin *beyond* the
    resampled region. The others (eye-opening lid margins, nostrils, anything over the resampled
    face that the fit chose not to place) are not conformed: the scan there is the face's own
    surface (an eyeball, a nostril's floor) that the fit deliberately left them off."""
    foot = surface.closest(np.asarray(head, np.float64), capture_mm)
    return foot.border | ~(foot.distance < capture_mm)


def oriented(points: np.ndarray, triangles: np.ndarray, toward=(0.0, 0.0, 1.0)) -> np.ndarray:
    """The triangles wound so that their normals point out of the surface: for a closed mesh
    (every edge shared by two triangles) outward by the signed volume, else toward ``toward`` on
    the (area-weighted) average -- a range image or the front of a face seen from +Z."""
    tri = np.asarray(triangles, np.int64)
    if not len(tri):
        return tri
    p = np.asarray(points, np.float64)
    cross = np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]])
    _, counts = _edge_counts(tri)
    if (counts == 2).all():
        score = float(np.einsum("ij,ij->", p[tri[:, 0]] - p.mean(axis=0), cross))
    else:
        score = float(cross.sum(axis=0) @ np.asarray(toward, np.float64))
    return tri if score >= 0 else tri[:, ::-1].copy()


def boundary_vertices(n: int, triangles: np.ndarray) -> np.ndarray:
    """(n,) bool: the vertices on an edge used by one triangle only (the surface's outline and the
    rims of its holes) -- feet on triangles touching them may lie beyond what was scanned."""
    edges, counts = _edge_counts(np.asarray(triangles, np.int64))
    out = np.zeros(n, bool)
    out[edges[counts == 1].ravel()] = True
    return out


def _edge_counts(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The undirected edges of triangles, (e, 2) int64 (low, high), and how many triangles use each."""
    if not len(tri):
        return np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
    a = np.concatenate([tri[:, 0], tri[:, 1], tri[:, 2]])
    b = np.concatenate([tri[:, 1], tri[:, 2], tri[:, 0]])
    low, high = np.minimum(a, b), np.maximum(a, b)
    base = int(high.max()) + 1
    keys, counts = np.unique(low * base + high, return_counts=True)
    return np.stack([keys // base, keys % base], axis=1), counts


def scan_surface(points: np.ndarray, triangles: np.ndarray, toward=(0.0, 0.0, 1.0)) -> Surface:
    """A scan as a :class:`Surface` for :func:`conform_to_scan`: its triangles :func:`oriented`,
    the vertices of its outline and hole rims marked as border; unused points dropped."""
    p = np.asarray(points, np.float64)
    tri = oriented(p, triangles, toward)
    used = np.unique(tri)
    index = np.full(len(p), -1, np.int64)
    index[used] = np.arange(len(used))
    tri = index[tri]
    return Surface(p[used], tri, boundary_vertices(len(used), tri))


def conform_to_scan(head: np.ndarray, faces: np.ndarray, scan: Surface, free: np.ndarray, data: np.ndarray,
                    rules: ConformRules = ConformRules()) -> ScanConform:
    """The head with its free vertices conformed to the scan (module docstring).

    head : (n, 3) float64 mm; faces : (m, 3) int64 its triangles (wound outward); scan : the scan
    surface (:func:`scan_surface`), same frame; free, data : (n,) bool (:func:`outside_skin`).
    Fewer than ``rules.min_pairs`` pairs: the head comes back unchanged (paired all False).
    """
    x = np.asarray(head, np.float64)
    n = len(x)
    free = np.asarray(free, bool)
    data = np.asarray(data, bool) & free
    candidates = int(data.sum())
    unchanged = ScanConform(x.copy(), np.zeros(n, bool), candidates, float("nan"), float("nan"), float("nan"), 0.0, 0.0)
    if candidates < rules.min_pairs or not len(scan.triangles):
        return unchanged
    before = scan.closest(x[data], rules.capture_mm)
    try:
        reg = register(x, faces, scan, data=data, deformable=free, rules=rules.registration)
    except ValueError as exc:  # fewer than 4 pairs
        log.info("scan conform: %s; the head is left as fitted", exc)
        return unchanged
    paired = reg.paired & data
    if paired.sum() < rules.min_pairs:
        return unchanged
    out = reg.points
    residual = reg.foot.distance[paired]
    was = np.full(n, np.nan)
    was[data] = before.distance
    shift = np.linalg.norm(out - x, axis=1)
    return ScanConform(out, paired, candidates, float(residual.mean()), float(np.percentile(residual, 95)),
                       float(np.nanmean(np.where(np.isfinite(was[paired]), was[paired], np.nan))),
                       float(shift.max()), float(shift[paired].mean()))
