"""The patch lattice: 7 column lines x 6 row lines = 42 reference points that bound the
6 (columns) x 5 (rows) = 30 resampling patches (paper section 4.3, Fig. 3 right), pure numpy.

Every point is derived from landmarks in the *normalised* frame (mm; face down +Z, x from the
subject's right to left, y up, mouth width 49.32 mm; :mod:`pipeline.geometry.normalize`). Only
x and y are used; the resampling takes z from the scan surface under each point. The lattice
can be built from the iBUG 68 points alone (``ibug:N``, stored under their canonical names where
one exists), from the canonical vocabulary, or from as few as the four normalisation points
(:data:`REQUIRED`): a documented fallback derives every other input.

Widths are measured in ``h``, the outer eye corner's distance from the eye midpoint (per side).
The side columns are *not* the silhouette: a frontal scan sees the face contour at grazing
angles and loses it altogether on the side turned away from the scanner (the virtual range
finder poses heads up to +-20 deg; the far cheek is then hidden beyond about 1.2 h at eye height
and 0.9 h at mouth height), annotators' contour clicks are unreliable there, and a frontal
projection resamples steep surfaces poorly. The outer columns therefore follow fixed proportions
of the eye width, narrowing toward the forehead and the chin like the face itself; contour
landmarks (``contour_*``, the iBUG jaw points 0-16) are not used.

Column lines, left to right (increasing x; ``_r`` / ``_l`` = the subject's own side):

=============  ===============================================================================
column         line
=============  ===============================================================================
contour_r      the right side of the sampled face, at ``side_width`` x h from the midline
eye_outer_r    through eye_outer_r: its x on the brow row, the corner itself on the eye row,
               converging toward the midline below (0.9 h on the nose-base row, half way from
               the mouth corner to the side on the mouth row)
eye_inner_r    through eye_inner_r, the alar base and the mouth corner
midline        forehead_top, brow midpoint, eye-row midpoint, subnasale, stomion, chin
eye_inner_l .. mirror images of the right-side columns
=============  ===============================================================================

Row lines, top to bottom, and the point on each column (defaults of :class:`LatticeRules`):

============  ======================================================================================
row           points
============  ======================================================================================
forehead_top  midline: forehead_top. Others: 0.65 x the brow row's x (from the midline), at
              forehead_top's height (the forehead narrows like a dome)
brow          midline: midpoint of the inner brow ends. Eye columns: the x of the eye corner below,
              the y of that side's brow line there (every brow point of the side sorted by x --
              brow_outer, ibug:18, brow_mid, ibug:20, brow_inner; mirrored on the left -- joined
              and held flat beyond its ends). Side: 1.1 h, at the brow's height above eye_outer
eye           eye_outer_r, eye_inner_r, (x of nasion, y of the inner corners' midpoint),
              eye_inner_l, eye_outer_l; side: 1.15 h at the outer corner's height
nose_base     midline: subnasale. Inner: alar_r / alar_l. Outer: 0.9 h; side: 1.05 h; both at the
              alar point's height
mouth         midline: stomion. Inner: the mouth corners. Side: 0.8 h (at least 0.2 h beyond the
              corner); outer: half way from the corner to the side; all at the corner's height
chin          midline: chin. Others: 0.85 x the mouth row's x (from the chin), rising from the
              chin's height 0.2 (inner), 0.45 (outer), 0.75 (side) of the way to the mouth row
============  ======================================================================================

Derived inputs (the first rule whose landmarks are present wins):

* eye_inner_*: annotated; else 32 % of the way from that side's outer corner to the other one;
* stomion: midpoint of ibug:62 / ibug:66 (inner lips); else of lip_upper_mid / lip_lower_mid;
  else of the mouth corners;
* subnasale: annotated; else midpoint of the alar bases; else 65 % of the way from the eye
  midpoint down to the stomion;
* alar_*: annotated; else (x of eye_inner, y of subnasale);
* nasion: annotated; else the eye midpoint (of the inner corners);
* chin: annotated; else stomion + 2 (stomion - subnasale) (lower-face proportions 1 : 2);
* forehead_top: annotated; else nasion + (nasion - subnasale) (the facial thirds);
* brows: annotated points; with none on a side, that side's brow row lies 30 % of the way
  from the eye row to forehead_top (the midline point too when an inner brow end is missing).

The lattice is checked: x strictly increasing along each row, y strictly decreasing down each
column; a violation names both points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.errors import InputError
from pipeline.geometry.landmarks import REQUIRED_LANDMARKS

__all__ = [
    "ROW_LINES", "COLUMN_LINES", "LATTICE_NAMES", "REQUIRED", "LatticeRules", "Lattice",
    "LatticeError", "patch_lattice", "lattice_name",
]

ROW_LINES: tuple[str, ...] = ("forehead_top", "brow", "eye", "nose_base", "mouth", "chin")
COLUMN_LINES: tuple[str, ...] = ("contour_r", "eye_outer_r", "eye_inner_r", "midline",
                                 "eye_inner_l", "eye_outer_l", "contour_l")
REQUIRED: tuple[str, ...] = REQUIRED_LANDMARKS


def lattice_name(row: int, col: int) -> str:
    """``"<row line>:<column line>"``, e.g. ``"eye:eye_outer_r"``."""
    return f"{ROW_LINES[row]}:{COLUMN_LINES[col]}"


#: The 42 point names, row-major from the top row, each row from the subject's right.
LATTICE_NAMES: tuple[str, ...] = tuple(lattice_name(r, c) for r in range(len(ROW_LINES))
                                       for c in range(len(COLUMN_LINES)))

#: Brow points of each side, any of which may be present.
_BROWS = {"r": ("brow_outer_r", "ibug:18", "brow_mid_r", "ibug:20", "brow_inner_r"),
          "l": ("brow_inner_l", "ibug:23", "brow_mid_l", "ibug:25", "brow_outer_l")}

# proportions of the fallbacks (module docstring)
_EYE_INNER_FRACTION = 0.32
_SUBNASALE_FRACTION = 0.65
_CHIN_FACTOR = 2.0
_BROW_FRACTION = 0.30
_MOUTH_SIDE_MARGIN = 0.2


class LatticeError(InputError):
    """The landmarks do not give a valid lattice; the message names the landmark or point."""


@dataclass(frozen=True)
class LatticeRules:
    """The constants of the lattice rules (module docstring); defaults are the documented ones.

    Widths are in units of h, the outer eye corner's distance from the eye midpoint (per side).

    side_width : (brow, eye, nose_base, mouth) rows: the side (``contour_*``) column's distance
        from the midline
    nose_outer : the outer column's distance from the midline on the nose-base row
    mouth_outer : the outer column on the mouth row lies this fraction of the way from the mouth
        corner to the side column
    forehead_narrowing : the forehead row's x = this x the brow row's x (from the midline)
    chin_narrowing : the chin row's x = this x the mouth row's x (from the chin)
    chin_rise : (inner, outer, side) columns: the chin row point lies this fraction of the way
        from the chin's height up to the mouth row
    """

    side_width: tuple[float, float, float, float] = (1.1, 1.15, 1.05, 0.8)
    nose_outer: float = 0.9
    mouth_outer: float = 0.5
    forehead_narrowing: float = 0.65
    chin_narrowing: float = 0.85
    chin_rise: tuple[float, float, float] = (0.2, 0.45, 0.75)

    def __post_init__(self):
        for name in ("mouth_outer", "forehead_narrowing", "chin_narrowing"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ValueError(f"LatticeRules.{name} is {getattr(self, name)}; it must be in (0, 1]")
        if len(self.side_width) != 4 or not all(w > 0.0 for w in self.side_width):
            raise ValueError(f"LatticeRules.side_width is {self.side_width}; need 4 positive widths")
        if not 0.0 < self.nose_outer < self.side_width[2]:
            raise ValueError(f"LatticeRules.nose_outer is {self.nose_outer}; it must be in (0, side_width[2])")
        if len(self.chin_rise) != 3 or not 0.0 <= self.chin_rise[0] < self.chin_rise[1] < self.chin_rise[2] < 1.0:
            raise ValueError(f"LatticeRules.chin_rise is {self.chin_rise}; need 0 <= inner < outer < side < 1")


@dataclass(frozen=True)
class Lattice:
    """The 42 lattice points of one face.

    xy : (6, 7, 2) float64, mm, normalised frame: [row line, column line] -> (x, y)
    derivation : (6, 7) nested tuples of str: how each point was obtained
    """

    xy: np.ndarray
    derivation: tuple[tuple[str, ...], ...]

    @property
    def names(self) -> tuple[str, ...]:
        return LATTICE_NAMES

    @property
    def flat_xy(self) -> np.ndarray:
        """(42, 2) float64, mm, in :data:`LATTICE_NAMES` order."""
        return self.xy.reshape(-1, 2)

    def describe(self, index: int) -> str:
        """How flat point ``index`` was derived."""
        r, c = divmod(int(index), len(COLUMN_LINES))
        return self.derivation[r][c]


def _xy_of(landmarks: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = {}
    for name, value in landmarks.items():
        v = np.asarray(value, np.float64).ravel()
        if v.shape[0] < 2 or not np.all(np.isfinite(v[:2])):
            raise LatticeError(f"landmark {name!r} is not a finite position: {v.tolist()!r}")
        out[name] = v[:2].copy()
    return out


def patch_lattice(landmarks: dict[str, np.ndarray], rules: LatticeRules = LatticeRules()) -> Lattice:
    """The 42 lattice points of a face from its landmarks (normalised frame, mm).

    landmarks : name -> (3,) (or (2,)) float64, mm, normalised frame; canonical names and
        ``ibug:N`` names (as the scan stage stores them). Only x, y are used.
    Returns a :class:`Lattice`. Raises :class:`LatticeError` naming a missing required landmark,
    a non-finite one, or the two points of a mis-ordered lattice.
    """
    m = _xy_of(landmarks)
    missing = [n for n in REQUIRED if n not in m]
    if missing:
        raise LatticeError(f"missing landmark {missing[0]!r} needed for the patch lattice")
    has = lambda *names: all(n in m for n in names)  # noqa: E731
    xy = np.full((len(ROW_LINES), len(COLUMN_LINES), 2), np.nan)
    how = [["" for _ in COLUMN_LINES] for _ in ROW_LINES]

    def put(row: str, col: str, p, note: str) -> None:
        r, c = ROW_LINES.index(row), COLUMN_LINES.index(col)
        xy[r, c] = np.asarray(p, np.float64)
        how[r][c] = note

    def at(row: str, col: str) -> np.ndarray:
        return xy[ROW_LINES.index(row), COLUMN_LINES.index(col)]

    sides = ("r", "l")
    other = {"r": "l", "l": "r"}
    sign = {"r": -1.0, "l": 1.0}
    eo = {s: m[f"eye_outer_{s}"] for s in sides}
    mc = {s: m[f"mouth_corner_{s}"] for s in sides}
    ei, ei_note = {}, {}
    for s in sides:
        if has(f"eye_inner_{s}"):
            ei[s], ei_note[s] = m[f"eye_inner_{s}"], f"eye_inner_{s}"
        else:
            ei[s] = eo[s] + _EYE_INNER_FRACTION * (eo[other[s]] - eo[s])
            ei_note[s] = f"{_EYE_INNER_FRACTION:.0%} of the way from eye_outer_{s} to eye_outer_{other[s]}"
    eye_mid = 0.5 * (ei["r"] + ei["l"])
    h = {s: abs(eo[s][0] - eye_mid[0]) for s in sides}

    def side_x(s: str, width: float) -> float:
        return float(eye_mid[0] + sign[s] * width * h[s])

    if has("ibug:62", "ibug:66"):
        stomion, st_note = 0.5 * (m["ibug:62"] + m["ibug:66"]), "midpoint of ibug:62 / ibug:66"
    elif has("lip_upper_mid", "lip_lower_mid"):
        stomion, st_note = 0.5 * (m["lip_upper_mid"] + m["lip_lower_mid"]), "midpoint of lip_upper_mid / lip_lower_mid"
    else:
        stomion, st_note = 0.5 * (mc["r"] + mc["l"]), "midpoint of the mouth corners"
    if has("subnasale"):
        subnasale, sn_note = m["subnasale"], "subnasale"
    elif has("alar_r", "alar_l"):
        subnasale, sn_note = 0.5 * (m["alar_r"] + m["alar_l"]), "midpoint of the alar bases"
    else:
        subnasale = eye_mid + _SUBNASALE_FRACTION * (stomion - eye_mid)
        sn_note = f"{_SUBNASALE_FRACTION:.0%} of the way from the eye midpoint to the stomion"
    nasion, nasion_note = (m["nasion"], "nasion") if has("nasion") else (eye_mid, "the eye midpoint")
    if has("chin"):
        chin, chin_note = m["chin"], "chin"
    else:
        chin = stomion + _CHIN_FACTOR * (stomion - subnasale)
        chin_note = f"stomion + {_CHIN_FACTOR:g} (stomion - subnasale)"
    if has("forehead_top"):
        forehead, fh_note = m["forehead_top"], "forehead_top"
    else:
        forehead = nasion + (nasion - subnasale)
        fh_note = f"{nasion_note} + ({nasion_note} - subnasale) (facial thirds)"
    rise = _BROW_FRACTION * (forehead[1] - eye_mid[1])
    w_brow, w_eye, w_nose, w_mouth = rules.side_width

    # --- eye row
    if has("nasion"):
        put("eye", "midline", [nasion[0], eye_mid[1]], "x of nasion, y of the inner eye corners' midpoint")
    else:
        put("eye", "midline", eye_mid, "midpoint of the inner eye corners")
    for s in sides:
        put("eye", f"eye_outer_{s}", eo[s], f"eye_outer_{s}")
        put("eye", f"eye_inner_{s}", ei[s], ei_note[s])
        put("eye", f"contour_{s}", [side_x(s, w_eye), eo[s][1]], f"{w_eye:g} h from the midline, y of eye_outer_{s}")

    # --- brow row
    if has("brow_inner_r", "brow_inner_l"):
        put("brow", "midline", 0.5 * (m["brow_inner_r"] + m["brow_inner_l"]), "midpoint of the inner brow ends")
    else:
        put("brow", "midline", [eye_mid[0], eye_mid[1] + rise],
            f"{_BROW_FRACTION:.0%} of the way from the eye midpoint up to forehead_top")
    for s in sides:
        pts = [m[n] for n in _BROWS[s] if n in m]
        line = np.array(sorted(pts, key=lambda p: p[0])) if pts else None
        for col, corner in ((f"eye_outer_{s}", eo[s]), (f"eye_inner_{s}", ei[s])):
            if line is not None:
                put("brow", col, [corner[0], np.interp(corner[0], line[:, 0], line[:, 1])],
                    f"brow line ({s}) above {col}")
            else:
                put("brow", col, [corner[0], corner[1] + rise],
                    f"{_BROW_FRACTION:.0%} of the way from {col} up to forehead_top's height")
        put("brow", f"contour_{s}", [side_x(s, w_brow), at("brow", f"eye_outer_{s}")[1]],
            f"{w_brow:g} h from the midline, y of the brow above eye_outer_{s}")

    # --- forehead row: the brow row's x pulled toward the midline, at forehead_top's height
    for col in COLUMN_LINES:
        if col == "midline":
            put("forehead_top", col, forehead, fh_note)
        else:
            x = forehead[0] + rules.forehead_narrowing * (at("brow", col)[0] - forehead[0])
            put("forehead_top", col, [x, forehead[1]],
                f"{rules.forehead_narrowing:g} x the brow row's x from the midline, y of forehead_top")

    # --- nose-base row
    put("nose_base", "midline", subnasale, sn_note)
    for s in sides:
        if has(f"alar_{s}"):
            alar, note = m[f"alar_{s}"], f"alar_{s}"
        else:
            alar, note = np.array([ei[s][0], subnasale[1]]), f"x of eye_inner_{s}, y of subnasale"
        put("nose_base", f"eye_inner_{s}", alar, note)
        put("nose_base", f"eye_outer_{s}", [side_x(s, rules.nose_outer), alar[1]],
            f"{rules.nose_outer:g} h from the midline, y of the alar point")
        put("nose_base", f"contour_{s}", [side_x(s, w_nose), alar[1]],
            f"{w_nose:g} h from the midline, y of the alar point")

    # --- mouth row
    put("mouth", "midline", stomion, st_note)
    for s in sides:
        side = sign[s] * max(w_mouth * h[s], abs(mc[s][0] - eye_mid[0]) + _MOUTH_SIDE_MARGIN * h[s])
        cx = eye_mid[0] + side
        put("mouth", f"eye_inner_{s}", mc[s], f"mouth_corner_{s}")
        put("mouth", f"eye_outer_{s}", [mc[s][0] + rules.mouth_outer * (cx - mc[s][0]), mc[s][1]],
            f"{rules.mouth_outer:g} of the way from mouth_corner_{s} to the side column")
        put("mouth", f"contour_{s}", [cx, mc[s][1]],
            f"{w_mouth:g} h from the midline (at least {_MOUTH_SIDE_MARGIN:g} h beyond the corner), "
            f"y of mouth_corner_{s}")

    # --- chin row: the mouth row's x narrowed toward the chin, rising toward the sides
    put("chin", "midline", chin, chin_note)
    for s in sides:
        for col, rise_c in zip((f"eye_inner_{s}", f"eye_outer_{s}", f"contour_{s}"), rules.chin_rise):
            top = at("mouth", col)
            put("chin", col, [chin[0] + rules.chin_narrowing * (top[0] - chin[0]),
                              chin[1] + rise_c * (top[1] - chin[1])],
                f"{rules.chin_narrowing:g} x the mouth row's x from the chin, {rise_c:g} of the way "
                "from the chin's height up to the mouth row")

    check_order(xy)
    return Lattice(xy, tuple(tuple(r) for r in how))


def check_order(xy: np.ndarray) -> None:
    """Raise LatticeError unless x increases along each row and y decreases down each column.

    xy : (6, 7, 2) float64, mm.
    """
    if not np.all(np.isfinite(xy)):
        bad = np.argwhere(~np.isfinite(xy).all(axis=2))[0]
        raise LatticeError(f"lattice point {lattice_name(*bad)!r} is not finite")
    for r in range(xy.shape[0]):
        for c in range(xy.shape[1] - 1):
            if not xy[r, c, 0] < xy[r, c + 1, 0]:
                raise LatticeError(
                    f"lattice point {lattice_name(r, c)!r} (x={xy[r, c, 0]:.1f} mm) must have a smaller x than "
                    f"{lattice_name(r, c + 1)!r} (x={xy[r, c + 1, 0]:.1f} mm): check the landmarks of that row")
    for c in range(xy.shape[1]):
        for r in range(xy.shape[0] - 1):
            if not xy[r, c, 1] > xy[r + 1, c, 1]:
                raise LatticeError(
                    f"lattice point {lattice_name(r, c)!r} (y={xy[r, c, 1]:.1f} mm) must lie above "
                    f"{lattice_name(r + 1, c)!r} (y={xy[r + 1, c, 1]:.1f} mm): check the landmarks of that column")
