"""Facial regions on the shared 90,000-point layout and feature standardisation, pure numpy/scipy.

Every face of a model shares the layout (:mod:`pipeline.geometry.layout`): sample i is the same
anatomical place on every face. A region is therefore one set of layout indices, defined once on
the model's **mean face** from its mean patch lattice (``MorphableModel.lattice_points``, the 42
named points of :mod:`pipeline.geometry.lattice`, rows forehead_top, brow, eye, nose_base, mouth,
chin; columns contour_r .. contour_l) and then used for every face of the model. The rules work in
the x-y plane of the normalised frame (the layout is a height field over x-y), in units taken from
the lattice itself, so they follow the mean face's proportions. Write ``P(row, col)`` for a lattice
point's (x, y), ``h`` for half the distance between an eye's outer and inner corner (about 10 mm on
the demo model) and ``y_row`` for the y of a row's midline point.

==========  ================================================================================
region      rule (hard mask; x-y of the mean face's samples)
==========  ================================================================================
eye_r/_l    ellipse centred between the eye's corners (eye:eye_outer, eye:eye_inner), major axis
            along the corner line, semi-axes 1.3 h along and 0.75 h across: the fissure, the
            lids and the canthi (the texture model's own eye mask is 1.1 h x 0.55 h)
brow_r/_l   within 0.4 h of the brow-row segment from brow:eye_inner to brow:eye_outer, the
            segment extended 0.3 h beyond the outer end (the brow's tail reaches past the corner)
nose        polygon: the root at 0.25 of the way from y_eye up to y_brow, 0.35 x the inner eye
            corners' x; the sides through the alar points (nose_base:eye_inner) widened 1.15 x
            from the midline, at their height and 0.35 of the way up to the eye row; the base at
            0.2 of the way from the subnasale down to the stomion, 0.6 x the alar x
mouth       two half-ellipses centred at the stomion (mouth:midline), semi-axis 1.2 x half the
            mouth-corner distance in x; up to 0.6 of the way to the subnasale, down 0.4 of the way
            to the chin (lips, philtrum's lower part, the lip corners' surroundings)
chin        ellipse centred 0.3 of the way up from the chin point (chin:midline) to the stomion,
            semi-axes 1.1 x the chin row's inner-column x and 0.45 x (stomion - chin) in y
outline     band of ``OUTLINE_BAND_H`` (0.8 h) inside the sampled region's left, right and lower
            border (the sides of the face and the jaw line; the top edge is the forehead cut, not
            an outline), measured in x-y to the nearest border sample
cheek_r/_l  polygon eye:eye_outer, eye:eye_inner lowered 0.2 of the way to the nose-base row,
            nose_base:eye_inner, mouth:eye_inner, mouth:eye_outer, mouth:contour, nose_base:contour,
            eye:contour (the side's lattice cells between the eye and mouth rows)
forehead    above the brow row (the piecewise-linear line through the brow row's points, x
            clamped to its ends)
==========  ================================================================================

Combined names: ``eyes`` = eye_r + eye_l, ``brows``, ``cheeks`` likewise. The hard masks are made
disjoint by priority, in :data:`PRIORITY` order (eyes, brows, nose, mouth, chin, outline, cheeks,
forehead): a sample in two rules belongs to the earlier one. Samples in no rule (the glabella
between the brows and the nasal root, the temples beside the eyes inside the outline band's reach,
...) belong to no region and always stay the face's own.

**Soft weights** (:func:`region_weights`): 1 on the hard mask, and outside it ``1 - s(d / blend)``
with d the 3D distance (mm, on the mean face) to the nearest hard-mask sample, ``blend`` the band
width in mm and s the smoothstep ``3t^2 - 2t^3`` (s(t >= 1) = 1): weights are 0 beyond the band.
Because d is 1-Lipschitz and |s'| <= 1.5, neighbouring samples i, j differ in weight by at most
``1.5 |p_i - p_j| / blend`` (p on the mean face): the **blend gradient** (:data:`MAX_SLOPE`).

**Standardisation** (:func:`blend_faces`): a face F and a standard S become
``(1 - w) F + w S`` per sample, for shape (points), texture (colours) or both; where w = 1 the
result is S exactly (0 x F is 0 and 1 x S is S in floating point), so every face of a set carries
identical values there. The displacement from F is ``w (S - F)``; across a mesh edge it changes by
at most ``|D_i - D_j| + |w_i - w_j| |D|`` with D = S - F: the face difference's own variation plus
the blend gradient times the face difference -- no step larger than the band allows.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from pipeline.errors import InputError
from pipeline.geometry.layout import GridLayout
from pipeline.model.facs import EASINGS

__all__ = ["BASE_REGIONS", "GROUPS", "REGION_NAMES", "PRIORITY", "DEFAULT_BLEND_MM", "MAX_SLOPE",
           "RegionError", "RegionSet", "face_regions", "model_regions", "grid_lattice", "parse_regions", "region_weights", "blend_faces",
           "PARTS", "mesh_edges", "border_slope"]

#: Disjoint regions, in priority order (an earlier one wins a sample in two rules).
PRIORITY: tuple[str, ...] = ("eye_r", "eye_l", "brow_r", "brow_l", "nose", "mouth", "chin", "outline",
                             "cheek_r", "cheek_l", "forehead")
BASE_REGIONS = PRIORITY
#: Names for both sides together.
GROUPS: dict[str, tuple[str, ...]] = {"eyes": ("eye_r", "eye_l"), "brows": ("brow_r", "brow_l"),
                                      "cheeks": ("cheek_r", "cheek_l")}
#: Every name :func:`parse_regions` accepts.
REGION_NAMES: tuple[str, ...] = ("eyes", "brows", "nose", "mouth", "chin", "outline", "cheeks", "forehead",
                                 "eye_r", "eye_l", "brow_r", "brow_l", "cheek_r", "cheek_l")
#: What a standardisation replaces.
PARTS = ("shape", "texture", "both")
#: Default blend band (mm): wide enough that the border is smooth at render resolution, narrow
#: enough to stay off the neighbouring features (the eye-brow gap is ~5-8 mm on the demo model).
DEFAULT_BLEND_MM = 8.0
#: max |s'(t)| of the smoothstep: the weight's slope is at most MAX_SLOPE / blend per mm.
MAX_SLOPE = 1.5

# rule constants (module docstring), in h unless said otherwise
EYE_HALF_LENGTH = 1.3
EYE_HALF_HEIGHT = 0.75
BROW_RADIUS = 0.4
BROW_TAIL = 0.3
NOSE_ROOT_UP = 0.25
NOSE_ROOT_WIDTH = 0.35
NOSE_ALA_WIDEN = 1.15
NOSE_ALA_UP = 0.35
NOSE_BASE_DOWN = 0.2
NOSE_BASE_WIDTH = 0.6
MOUTH_WIDTH = 1.2
MOUTH_UP = 0.6
MOUTH_DOWN = 0.4
CHIN_CENTRE_UP = 0.3
CHIN_WIDTH = 1.1
CHIN_HEIGHT = 0.45
OUTLINE_BAND_H = 0.8
CHEEK_EYE_DROP = 0.2


class RegionError(InputError):
    """A region name or blend that cannot be used; the message names the valid ones."""


def parse_regions(text) -> tuple[str, ...]:
    """'eyes,mouth' (or a list) -> the base regions it names, in :data:`PRIORITY` order.

    RegionError naming the bad name and every valid one for an unknown or empty name."""
    names = [s.strip() for s in (text.split(",") if isinstance(text, str) else text)]
    if not names or any(not n for n in names):
        raise RegionError(f"no region named in {text!r}; valid regions: {', '.join(REGION_NAMES)}")
    chosen = set()
    for name in names:
        if name not in REGION_NAMES:
            raise RegionError(f"unknown region {name!r}; valid regions: {', '.join(REGION_NAMES)}")
        chosen.update(GROUPS.get(name, (name,)))
    return tuple(r for r in PRIORITY if r in chosen)


def _inside_polygon(xy: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(n,) bool: even-odd rule, xy (n, 2), polygon (k, 2) in order."""
    x, y = xy[:, 0], xy[:, 1]
    inside = np.zeros(len(xy), bool)
    for (x0, y0), (x1, y1) in zip(polygon, np.roll(polygon, -1, axis=0)):
        crosses = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < xc)
    return inside


def _ellipse(xy, centre, along, a, b) -> np.ndarray:
    along = along / np.linalg.norm(along)
    across = np.array([-along[1], along[0]])
    q = xy - centre
    return (q @ along / a) ** 2 + (q @ across / b) ** 2 <= 1.0


def _segment_distance(xy, a, b) -> np.ndarray:
    ab = b - a
    t = np.clip(((xy - a) @ ab) / float(ab @ ab), 0.0, 1.0)
    return np.linalg.norm(xy - (a + t[:, None] * ab), axis=1)


def _rules(xy: np.ndarray, lattice: dict[str, np.ndarray], layout: GridLayout) -> dict[str, np.ndarray]:
    """Each base region's rule mask (may overlap), (n,) bool; see the module docstring."""
    P = lambda row, col: lattice[f"{row}:{col}"]  # noqa: E731
    out = {}
    y = {row: P(row, "midline")[1] for row in ("brow", "eye", "nose_base", "mouth", "chin")}
    for s, sign in (("r", -1.0), ("l", 1.0)):
        outer, inner = P("eye", f"eye_outer_{s}"), P("eye", f"eye_inner_{s}")
        h = 0.5 * float(np.linalg.norm(outer - inner))
        out[f"eye_{s}"] = _ellipse(xy, 0.5 * (outer + inner), outer - inner, EYE_HALF_LENGTH * h, EYE_HALF_HEIGHT * h)
        b_in, b_out = P("brow", f"eye_inner_{s}"), P("brow", f"eye_outer_{s}")
        tail = b_out + BROW_TAIL * h * (b_out - b_in) / np.linalg.norm(b_out - b_in)
        out[f"brow_{s}"] = _segment_distance(xy, b_in, tail) <= BROW_RADIUS * h
    h = 0.5 * float(np.linalg.norm(P("eye", "eye_outer_r") - P("eye", "eye_inner_r")) +
                    np.linalg.norm(P("eye", "eye_outer_l") - P("eye", "eye_inner_l"))) / 2
    # nose
    root_y = y["eye"] + NOSE_ROOT_UP * (y["brow"] - y["eye"])
    base_y = y["nose_base"] - NOSE_BASE_DOWN * (y["nose_base"] - y["mouth"])
    ala_r, ala_l = P("nose_base", "eye_inner_r"), P("nose_base", "eye_inner_l")
    mid_x = P("nose_base", "midline")[0]
    up = y["nose_base"] + NOSE_ALA_UP * (y["eye"] - y["nose_base"])

    def wide(p, f):
        return mid_x + f * (p[0] - mid_x)

    nose = np.array([
        (wide(P("eye", "eye_inner_r"), NOSE_ROOT_WIDTH), root_y), (wide(P("eye", "eye_inner_l"), NOSE_ROOT_WIDTH), root_y),
        (wide(ala_l, NOSE_ALA_WIDEN), up), (wide(ala_l, NOSE_ALA_WIDEN), ala_l[1]),
        (wide(ala_l, NOSE_BASE_WIDTH), base_y), (wide(ala_r, NOSE_BASE_WIDTH), base_y),
        (wide(ala_r, NOSE_ALA_WIDEN), ala_r[1]), (wide(ala_r, NOSE_ALA_WIDEN), up)])
    out["nose"] = _inside_polygon(xy, nose)
    # mouth
    stomion = P("mouth", "midline")
    corners = P("mouth", "eye_inner_l") - P("mouth", "eye_inner_r")
    a = MOUTH_WIDTH * 0.5 * float(np.linalg.norm(corners))
    above = xy[:, 1] >= stomion[1]
    b = np.where(above, MOUTH_UP * (y["nose_base"] - stomion[1]), MOUTH_DOWN * (stomion[1] - y["chin"]))
    q = xy - stomion
    out["mouth"] = (q[:, 0] / a) ** 2 + (q[:, 1] / b) ** 2 <= 1.0
    # chin
    chin = P("chin", "midline")
    centre = chin + CHIN_CENTRE_UP * (stomion - chin)
    half_x = CHIN_WIDTH * 0.5 * abs(P("chin", "eye_inner_l")[0] - P("chin", "eye_inner_r")[0])
    out["chin"] = _ellipse(xy, centre, np.array([1.0, 0.0]), half_x, CHIN_HEIGHT * (stomion[1] - chin[1]))
    # outline: band inside the left, right and bottom border of the sampled region
    g = layout.global_to_index
    border = np.unique(np.concatenate([g[:, 0], g[:, -1], g[-1, :]]))
    dist, _ = cKDTree(xy[border]).query(xy)
    out["outline"] = dist <= OUTLINE_BAND_H * h
    # cheeks
    for s in ("r", "l"):
        drop = np.array([0.0, -CHEEK_EYE_DROP * (y["eye"] - y["nose_base"])])
        out[f"cheek_{s}"] = _inside_polygon(xy, np.array([
            P("eye", f"eye_outer_{s}") + drop, P("eye", f"eye_inner_{s}") + drop, P("nose_base", f"eye_inner_{s}"),
            P("mouth", f"eye_inner_{s}"), P("mouth", f"eye_outer_{s}"), P("mouth", f"contour_{s}"),
            P("nose_base", f"contour_{s}"), P("eye", f"contour_{s}")]))
    # forehead: above the brow row
    brow = np.array([P("brow", c) for c in ("contour_r", "eye_outer_r", "eye_inner_r", "midline",
                                             "eye_inner_l", "eye_outer_l", "contour_l")])
    out["forehead"] = xy[:, 1] > np.interp(xy[:, 0], brow[:, 0], brow[:, 1])
    return out


@dataclass(frozen=True)
class RegionSet:
    """The regions of one model's layout.

    points : (n, 3) float64, mm, the mean face the regions were defined on.
    hard : base region -> (n,) bool, disjoint (:data:`PRIORITY`).
    layout : the shared layout.
    """

    points: np.ndarray
    hard: dict[str, np.ndarray]
    layout: GridLayout

    @cached_property
    def _trees(self) -> dict:
        return {}

    def distance(self, region: str) -> np.ndarray:
        """(n,) float64 mm: 3D distance on the mean face to the nearest sample of ``region`` (0 inside)."""
        if region not in self._trees:
            mask = self.hard[region]
            if not mask.any():
                raise RegionError(f"region {region!r} is empty on this model's mean face")
            d, _ = cKDTree(self.points[mask]).query(self.points)
            d[mask] = 0.0
            self._trees[region] = d
        return self._trees[region]

    def mask(self, regions) -> np.ndarray:
        """(n,) bool: the union of the named regions' hard masks (names as :func:`parse_regions`)."""
        out = np.zeros(len(self.points), bool)
        for r in parse_regions(regions):
            out |= self.hard[r]
        return out

    def weights(self, regions, blend_mm: float = DEFAULT_BLEND_MM) -> np.ndarray:
        """(n,) float64 in [0, 1]: the soft weight of the union of the named regions
        (1 on the hard masks, smoothstep fall-off over ``blend_mm`` mm; module docstring)."""
        return region_weights(self, parse_regions(regions), blend_mm)

    def label_image(self) -> np.ndarray:
        """(n,) int64: index into :data:`PRIORITY` of each sample's region, -1 for none."""
        out = np.full(len(self.points), -1, np.int64)
        for k, r in enumerate(PRIORITY):
            out[self.hard[r]] = k
        return out


def face_regions(points: np.ndarray, lattice_names, lattice_points: np.ndarray, layout: GridLayout) -> RegionSet:
    """The regions on a face in the shared layout (normally the model's mean face).

    points : (n, 3) float64, mm, normalised frame (the model's shape frame); lattice_names (42,)
    and lattice_points (42, 3) mm in the same frame (``MorphableModel.lattice_names/_points``).
    RegionError when the lattice lacks a point the rules need.
    """
    points = np.asarray(points, np.float64)
    if points.shape != (layout.n_points, 3):
        raise ValueError(f"points {points.shape} do not match the layout's {layout.n_points} points")
    names = list(lattice_names)
    lattice = {n: np.asarray(p, np.float64)[:2] for n, p in zip(names, np.asarray(lattice_points).reshape(-1, 3))}
    from pipeline.geometry.lattice import LATTICE_NAMES
    missing = [n for n in LATTICE_NAMES if n not in lattice]
    if missing:
        raise RegionError(f"the model has no patch lattice point {missing[0]!r} (regions need the 42 lattice "
                          "points of the mean face; rebuild model.usdc with a current `facestim pca`)")
    rules = _rules(points[:, :2], lattice, layout)
    hard, taken = {}, np.zeros(len(points), bool)
    for r in PRIORITY:
        hard[r] = rules[r] & ~taken
        taken |= hard[r]
    return RegionSet(points, hard, layout)


def grid_lattice(points: np.ndarray, layout: GridLayout) -> tuple[tuple[str, ...], np.ndarray]:
    """The patch lattice as the layout itself places it: each of the (patch_rows + 1) x
    (patch_cols + 1) lattice points is the mean of the (up to four) samples around its patch
    corner on the global grid (half a cell from the true corner). For faces or models that carry no
    lattice (a model built from faces without one); needs the default 5 x 6 patches.

    points : (n, 3) float64 mm. Returns (LATTICE_NAMES, (42, 3) float64 mm)."""
    from pipeline.geometry.lattice import COLUMN_LINES, LATTICE_NAMES, ROW_LINES
    if (layout.patch_rows + 1, layout.patch_cols + 1) != (len(ROW_LINES), len(COLUMN_LINES)):
        raise RegionError(f"a {layout.patch_rows} x {layout.patch_cols} patch layout has no named lattice "
                          f"(regions need {len(ROW_LINES) - 1} x {len(COLUMN_LINES) - 1} patches)")
    g = layout.global_to_index
    rows, cols = layout.global_shape
    out = np.empty((len(ROW_LINES), len(COLUMN_LINES), 3))
    for i in range(len(ROW_LINES)):
        rr = [r for r in (i * layout.grid_rows - 1, i * layout.grid_rows) if 0 <= r < rows]
        for j in range(len(COLUMN_LINES)):
            cc = [c for c in (j * layout.grid_cols - 1, j * layout.grid_cols) if 0 <= c < cols]
            out[i, j] = points[g[np.ix_(rr, cc)].ravel()].mean(axis=0)
    return LATTICE_NAMES, out.reshape(-1, 3)


def model_regions(model) -> RegionSet:
    """The regions of a :class:`pipeline.model.pca.MorphableModel`'s layout, on its mean face and
    mean lattice (:func:`face_regions`); a model without a lattice uses :func:`grid_lattice` of its
    mean face."""
    points, _ = model.mean_face()
    names, lattice = model.lattice_names, model.lattice_points
    if len(names) == 0:
        names, lattice = grid_lattice(points, model.layout)
    return face_regions(points, names, lattice, model.layout)


def region_weights(regions: RegionSet, names, blend_mm: float = DEFAULT_BLEND_MM) -> np.ndarray:
    """(n,) float64 in [0, 1]: 1 on the union of the hard masks of ``names`` (base region names),
    ``1 - smoothstep(d / blend_mm)`` beyond it (d: mm to the union on the mean face); blend 0 = hard."""
    if not (np.isfinite(blend_mm) and blend_mm >= 0):
        raise RegionError(f"blend width {blend_mm!r} mm must be a finite number >= 0")
    d = np.min([regions.distance(r) for r in names], axis=0)
    if blend_mm == 0:
        return (d == 0).astype(np.float64)
    return 1.0 - EASINGS["smoothstep"](np.clip(d / blend_mm, 0.0, 1.0))


def mesh_edges(layout: GridLayout) -> np.ndarray:
    """(e, 2) int64: every edge of the layout's triangulation once, (i < j)."""
    f = layout.faces
    return np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)


def border_slope(regions: RegionSet, shift: np.ndarray, weights: np.ndarray, percentile: float = 99.0) -> float:
    """How steep the blend makes the border: the ``percentile`` of |shift_i - shift_j| / |p_i - p_j|
    over the mesh edges with an end in the band (0 < w < 1), p on the mean face.

    shift : (n, 3) float64 mm, the output minus the face (``w (S - F)``); weights : (n,). A slope of
    0.5 tilts the surface by ~27 deg against the face's own; it falls as the band widens
    (~1.5 |S - F| / blend). 0.0 when there is no band."""
    i, j = mesh_edges(regions.layout).T
    band = ((weights[i] > 0) & (weights[i] < 1)) | ((weights[j] > 0) & (weights[j] < 1))
    if not band.any():
        return 0.0
    i, j = i[band], j[band]
    length = np.linalg.norm(regions.points[i] - regions.points[j], axis=1)
    return float(np.percentile(np.linalg.norm(shift[i] - shift[j], axis=1) / length, percentile))


def blend_faces(own: np.ndarray, standard: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``(1 - w) own + w standard`` per sample: own, standard (n, c) float (points mm or linear
    colours), weights (n,) in [0, 1]. Exactly ``standard`` where w = 1, exactly ``own`` where w = 0.
    Returns (n, c) float64."""
    own = np.asarray(own, np.float64)
    standard = np.asarray(standard, np.float64)
    w = np.asarray(weights, np.float64)[:, None]
    if own.shape != standard.shape or w.shape[0] != own.shape[0]:
        raise ValueError(f"blend: own {own.shape}, standard {standard.shape} and weights {w.shape[:1]} disagree")
    return (1.0 - w) * own + w * standard
