"""Dense refinement of a group's correspondence (issue 7, item 2), pure numpy/scipy.

The landmark warp (:mod:`pipeline.geometry.warp`) places each face's samples from its landmarks,
so every millimetre of click error moves the samples near the click. Refinement registers each
resampled face densely to the group's mean face, in the manner of Blanz & Vetter's optical flow
on geometry and texture images, and iterates with the mean (groupwise registration):

1. **Feature images** on the layout's global grid (:func:`feature_images`): the band-pass of the
   depth, ``G(fine) * z - G(coarse) * z`` (Gaussians in grid cells, normalised over the scanned
   samples), and, for scans with colour, the same band-pass of log luminance times
   ``colour_weight`` (mm per log unit). The band-pass keeps creases, ridges and feature edges
   (the nose, lids, lips, brows) and drops what differs between faces without marking anatomy:
   the overall depth, tilt and broad curvature.
2. **Displacement field**: each face's samples move on the global grid by a smooth field ``d``
   (rows, cols; grid cells), bilinear on a control grid every ``control_spacing`` cells.
3. **Groupwise Gauss-Newton** (:func:`register_group`): for ``outer_iterations`` rounds, the mean
   of the faces' feature images, each sampled at its displaced grid, is the target; each face
   takes ``gauss_newton_steps`` steps minimising ``sum_i w_i |F(q_i + d_i) - M_i|^2
   + smoothness |grad D|^2 + stiffness |D|^2`` (``w``: scanned, not filled; every
   ``subsample``-th cell; the outer patch columns get ``side_weight``, default 0). The stiffness
   keeps regions without features where the landmark warp put them. The outer columns reach
   toward the face outline, seen at grazing angles: their depth band-pass is steep but marks no
   anatomy, and registering it made them worse (tuning faces, 2 mm: ICT spread 1.64 / 4.20 ->
   1.88 / 5.10 mm with weight 1, -> 1.55 / 3.96 with weight 0; cohort 1.61 / 3.67 -> 1.73 /
   4.83 and 1.45 / 3.42). After each round the fields' mean over the faces is removed, so the group's frame
   does not drift.

   **The side prior** (:func:`field_prior`): on the control nodes of the outer patch columns and
   ``side_margin`` cells beyond them into the eye columns (:func:`side_nodes`) the stiffness is
   ``side_stiffness`` (0) and the membrane between two such nodes ``side_smoothness`` (0.1), so
   the side columns carry the inner face's field on outward instead of falling back to the
   landmark warp. Why: on the tuning faces the displacement that would put a side sample on its
   group-mean anatomy (from the true correspondence) is large in the cheek and jaw rows (eyes
   to chin: 5-7.5 cells RMS, against 1.2-1.9 in the forehead and brow rows), is the same at
   0.5 mm as at 2 mm landmark error (so it is the warp's model error, not click noise), and
   correlates 0.8-0.9 with the displacement needed at the eye columns' outer edge. No cue *in*
   the side columns predicted it: the turn of the surface normal (atan2(n_x, n_z), matched as a
   channel with weight 3-30) correlated -0.1 and made the sides worse (ICT side columns 2.30 /
   5.29 -> 2.35-2.69 / 5.39-5.88 mm); the contour landmarks' offsets from the warped reference
   (ICT iBUG 0-5, 11-16; cohort ``contour_*``) correlated 0.15 (ICT) and 0.4 (cohort) with it,
   at ~15-20 x its size (clicks snap onto the grazing surface); the scan's visible extent beyond
   the region, 0.0; 3D arc length from the eye column 0.2-0.5. Tuning faces, 2 mm, spread and
   pairwise mean / p95 mm (side columns in brackets), former prior -> side prior: ICT 1.55 /
   3.96 (2.30 / 5.29), 2.23 / 5.58 -> 1.48 / 3.63 (2.09 / 4.54), 2.14 / 5.07; cohort 1.45 / 3.42
   (1.91 / 4.65), 2.12 / 5.00 -> 1.36 / 3.14 (1.65 / 4.01), 1.99 / 4.56; the inner four columns
   no worse (ICT 1.20 / 2.65 -> 1.19 / 2.60, cohort 1.24 / 2.79 -> 1.22 / 2.73). Any side stiffness gave most of the gain back (0.03: ICT 1.52 / 3.87); so did
   a margin of 0 (ICT 1.51 / 3.77) or keeping the full membrane across the rows; a bending term
   along the rows (carrying the slope, not only the value) was no better on ICT (1.47 / 3.55)
   and worse on the cohort (1.43 / 3.40); side membranes 0.03-0.1 lie within 0.07 mm, but 0.03
   folded one more face's sample grid than the former prior (one cell, so that face's whole
   field was halved) and 0.1 none.
   Held-out faces (seeds 2 and 3, 20 per set, 2 mm; ``bench_landmarks.py --no-subsets --n 20``),
   former prior -> side prior, spread and pairwise mean / p95 mm: cohort s2 1.57 / 3.85, 2.22 /
   5.43 -> 1.51 / 3.65, 2.16 / 5.19; s3 1.55 / 3.90, 2.21 / 5.50 -> 1.47 / 3.56, 2.11 / 5.08; ICT
   s2 1.61 / 4.32, 2.31 / 6.17 -> 1.50 / 3.77, 2.16 / 5.40; s3 1.68 / 4.48, 2.40 / 6.32 -> 1.60 /
   4.07, 2.30 / 5.75 (side columns 2.20-2.66 / 5.15-7.02 -> 2.02-2.42 / 4.62-6.03; inner four
   columns: means within 0.01 mm, p95 -0.05 to +0.01). Still short of the whole-face targets
   (1.5 / 3.0, 2.0 / 4.0): on the tuning faces the side columns hold 56 % (cohort) and 74 % (ICT)
   of the face pairs more than 4 mm apart.
4. **Positions** (:func:`displaced_positions`): the refined sample at grid point ``q`` is the
   face's warped sample position interpolated at ``q + d(q)`` (extrapolated linearly beyond the
   layout's border), the lattice points likewise; the resampling then casts its rays there, so
   x and y of a sample stay exactly its position and z comes from the scan. A field that would
   fold the sample grid over (more cells than the warp's own grid) is halved until it does not.

Constants (:class:`RefineRules`) were chosen on *tuning* faces (12 ICT-FaceKit identities and 12
default-cohort subjects at seed 1 with 2 mm RMS landmark error; never the seeds 0, 2 and 3 the
tests and the README report), first on the region that stopped short of the face outline: there
spread went from 1.42 / 3.48 to 1.36 / 3.32 mm (ICT) and from 1.44 / 3.22 to 1.27 / 2.91 mm
(cohort), mean / p95; the smoothness, stiffness and spacing form a flat optimum (0.3-3, 0.1-1,
10-15 cells within 0.03 mm). A coarser band (coarse 20 cells) or a
coarse-to-fine schedule made ICT *worse* (1.44-1.62 mm mean): broad depth differences between
faces are identity, not misregistration; without the stiffness the featureless forehead drifted
(+0.4 mm there). See benchmarks/bench_landmarks.py for the measured curve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy import ndimage

from pipeline.geometry.layout import DEFAULT_LAYOUT, GridLayout

__all__ = ["RefineRules", "feature_images", "register_group", "displaced_positions", "GridDisplacement",
           "field_prior", "side_nodes"]

#: Rec. 709 luminance weights of linear RGB.
_LUMA = np.array([0.2126, 0.7152, 0.0722])
#: log(LUMINANCE_FLOOR + Y): keeps dark pixels (pupils, brows) from dominating the texture channel.
_LUMINANCE_FLOOR = 0.01


@dataclass(frozen=True)
class RefineRules:
    """Constants of the dense refinement (see the module docstring; grid cells are ~0.5-0.7 mm).

    fine_sigma, coarse_sigma : the band-pass Gaussians (grid cells); colour_weight : mm of depth
    band-pass per unit of log luminance band-pass (0: geometry only); control_spacing : cells
    between control nodes; smoothness, stiffness : weights of the membrane and magnitude terms
    (feature units squared per cell squared); outer_iterations, gauss_newton_steps, subsample :
    the solver's schedule; side_weight : the data weight of the two outer patch columns, which
    reach toward the face outline (0: they carry no data and follow the inner face through the
    smoothness term); side_stiffness, side_smoothness : the stiffness and membrane weights on the
    control nodes of those columns and ``side_margin`` grid cells beyond them (the side prior,
    :func:`field_prior`; they apply where :func:`register_group` is told the side columns' width).
    """

    fine_sigma: float = 1.5
    coarse_sigma: float = 12.0
    colour_weight: float = 10.0
    control_spacing: int = 15
    smoothness: float = 1.0
    stiffness: float = 0.3
    outer_iterations: int = 4
    gauss_newton_steps: int = 2
    subsample: int = 2
    side_weight: float = 0.0
    side_stiffness: float = 0.0
    side_smoothness: float = 0.1
    side_margin: int = 15

    def __post_init__(self):
        if not 0 < self.fine_sigma < self.coarse_sigma:
            raise ValueError("RefineRules needs 0 < fine_sigma < coarse_sigma")
        if self.control_spacing < 2 or self.subsample < 1 or self.outer_iterations < 0 or self.gauss_newton_steps < 1:
            raise ValueError("RefineRules: control_spacing >= 2, subsample >= 1, outer_iterations >= 0, "
                             "gauss_newton_steps >= 1")
        if self.colour_weight < 0 or self.smoothness < 0 or self.stiffness < 0:
            raise ValueError("RefineRules: colour_weight, smoothness and stiffness must be >= 0")
        if self.side_stiffness < 0 or self.side_smoothness <= 0 or self.side_margin < 0:
            raise ValueError("RefineRules: side_stiffness and side_margin must be >= 0, side_smoothness > 0")


@dataclass(frozen=True, eq=False)
class GridDisplacement:
    """One face's refinement: ``rows, cols`` (global grid shape) float64 fields in grid cells."""

    rows: np.ndarray
    cols: np.ndarray

    @property
    def rms_cells(self) -> float:
        return float(np.sqrt(np.mean(self.rows**2 + self.cols**2)))


def _image(values: np.ndarray, layout: GridLayout) -> np.ndarray:
    return np.asarray(values)[layout.global_to_index]


def _smooth(a: np.ndarray, w: np.ndarray, sigma: float) -> np.ndarray:
    num = ndimage.gaussian_filter(a * w, sigma, mode="nearest")
    den = ndimage.gaussian_filter(w, sigma, mode="nearest")
    return num / np.maximum(den, 1e-9)


def feature_images(points: np.ndarray, colors: np.ndarray | None, filled: np.ndarray,
                   rules: RefineRules = RefineRules(), layout: GridLayout = DEFAULT_LAYOUT
                   ) -> tuple[np.ndarray, np.ndarray]:
    """A resampled face's feature images and weights on the global grid.

    points : (n, 3) mm, colors : (n, 3) linear RGB or None (no colour channel), filled : (n,) bool,
    all in layout order. Returns (features (c, rows, cols) float64, weights (rows, cols) float64,
    1 where scanned).
    """
    w = (~_image(np.asarray(filled, bool), layout)).astype(np.float64)
    side = layout.grid_cols  # the outer patch columns reach toward the face outline
    w[:, :side] *= rules.side_weight
    w[:, -side:] *= rules.side_weight
    z = _image(np.asarray(points, np.float64)[:, 2], layout)
    channels = [_smooth(z, w, rules.fine_sigma) - _smooth(z, w, rules.coarse_sigma)]
    if colors is not None and rules.colour_weight > 0:
        lum = np.log(_LUMINANCE_FLOOR + _image(np.asarray(colors, np.float64) @ _LUMA, layout))
        channels.append(rules.colour_weight * (_smooth(lum, w, rules.fine_sigma) - _smooth(lum, w, rules.coarse_sigma)))
    return np.stack(channels), w


def _control_grid(shape: tuple[int, int], spacing: int) -> tuple[int, int]:
    return int(np.ceil((shape[0] - 1) / spacing)) + 1, int(np.ceil((shape[1] - 1) / spacing)) + 1


def _bilinear_basis(r: np.ndarray, c: np.ndarray, shape: tuple[int, int], spacing: int) -> sp.csr_matrix:
    """(len(r), nodes) weights of the control nodes at grid positions (r, c) (clamped to the grid)."""
    nr, nc = _control_grid(shape, spacing)
    fr = np.clip(np.asarray(r, np.float64), 0, shape[0] - 1) / spacing
    fc = np.clip(np.asarray(c, np.float64), 0, shape[1] - 1) / spacing
    r0 = np.minimum(fr.astype(np.int64), nr - 2)
    c0 = np.minimum(fc.astype(np.int64), nc - 2)
    ar, ac = fr - r0, fc - c0
    n = len(fr)
    rows, cols, vals = [], [], []
    for dr, wr in ((0, 1 - ar), (1, ar)):
        for dc, wc in ((0, 1 - ac), (1, ac)):
            rows.append(np.arange(n))
            cols.append((r0 + dr) * nc + c0 + dc)
            vals.append(wr * wc)
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, nr * nc))


def side_nodes(shape: tuple[int, int], rules: RefineRules = RefineRules(), side_cols: int = 0) -> np.ndarray:
    """(node rows, node cols) bool: the control nodes within ``side_cols`` + ``side_margin`` grid
    columns of either border (``side_cols``: the outer patch columns' width, ``layout.grid_cols``;
    0: no side nodes)."""
    nr, nc = _control_grid(shape, rules.control_spacing)
    c = np.minimum(np.arange(nc) * rules.control_spacing, shape[1] - 1)
    reach = side_cols + rules.side_margin if side_cols > 0 else 0
    return np.broadcast_to((c < reach) | (c > shape[1] - 1 - reach), (nr, nc)).copy()


def field_prior(shape: tuple[int, int], rules: RefineRules = RefineRules(), side_cols: int = 0) -> sp.csr_matrix:
    """The displacement field's prior, (2 nodes, 2 nodes), the same for the row and column
    components: ``smoothness`` x the membrane (4-neighbour differences of the control nodes) plus
    ``stiffness`` x the magnitude; on the side nodes (:func:`side_nodes`) ``side_smoothness`` for
    the differences between two side nodes and ``side_stiffness`` for the magnitude, so the inner
    face's field carries on outward instead of falling back to the landmark warp (module
    docstring, step 3)."""
    nr, nc = _control_grid(shape, rules.control_spacing)
    nodes = nr * nc
    side = side_nodes(shape, rules, side_cols).ravel()
    idx = np.arange(nodes).reshape(nr, nc)
    a = np.concatenate([idx[:, :-1].ravel(), idx[:-1].ravel()])
    b = np.concatenate([idx[:, 1:].ravel(), idx[1:].ravel()])
    weight = np.where(side[a] & side[b], rules.side_smoothness, rules.smoothness)
    e = np.arange(len(a))
    d = sp.csr_matrix((np.r_[np.ones(len(a)), -np.ones(len(a))], (np.r_[e, e], np.r_[a, b])), shape=(len(a), nodes))
    one = d.T @ sp.diags(weight) @ d + sp.diags(np.where(side, rules.side_stiffness, rules.stiffness))
    return sp.block_diag([one, one]).tocsr()


def _sample(image: np.ndarray, r: np.ndarray, c: np.ndarray, outside: float | None = None) -> np.ndarray:
    """Bilinear samples of ``image`` at (r, c); beyond the border the edge value, or ``outside``."""
    if outside is None:
        return ndimage.map_coordinates(image, [r, c], order=1, mode="nearest")
    return ndimage.map_coordinates(image, [r, c], order=1, mode="constant", cval=outside)


def _sample_images(images: list[np.ndarray], r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Bilinear samples of several (rows, cols) images at (r, c), one set of corner indices and
    weights for all: as :func:`_sample` with the edge value beyond the border, except the *last*
    image (the weights), which is 0 outside [0, rows - 1] x [0, cols - 1] (``outside=0``).
    Returns (len(images), len(r)) float64."""
    n0, n1 = images[0].shape
    rr, cc = np.clip(r, 0, n0 - 1), np.clip(c, 0, n1 - 1)
    i = np.minimum(rr.astype(np.int64), n0 - 2)
    j = np.minimum(cc.astype(np.int64), n1 - 2)
    fr, fc = rr - i, cc - j
    w00, w01, w10, w11 = (1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc
    flat = i * n1 + j
    out = np.empty((len(images), len(r)))
    for k, image in enumerate(images):
        v = image.ravel()
        out[k] = w00 * v[flat] + w01 * v[flat + 1] + w10 * v[flat + n1] + w11 * v[flat + n1 + 1]
    out[-1] = np.where((r >= 0) & (r <= n0 - 1) & (c >= 0) & (c <= n1 - 1), out[-1], 0.0)
    return out


class _NormalEquations:
    """The Gauss-Newton steps of a bilinear control-node field sampled at fixed grid positions
    (R, C), without sparse Jacobians: ``B^T diag(a) B`` (B: :func:`_bilinear_basis`) sums
    ``a_s phi_k(s) phi_l(s)`` over the samples of each control cell for its four corner nodes
    k, l; the 16 products per sample are fixed, so a step costs three small sparse products and
    a scatter into the system's fixed sparsity pattern (then the same sparse LU as before).
    """

    def __init__(self, R: np.ndarray, C: np.ndarray, shape: tuple[int, int], spacing: int, prior: sp.spmatrix):
        nr, nc = _control_grid(shape, spacing)
        fr = np.clip(R, 0, shape[0] - 1) / spacing
        fc = np.clip(C, 0, shape[1] - 1) / spacing
        r0 = np.minimum(fr.astype(np.int64), nr - 2)
        c0 = np.minimum(fc.astype(np.int64), nc - 2)
        ar, ac = fr - r0, fc - c0
        phi = np.stack([(1 - ar) * (1 - ac), (1 - ar) * ac, ar * (1 - ac), ar * ac], 1)      # (n, 4)
        corner = np.stack([r0 * nc + c0, r0 * nc + c0 + 1, (r0 + 1) * nc + c0, (r0 + 1) * nc + c0 + 1], 1)
        cell = r0 * (nc - 1) + c0
        cells = (nr - 1) * (nc - 1)
        n = self.nodes = nr * nc
        self.products = (phi[:, :, None] * phi[:, None, :]).reshape(len(R), 16)         # (n, 16)
        self.gather = sp.csr_matrix((np.ones(len(R)), (cell, np.arange(len(R)))), shape=(cells, len(R)))
        self.basis_t = sp.csr_matrix((phi.ravel(), (corner.ravel(), np.repeat(np.arange(len(R)), 4))),
                                     shape=(n, len(R)))
        cell_corner = np.zeros((cells, 4), np.int64)
        cell_corner[cell] = corner
        k = np.repeat(cell_corner, 4, axis=1).ravel()                                   # (cells * 16,) node pairs
        m = np.tile(cell_corner, (1, 4)).ravel()
        prior = sp.coo_matrix(prior)
        self.prior = prior.data
        # the system's entries: the prior's, then the rr, rc, cr and cc blocks of the cells' sums,
        # each summed into its place in a fixed CSC pattern
        rows = np.concatenate([prior.row, k, k, k + n, k + n])
        cols = np.concatenate([prior.col, m, m + n, m, m + n])
        keys, self.slot = np.unique(cols * 2 * n + rows, return_inverse=True)
        self.indices = keys % (2 * n)
        self.indptr = np.searchsorted(keys // (2 * n), np.arange(2 * n + 1))

    def _cell_sums(self, a: np.ndarray) -> np.ndarray:
        """(cells, 16): sum over each control cell's samples of a_s phi_k(s) phi_l(s)."""
        g = self.gather
        return sp.csr_matrix((a[g.indices], g.indices, g.indptr), shape=g.shape) @ self.products

    def solve(self, a_rr: np.ndarray, a_rc: np.ndarray, a_cc: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The step x solving (prior + [[B^T diag(a_rr) B, B^T diag(a_rc) B], [B^T diag(a_rc) B,
        B^T diag(a_cc) B]]) x = b."""
        rr, rc, cc = (self._cell_sums(a).ravel() for a in (a_rr, a_rc, a_cc))
        data = np.bincount(self.slot, weights=np.concatenate([self.prior, rr, rc, rc, cc]), minlength=len(self.indices))
        n2 = 2 * self.nodes
        return spla.spsolve(sp.csc_matrix((data, self.indices, self.indptr), shape=(n2, n2)), b)


def register_group(features: list[np.ndarray], weights: list[np.ndarray],
                   rules: RefineRules = RefineRules(), side_cols: int = 0) -> list[GridDisplacement]:
    """Groupwise registration of feature images (module docstring, step 3).

    features : per face (c, rows, cols) float64; weights : per face (rows, cols) in [0, 1];
    side_cols : the width (grid columns) of the outer patch columns, whose nodes take the side
    prior (:func:`field_prior`; ``layout.grid_cols``); 0: none.
    Returns one :class:`GridDisplacement` per face; their mean over the faces is zero.
    """
    k = len(features)
    shape = features[0].shape[1:]
    if k < 2 or rules.outer_iterations == 0:
        return [GridDisplacement(np.zeros(shape), np.zeros(shape)) for _ in range(k)]
    rr0, cc0 = np.meshgrid(np.arange(0, shape[0], rules.subsample), np.arange(0, shape[1], rules.subsample),
                           indexing="ij")
    R, C = rr0.ravel().astype(np.float64), cc0.ravel().astype(np.float64)
    basis = _bilinear_basis(R, C, shape, rules.control_spacing)
    nodes = basis.shape[1]
    prior = field_prior(shape, rules, side_cols)
    gradients = [(np.gradient(f, axis=1), np.gradient(f, axis=2)) for f in features]
    normal = _NormalEquations(R, C, shape, rules.control_spacing, prior)
    fields = [np.zeros(2 * nodes) for _ in range(k)]  # [row displacements; col displacements] at the nodes

    def at(face: int) -> tuple[np.ndarray, np.ndarray]:
        return R + basis @ fields[face][:nodes], C + basis @ fields[face][nodes:]

    for _ in range(rules.outer_iterations):
        total, weight = 0.0, 0.0
        for face in range(k):
            sampled = _sample_images([*features[face], weights[face]], *at(face))
            w = sampled[-1]
            total = total + w * sampled[:-1]
            weight = weight + w
        mean = total / np.maximum(weight, 1e-9)
        for face in range(k):
            m = features[face].shape[0]
            for _ in range(rules.gauss_newton_steps):
                sampled = _sample_images([*features[face], *gradients[face][0], *gradients[face][1], weights[face]],
                                         *at(face))
                w = (sampled[-1] > 0.99).astype(np.float64)
                value, gr, gc = sampled[:m], sampled[m:2 * m], sampled[2 * m:3 * m]
                residual = w * (value - mean)
                rhs = -(prior @ fields[face]) - np.concatenate([normal.basis_t @ (gr * residual).sum(axis=0),
                                                                normal.basis_t @ (gc * residual).sum(axis=0)])
                lhs = (w * (gr * gr).sum(axis=0), w * (gr * gc).sum(axis=0), w * (gc * gc).sum(axis=0))
                fields[face] = fields[face] + normal.solve(*lhs, rhs)
        centre = np.mean(fields, axis=0)
        fields = [f - centre for f in fields]
    full_r, full_c = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    dense = _bilinear_basis(full_r.ravel(), full_c.ravel(), shape, rules.control_spacing)
    return [GridDisplacement((dense @ f[:nodes]).reshape(shape), (dense @ f[nodes:]).reshape(shape)) for f in fields]


def _fold_count(xy_image: np.ndarray) -> int:
    """Cells of the (rows, cols, 2) sample grid whose orientation differs from the grid's majority."""
    a = xy_image[:-1, :-1]
    e1 = xy_image[:-1, 1:] - a
    e2 = xy_image[1:, :-1] - a
    cross = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]
    sign = np.sign(np.median(cross))
    return int((cross * sign <= 0).sum())


def displaced_positions(sample_xy: np.ndarray, lattice_xy: np.ndarray, displacement: GridDisplacement,
                        layout: GridLayout = DEFAULT_LAYOUT, max_halvings: int = 8
                        ) -> tuple[np.ndarray, np.ndarray, float]:
    """Refined sample and lattice positions (module docstring, step 4).

    sample_xy : (n, 2) mm, layout order (the warped samples); lattice_xy : (patch_rows + 1,
    patch_cols + 1, 2) mm; displacement : the face's field. Returns (sample_xy (n, 2), lattice_xy,
    the share of the field applied: 1, or less where the full field folded the grid).
    """
    rows, cols = layout.global_shape
    pad = 64
    grid = np.asarray(sample_xy, np.float64)[layout.global_to_index]            # (rows, cols, 2)
    padded = np.stack([np.pad(grid[..., j], pad, mode="reflect", reflect_type="odd") for j in range(2)], -1)
    R, C = np.meshgrid(np.arange(rows, dtype=np.float64), np.arange(cols, dtype=np.float64), indexing="ij")
    # lattice corners sit between the border samples of neighbouring patches
    lr = np.arange(layout.patch_rows + 1) * layout.grid_rows - 0.5
    lc = np.arange(layout.patch_cols + 1) * layout.grid_cols - 0.5
    LR, LC = np.meshgrid(lr, lc, indexing="ij")
    allowed = _fold_count(grid)  # the warp's own grid (normally 0)
    share = 1.0
    for _ in range(max_halvings + 1):
        dr = share * displacement.rows
        dc = share * displacement.cols
        r, c = R + dr, C + dc
        moved = np.stack([ndimage.map_coordinates(padded[..., j], [r + pad, c + pad], order=1, mode="nearest")
                          for j in range(2)], -1)
        if _fold_count(moved) <= allowed:
            break
        share *= 0.5
    else:
        return np.asarray(sample_xy, np.float64).copy(), np.asarray(lattice_xy, np.float64).copy(), 0.0
    ldr = _sample(displacement.rows, LR.ravel(), LC.ravel()) * share
    ldc = _sample(displacement.cols, LR.ravel(), LC.ravel()) * share
    offset = np.stack([ndimage.map_coordinates(padded[..., j], [LR.ravel() + ldr + pad, LC.ravel() + ldc + pad],
                                               order=1, mode="nearest")
                       - ndimage.map_coordinates(padded[..., j], [LR.ravel() + pad, LC.ravel() + pad], order=1,
                                                 mode="nearest") for j in range(2)], -1)
    out = np.empty_like(np.asarray(sample_xy, np.float64))
    out[layout.global_to_index.ravel()] = moved.reshape(-1, 2)
    return out, np.asarray(lattice_xy, np.float64) + offset.reshape(np.shape(lattice_xy)), share
