"""Binocular gaze (issue 9 items 4-6): eye rotations toward 3D targets, Listing's law, angle kappa,
lids that follow vertical gaze, saccades on the main sequence and fixation sequences, pure numpy.

Conventions (stated once; every public function here follows them):

* **Head frame**: the rig's frame, millimetres, +Z out of the face (the face looks down +Z), +Y up,
  +X toward the subject's own left; ``'L'`` / ``'R'`` are the subject's left (+X) and right eye.
  Eye rotation centres and targets are points in this frame.
* **Eye orientation**: a unit quaternion ``(w, x, y, z)`` float64 (``w >= 0``) that turns the
  eye-local frame of :mod:`pipeline.model.eye` (origin at the rotation centre, +Z the optical axis)
  into the head frame: ``p_head = centre + q * p_local * q^-1``. The identity puts the optical
  axis along the head's +Z (the rig's ``xformOp:orient`` identity).
* **Visual axis** (the line of sight): the line through the eye's rotation centre whose direction in
  the eye-local frame is the optical axis turned by **angle kappa** nasally in the eye's horizontal
  (x-z) plane, and by ``kappa_vertical_deg`` upward:
  ``v = (n sin(k_h) cos(k_v), sin(k_v), cos(k_h) cos(k_v))`` with ``n = -1`` for the left eye (nasal
  is -X) and ``+1`` for the right. Physiologically the visual axis joins the fixated point, the
  nodal points and the fovea; the nodal points lie ~6.3 mm in front of the rotation centre on the
  optical axis (Gullstrand's eye: ~7.2 mm behind the apex), so the true line of sight is parallel
  to this one, offset by ~6.3 sin(kappa) = 0.55 mm: an aiming difference of 0.55 mm / distance
  (0.03 deg at 1 m, 0.16 deg at 20 cm). :func:`eye_rotation` turns ``v`` onto the direction from
  the centre to the target, so the visual axis as defined here passes through
  the target (to rounding). With ``kappa_deg = 0`` the visual axis is the optical axis.
* **Primary position and Listing's law, stated for the visual axis**: the primary position is the
  orientation ``K`` in which the visual axis looks straight ahead, along the head's +Z: ``K`` is
  the shortest rotation taking ``v`` to +Z (so the optical axis then points kappa temporally; the
  eyes look slightly divergent, the "positive angle kappa" of clinical practice). Every gaze
  orientation is ``q = Q * K`` where ``Q``, the rotation *from the primary position*, has its axis
  in Listing's plane (the head's x-y plane, perpendicular to the primary visual direction): the
  quaternion ``Q`` has **no component along +Z** (``Q_z = 0``), i.e. no torsion about the primary
  line of sight. ``Q`` is the shortest rotation from +Z to the gaze direction ``d``:
  ``Q = normalise(1 + d_z, -d_y, d_x, 0)``. With kappa off, ``K`` is the identity and ``q = Q``.
  ``listing=False`` uses a Fick gimbal instead (azimuth about the head's Y, then elevation about
  the turned X; the torsion this gives at oblique gaze is what :attr:`EyeRotation.torsion_deg`
  reports). Torsion is the twist of ``Q`` about +Z in the swing-twist split: ``2 atan2(Q_z, Q_w)``.
* **Gaze angles** of a direction ``d`` (unit, head frame): azimuth ``atan2(d_x, d_z)``, positive
  toward +X (the subject's left), elevation ``atan2(d_y, hypot(d_x, d_z))``, positive up, degrees.
  Physiological limits (:class:`GazeRules`): +-45 deg azimuth, +35 deg / -50 deg elevation of the
  visual axis (the typical adult oculomotor range; e.g. Leigh & Zee, *The Neurology of Eye
  Movements*, ~45-50 deg horizontally, less upward than downward); beyond, the direction is clamped
  onto the limit with a :class:`GazeWarning` that names it, and the visual axis then misses the
  target (``clamped=True``).
* **Vergence**: the angle between the two visual axes, degrees; for a target straight ahead of the
  cyclopean point (midway between the rotation centres) at distance ``d`` it is
  ``2 atan(IPD / 2d)``, IPD the distance between the rotation centres.
* **Lids** (:func:`lid_weights`): weights 0-1 of the rig's blend-shape tokens (``AU64_L``...).
* **Time**: frame ``k`` at ``t_k = k / fps`` exactly (:func:`pipeline.model.facs.frame_times`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from fractions import Fraction

import numpy as np

from pipeline.errors import InputError
from pipeline.model.eye import KAPPA_DEG, finite_fields
from pipeline.model.expression import au_sort_key
from pipeline.model.facs import ExpressionError, Samples, frame_times, parse_au, parse_fps, parse_token, token_of
from pipeline.tolerances import GAZE_LIMIT_SLACK_DEG

SIDES = ("L", "R")


class GazeError(InputError):
    """A gaze target, rule or fixation sequence that cannot be used (one line naming the value)."""


class GazeWarning(UserWarning):
    """A gaze direction or target was clamped to a limit (the message names the limit)."""


# ============================================================================ quaternions (w, x, y, z)

def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of (..., 4) float64 quaternions (w, x, y, z): ``b`` applied first."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors by (..., 4) unit quaternions: ``q v q^-1`` (broadcasting)."""
    q, v = np.asarray(q, np.float64), np.asarray(v, np.float64)
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The shortest rotation taking unit vector(s) ``a`` to ``b`` (..., 3) -> (..., 4), w >= 0
    (undefined for opposite vectors)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    q = np.concatenate([1.0 + np.sum(a * b, axis=-1, keepdims=True), np.cross(a, b)], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _axis_quat(axis: int, angle_rad: np.ndarray) -> np.ndarray:
    angle_rad = np.asarray(angle_rad, np.float64)
    q = np.zeros(angle_rad.shape + (4,))
    q[..., 0] = np.cos(angle_rad / 2)
    q[..., 1 + axis] = np.sin(angle_rad / 2)
    return q


def to_head(points_local, centre, quaternion) -> np.ndarray:
    """Eye-local points (..., 3) mm (e.g. the :func:`pipeline.model.eye.entrance_pupil` centre
    ``(0, 0, z)``) into the head frame: ``centre + q p q^-1`` (the rig's translate-then-orient)."""
    return np.asarray(centre, np.float64) + quat_rotate(quaternion, points_local)


# ============================================================================ rules

@dataclass(frozen=True)
class GazeRules:
    """How the eyes aim and the lids follow (angles in degrees, lengths in mm).

    kappa_deg : angle kappa, the visual axis nasal of the optical axis (module docstring); 0 = off.
    kappa_vertical_deg : the visual axis above (+) or below the optical axis; 0 by default.
    listing : True: Listing's law for the visual axis; False: a Fick gimbal (no Listing torsion rule).
    horizontal_limit_deg, up_limit_deg, down_limit_deg : the physiological range of the visual
        axis (+-45, +35, -50): beyond it the gaze is clamped with a :class:`GazeWarning`.
    min_distance_mm : a target nearer than this to a rotation centre is refused (50 mm: closer than
        any near point of convergence, and inside the face for most directions).
    min_depth_mm : a target must lie at least this far in front (head +Z) of each rotation centre
        (20 mm: in front of the corneas, which are 13.5 mm in front of the centres); a target behind
        or inside the head is refused.
    clamp : False: a target refused by the two rules above raises :class:`GazeError`; True: it is
        moved onto the nearest allowed point (depth first, then distance) with a :class:`GazeWarning`.
    lid_down_gain, lid_up_gain : the upper lid's rotation per degree of downward / upward gaze
        (1.0: the lid follows downward gaze about 1:1; 0.8: less upward, as issue 9 asks; e.g.
        Becker & Fuchs 1988, "Lid-eye coordination during vertical gaze changes in man and
        monkey", J. Neurophysiol. 60:1227-1252: the upper lid follows the eye with similar
        amplitudes in downgaze). 0.8 rather than the earlier 0.6: on the CC0 (MakeHuman / Anny)
        generic head with its fitted eyes, seen from 0.5 m in front, the upper lid then covers
        5 % of the 4 mm pupil at 15 deg up and 8 % at 20 deg (0.6: 10 % and 17 %; with the earlier
        AU63 token 47 % and 71 %, 70 % and 94 % with no coupling at all);
        tests/model/test_eye_socket.py checks at most 10 % at 15 deg.
    lid_down_token, lid_up_token : the AU blend shapes that move the lids with gaze; per eye the
        sided tokens (``AU64_L``, ``AU64_R``) get the weights. Default AU64 ("eyes down") and AU05
        (upper lid raiser). AU63 ("eyes up") was the up token: in ICT-FaceKit the ARKit
        eyeLookDown/Up shapes move the lids only (its eyeballs are separate meshes), i.e. they are
        the lid-follows-gaze shapes, but the CC0 default model's AU63 raises the upper lid only
        2.3 mm at weight 1 (about 11 deg over its 12 mm helper eyeball), so the lid could not
        follow more than ~10 deg of upward gaze at any weight; its AU05 raises it 3.6 mm (17 deg).
        For ICT-FaceKit rigs ``lid_up_token="AU63", lid_up_full_deg=17.5`` uses its eyeLookUp
        shapes. Models whose AU64 also moves eyeball geometry, or lacks it, can use AU45 (lid
        lowering as a partial blink) instead. An expression's own AU05 adds to the gaze's (then
        clipped to 1, :func:`combine_lids`).
    lid_down_full_deg, lid_up_full_deg : the lid rotation (deg) the token makes at weight 1:
        measured as the largest lid-vertex displacement at weight 1 over a 12 mm eyeball radius:
        ICT-FaceKit eyeLookDown 7.7 mm -> 37 deg, eyeLookUp 3.7 mm -> 17.5 deg, eyeBlink 9.6 mm ->
        46 deg, eyeWide 3.6 mm -> 17 deg; the CC0 model's AU05 3.6 mm -> 17 deg (its AU64 3.7 mm
        -> 18 deg; the down default stays ICT's 37 deg, a lid that lags downward gaze uncovers
        sclera but never the pupil).
    """

    kappa_deg: float = KAPPA_DEG
    kappa_vertical_deg: float = 0.0
    listing: bool = True
    horizontal_limit_deg: float = 45.0
    up_limit_deg: float = 35.0
    down_limit_deg: float = 50.0
    min_distance_mm: float = 50.0
    min_depth_mm: float = 20.0
    clamp: bool = False
    lid_down_gain: float = 1.0
    lid_up_gain: float = 0.8
    lid_down_token: str = "AU64"
    lid_up_token: str = "AU05"
    lid_down_full_deg: float = 37.0
    lid_up_full_deg: float = 17.0

    def __post_init__(self):
        flags, tokens = ("listing", "clamp"), ("lid_down_token", "lid_up_token")
        finite_fields(self, GazeError, "gaze rule", skip=flags + tokens)
        for name in flags:
            if not isinstance(getattr(self, name), bool):
                raise GazeError(f"gaze rule {name} = {getattr(self, name)!r} must be true or false")
        for name in tokens:
            value = getattr(self, name)
            try:
                token = parse_au(value)
            except ExpressionError as exc:
                raise GazeError(f"gaze rule {name}: {exc}") from None
            if parse_token(token)[1] is not None:
                raise GazeError(f"gaze rule {name} = {value!r} must name an AU without a side (the sides are per eye)")
            object.__setattr__(self, name, token)
        if not 0 <= self.kappa_deg <= 15 or abs(self.kappa_vertical_deg) > 15:
            raise GazeError(f"kappa {self.kappa_deg:g} deg / vertical {self.kappa_vertical_deg:g} deg must be "
                            "within 0-15 / +-15 deg")
        for name in ("horizontal_limit_deg", "up_limit_deg", "down_limit_deg"):
            if not 0 < getattr(self, name) < 90:
                raise GazeError(f"gaze rule {name} = {getattr(self, name):g} must be between 0 and 90 deg")
        for name in ("min_distance_mm", "min_depth_mm", "lid_down_full_deg", "lid_up_full_deg"):
            if getattr(self, name) <= 0:
                raise GazeError(f"gaze rule {name} = {getattr(self, name):g} must be > 0")
        for name in ("lid_down_gain", "lid_up_gain"):
            if getattr(self, name) < 0:
                raise GazeError(f"gaze rule {name} = {getattr(self, name):g} must be >= 0")

    @property
    def limits(self) -> tuple[float, float, float]:
        """(horizontal +-, up, down) limits of the visual axis, degrees."""
        return self.horizontal_limit_deg, self.up_limit_deg, self.down_limit_deg

    @property
    def lid_tokens(self) -> tuple[str, ...]:
        """The sided lid tokens :func:`lid_weights` fills, sorted by AU number, left before right."""
        keys = {parse_token(t)[0]: t for t in (self.lid_down_token, self.lid_up_token)}
        return tuple(f"{keys[n]}_{s}" for n in sorted(keys) for s in SIDES)


DEFAULT_RULES = GazeRules()


def _side(side: str) -> str:
    if side not in SIDES:
        raise GazeError(f"eye side {side!r} must be 'L' (the subject's left, +X) or 'R'")
    return side


def visual_axis(side: str, rules: GazeRules = DEFAULT_RULES) -> np.ndarray:
    """(3,) float64 unit direction of the visual axis in the eye-local frame (module docstring)."""
    nasal = -1.0 if _side(side) == "L" else 1.0
    kh, kv = math.radians(rules.kappa_deg), math.radians(rules.kappa_vertical_deg)
    return np.array([nasal * math.sin(kh) * math.cos(kv), math.sin(kv), math.cos(kh) * math.cos(kv)])


def primary_orientation(side: str, rules: GazeRules = DEFAULT_RULES) -> np.ndarray:
    """(4,) quaternion ``K`` of the primary position: the visual axis along the head's +Z."""
    return quat_between(visual_axis(side, rules), np.array([0.0, 0.0, 1.0]))


# ============================================================================ directions and angles

def direction_from_angles(azimuth_deg, elevation_deg) -> np.ndarray:
    """(..., 3) unit directions of gaze angles (module docstring): ``(cos e sin a, sin e, cos e cos a)``."""
    a, e = np.radians(np.asarray(azimuth_deg, np.float64)), np.radians(np.asarray(elevation_deg, np.float64))
    return np.stack([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)], axis=-1)


def angles_of(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(azimuth, elevation) degrees of (..., 3) directions (module docstring)."""
    d = np.asarray(direction, np.float64)
    return (np.degrees(np.arctan2(d[..., 0], d[..., 2])),
            np.degrees(np.arctan2(d[..., 1], np.hypot(d[..., 0], d[..., 2]))))


def cyclopean(centres: Mapping[str, Sequence[float]]) -> np.ndarray:
    """(3,) the point midway between the two rotation centres, mm, head frame."""
    c = _centres(centres)
    return (c["L"] + c["R"]) / 2


def interpupillary_distance(centres: Mapping[str, Sequence[float]]) -> float:
    """Distance between the rotation centres, mm (= the interpupillary distance at far fixation,
    when the pupils sit on the lines through the centres parallel to +Z)."""
    c = _centres(centres)
    return float(np.linalg.norm(c["L"] - c["R"]))


def target_from_angles(azimuth_deg: float, elevation_deg: float, distance_mm: float,
                       origin: Sequence[float] | Mapping[str, Sequence[float]] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """(3,) float64 head-frame point at ``distance_mm`` from ``origin`` in the direction of the gaze
    angles (module docstring). ``origin``: a point, or the eye centres ``{'L', 'R'}`` for their
    cyclopean point (the usual origin of "angles at a distance")."""
    if isinstance(origin, Mapping):
        origin = cyclopean(origin)
    origin = _point(origin, "gaze origin")
    for name, value in (("azimuth", azimuth_deg), ("elevation", elevation_deg)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise GazeError(f"gaze {name} {value!r} is not a finite number of degrees")
    if abs(elevation_deg) >= 90 or abs(azimuth_deg) >= 180:
        raise GazeError(f"gaze angles {azimuth_deg:g}, {elevation_deg:g} deg: azimuth must be within +-180 and "
                        "elevation within +-90 deg")
    if isinstance(distance_mm, bool) or not isinstance(distance_mm, (int, float)) or not math.isfinite(distance_mm) \
            or distance_mm <= 0:
        raise GazeError(f"gaze distance {distance_mm!r} mm must be a finite number > 0")
    return origin + distance_mm * direction_from_angles(azimuth_deg, elevation_deg)


def _point(value, what: str) -> np.ndarray:
    try:
        p = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise GazeError(f"{what} {value!r} is not three numbers (x, y, z mm)") from None
    if p.shape != (3,) or not np.isfinite(p).all():
        raise GazeError(f"{what} {value!r} is not three finite numbers (x, y, z mm)")
    return p


def _centres(centres: Mapping[str, Sequence[float]]) -> dict[str, np.ndarray]:
    if not isinstance(centres, Mapping) or set(centres) != set(SIDES):
        raise GazeError(f"eye centres must be a mapping with keys 'L' and 'R', got {centres!r}")
    c = {s: _point(centres[s], f"eye {s} rotation centre") for s in SIDES}
    if c["L"][0] <= c["R"][0]:
        raise GazeError(f"eye L's centre x {c['L'][0]:g} mm must be greater than eye R's {c['R'][0]:g} mm "
                        "(+X is the subject's left)")
    return c


def _fmt(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:.1f}" for v in p) + ")"


def _checked_target(centre: np.ndarray, target: np.ndarray, side: str, rules: GazeRules) -> np.ndarray:
    """The target, refused (GazeError) or clamped (rules.clamp, GazeWarning) when it is behind or
    inside the head or too near the eye."""
    depth = target[2] - centre[2]
    if depth < rules.min_depth_mm:
        message = (f"gaze target {_fmt(target)} mm is behind the eyes or inside the head: {depth:.1f} mm in front "
                   f"of eye {side}'s rotation centre (min_depth_mm {rules.min_depth_mm:g})")
        if not rules.clamp:
            raise GazeError(message)
        target = target.copy()
        target[2] = centre[2] + rules.min_depth_mm
        warnings.warn(f"{message}; clamped to z = {target[2]:.1f} mm", GazeWarning, stacklevel=3)
    offset = target - centre
    distance = float(np.linalg.norm(offset))
    if distance < rules.min_distance_mm:
        message = (f"gaze target {_fmt(target)} mm is {distance:.1f} mm from eye {side}'s rotation centre "
                   f"(min_distance_mm {rules.min_distance_mm:g})")
        if not rules.clamp:
            raise GazeError(message)
        target = centre + offset * (rules.min_distance_mm / distance)
        warnings.warn(f"{message}; clamped to {_fmt(target)} mm", GazeWarning, stacklevel=3)
    return target


def _clamp_angles(az: np.ndarray, el: np.ndarray, side: str, rules: GazeRules, warn: bool = True):
    """Gaze angles clamped to the rules' limits; (az, el, clamped bool array). Warns once per call."""
    h, up, down = rules.limits
    slack = GAZE_LIMIT_SLACK_DEG  # a direction built at the limit comes back a few ulps beyond it
    clamped = (np.abs(az) > h + slack) | (el > up + slack) | (el < -down - slack)
    az_c, el_c = np.clip(az, -h, h), np.clip(el, -down, up)
    if warn and np.any(clamped):
        parts = []
        if np.any(np.abs(az) > h + slack):
            worst = float(np.ravel(az)[np.argmax(np.abs(np.ravel(az)))])
            parts.append(f"azimuth {worst:+.1f} deg beyond the horizontal limit +-{h:g} deg")
        if np.any(el > up + slack):
            parts.append(f"elevation {float(np.max(el)):+.1f} deg beyond the upward limit +{up:g} deg")
        if np.any(el < -down - slack):
            parts.append(f"elevation {float(np.min(el)):+.1f} deg beyond the downward limit -{down:g} deg")
        warnings.warn(f"eye {side}: gaze " + " and ".join(parts) + "; clamped to the limit", GazeWarning, stacklevel=3)
    return az_c, el_c, clamped


def _orientations(direction: np.ndarray, side: str, rules: GazeRules) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4) orientations q = Q K and (..., ) torsion (deg) for (..., 3) unit gaze directions."""
    d = np.asarray(direction, np.float64)
    if rules.listing:
        q = np.stack([1.0 + d[..., 2], -d[..., 1], d[..., 0], np.zeros(d.shape[:-1])], axis=-1)
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
    else:
        az, el = angles_of(d)
        q = quat_multiply(_axis_quat(1, np.radians(az)), _axis_quat(0, -np.radians(el)))
    torsion = np.degrees(2.0 * np.arctan2(q[..., 3], q[..., 0]))
    if rules.kappa_deg or rules.kappa_vertical_deg:
        q = quat_multiply(q, primary_orientation(side, rules))
    q = np.where(q[..., :1] < 0, -q, q)
    return q, torsion


# ============================================================================ one frame

@dataclass(frozen=True, eq=False)
class EyeRotation:
    """One eye's orientation (module docstring).

    quaternion : (4,) float64 (w, x, y, z), eye-local -> head frame; azimuth_deg, elevation_deg : the
    visual axis's gaze angles; torsion_deg : the twist about the primary line of sight (0 under
    Listing's law); clamped : the gaze angles were clamped to the limits (the visual axis misses
    the target); direction : (3,) unit visual-axis direction, head frame; target : (3,) the target
    aimed at (after any ``rules.clamp`` move), mm.
    """

    quaternion: np.ndarray
    azimuth_deg: float
    elevation_deg: float
    torsion_deg: float
    clamped: bool
    direction: np.ndarray
    target: np.ndarray


def eye_rotation(centre: Sequence[float], target: Sequence[float], side: str,
                 rules: GazeRules = DEFAULT_RULES) -> EyeRotation:
    """The orientation that puts the eye's visual axis through ``target`` (module docstring).

    centre, target : (3,) head-frame points, mm; side : 'L' or 'R' (the kappa is nasal).
    GazeError (or, with ``rules.clamp``, a GazeWarning and a moved target) for a target behind or
    inside the head or nearer than ``rules.min_distance_mm``; a GazeWarning naming the limit when
    the gaze angles are clamped."""
    side = _side(side)
    centre, target = _point(centre, f"eye {side} rotation centre"), _point(target, "gaze target")
    target = _checked_target(centre, target, side, rules)
    d = target - centre
    d /= np.linalg.norm(d)
    az, el = angles_of(d)
    az_c, el_c, clamped = _clamp_angles(az, el, side, rules)
    if clamped:
        d = direction_from_angles(az_c, el_c)
    q, torsion = _orientations(d, side, rules)
    return EyeRotation(q, float(az_c), float(el_c), float(torsion), bool(clamped), d, target)


def lid_weights(elevation_l, elevation_r, rules: GazeRules = DEFAULT_RULES) -> dict[str, float | np.ndarray]:
    """Lid blend-shape weights that follow vertical gaze: {token: weight 0-1} for
    :attr:`GazeRules.lid_tokens` (``AU05_L``, ``AU05_R``, ``AU64_L``, ``AU64_R`` by default).

    elevation_l, elevation_r : visual-axis elevation of each eye, degrees (+ up); scalars or (n,)
    arrays (then every weight is an (n,) array). Downward gaze of theta deg turns the upper lid by
    ``lid_down_gain * theta``, giving the down token ``min(1, lid_down_gain * theta / lid_down_full_deg)``;
    upward gaze likewise with the up gain and token; the other token is 0. The lower lid moves
    with the same shapes (ICT's eyeLook shapes move both lids)."""
    out: dict[str, float | np.ndarray] = {}
    scalar = np.ndim(elevation_l) == 0 and np.ndim(elevation_r) == 0
    for side, el in (("L", elevation_l), ("R", elevation_r)):
        el = np.asarray(el, np.float64)
        down = np.clip(rules.lid_down_gain * np.maximum(-el, 0.0) / rules.lid_down_full_deg, 0.0, 1.0)
        up = np.clip(rules.lid_up_gain * np.maximum(el, 0.0) / rules.lid_up_full_deg, 0.0, 1.0)
        if rules.lid_down_token == rules.lid_up_token:  # one shape for both directions
            down = up = np.maximum(down, up)
        out[f"{rules.lid_down_token}_{side}"] = float(down) if scalar else down
        out[f"{rules.lid_up_token}_{side}"] = float(up) if scalar else up
    return {t: out[t] for t in rules.lid_tokens}


#: AUs that close the eye: while one of them is on, the gaze-following lid weight fades out
#: (:func:`combine_lids`).
CLOSING_AUS = ("AU43", "AU45")


def combine_lids(gaze_lids: Mapping[str, float | np.ndarray], expression_weights: Mapping[str, float | np.ndarray],
                 closing: Sequence[str] = CLOSING_AUS) -> dict[str, float | np.ndarray]:
    """Lid weights from gaze combined with an expression's weights (blinks on top), clipped to [0, 1].

    gaze_lids : sided tokens -> weight (:func:`lid_weights`); expression_weights : any AU tokens ->
    weight (scalars or (n,) arrays, e.g. a blink AU45 time curve). Rules:

    * a token in both: the weights add (then clip to [0, 1]);
    * a bilateral expression token whose AU the gaze gives per side (``AU45`` and ``AU45_L``) is
      split into its sides first (the bilateral shape is the sum of the sides, so ``AU45: w`` is
      ``AU45_L: w, AU45_R: w``);
    * a gaze token that is not itself a closing AU (:data:`CLOSING_AUS`) is scaled by ``1 - c``, c
      the strongest closing weight on that side (bilateral or sided): a blink closes the lid
      exactly as in the expression, never past it, and the lid returns to its gaze-following
      position as the blink opens;
    * every other token passes through.
    """
    closing = tuple(parse_au(c) for c in closing)
    expr = dict(expression_weights)
    gaze_aus = {parse_token(t)[0] for t in gaze_lids}
    for token in list(expr):
        number, side = parse_token(token)
        if side is None and number in gaze_aus:
            w = expr.pop(token)
            for s in SIDES:
                expr[f"{token}_{s}"] = expr.get(f"{token}_{s}", 0.0) + w

    def closing_on(side: str):
        c = 0.0
        for au in closing:
            for t in (au, f"{au}_{side}"):
                if t in expr:
                    c = np.maximum(c, expr[t])
        return np.clip(c, 0.0, 1.0)

    out = dict(expr)
    for token, w in gaze_lids.items():
        number, side = parse_token(token)
        own = token_of(number) in closing
        g = w if own or side is None else w * (1.0 - closing_on(side))
        out[token] = np.clip(expr.get(token, 0.0) + g, 0.0, 1.0)
    return {t: (float(w) if np.ndim(w) == 0 else w) for t, w in out.items()}


@dataclass(frozen=True, eq=False)
class Gaze:
    """Both eyes aimed at one target: rotations {'L', 'R'} (:class:`EyeRotation`), vergence_deg (the
    angle between the visual axes), lid_weights ({token: weight}, :func:`lid_weights`), target (3,)."""

    rotations: dict[str, EyeRotation]
    vergence_deg: float
    lid_weights: dict[str, float]
    target: np.ndarray


def _vergence(d_l: np.ndarray, d_r: np.ndarray) -> np.ndarray:
    """Angle (deg) between unit directions, stable for small angles."""
    return np.degrees(2.0 * np.arctan2(np.linalg.norm(d_l - d_r, axis=-1), np.linalg.norm(d_l + d_r, axis=-1)))


def gaze(centres: Mapping[str, Sequence[float]], target: Sequence[float], rules: GazeRules = DEFAULT_RULES) -> Gaze:
    """Both eyes toward one target (each eye independently: near targets converge).

    centres : {'L': (3,), 'R': (3,)} rotation centres, mm, head frame; target : (3,) mm.
    With ``rules.clamp`` a refused target is moved (once, for both eyes, so they still fixate one
    point)."""
    c = _centres(centres)
    t = _point(target, "gaze target")
    for side in SIDES:
        t = _checked_target(c[side], t, side, rules)
    rot = {side: eye_rotation(c[side], t, side, rules) for side in SIDES}
    lids = lid_weights(rot["L"].elevation_deg, rot["R"].elevation_deg, rules)
    return Gaze(rot, float(_vergence(rot["L"].direction, rot["R"].direction)), lids, t)


# ============================================================================ saccades

@dataclass(frozen=True)
class MainSequence:
    """Saccade timing against amplitude A (deg) and the velocity profile's shape.

    Duration ``D = slope_ms * A + intercept_ms`` (ms): Carpenter (1988), *Movements of the Eyes*,
    2nd ed., Pion, London: D = 2.2 A + 21 ms. Peak velocity ``V = vmax (1 - exp(-A / c))`` (deg/s),
    the exponential form of Baloh, Sills, Kumley & Honrubia (1975), "Quantitative measurement of
    saccade amplitude, duration, and velocity", Neurology 25:1065-1070; the defaults vmax =
    700 deg/s, c = 14 deg are typical values of this fit for young adults (fit it to your own
    population when it matters). Together they fix the profile's peak-to-mean ratio
    ``Q = V D / A`` (1.05 at A -> 0, 1.5 at 10 deg, 1.8 at 40 deg with the defaults), which the
    profile (:func:`saccade_position`) reproduces exactly.

    accel_share : the acceleration phase's share of the two ramps (0.4: acceleration shorter than
        deceleration, the positive skew of saccade velocity profiles; Van Opstal & Van Gisbergen
        1987, Vision Res. 27:731-745).
    """

    slope_ms: float = 2.2
    intercept_ms: float = 21.0
    vmax_deg_s: float = 700.0
    c_deg: float = 14.0
    accel_share: float = 0.4

    def __post_init__(self):
        finite_fields(self, GazeError, "main sequence")
        for f in fields(self):
            if getattr(self, f.name) <= 0:
                raise GazeError(f"main sequence {f.name} = {getattr(self, f.name):g} must be > 0")
        if self.accel_share >= 1:
            raise GazeError(f"main sequence accel_share {self.accel_share:g} must be below 1")


DEFAULT_MAIN_SEQUENCE = MainSequence()


def saccade_duration_ms(amplitude_deg, main_sequence: MainSequence = DEFAULT_MAIN_SEQUENCE):
    """Saccade duration, ms: ``D = 2.2 A + 21`` (Carpenter 1988; :class:`MainSequence`)."""
    a = np.asarray(amplitude_deg, np.float64)
    d = main_sequence.slope_ms * a + main_sequence.intercept_ms
    return float(d) if d.ndim == 0 else d


def saccade_peak_velocity(amplitude_deg, main_sequence: MainSequence = DEFAULT_MAIN_SEQUENCE):
    """Saccade peak velocity, deg/s: ``V = vmax (1 - exp(-A / c))`` (Baloh et al. 1975 form;
    :class:`MainSequence`)."""
    a = np.asarray(amplitude_deg, np.float64)
    v = main_sequence.vmax_deg_s * -np.expm1(-a / main_sequence.c_deg)
    return float(v) if v.ndim == 0 else v


def _ramps(amplitude: np.ndarray, ms: MainSequence):
    """(duration s, peak deg/s, accel ramp fraction, decel ramp fraction) per amplitude (deg)."""
    a = np.asarray(amplitude, np.float64)
    dur = np.asarray(saccade_duration_ms(a, ms)) / 1000.0
    peak = np.asarray(saccade_peak_velocity(a, ms))
    limit = ms.vmax_deg_s * ms.intercept_ms / 1000.0 / ms.c_deg  # Q as A -> 0
    q = np.where(a > 0, peak * dur / np.where(a > 0, a, 1.0), limit)
    bad = (q < 1.0 - 1e-12) | (q > 2.0 + 1e-12)
    if np.any(bad):
        i = int(np.argmax(np.ravel(bad)))
        raise GazeError(f"the main sequence gives peak velocity x duration / amplitude = {float(np.ravel(q)[i]):.3f} "
                        f"at {float(np.ravel(a)[i]):g} deg; the saccade profile can make 1-2 (change vmax_deg_s, "
                        "c_deg or the duration line)")
    ramp = 2.0 * (1.0 - 1.0 / np.clip(q, 1.0, 2.0))
    return dur, peak, ms.accel_share * ramp, (1.0 - ms.accel_share) * ramp


def _ramp_integral(tau: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Integral 0..tau of the raised-cosine ramp (1 - cos(pi s / width)) / 2, tau in [0, width]."""
    with np.errstate(divide="ignore", invalid="ignore"):
        out = tau / 2 - width / (2 * np.pi) * np.sin(np.pi * tau / np.where(width > 0, width, 1.0))
    return np.where(width > 0, out, 0.0)


def _profile(tau: np.ndarray, ta: np.ndarray, td: np.ndarray) -> np.ndarray:
    """Position (fraction of the amplitude) at normalised time tau in [0, 1] of the plateau profile."""
    tau = np.clip(tau, 0.0, 1.0)
    total = 1.0 - (ta + td) / 2
    acc = _ramp_integral(np.minimum(tau, ta), ta)
    flat = np.clip(tau - ta, 0.0, np.maximum(1.0 - ta - td, 0.0))
    dec_start = 1.0 - td
    dec = np.where(tau > dec_start, td / 2 - _ramp_integral(1.0 - tau, td), 0.0)
    return (acc + flat + dec) / total


def saccade_position(t_s, amplitude_deg: float, main_sequence: MainSequence = DEFAULT_MAIN_SEQUENCE) -> np.ndarray:
    """Angle travelled (deg, 0 ... A) at times ``t_s`` (s, from the saccade's onset) of a saccade of
    amplitude A on the main sequence.

    The velocity profile: a raised-cosine acceleration ramp, a plateau at the peak velocity V and a
    raised-cosine deceleration ramp, lasting exactly D; the ramps' total share of D is
    ``2 (1 - 1/Q)`` (Q = V D / A) so the area is A, split by ``accel_share``. Velocity is continuous
    and zero at both ends; peak velocity and duration equal the main-sequence formulas."""
    a = float(amplitude_deg)
    if not math.isfinite(a) or a < 0:
        raise GazeError(f"saccade amplitude {amplitude_deg!r} deg must be a finite number >= 0")
    dur, _, ta, td = _ramps(np.asarray(a), main_sequence)
    return a * _profile(np.asarray(t_s, np.float64) / dur, ta, td)


# ============================================================================ fixation sequences

@dataclass(frozen=True, eq=False)
class GazeSamples:
    """Gaze sampled at frames k = 0 ... n-1 (t_k = k / fps).

    fps : exact frame rate; times : (n,) float64 s; quaternions : {'L', 'R'} -> (n, 4) float64
    (w, x, y, z) eye orientations; azimuth_deg, elevation_deg : {'L', 'R'} -> (n,) visual-axis gaze
    angles; tokens : lid tokens; lid_weights : (n, len(tokens)) float64 in [0, 1]; targets : (n, 3)
    the fixation target each frame belongs to (the saccade's destination during a saccade), mm;
    fixation : (n,) int64 index of that fixation; saccade : (n,) bool, frame inside a saccade.
    """

    fps: Fraction
    times: np.ndarray
    quaternions: dict[str, np.ndarray]
    azimuth_deg: dict[str, np.ndarray]
    elevation_deg: dict[str, np.ndarray]
    tokens: tuple[str, ...]
    lid_weights: np.ndarray
    targets: np.ndarray
    fixation: np.ndarray
    saccade: np.ndarray

    @property
    def vergence_deg(self) -> np.ndarray:
        """(n,) angle between the two visual axes, degrees."""
        d = {s: direction_from_angles(self.azimuth_deg[s], self.elevation_deg[s]) for s in SIDES}
        return _vergence(d["L"], d["R"])

    def lid_samples(self) -> Samples:
        """The lid weights as :class:`pipeline.model.facs.Samples`."""
        return Samples(self.fps, self.tokens, self.lid_weights)

    def with_expression(self, expression: Samples | None = None, closing: Sequence[str] = CLOSING_AUS) -> Samples:
        """The lid weights combined with an expression's AU time curves (e.g. blinks) into one
        :class:`~pipeline.model.facs.Samples` for the rig's SkelAnimation, frame by frame with
        :func:`combine_lids`; columns sorted by AU number, bilateral before sides.

        Both must share the frame rate; when one is shorter it holds its last frame (the gaze its
        last fixation, the expression its last weights)."""
        if expression is None:
            return self.lid_samples()
        if expression.fps != self.fps:
            raise GazeError(f"the expression is sampled at {expression.fps} fps, the gaze at {self.fps} fps")
        n = max(len(self.times), len(expression.weights))

        def held(weights: np.ndarray) -> np.ndarray:
            pad = n - len(weights)
            return np.concatenate([weights, np.repeat(weights[-1:], pad, axis=0)]) if pad else weights

        lids, expr = held(self.lid_weights), held(np.asarray(expression.weights, np.float64))
        out = combine_lids({t: lids[:, i] for i, t in enumerate(self.tokens)},
                           {t: expr[:, i] for i, t in enumerate(expression.tokens)}, closing)
        tokens = tuple(sorted(out, key=au_sort_key))
        return Samples(self.fps, tokens, np.column_stack([np.broadcast_to(out[t], (n,)) for t in tokens]))


def _fixations(fixations) -> tuple[np.ndarray, np.ndarray]:
    try:
        items = list(fixations)
    except TypeError:
        raise GazeError(f"fixations {fixations!r} must be a list of (time_s, target)") from None
    if not items:
        raise GazeError("the fixation sequence is empty")
    times, targets = [], []
    for i, item in enumerate(items):
        try:
            t, target = item
        except (TypeError, ValueError):
            raise GazeError(f"fixation {i} {item!r} is not (time_s, (x, y, z))") from None
        if isinstance(t, bool) or not isinstance(t, (int, float, Fraction)) or not math.isfinite(float(t)) or t < 0:
            raise GazeError(f"fixation {i} time {t!r} must be a finite number of seconds >= 0")
        if times and float(t) <= times[-1]:
            raise GazeError(f"fixation {i} at {float(t):g} s does not come after fixation {i - 1} at {times[-1]:g} s")
        times.append(float(t))
        targets.append(_point(target, f"fixation {i} target"))
    return np.array(times), np.array(targets)


def fixation_sequence(fixations, fps, rules: GazeRules | None = None,
                      centres: Mapping[str, Sequence[float]] | None = None, *,
                      duration: float | None = None,
                      main_sequence: MainSequence = DEFAULT_MAIN_SEQUENCE) -> GazeSamples:
    """Per-frame gaze for a sequence of fixations joined by saccades.

    fixations : [(time_s, target (3,) mm)], times strictly increasing: the eyes hold the first
    target from t = 0 (or from its time; before it they already look at it) and at each later
    fixation's time start a saccade toward it; fps : frame rate (30, "30000/1001", ...; exact
    frames, :func:`pipeline.model.facs.frame_times`); centres : {'L', 'R'} rotation centres (required);
    duration : clip length, s (default: the end of the last saccade, rounded up to a frame).

    Saccades: both eyes start together and share one time course (yoked, Hering's law), the one of
    the larger of the two eyes' amplitudes (the angle between its visual-axis directions before and
    after) on the :class:`MainSequence`; each eye's gaze angles (azimuth, elevation) move along a
    straight line from the old to the new values with that profile (so they stay inside the
    rectangular limits), and each frame's orientation follows Listing's law. Vergence changes
    within the same saccade (real disjunctive saccades add a slower vergence component, not
    modelled). A fixation that starts before the previous saccade ends is a GazeError. Each target
    is checked (and clamped) as in :func:`gaze`, each clamping warns once.
    """
    rules = DEFAULT_RULES if rules is None else rules
    if centres is None:
        raise GazeError("fixation_sequence needs the eye rotation centres {'L': (x, y, z), 'R': (x, y, z)}")
    c = _centres(centres)
    fps_q = _parse_fps(fps)
    t_fix, targets = _fixations(fixations)
    m = len(t_fix)
    az = {s: np.empty(m) for s in SIDES}
    el = {s: np.empty(m) for s in SIDES}
    for i in range(m):
        t = targets[i]
        for side in SIDES:
            t = _checked_target(c[side], t, side, rules)
        targets[i] = t
        for side in SIDES:
            d = t - c[side]
            a, e = angles_of(d / np.linalg.norm(d))
            az[side][i], el[side][i], _ = _clamp_angles(a, e, side, rules)
    dirs = {s: direction_from_angles(az[s], el[s]) for s in SIDES}
    # amplitude of saccade i (into fixation i), the larger eye's
    amp = np.zeros(m)
    if m > 1:
        amp[1:] = np.maximum(*(_vergence(dirs[s][:-1], dirs[s][1:]) for s in SIDES))
    dur, _, ta, td = _ramps(amp, main_sequence)
    dur = np.where(amp > 0, dur, 0.0)
    ends = t_fix + dur
    late = np.flatnonzero(ends[1:-1] > t_fix[2:] + 1e-12) if m > 2 else np.array([], int)
    if late.size:
        i = int(late[0]) + 1
        raise GazeError(f"fixation {i + 1} at {t_fix[i + 1]:g} s starts before the saccade to fixation {i} ends "
                        f"({ends[i]:.4f} s: {amp[i]:.1f} deg takes {dur[i] * 1000:.1f} ms)")
    if duration is None:
        end = Fraction(repr(float(ends[-1])))
        duration = Fraction(math.ceil(end * fps_q)) / fps_q
    try:
        times = frame_times(fps_q, duration)
    except ExpressionError as exc:
        raise GazeError(exc.problem) from None
    seg = np.clip(np.searchsorted(t_fix, times, side="right") - 1, 0, m - 1)
    prev = np.maximum(seg - 1, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = np.where(dur[seg] > 0, (times - t_fix[seg]) / np.where(dur[seg] > 0, dur[seg], 1.0), 1.0)
    tau = np.where(times < t_fix[0], 1.0, tau)
    p = np.where(seg > 0, _profile(tau, ta[seg], td[seg]), 1.0)
    in_saccade = (seg > 0) & (tau < 1.0) & (amp[seg] > 0)
    quats, az_t, el_t = {}, {}, {}
    for side in SIDES:
        a = az[side][prev] + p * (az[side][seg] - az[side][prev])
        e = el[side][prev] + p * (el[side][seg] - el[side][prev])
        quats[side], _ = _orientations(direction_from_angles(a, e), side, rules)
        az_t[side], el_t[side] = a, e
    lids = lid_weights(el_t["L"], el_t["R"], rules)
    tokens = tuple(lids)
    weights = np.column_stack([np.broadcast_to(lids[t], times.shape) for t in tokens]).astype(np.float64)
    return GazeSamples(fps_q, times, quats, az_t, el_t, tokens, weights, targets[seg].copy(),
                       seg.astype(np.int64), in_saccade)


def _parse_fps(fps) -> Fraction:
    """:func:`pipeline.model.facs.parse_fps`, its error as a GazeError."""
    try:
        return parse_fps(fps)
    except ExpressionError as exc:
        raise GazeError(exc.problem) from None
