"""The eyes in a rig's sockets (issue 9 items 2 and 3), pure numpy: where each eyeball goes, how
big it is, and the lids made to clear it over the supported gaze range.

Conventions (those of :mod:`pipeline.model.expression`): the head frame, mm, +x the subject's
left, +y up, +z out of the face; side ``'L'`` is the eye at +x. The eye's own frame (the eye
meshes of :func:`pipeline.model.eye.eye_meshes`): origin = the rotation centre, +z = the optical
axis; in primary position (the identity rotation) the optical axis is the head's +z.

**Placement** (:func:`place_eyes`), per eye, from the rig head *before* the generic model's eyeball
helpers are removed and from its eye landmarks:

* the helper sphere: a least-squares sphere through the helper's vertices (the fit moves them
  rigidly up to scale, so the residual is ~0.005 mm): centre ``c_h`` and radius ``r_h``;
* size: ``anatomy.scaled(r_h / reference_radius)`` (``reference_radius`` = the generic model's own
  helper radius, 14.95 mm for hm08: the face's socket relative to the generic one), which
  :meth:`pipeline.model.eye.EyeAnatomy.scaled` clamps to anthropometric limits; the factor asked
  for and the one applied are both reported;
* rotation centre: concentric with the helper sphere in x and y, and in depth such that the
  corneal apex keeps the helper's proportion: ``apex = c_h + r_h * (13.5 / reference_radius)``
  along +z, so on the generic head the rotation centre *is* the helper's centre. The hm08 lids
  are modelled round the helper sphere (their shell is concentric with it), so a concentric eye
  needs the least lid correction: tried on the generic head, an eye centred on the palpebral
  fissure instead (1.1 mm lateral, 1.9 mm lower) needed pushes of up to 3.7 mm against 2.1 mm;
* the eye corners and lid points give the palpebral fissure's centre (mean x of the corners, mean
  y of the upper and lower lid points), reported as :meth:`EyePlacement.fissure_offset_mm` (on
  hm08 the fissure centre lies 1.1 mm lateral and 1.9 mm below the socket centre);
* the interpupillary distance (between the rotation centres, which is the IPD at far fixation)
  follows the face.

**Eye openings** (:func:`fit_rig_eyes`): the hm08 lids tuck their inner edge *into* the helper
sphere (the lid wraps round into the socket lining), so an anatomical eyeball intersects that
inner edge. The checked poses are every gaze on a grid over the supported range (lids following
gaze, :func:`gaze_poses`) times the lid AU weight sets :data:`LID_WEIGHT_SETS` (with and without
AU5, AU7, AU43, AU45, blinks at several weights). Two steps:

1. :func:`conform_lids`, on the *rest* poses (gaze only, its lid-coupling tokens included): every
   head vertex near an eye that comes closer to the rotation centre than the eyeball surface in
   its direction plus ``clearance`` is pushed radially outward in the *neutral* head by its worst
   deficit (edge midpoints push both ends; spread over the one-ring, never shrinking below what a
   vertex needs itself); repeated until every rest pose clears. The inner lid surface then lies
   against the eyeball: the lid margins sit on it.
2. :func:`correct_offsets`, on all poses: where an expression pose still touches, the AU with the
   largest weight in it gets its offset at that vertex moved outward by ``deficit / weight``
   (bilateral and sided tokens together). Linear blend shapes move each lid vertex on a straight
   line, a chord that cuts the cornea's bulge in mid-blink; correcting the offset closes the lid
   further out instead of bulging the open lid (a neutral push for a mid-blink deficit made
   spikes on the demo's fitted faces: 10 mm on the average female, 4.8 mm with this split).

**Clearance** (:func:`eye_clearance`) is the radial gap: for a point ``p`` in the eye's frame,
``|p| - rho(angle(p, +z))`` with ``rho`` the eyeball's radial profile
(:class:`EyeProfile`: the largest radius of the sclera and cornea vertices per angle from the
optical axis, made non-increasing away from the axis, so it bounds the meshes' surface from
outside). A positive gap means the point is outside the sclera and the cornea. Edge midpoints of
the head can be passed as points too (a chord between two outside vertices can dip inside).
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import InputError

log = logging.getLogger(__name__)

SIDES = ("L", "R")
#: Default gap between a lid vertex and the eyeball, mm (covers the chord of a 2 mm lid edge over
#: the cornea, ~0.07 mm, and float32 rounding).
DEFAULT_CLEARANCE_MM = 0.2
#: Extra push beyond a vertex's deficit, mm (so the next round does not chase 1e-6 mm deficits).
PUSH_MARGIN_MM = 0.01
#: Head vertices closer than this to a rotation centre (in the neutral head) are checked, mm.
NEAR_EYE_MM = 20.0
#: Profile resolution: angle bins from the optical axis.
PROFILE_BINS = 181


class EyePlacementError(InputError):
    """The eyes cannot be placed in this head (one line; the caller adds the file)."""


@dataclass(frozen=True)
class SocketSphere:
    """A least-squares sphere through one eyeball helper: centre (3,) float64 mm (head frame),
    radius mm, residual_mm = the largest |distance - radius| of its vertices."""

    centre: np.ndarray
    radius: float
    residual_mm: float


def fit_sphere(points: np.ndarray) -> SocketSphere:
    """The least-squares sphere (algebraic fit, |p|^2 = 2 c.p + k) through (n >= 4, 3) points."""
    p = np.asarray(points, np.float64)
    a = np.column_stack([2.0 * p, np.ones(len(p))])
    x, *_ = np.linalg.lstsq(a, (p ** 2).sum(axis=1), rcond=None)
    centre = x[:3]
    radius = float(np.sqrt(x[3] + centre @ centre))
    residual = float(np.abs(np.linalg.norm(p - centre, axis=1) - radius).max())
    return SocketSphere(centre, radius, residual)


def socket_spheres(vertices: np.ndarray, eye_mask: np.ndarray) -> dict[str, SocketSphere]:
    """The two helper spheres of ``vertices`` (n, 3) mm under the (n,) bool ``eye_mask``: 'L' the
    helper at +x (the subject's left), 'R' at -x. EyePlacementError when a side has < 4 vertices."""
    v = np.asarray(vertices, np.float64)
    mask = np.asarray(eye_mask, bool)
    out = {}
    for side, on_side in (("L", v[:, 0] > 0), ("R", v[:, 0] < 0)):
        sel = mask & on_side
        if sel.sum() < 4:
            raise EyePlacementError(f"the eye region has {int(sel.sum())} vertices on the {side} side "
                                    "(an eyeball helper needs at least 4)")
        out[side] = fit_sphere(v[sel])
    return out


# --------------------------------------------------------------------------- the eyeball's outline


@dataclass(frozen=True)
class EyeProfile:
    """The eyeball's radial outline about its rotation centre.

    angles : (k,) float64 rad from the optical axis (0 .. pi, evenly spaced)
    radius : (k,) float64 mm, non-increasing: the largest radius of the sclera and cornea at that
        angle or any larger one (so ``radius_at`` bounds the surface from outside)
    """

    angles: np.ndarray
    radius: np.ndarray

    @classmethod
    def from_meshes(cls, meshes: Mapping[str, object], parts: Sequence[str] = ("sclera", "cornea"),
                    bins: int = PROFILE_BINS) -> EyeProfile:
        """From :func:`pipeline.model.eye.eye_meshes` (eye-local frame): the vertices of ``parts``
        binned by angle from +z, the maximum radius per bin, then the running maximum from the
        back to the front (empty bins take their neighbour's value)."""
        points = np.concatenate([np.asarray(meshes[p].vertices, np.float64) for p in parts])
        r = np.linalg.norm(points, axis=1)
        keep = r > 0
        alpha = np.arccos(np.clip(points[keep, 2] / r[keep], -1.0, 1.0))
        angles = np.linspace(0.0, np.pi, bins)
        index = np.clip(np.rint(alpha / np.pi * (bins - 1)).astype(int), 0, bins - 1)
        radius = np.zeros(bins)
        np.maximum.at(radius, index, r[keep])
        # a bin with no vertex borrows its neighbour's value (both sides, conservative)
        radius = np.maximum(radius, np.maximum(np.r_[radius[1:], 0.0], np.r_[0.0, radius[:-1]]))
        radius = np.maximum.accumulate(radius[::-1])[::-1]
        return cls(angles, radius)

    def radius_at(self, alpha: np.ndarray) -> np.ndarray:
        """(...,) mm outline radius at angles ``alpha`` (rad from the optical axis)."""
        return np.interp(alpha, self.angles, self.radius)

    @property
    def apex_mm(self) -> float:
        return float(self.radius[0])


def rotate(quaternions: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate (3,) or (n, 3) ``vectors`` by (4,) or (r, 4) unit quaternions (w, x, y, z):
    (r, n, 3) (or the broadcast shape), float64."""
    q = np.asarray(quaternions, np.float64)
    v = np.asarray(vectors, np.float64)
    w, u = q[..., :1], q[..., 1:]
    if q.ndim == 2 and v.ndim == 2:
        w, u, v = w[:, None], u[:, None], v[None]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def eye_clearance(points: np.ndarray, centre: np.ndarray, profile: EyeProfile,
                  quaternion: np.ndarray | None = None) -> np.ndarray:
    """(n,) float64 mm radial gap of head-frame ``points`` (n, 3) from an eyeball at ``centre``
    (3,) rotated by ``quaternion`` (4,) w, x, y, z (None: primary position): positive outside
    the sclera and cornea (module docstring)."""
    d = np.asarray(points, np.float64) - np.asarray(centre, np.float64)
    axis = np.array([0.0, 0.0, 1.0]) if quaternion is None else rotate(quaternion, [0.0, 0.0, 1.0])
    r = np.linalg.norm(d, axis=1)
    cos = np.divide(d @ axis, r, out=np.ones_like(r), where=r > 0)
    return r - profile.radius_at(np.arccos(np.clip(cos, -1.0, 1.0)))


# --------------------------------------------------------------------------- placement


@dataclass(frozen=True)
class EyePlacement:
    """Where the eyes of one rig go (module docstring).

    centres : side -> (3,) float64 mm rotation centre, head frame
    anatomy : side -> the scaled EyeAnatomy (pipeline.model.eye)
    scale_requested : side -> r_h / reference_radius; scale_applied : side -> the factor of
        ``anatomy`` (after the anthropometric clamp)
    sockets : side -> the helper's SocketSphere
    fissure : side -> (2,) float64 mm (x, y) of the palpebral fissure's centre (mean x of the eye
        corners, mean y of the upper and lower lid points), for the report
    """

    centres: dict[str, np.ndarray]
    anatomy: dict[str, object]
    scale_requested: dict[str, float]
    scale_applied: dict[str, float]
    sockets: dict[str, SocketSphere]
    fissure: dict[str, np.ndarray]

    def fissure_offset_mm(self, side: str) -> np.ndarray:
        """(2,) mm: the fissure centre minus the rotation centre in x and y."""
        return self.fissure[side] - self.centres[side][:2]

    @property
    def interpupillary_mm(self) -> float:
        """Distance between the rotation centres, mm (the IPD at far fixation)."""
        return float(np.linalg.norm(self.centres["L"] - self.centres["R"]))

    @property
    def cyclopean(self) -> np.ndarray:
        """(3,) float64 mm: the midpoint of the rotation centres (origin of gaze angles)."""
        return 0.5 * (self.centres["L"] + self.centres["R"])


def _landmark(landmarks: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    if name not in landmarks:
        raise EyePlacementError(f"the head has no {name!r} landmark (eye placement needs the eye corners and "
                                "the upper and lower lid points)")
    return np.asarray(landmarks[name], np.float64)


def place_eyes(vertices: np.ndarray, eye_mask: np.ndarray, landmarks: Mapping[str, np.ndarray], anatomy,
               reference_radius: float) -> EyePlacement:
    """Place both eyes (module docstring).

    vertices : (n, 3) mm, the rig head with its eyeball helpers (head frame)
    eye_mask : (n,) bool, the helpers' vertices (the generic model's region 'eyes')
    landmarks : name -> (3,) mm on ``vertices``: eye_inner_l/r, eye_outer_l/r (required) and
        eye_upper_l/r, eye_lower_l/r (the fissure's height; the corners' when absent)
    anatomy : the unscaled :class:`pipeline.model.eye.EyeAnatomy`
    reference_radius : mm, the generic model's helper radius (its own :func:`socket_spheres`)
    """
    if not reference_radius > 0:
        raise EyePlacementError(f"reference helper radius {reference_radius!r} must be positive")
    sockets = socket_spheres(vertices, eye_mask)
    centres, scaled, asked, applied, fissure = {}, {}, {}, {}, {}
    for side in SIDES:
        s = side.lower()
        inner, outer = _landmark(landmarks, f"eye_inner_{s}"), _landmark(landmarks, f"eye_outer_{s}")
        lids = [landmarks[f"eye_{k}_{s}"] for k in ("upper", "lower") if f"eye_{k}_{s}" in landmarks]
        upper, lower = (np.asarray(lids[0]), np.asarray(lids[1])) if len(lids) == 2 else (inner, outer)
        factor = sockets[side].radius / reference_radius
        eye = anatomy.scaled(factor)
        asked[side] = float(factor)
        applied[side] = float(eye.apex_to_rotation_centre_mm / anatomy.apex_to_rotation_centre_mm)
        c_h, r_h = sockets[side].centre, sockets[side].radius
        apex_z = c_h[2] + r_h * anatomy.apex_to_rotation_centre_mm / reference_radius
        centres[side] = np.array([c_h[0], c_h[1], apex_z - eye.apex_to_rotation_centre_mm])
        fissure[side] = np.array([0.5 * (inner[0] + outer[0]), 0.5 * (upper[1] + lower[1])])
        scaled[side] = eye
    if not centres["L"][0] > centres["R"][0]:
        raise EyePlacementError(f"the left eye's centre (x = {centres['L'][0]:.1f} mm) is not on the +x side of "
                                f"the right one's ({centres['R'][0]:.1f} mm)")
    return EyePlacement(centres, scaled, asked, applied, sockets, fissure)


# --------------------------------------------------------------------------- eye openings


@dataclass(frozen=True)
class Poses:
    """The poses a clearance is checked in, as arrays (one row per pose).

    tokens : the AU tokens weighted; weights : (p, len(tokens)) float64 AU weights of the head
    rotations : side -> (p, 4) float64 unit quaternions w, x, y, z of that eye (a side not given
        stays in primary position)
    """

    tokens: tuple[str, ...]
    weights: np.ndarray
    rotations: Mapping[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def build(cls, rotations: Mapping[str, np.ndarray], weights: Sequence[Mapping[str, float]]) -> Poses:
        """From per-pose rotations (side -> (p, 4)) and per-pose weights (p mappings token -> weight)."""
        tokens = tuple(sorted({t for w in weights for t in w}))
        column = {t: j for j, t in enumerate(tokens)}
        array = np.zeros((len(weights), len(tokens)))
        for i, w in enumerate(weights):
            for t, x in w.items():
                array[i, column[t]] = float(x)
        return cls(tokens, array, {s: np.asarray(q, np.float64).reshape(-1, 4) for s, q in rotations.items()})

    def __len__(self) -> int:
        return len(self.weights)

    def subset(self, rows: np.ndarray) -> Poses:
        """The poses at ``rows`` (a bool mask or indices)."""
        return Poses(self.tokens, self.weights[rows], {s: q[rows] for s, q in self.rotations.items()})

    def __add__(self, other: Poses) -> Poses:
        """Both sets of poses (tokens merged; a token one side lacks weighs 0 there)."""
        tokens = tuple(sorted(set(self.tokens) | set(other.tokens)))

        def widen(p: Poses) -> np.ndarray:
            w = np.zeros((len(p), len(tokens)))
            for j, t in enumerate(p.tokens):
                w[:, tokens.index(t)] = p.weights[:, j]
            return w

        sides = set(self.rotations) | set(other.rotations)
        ident = np.array([1.0, 0.0, 0.0, 0.0])
        rot = {s: np.concatenate([p.rotations.get(s, np.tile(ident, (len(p), 1))) for p in (self, other)])
               for s in sides}
        return Poses(tokens, np.concatenate([widen(self), widen(other)]), rot)

    def at_rest(self, moving: Sequence[str]) -> np.ndarray:
        """(p,) bool: the poses in which none of ``moving`` has a weight."""
        cols = [j for j, t in enumerate(self.tokens) if t in set(moving)]
        return ~(self.weights[:, cols] != 0).any(axis=1) if cols else np.ones(len(self), bool)


@dataclass(frozen=True)
class LidFit:
    """What :func:`conform_lids` did: vertices (n, 3) float32 the corrected neutral head; pushed
    (k,) int64 the moved vertices; push_mm (k,) their displacement lengths; min_clearance_mm the
    smallest gap over every checked pose afterwards (>= clearance unless rounds ran out); rounds."""

    vertices: np.ndarray
    pushed: np.ndarray
    push_mm: np.ndarray
    min_clearance_mm: float
    rounds: int


#: Poses evaluated at once (bounds memory: chunk x vertices x 3 float64).
_CHUNK = 256


def _gaps(vertices: np.ndarray, aus: Mapping[str, np.ndarray], centres: Mapping[str, np.ndarray],
          profiles: Mapping[str, EyeProfile], poses: Poses, ids: np.ndarray, chunk: int = _CHUNK,
          below: float = np.inf, only: np.ndarray | None = None):
    """Yield (pose slice, side, gaps (c, k), posed) over the poses; ``posed(rows, points)`` gives
    the posed positions (len, 3) of points (indices into ``ids``) in poses ``rows`` (global rows).

    below : mm; a point that cannot come nearer than this to a side's eyeball in any pose (its
    neutral distance from the centre, less the longest path a pose can move it -- over the poses,
    the largest sum over tokens of its offset length times the token's weight --, less the outline's apex
    radius) gets gap +inf for that side without being evaluated. Gaps below ``below`` are exactly
    those of ``below = inf`` (every point evaluated). only : (len(ids),) bool or None: the points
    evaluated at all (the rest +inf; a caller's repeat round passes the points that moved)."""
    base = np.asarray(vertices, np.float64)[ids]
    offsets = np.stack([np.asarray(aus[t], np.float64)[ids] for t in poses.tokens]) if poses.tokens else \
        np.zeros((0, len(ids), 3))
    reach = (np.abs(poses.weights) @ np.linalg.norm(offsets, axis=2)).max(axis=0) if len(poses) and poses.tokens \
        else np.zeros(len(ids))
    evaluated = np.ones(len(ids), bool) if only is None else np.asarray(only, bool)
    z = np.array([0.0, 0.0, 1.0])

    def posed(rows: np.ndarray, points: np.ndarray) -> np.ndarray:
        return base[points] + np.einsum("it,tid->id", poses.weights[rows], offsets[:, points])

    columns = {side: np.flatnonzero(evaluated & (np.linalg.norm(base - centre, axis=1) - reach
                                                 - profiles[side].apex_mm < below + 1e-6))
               for side, centre in centres.items()}
    rest = {side: base[columns[side]] - centre for side, centre in centres.items()}
    moves = {side: offsets[:, cols].reshape(len(offsets), -1) for side, cols in columns.items()}
    for start in range(0, len(poses), chunk):
        sl = slice(start, min(start + chunk, len(poses)))
        for side, centre in centres.items():
            cols = columns[side]
            gap = np.full((sl.stop - sl.start, len(ids)), np.inf)
            if len(cols):
                q = poses.rotations.get(side)
                axes = np.broadcast_to(z, (sl.stop - sl.start, 3)) if q is None else rotate(q[sl], z)
                d = np.repeat(rest[side][None], sl.stop - sl.start, axis=0)
                if len(offsets):    # the blend-shape sum as one BLAS product (einsum's loops took most of the time)
                    d += (poses.weights[sl] @ moves[side]).reshape(d.shape)
                r = np.sqrt(np.einsum("pkd,pkd->pk", d, d))
                cos = np.divide(np.matmul(d, axes[:, :, None])[..., 0], r, out=np.ones_like(r), where=r > 0)
                gap[:, cols] = r - profiles[side].radius_at(np.arccos(np.clip(cos, -1.0, 1.0)))
            yield sl, side, gap, posed


def _edges_touching(points: np.ndarray | None, edges: np.ndarray) -> np.ndarray | None:
    """(e,) bool: the edges with an end among ``points`` ((k,) bool; None: every edge, as None)."""
    return None if points is None else points[edges].any(axis=1)


def near_eye_vertices(vertices: np.ndarray, centres: Mapping[str, np.ndarray], radius: float = NEAR_EYE_MM) -> np.ndarray:
    """(k,) int64 ids of the vertices within ``radius`` mm of a rotation centre."""
    v = np.asarray(vertices, np.float64)
    near = np.zeros(len(v), bool)
    for c in centres.values():
        near |= np.linalg.norm(v - c, axis=1) < radius
    return np.flatnonzero(near)


def _local_edges(faces: np.ndarray, ids: np.ndarray, n: int) -> np.ndarray:
    local = np.full(n, -1)
    local[ids] = np.arange(len(ids))
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(local[e], axis=1), axis=0)
    return e[(e >= 0).all(axis=1)]


def min_clearance(vertices: np.ndarray, aus: Mapping[str, np.ndarray], centres: Mapping[str, np.ndarray],
                  profiles: Mapping[str, EyeProfile], poses: Poses, ids: np.ndarray | None = None,
                  faces: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """The smallest radial gap (mm) of the head's vertices ``ids`` (default: those within
    NEAR_EYE_MM of a centre) from either eyeball over ``poses``, and (n_ids,) the per-vertex
    minimum. With ``faces``, the midpoints of the edges among ``ids`` are checked too (their
    gaps enter the returned minimum, not the per-vertex array)."""
    v = np.asarray(vertices, np.float64)
    if ids is None:
        ids = near_eye_vertices(v, centres)
    per_vertex = np.full(len(ids), np.inf)
    for _, _, gap, _ in _gaps(v, aus, centres, profiles, poses, ids):
        per_vertex = np.minimum(per_vertex, gap.min(axis=0))
    best = float(per_vertex.min()) if len(ids) else np.inf
    if faces is not None:
        edges = _local_edges(np.asarray(faces, np.int64), ids, len(v))
        mids = 0.5 * (v[ids[edges[:, 0]]] + v[ids[edges[:, 1]]])
        for _, _, gap, _ in _gaps(mids, _edge_aus(aus, poses, ids, edges), centres, profiles, poses, np.arange(len(mids)),
                                  below=best):
            best = min(best, float(gap.min()))
    return best, per_vertex


def _edge_aus(aus, poses: Poses, ids: np.ndarray, e: np.ndarray) -> dict[str, np.ndarray]:
    return {t: 0.5 * (np.asarray(aus[t], np.float64)[ids[e[:, 0]]] + np.asarray(aus[t], np.float64)[ids[e[:, 1]]])
            for t in poses.tokens}


def conform_lids(vertices: np.ndarray, faces: np.ndarray, aus: Mapping[str, np.ndarray],
                 centres: Mapping[str, np.ndarray], profiles: Mapping[str, EyeProfile], poses: Poses,
                 clearance: float = DEFAULT_CLEARANCE_MM, spread: int = 2, max_rounds: int = 12) -> LidFit:
    """Push the lid and socket vertices that come closer than ``clearance`` to an eyeball in any
    of ``poses`` outward in the neutral head (module docstring): each along the radial direction
    (from that eye's rotation centre) of its posed position in its worst pose, by its deficit
    there, spread over the one-ring; repeated until every pose clears.

    vertices : (n, 3) mm the head without the eyeball helpers; faces : (m, 3) its triangles;
    aus : token -> (n, 3) offsets (only ``poses.tokens`` are read); centres, profiles :
    side -> rotation centre (3,) / EyeProfile. Returns a :class:`LidFit`."""
    v = np.asarray(vertices, np.float64).copy()
    faces = np.asarray(faces, np.int64)
    ids = near_eye_vertices(v, centres)
    e = _local_edges(faces, ids, len(v))
    total = np.zeros((len(ids), 3))
    rounds = 0
    pushed = None       # after the first round only the points pushed can have come short
    for rounds in range(1, max_rounds + 1):
        deficit = np.zeros(len(ids))
        direction = np.zeros((len(ids), 3))
        for sl, side, gap, posed in _gaps(v, aus, centres, profiles, poses, ids, below=clearance, only=pushed):
            need = clearance - gap                              # (c, k)
            worst = np.argmax(need, axis=0)
            value = need[worst, np.arange(len(ids))]
            better = value > deficit
            if better.any():
                k = np.flatnonzero(better)
                d = posed(sl.start + worst[k], k) - centres[side]
                deficit[k] = value[k]
                direction[k] = d / np.linalg.norm(d, axis=1, keepdims=True)
        # an edge whose midpoint is short pushes both its ends (a chord can dip under the cornea)
        for sl, side, gap, _ in _gaps(0.5 * (v[ids[e[:, 0]]] + v[ids[e[:, 1]]]), _edge_aus(aus, poses, ids, e),
                                      centres, profiles, poses, np.arange(len(e)), below=clearance,
                                      only=_edges_touching(pushed, e)):
            need = (clearance - gap).max(axis=0)
            for end in (0, 1):
                k = e[:, end]
                short = need > deficit[k]
                if short.any():
                    kk = k[short]
                    d = v[ids[kk]] - centres[side]
                    deficit[kk] = need[short]
                    direction[kk] = d / np.linalg.norm(d, axis=1, keepdims=True)
        if not (deficit > 0).any():
            break
        log.debug("conform_lids round %d: %d vertices short, worst %.3f mm", rounds, int((deficit > 0).sum()),
                  deficit.max())
        push = np.where(deficit > 0, deficit + PUSH_MARGIN_MM, 0.0)
        smooth = push.copy()
        counts = np.bincount(e.ravel(), minlength=len(ids)).astype(np.float64)
        for _ in range(spread):
            s = np.bincount(e[:, 0], smooth[e[:, 1]], len(ids)) + np.bincount(e[:, 1], smooth[e[:, 0]], len(ids))
            smooth = np.maximum(push, 0.5 * smooth + 0.5 * np.divide(s, counts, out=np.zeros_like(s), where=counts > 0))
        # a vertex moved only by the spreading goes along its own radial direction from the nearest centre
        no_dir = (np.linalg.norm(direction, axis=1) == 0) & (smooth > 0)
        if no_dir.any():
            cs = np.stack(list(centres.values()))
            pts = v[ids[no_dir]]
            d = pts - cs[np.argmin(np.linalg.norm(pts[:, None] - cs[None], axis=2), axis=1)]
            direction[no_dir] = d / np.linalg.norm(d, axis=1, keepdims=True)
        step = smooth[:, None] * direction
        v[ids] += step
        total += step
        pushed = (step != 0).any(axis=1)
    gap, _ = min_clearance(v, aus, centres, profiles, poses, ids, faces)
    moved = np.linalg.norm(total, axis=1) > 0
    return LidFit(v.astype(np.float32), ids[moved], np.linalg.norm(total[moved], axis=1), gap, rounds)


@dataclass(frozen=True)
class OffsetFit:
    """What :func:`correct_offsets` did: aus the corrected offsets (token -> (n, 3) float32, every
    token, changed or not); changed token -> (k,) int64 the vertices whose offset moved;
    max_change_mm the largest offset change; min_clearance_mm over every pose afterwards; rounds."""

    aus: dict[str, np.ndarray]
    changed: dict[str, np.ndarray]
    max_change_mm: float
    min_clearance_mm: float
    rounds: int


def _add_with_partners(out: dict[str, np.ndarray], total: dict[str, np.ndarray], token: str, ids: np.ndarray,
                       delta: np.ndarray) -> None:
    """Add ``delta`` (len(ids), 3) to ``token``'s offsets at ``ids`` and to the tokens that must
    move with it so a bilateral shape stays the sum of its sides: a sided token's bilateral
    (AU45_L -> AU45); for a bilateral token, per vertex the side whose offset is the larger there
    (AU45 -> AU45_L at a vertex eyeBlinkLeft moves most)."""
    moved = np.linalg.norm(delta, axis=1) > 0
    rows, d = ids[moved], delta[moved]
    local = np.flatnonzero(moved)
    out[token][rows] += d
    total[token][local] += d
    if token.endswith(("_L", "_R")):
        partner = token[:-2]
        if partner in out:
            out[partner][rows] += d
            total[partner][local] += d
        return
    sides = [f"{token}_{s}" for s in SIDES if f"{token}_{s}" in out]
    if not sides:
        return
    size = np.stack([np.linalg.norm(out[t][rows], axis=1) for t in sides], axis=1)
    pick = np.argmax(size, axis=1)
    for i, t in enumerate(sides):
        sel = pick == i
        out[t][rows[sel]] += d[sel]
        total[t][local[sel]] += d[sel]


def _blame(state, k: np.ndarray, need: np.ndarray, direction: np.ndarray, weights: np.ndarray,
           movable: Sequence[int], moves: np.ndarray) -> None:
    """Record, for points ``k`` short by ``need`` along unit ``direction`` in poses with AU
    ``weights`` (rows, all tokens), the AU (column of ``movable``) that moves the point most there
    (weight x its offset length, ``moves`` (n_ids, len(movable)) mm) and the offset step
    ``need / weight`` that clears the pose, where this need beats the recorded one.
    state : (deficit (k,), step (k, 3), token (k,)) arrays, updated in place."""
    deficit, step, token = state
    if not movable or not len(k):
        return
    w = weights[:, list(movable)]
    j = np.argmax(w * moves[k], axis=1)
    wj = w[np.arange(len(k)), j]
    ok = (need > deficit[k]) & (wj > 0)
    k, need, direction, j, wj = k[ok], need[ok], direction[ok], j[ok], wj[ok]
    deficit[k] = need
    token[k] = np.asarray(movable)[j]
    step[k] = (need / wj)[:, None] * direction


def _shortest(sl: slice, posed, gap: np.ndarray, centre: np.ndarray, clearance: float):
    """Of a chunk of poses (``posed``: :func:`_gaps`'): the points short of ``clearance`` in some
    pose, their worst deficit, the unit radial direction of their posed position there and that
    pose's row."""
    need = clearance - gap
    worst = np.argmax(need, axis=0)
    value = need[worst, np.arange(need.shape[1])]
    k = np.flatnonzero(value > 0)
    d = posed(sl.start + worst[k], k) - centre
    return k, value[k], d / np.linalg.norm(d, axis=1, keepdims=True), sl.start + worst[k]


def correct_offsets(vertices: np.ndarray, faces: np.ndarray, aus: Mapping[str, np.ndarray],
                    centres: Mapping[str, np.ndarray], profiles: Mapping[str, EyeProfile], poses: Poses,
                    fixed: Sequence[str] = (), clearance: float = DEFAULT_CLEARANCE_MM, spread: int = 2,
                    max_rounds: int = 16) -> OffsetFit:
    """Make the AU blend shapes clear the eyeballs where the neutral head already does (run
    :func:`conform_lids` on the rest poses first): for each vertex (or edge midpoint) short of
    ``clearance`` in some pose, the AU with the largest weight there (not one of ``fixed``, e.g.
    the gaze-coupled lid tokens) gets its offset at that vertex moved radially outward (from that
    eye's rotation centre, along the posed point's direction) by ``deficit / weight``, so the pose
    clears; bilateral and sided tokens move together (:func:`_add_with_partners`); spread over the one-ring
    like the neutral pushes; repeated until every pose clears. A blink whose lid path cuts the
    cornea as a chord thus closes further out. Offsets are the model's (n, 3) arrays; only
    vertices near the eyes change."""
    v = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    out = {t: np.asarray(a, np.float64).copy() for t, a in aus.items()}
    ids = near_eye_vertices(v, centres)
    e = _local_edges(faces, ids, len(v))
    counts = np.bincount(e.ravel(), minlength=len(ids)).astype(np.float64)
    movable = [j for j, t in enumerate(poses.tokens) if t not in set(fixed)]
    total = {t: np.zeros((len(ids), 3)) for t in out}
    rounds = 0
    before = None       # the checked offsets a round started from: only the points they moved are re-checked
    for rounds in range(1, max_rounds + 1):
        now = np.stack([out[t][ids] for t in poses.tokens]) if poses.tokens else np.zeros((0, len(ids), 3))
        moved = None if before is None else (now != before).any(axis=(0, 2))
        before = now
        deficit = np.zeros(len(ids))
        step = np.zeros((len(ids), 3))
        token = np.full(len(ids), -1)

        state = (deficit, step, token)
        moves = np.stack([np.linalg.norm(out[poses.tokens[j]][ids], axis=1) for j in movable], axis=1) \
            if movable else np.zeros((len(ids), 0))
        for sl, side, gap, posed in _gaps(v, out, centres, profiles, poses, ids, below=clearance, only=moved):
            k, value, d, rows = _shortest(sl, posed, gap, centres[side], clearance)
            _blame(state, k, value, d, poses.weights[rows], movable, moves)
        mids = 0.5 * (v[ids[e[:, 0]]] + v[ids[e[:, 1]]])
        for sl, side, gap, posed in _gaps(mids, _edge_aus(out, poses, ids, e), centres, profiles, poses,
                                          np.arange(len(e)), below=clearance, only=_edges_touching(moved, e)):
            short, value, d, rows = _shortest(sl, posed, gap, centres[side], clearance)
            for end in (0, 1):
                _blame(state, e[short, end], value, d, poses.weights[rows], movable, moves)
        if not (deficit > 0).any():
            break
        log.debug("correct_offsets round %d: %d vertices short, worst %.3f mm", rounds, int((deficit > 0).sum()),
                  deficit.max())
        for j in np.unique(token[token >= 0]):
            t = poses.tokens[j]
            sel = token == j
            mag = np.where(sel, np.linalg.norm(step, axis=1) + PUSH_MARGIN_MM, 0.0)
            direction = np.zeros((len(ids), 3))
            direction[sel] = step[sel] / np.linalg.norm(step[sel], axis=1, keepdims=True)
            smooth = mag.copy()
            moved = sel.copy()
            for _ in range(spread):
                acc = np.bincount(e[:, 0], smooth[e[:, 1]], len(ids)) + np.bincount(e[:, 1], smooth[e[:, 0]], len(ids))
                smooth = np.maximum(mag, 0.5 * smooth + 0.5 * np.divide(acc, counts, out=np.zeros_like(acc),
                                                                        where=counts > 0))
            # neighbours moved only by the spreading take the mean direction of their moved neighbours
            spread_to = (smooth > 0) & ~moved
            if spread_to.any():
                acc = np.zeros((len(ids), 3))
                np.add.at(acc, e[:, 0], direction[e[:, 1]])
                np.add.at(acc, e[:, 1], direction[e[:, 0]])
                norm = np.linalg.norm(acc, axis=1)
                ok = spread_to & (norm > 0)
                direction[ok] = acc[ok] / norm[ok, None]
                smooth[spread_to & ~ok] = 0.0
            _add_with_partners(out, total, t, ids, smooth[:, None] * direction)
    gap, _ = min_clearance(v, out, centres, profiles, poses, ids, faces)
    changed = {t: ids[np.linalg.norm(d, axis=1) > 0] for t, d in total.items() if np.any(d)}
    biggest = max((float(np.linalg.norm(d, axis=1).max()) for d in total.values() if np.any(d)), default=0.0)
    return OffsetFit({t: a.astype(np.float32) for t, a in out.items()}, changed, biggest, gap, rounds)


#: AU weight sets checked by default with every gaze (issue 9 item 3: with and without AU5, AU7,
#: AU43, AU45; the ones the rig lacks are left out). Blinks at several weights: the lid's path
#: over the cornea is a straight line per vertex (a chord), so the middle of a blink matters.
LID_WEIGHT_SETS: tuple[dict[str, float], ...] = (
    {}, {"AU05": 1.0}, {"AU07": 1.0}, {"AU43": 0.5}, {"AU43": 1.0}, {"AU45": 0.25}, {"AU45": 0.5}, {"AU45": 0.75}, {"AU45": 1.0},
    {"AU05": 1.0, "AU45": 0.5}, {"AU07": 1.0, "AU45": 1.0}, {"AU07": 1.0, "AU43": 1.0},
    # one eye blinking (a fitted head's sided shapes may reach across the midline)
    {"AU45_L": 0.5}, {"AU45_L": 1.0}, {"AU45_R": 0.5}, {"AU45_R": 1.0}, {"AU45_L": 1.0, "AU45_R": 0.5},
    {"AU45_L": 0.5, "AU45_R": 1.0})


def gaze_poses(centres: Mapping[str, np.ndarray], tokens: Sequence[str], rules=None, step_deg: float = 7.5,
               weight_sets: Sequence[Mapping[str, float]] = LID_WEIGHT_SETS, offset_deg: float = 0.0,
               distance_mm: float | None = None) -> Poses:
    """Every combination of a gaze direction on a grid over the supported range (the visual axis
    from -limit to +limit horizontally, -down to +up vertically, ``step_deg`` apart starting
    ``offset_deg`` inside the lower limits, the limits included; far fixation, both eyes at the
    same angles, or with ``distance_mm`` both eyes on the point that far from the cyclopean point in
    that direction, so they converge) with every weight set, the gaze's lid
    weights combined with it as the gaze layer does (:func:`pipeline.model.gaze.combine_lids`:
    blinks on top). Weights of tokens the rig lacks (``tokens``) are dropped (a set left empty by
    that is dropped too, unless it was empty to begin with)."""
    from pipeline.model.gaze import (
        DEFAULT_RULES,
        GazeWarning,
        combine_lids,
        direction_from_angles,
        eye_rotation,
        lid_weights,
    )

    rules = DEFAULT_RULES if rules is None else rules
    h, up, down = rules.limits
    az = np.unique(np.r_[np.arange(-h + offset_deg, h, step_deg), h])
    el = np.unique(np.r_[np.arange(-down + offset_deg, up, step_deg), up])
    cyclopean = np.mean([np.asarray(c, np.float64) for c in centres.values()], axis=0)
    have = set(tokens)
    sets = []
    for w in weight_sets:
        kept = {t: x for t, x in w.items() if t in have}
        if kept or not w:
            sets.append(kept)
    # duplicates dropped in first-seen order (a set's order would follow the process's string hashing)
    sets = [dict(x) for x in dict.fromkeys(tuple(sorted(w.items())) for w in sets)]
    rotations = {s: [] for s in centres}
    weights = []
    for a in az:
        for e in el:
            direction = direction_from_angles(a, e)
            with warnings.catch_warnings():   # near the limits a near target clamps one eye: expected here
                warnings.simplefilter("ignore", GazeWarning)
                rot = {s: eye_rotation(c, (np.asarray(c) + 1.0e5 * direction) if distance_mm is None
                                       else cyclopean + distance_mm * direction, s, rules)
                       for s, c in centres.items()}
            lids = lid_weights(rot["L"].elevation_deg, rot["R"].elevation_deg, rules)
            lids = {t: x for t, x in lids.items() if t in have}
            for w in sets:
                weights.append({t: x for t, x in combine_lids(lids, w).items() if t in have})
                for s in centres:
                    rotations[s].append(rot[s].quaternion)
    return Poses.build({s: np.array(q) for s, q in rotations.items()}, weights)


@dataclass(frozen=True, eq=False)
class RigEyes:
    """The eyes of one rig, ready to write (:func:`pipeline.usd.gaze_layer.define_eyes`).

    centres : side -> (3,) float64 mm rotation centre, head frame; anatomy : side -> EyeAnatomy
    scale_requested, scale_applied : side -> factor (EyePlacement); iris : side -> (s, s, 3)
    float32 linear iris texture; min_clearance_mm : the smallest lid-eyeball gap over the checked
    poses; max_lid_push_mm : the largest neutral-head push conform_lids made; pushed : (k,) int64
    the pushed vertices (ids of the head without helpers); poses : how many poses were checked;
    max_offset_change_mm, corrected_aus : the largest AU-offset change correct_offsets made and
    the tokens it changed
    """

    centres: dict[str, np.ndarray]
    anatomy: dict[str, object]
    scale_requested: dict[str, float]
    scale_applied: dict[str, float]
    iris: dict[str, np.ndarray]
    min_clearance_mm: float
    max_lid_push_mm: float
    pushed: np.ndarray
    poses: int
    max_offset_change_mm: float = 0.0
    corrected_aus: tuple[str, ...] = ()

    @property
    def interpupillary_mm(self) -> float:
        return float(np.linalg.norm(self.centres["L"] - self.centres["R"]))


#: Default iris: the procedural texture (pipeline.model.eye.procedural_iris), size and colour.
IRIS_SIZE = 512
IRIS_COLOUR = "brown"


#: The second pose grid of :func:`fit_rig_eyes`: shifted by half a step and converged on a point
#: this near (mm from the cyclopean point), so poses between the first grid's and near vergence
#: are checked too.
NEAR_GRID_MM = 300.0


def fit_rig_eyes(head, eye_mask: np.ndarray, landmark_ids: Mapping[str, int], reference_radius: float,
                 anatomy=None, rules=None, clearance: float = DEFAULT_CLEARANCE_MM, step_deg: float = 10.0,
                 iris: Mapping[str, np.ndarray] | None = None, segments: int = 64):
    """The generic model's eyeball helpers replaced by anatomical eyes (issue 9 items 2-3).

    head : a :class:`pipeline.model.rig.RigHead` on the generic model's topology (helpers
    included); eye_mask : (n,) bool the helpers (region 'eyes'); landmark_ids : the generic
    model's landmark vertex ids; reference_radius : the generic model's own helper radius, mm;
    anatomy : EyeAnatomy (default the documented one); rules : GazeRules (range, lid coupling);
    iris : side -> texture (default procedural brown, seeds 0 / 1 so the eyes differ slightly).

    Returns (the head without helpers, lids conformed; RigEyes). EyeWarnings of the anatomy's
    clamp are logged, not raised."""

    from pipeline.model.eye import EyeAnatomy, eye_meshes, procedural_iris
    from pipeline.model.rig import remove_vertices

    anatomy = EyeAnatomy() if anatomy is None else anatomy
    vertices = np.asarray(head.vertices, np.float64)
    landmarks = {name: vertices[i] for name, i in landmark_ids.items()}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        placement = place_eyes(vertices, eye_mask, landmarks, anatomy, reference_radius)
    for w in caught:
        log.info("eye placement: %s", w.message)
    bare, _ = remove_vertices(head, eye_mask)
    profiles = {s: EyeProfile.from_meshes(eye_meshes(placement.anatomy[s], segments)) for s in SIDES}
    poses = (gaze_poses(placement.centres, bare.tokens, rules, step_deg)
             + gaze_poses(placement.centres, bare.tokens, rules, step_deg, offset_deg=step_deg / 2,
                          distance_mm=NEAR_GRID_MM))
    from pipeline.model.gaze import DEFAULT_RULES

    fixed = (DEFAULT_RULES if rules is None else rules).lid_tokens
    moving = [t for t in poses.tokens if t not in fixed]
    fit = conform_lids(bare.vertices, bare.faces, bare.aus, placement.centres, profiles,
                       poses.subset(poses.at_rest(moving)), clearance)
    offsets = correct_offsets(fit.vertices, bare.faces, bare.aus, placement.centres, profiles, poses, fixed, clearance)
    from dataclasses import replace

    fitted = replace(bare, vertices=fit.vertices, aus=offsets.aus)
    if iris is None:
        iris = {s: procedural_iris(IRIS_SIZE, IRIS_COLOUR, seed=i) for i, s in enumerate(SIDES)}
    eyes = RigEyes(placement.centres, placement.anatomy, placement.scale_requested, placement.scale_applied,
                   dict(iris), offsets.min_clearance_mm, float(fit.push_mm.max()) if len(fit.push_mm) else 0.0,
                   fit.pushed, len(poses), offsets.max_change_mm, tuple(sorted(offsets.changed)))
    return fitted, eyes
