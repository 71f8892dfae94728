"""Resampling a normalised scan into the fixed 90,000-point layout (paper section 4.3), pure numpy.

1. Sample positions in the normalised x-y plane, in one of two ways:

   * **own lattice** (the paper's method; the default without a reference): the patch lattice of
     the subject's landmarks (:mod:`pipeline.geometry.lattice`) bounds 5 x 6 patches; inside each
     patch the samples are the bilinear interpolation of its four corners at the layout's
     cell-centred ``patch_uv`` (patch edges are straight lines between lattice points, so
     neighbouring patches share them and the samples form one regular, fold-free grid);
   * **reference warp** (better correspondence, for a group of faces): the samples of a
     *reference* face -- the bilinear patches of the lattice of the group's mean landmark
     configuration (:func:`mean_reference`) -- carried onto the subject by a smooth warp fitted
     to the landmarks both share, less those on the silhouette (:func:`is_warp_control`;
     :class:`LandmarkWarp`: least-squares affine plus Gaussian
     radial basis functions of width ``sigma_mm``). A landmark then pulls the samples within a
     few centimetres of it, not a whole patch row, so features that vary independently (a
     longer nose, a lower mouth) no longer shift the cheeks beside them. The subject's lattice
     is the warped reference lattice.

   The region then keeps to the scan (:func:`_keep_edges_on_scan`): the side columns reach toward
   the face outline (:mod:`pipeline.geometry.lattice`), which a narrow face, a jaw turned down
   or the scanner's grazing dropout can put beyond the scanned surface on *both* sides. Rays
   every ``EDGE_WALK_STEP_MM`` along each row line, from the outer column out to the side point,
   find where the surface ends (a depth step of more than ``STEP_MM``, or a gap of more than
   ``EDGE_WALK_GAP_MM``); where it ends before the side point on both sides, both side points
   move in to the farther of the two ends (as a fraction of the way), and likewise the lowest
   row's side and outer points up their column lines from the mouth row. The side patches'
   samples move with them (:func:`move_side_columns`, :func:`move_bottom_row`: 0 at the patch's
   inner edge, so the grid stays continuous). The better-seen side decides, so a head turned away
   keeps its full region and its far side is mirrored (4). On the tuning faces (seed 1) this
   took the largest share of holes from 2.8 to 1.3 % (ICT, group warp) and on the seed-0 faces
   from 6.4 to 1.8 % (ICT) and 9.7 to 3.5 % (cohort), without changing the correspondence by
   more than 0.1 mm.

   Optionally (the resample stage's default) the positions are then *refined*: a smooth
   per-face displacement field from the dense groupwise registration of the resampled faces
   (:mod:`pipeline.geometry.refine`) moves the samples and the lattice before the rays are cast.

2. Each sample's surface point is where a ray from z = (scan's max z + 10 mm) along -Z first hits
   the scan surface: mesh scans as they are, range images triangulated on their sensor grid
   (:func:`pipeline.geometry.surface.triangulate_grid`), unstructured clouds by a Delaunay
   triangulation of their visible points seen along the view that sees them most squarely
   (:func:`cloud_surface`, :mod:`pipeline.geometry.cloud`). The rays are parallel, so they are
   cast by :class:`~pipeline.geometry.raycast.VerticalCaster` (binned triangles, float64; 3-4x
   faster to build and cast than Embree here, hits equal to Embree's within 2e-5 mm). x and y of
   a sample are exactly its position; z comes from the hit. Hits cut off from the main face surface by a
   depth step of more than ``STEP_MM`` between neighbouring samples (a ray passing the unseen
   side of the jaw and hitting the neck) count as holes.
3. Colour: the barycentric interpolation of the hit triangle's per-point linear colours.
4. Holes (no hit) whose mirror image (:attr:`GridLayout.mirror_index`: global grid column c <->
   cols - 1 - c, the anatomically mirrored place, since the lattice is built symmetrically) was
   hit -- the side of a head turned away from the scanner, the cheek behind the nose -- are
   *mirrored* (:func:`fill_mirrored`): z and colour are the mirror image's plus an offset that is
   harmonic over the grid, fitted to ``value - mirror's value`` where both sides were hit, so the
   filled part meets the real hits round it without a step. On the tuning faces (seed 1, 8 + 8,
   +-20 deg) the mirrored depths lie 0.65 / 1.95 mm (ICT) and 0.89 / 2.02 mm (cohort; mean / p95)
   from the true surface (the head mesh), where the harmonic fill alone missed by 4.1 / 13.6 and
   6.3 / 19.7 mm. The remaining holes (unseen on both sides) are filled by harmonic
   interpolation on the global grid (Laplace's equation with the hit and mirrored samples as
   boundary values, natural boundary at the grid border). x and y stay the sample position. All
   filled points are marked (``filled``), the mirrored ones also in ``mirrored``. More than
   ``max_filled_fraction`` filled without a mirror image, or more than ``max_mirrored_fraction``
   mirrored (:data:`~pipeline.tolerances.MAX_MIRRORED_FRACTION`: 25 %; +-20 deg scans mirror up
   to ~20 %, a profile ~40 %), is an error naming the subject and the patches concerned.
   ``mirror=False`` fills every hole harmonically.

A lattice point with no surface under it sits in a hole and is filled like any sample when scan
points lie within ``OFF_SCAN_DISTANCE_MM`` of it in x-y; farther, the lattice is off the scan,
an error naming the point -- unless its mirror image (column line k <-> 6 - k) lies over the
scan: then it is mirrored with the samples round it (its z is the nearest sample's).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pipeline.errors import InputError
from pipeline.geometry.cloud import CloudError, triangulate_cloud
from pipeline.geometry.lattice import LATTICE_NAMES, Lattice, LatticeRules, check_order, patch_lattice
from pipeline.geometry.layout import DEFAULT_LAYOUT, GridLayout
from pipeline.geometry.mesh import ScanData
from pipeline.geometry.raycast import VerticalCaster
from pipeline.geometry.refine import GridDisplacement, displaced_positions
from pipeline.geometry.surface import triangulate_grid
from pipeline.geometry.warp import (CHIN_JAW_POINTS, LandmarkWarp, ReferenceFace, WarpRules, is_warp_control,
                                    mean_reference)
from pipeline.tolerances import (EDGE_WALK_GAP_MM, EDGE_WALK_STEP_MM, MAX_FILLED_FRACTION, MAX_MIRRORED_FRACTION,
                                 MIN_CLOUD_POINTS, OFF_SCAN_DISTANCE_MM, OFF_SCAN_SPACINGS, STEP_MM)

__all__ = ["ResampleError", "Resampling", "ReferenceFace", "WarpRules", "LandmarkWarp", "mean_reference",
           "is_warp_control", "CHIN_JAW_POINTS", "sample_positions", "scan_triangles", "cloud_surface", "fill_harmonic",
           "fill_mirrored", "move_side_columns", "move_bottom_row", "patch_label", "resample_scan", "STEP_MM", "OFF_SCAN_DISTANCE_MM"]

#: The scan surface is built only over the samples' x-y bounding box grown by this (mm).
CROP_MARGIN_MM = 15.0
#: Rays start this far (mm) above the highest scan point.
RAY_START_MARGIN_MM = 10.0

_PATCH_ROWS = ("forehead", "brows to eyes", "eyes to nose base", "nose base to mouth", "mouth to chin")
_PATCH_COLS = ("right side", "right eye", "right centre", "left centre", "left eye", "left side")


class ResampleError(InputError):
    """A scan cannot be resampled (lattice off the scan, too many holes, no surface)."""


def patch_label(patch: int, layout: GridLayout = DEFAULT_LAYOUT) -> str:
    """Where patch number ``patch`` lies, e.g. ``"0 (forehead, right side)"``."""
    r, c = divmod(int(patch), layout.patch_cols)
    if (layout.patch_rows, layout.patch_cols) == (len(_PATCH_ROWS), len(_PATCH_COLS)):
        return f"{patch} ({_PATCH_ROWS[r]}, {_PATCH_COLS[c]})"
    return f"{patch} (row {r}, column {c})"


# ----------------------------------------------------------------------------- reference warp


# ----------------------------------------------------------------------------- sampling


def sample_positions(lattice_xy: np.ndarray, layout: GridLayout = DEFAULT_LAYOUT) -> np.ndarray:
    """Bilinear sample positions of every layout point inside its patch.

    lattice_xy : (patch_rows + 1, patch_cols + 1, 2) float64, mm. Returns (n_points, 2) float64, mm.
    """
    lat = np.asarray(lattice_xy, np.float64)
    if lat.shape != (layout.patch_rows + 1, layout.patch_cols + 1, 2):
        raise ValueError(f"a lattice of shape {lat.shape} does not bound the layout's "
                         f"{layout.patch_rows} x {layout.patch_cols} patches")
    pr, pc = np.divmod(layout.patch_of, layout.patch_cols)
    u, v = layout.patch_uv[:, :1], layout.patch_uv[:, 1:]
    return ((1 - u) * (1 - v) * lat[pr, pc] + u * (1 - v) * lat[pr, pc + 1]
            + (1 - u) * v * lat[pr + 1, pc] + u * v * lat[pr + 1, pc + 1])


def _warped(landmarks: dict[str, np.ndarray], reference: ReferenceFace, layout: GridLayout,
            rules: LatticeRules, warp: WarpRules) -> tuple[np.ndarray, Lattice]:
    ref = reference.landmarks()
    controls = [n for n in reference.names if n in landmarks and is_warp_control(n)]
    if len(controls) < 3:
        raise ResampleError(f"the face shares only {len(controls)} landmarks with the reference "
                            f"({', '.join(controls) or 'none'}); the warp needs 3")
    try:
        ref_lattice = patch_lattice(ref, rules)
    except InputError as exc:
        raise ResampleError(f"the reference face gives no lattice: {exc.problem}") from None
    f = LandmarkWarp(np.array([ref[n] for n in controls]),
                     np.array([np.asarray(landmarks[n], np.float64)[:2] for n in controls]), warp)
    lat_xy = f(ref_lattice.flat_xy).reshape(ref_lattice.xy.shape)
    check_order(lat_xy)
    notes = tuple(tuple(f"the reference's {d}, warped" for d in row) for row in ref_lattice.derivation)
    return f(sample_positions(ref_lattice.xy, layout)), Lattice(lat_xy, notes)


def move_side_columns(layout: GridLayout, xy: np.ndarray, lattice_xy: np.ndarray, new_sides: np.ndarray) -> np.ndarray:
    """Samples with the lattice's side columns moved: each side patch's samples shift by the
    side points' displacement, linear in v between the rows and weighted by the distance from
    the patch's inner edge (0 there, 1 at the side), so the side patches stay continuous with
    their neighbours (for bilinear patches this is exactly the bilinear patch of the new corners).

    xy : (n_points, 2) float64, mm; lattice_xy : (rows, cols, 2) float64, mm; new_sides : (rows,
    2, 2) float64, mm, the new (right, left) side points per row. Returns (n_points, 2) float64.
    """
    out = np.array(xy, np.float64, copy=True)
    pr, pc = np.divmod(layout.patch_of, layout.patch_cols)
    u, v = layout.patch_uv[:, 0], layout.patch_uv[:, 1]
    for k, (col, patch_col, weight) in enumerate(((0, 0, 1.0 - u), (-1, layout.patch_cols - 1, u))):
        delta = np.asarray(new_sides[:, k], np.float64) - lattice_xy[:, col]      # (rows, 2)
        sel = pc == patch_col
        d = (1.0 - v[sel])[:, None] * delta[pr[sel]] + v[sel][:, None] * delta[pr[sel] + 1]
        out[sel] += weight[sel][:, None] * d
    return out



# ----------------------------------------------------------------------------- surfaces


def cloud_surface(points: np.ndarray, max_edge_factor: float = 4.0, normals: np.ndarray | None = None,
                  subject_id: str = "") -> np.ndarray:
    """Triangles over the visible surface of an unstructured point cloud (normalised frame, the
    face toward +Z), as good as a range grid's: :func:`pipeline.geometry.cloud.triangulate_cloud`
    estimates the view that sees the cloud most squarely, keeps the points no other surface hides
    along it (a depth *gap* marks a hidden layer, a slope does not) and triangulates them by
    Delaunay in the plane normal to that view; triangles with a 3D edge longer than
    ``max_edge_factor`` x the median edge are removed, but for surface seen at a grazing angle
    (short across the view, long in depth; see :mod:`pipeline.geometry.cloud`).

    points : (n, 3) float64, mm; normals : optional (n, 3) float64 unit normals pointing out of
    the surface (toward the sensor), NaN rows estimated. Returns (m, 3) int64 indices into
    ``points``. Raises ResampleError (naming ``subject_id``) when qhull cannot triangulate them.
    """
    p = np.asarray(points, np.float64)
    if len(p) < 3:
        return np.zeros((0, 3), np.int64)
    try:
        return triangulate_cloud(p, normals, max_edge_factor=max_edge_factor).triangles
    except CloudError as exc:
        raise ResampleError((f"{subject_id}: " if subject_id else "") + exc.problem) from None


def scan_triangles(scan: ScanData, points: np.ndarray | None = None,
                   region: tuple[np.ndarray, np.ndarray] | None = None, subject_id: str = "") -> np.ndarray:
    """The scan surface as (m, 3) int64 triangles into its points: the mesh, the triangulated
    range grid, or (unstructured clouds) :func:`cloud_surface` of ``points`` (normalised frame;
    with the scan's ``normals`` where it has them, which must then be in the frame of ``points``).

    region : optional (low (2,), high (2,)) x-y box, mm: only the surface over it is built (mesh
    triangles overlapping it; grid and cloud points inside it), which saves time on big scans.
    A cloud with fewer than ``MIN_CLOUD_POINTS`` points in the region (the face) is too sparse:
    ResampleError naming ``subject_id``, the count and the limit.
    """
    pts = scan.points if points is None else points
    if scan.faces is not None and len(scan.faces):
        faces = np.asarray(scan.faces, np.int64)
        if region is None:
            return faces
        corner = pts[faces, :2]
        return faces[np.all(corner.min(axis=1) <= region[1], axis=1) & np.all(corner.max(axis=1) >= region[0], axis=1)]
    keep = np.arange(len(pts)) if region is None else \
        np.flatnonzero(np.all((pts[:, :2] >= region[0]) & (pts[:, :2] <= region[1]), axis=1))
    if scan.grid_index is not None and scan.grid_shape is not None:
        return keep[triangulate_grid(scan.grid_index[keep], scan.grid_shape, pts[keep])]
    if len(keep) < MIN_CLOUD_POINTS:
        where = "over the face region" if region is not None else "in all"
        raise ResampleError(f"{subject_id + ': ' if subject_id else ''}the point cloud has {len(keep)} points "
                            f"{where}, too sparse to triangulate (limit {MIN_CLOUD_POINTS})")
    normals = None if scan.normals is None else np.asarray(scan.normals, np.float64)[keep]
    return keep[cloud_surface(pts[keep], normals=normals, subject_id=subject_id)]


# ----------------------------------------------------------------------------- holes


def _grid_edges(layout: GridLayout) -> tuple[np.ndarray, np.ndarray]:
    g = layout.global_to_index
    return (np.concatenate([g[:, :-1].ravel(), g[:-1, :].ravel()]),
            np.concatenate([g[:, 1:].ravel(), g[1:, :].ravel()]))


@lru_cache(maxsize=4)
def _grid_laplacian(layout: GridLayout) -> sp.csr_matrix:
    """The global grid's 4-neighbour graph Laplacian (n_points, n_points), built once per layout."""
    a, b = _grid_edges(layout)
    n = layout.n_points
    w = sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    w = (w + w.T).tocsr()
    return (sp.diags(np.asarray(w.sum(axis=1)).ravel()) - w).tocsr()


def fill_harmonic(layout: GridLayout, values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Harmonic interpolation on the global grid: unknown entries solve Laplace's equation (the
    4-neighbour graph Laplacian) with the known ones as boundary values.

    values : (n_points, k) float64 (unknown rows ignored); known : (n_points,) bool.
    Returns (n_points, k) float64. Raises ResampleError when nothing is known.
    """
    values = np.asarray(values, np.float64)
    known = np.asarray(known, bool)
    out = values.copy()
    unknown = np.flatnonzero(~known)
    if len(unknown) == 0:
        return out
    if not known.any():
        raise ResampleError("no sample found the scan surface")
    rows = _grid_laplacian(layout)[unknown]
    rhs = -(rows[:, np.flatnonzero(known)] @ values[known])
    # every unknown connects to a known sample through the (connected) grid: non-singular
    out[unknown] = spla.splu(rows[:, unknown].tocsc()).solve(np.ascontiguousarray(rhs))
    return out


def fill_mirrored(layout: GridLayout, values: np.ndarray, known: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fill unknown samples whose mirror image (:attr:`GridLayout.mirror_index`) is known from it:
    value = the mirror's value + an offset that is harmonic over the grid (:func:`fill_harmonic`
    of ``values - values[mirror]`` from the samples known on both sides), so the filled part
    meets the known surface around it without a step and keeps the mirrored side's detail.

    values : (n_points, k) float64 (unknown rows ignored); known : (n_points,) bool.
    Returns (values (n_points, k) float64 with the mirrored rows filled, mirrored (n_points,) bool:
    the rows filled here). Rows unknown on both sides are left as they are.
    """
    values = np.asarray(values, np.float64)
    known = np.asarray(known, bool)
    mirror = layout.mirror_index
    mirrored = ~known & known[mirror]
    out = values.copy()
    if not mirrored.any():
        return out, mirrored
    both = known & known[mirror]
    if both.any():
        offset = fill_harmonic(layout, np.where(both[:, None], values - values[mirror], 0.0), both)[mirrored]
    else:  # nothing seen on both sides (a half face): the mirror image as it is
        offset = 0.0
    out[mirrored] = values[mirror][mirrored] + offset
    return out, mirrored



def _main_surface(layout: GridLayout, hit: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(n,) bool: the hits on the largest piece of surface that neighbouring samples reach
    without a depth step of more than STEP_MM."""
    if not hit.any():
        return hit
    a, b = _grid_edges(layout)
    ok = hit[a] & hit[b] & (np.abs(z[a] - z[b]) <= STEP_MM)
    n = layout.n_points
    graph = sp.coo_matrix((np.ones(int(ok.sum())), (a[ok], b[ok])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    return hit & (label == np.argmax(np.bincount(label[hit])))


def _describe_patches(filled: np.ndarray, layout: GridLayout) -> str:
    counts = np.bincount(layout.patch_of[filled], minlength=layout.n_patches)
    total, picked, running = counts.sum(), [], 0
    for p in np.argsort(-counts, kind="stable"):
        if counts[p] == 0 or len(picked) == 4:
            break
        picked.append(int(p))
        running += counts[p]
        if running >= 0.75 * total:
            break
    return ", ".join(patch_label(p, layout) for p in picked) + f" ({100 * running / max(total, 1):.0f} % of them)"


# ----------------------------------------------------------------------------- resampling


@dataclass
class Resampling:
    """The result of :func:`resample_scan` (normalised frame, layout order).

    points : (n, 3) float64, mm; colors : (n, 3) float32 linear RGB
    filled : (n,) bool, True where no ray found the scan surface (z and colour interpolated or
        mirrored)
    mirrored : (n,) bool, the filled points whose mirror image was hit, filled from it
        (:func:`fill_mirrored`); a subset of ``filled``
    lattice : the :class:`~pipeline.geometry.lattice.Lattice` bounding the patches
    lattice_points : (42, 3) float64, mm: lattice x-y with z from the scan surface
    hit_triangle : (n,) int64 index into ``triangles`` of the triangle each sample hit, -1 if filled
    hit_bary : (n, 3) float64 barycentric coordinates of the hit in that triangle (NaN if filled)
    triangles : (m, 3) int64 the scan surface used, indices into the scan's points
    refined_share : None without dense refinement, else the share of the face's displacement field
        applied (1, or less where the full field folded the sample grid; see
        :func:`pipeline.geometry.refine.displaced_positions`)
    """

    points: np.ndarray
    colors: np.ndarray
    filled: np.ndarray
    mirrored: np.ndarray
    lattice: Lattice
    lattice_points: np.ndarray
    hit_triangle: np.ndarray
    hit_bary: np.ndarray
    triangles: np.ndarray
    layout: GridLayout = field(default=DEFAULT_LAYOUT)
    refined_share: float | None = None

    @property
    def filled_fraction(self) -> float:
        """The share of filled points that were not mirrored (limited by ``max_filled_fraction``)."""
        return float((self.filled & ~self.mirrored).mean())

    @property
    def mirrored_fraction(self) -> float:
        """The share of mirrored points (limited by ``max_mirrored_fraction``)."""
        return float(self.mirrored.mean())


def resample_scan(scan: ScanData, landmarks: dict[str, np.ndarray], layout: GridLayout = DEFAULT_LAYOUT,
                  max_filled_fraction: float = MAX_FILLED_FRACTION, subject_id: str = "",
                  rules: LatticeRules = LatticeRules(), reference: ReferenceFace | None = None,
                  warp: WarpRules = WarpRules(), max_mirrored_fraction: float = MAX_MIRRORED_FRACTION,
                  mirror: bool = True, displacement: GridDisplacement | None = None,
                  start: Resampling | None = None) -> Resampling:
    """Resample a scan that is already in the normalised frame.

    scan : ScanData in the normalised frame (points (n, 3) mm, colors (n, 3) linear RGB)
    landmarks : name -> (3,) float64, mm, normalised frame
    layout : the shared sample layout; max_filled_fraction, max_mirrored_fraction : in [0, 1]
        (holes not mirrored, and mirrored ones)
    subject_id : named in error messages; rules : the lattice rules
    reference : None for the subject's own lattice (bilinear patches), or the reference face to
        warp from (see the module docstring); warp : the warp's constants
    mirror : fill holes whose mirror image was hit from it (False: every hole is filled
        harmonically and counts against ``max_filled_fraction``, a lattice point off the scan is
        an error)
    displacement : the face's dense refinement (:mod:`pipeline.geometry.refine`), applied to the
        sample and lattice positions before the rays are cast; None: none
    start : this scan's resampling with the same landmarks, reference and rules but without
        refinement (the stage's first pass): its sample and lattice positions (kept on the scan)
        and its surface are taken as they are instead of being built again; the result is the same
    Returns a :class:`Resampling`. Raises ResampleError (an InputError) for a lattice point off
    the scan, too many holes or mirrored points, or no surface; LatticeError for landmarks that
    give no valid lattice.
    """
    who = f"{subject_id}: " if subject_id else ""
    if not 0.0 <= max_filled_fraction <= 1.0:
        raise ValueError(f"max_filled_fraction is {max_filled_fraction}; it must be in [0, 1]")
    if not 0.0 <= max_mirrored_fraction <= 1.0:
        raise ValueError(f"max_mirrored_fraction is {max_mirrored_fraction}; it must be in [0, 1]")
    points = np.asarray(scan.points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3:
        raise ResampleError(f"{who}the scan has {len(points)} points; it needs at least 3")
    if not np.all(np.isfinite(points)):
        raise ResampleError(f"{who}the scan has {int((~np.isfinite(points)).any(axis=1).sum())} non-finite points")
    colors = np.asarray(scan.colors, np.float64)
    if start is not None:
        if start.refined_share is not None or start.layout != layout:
            raise ValueError("resample_scan: start must be an unrefined resampling in the same layout")
        xy, lattice, triangles = start.points[:, :2].copy(), start.lattice, np.asarray(start.triangles, np.int64)
    else:
        try:
            if reference is None:
                lattice = patch_lattice(landmarks, rules)
                xy = sample_positions(lattice.xy, layout)
            else:
                xy, lattice = _warped(landmarks, reference, layout, rules, warp)
        except InputError as exc:
            raise type(exc)(who + exc.problem) from None
        # only the surface over the samples matters to vertical rays (and to the off-scan check)
        inner = np.concatenate([xy, lattice.flat_xy])
        region = (inner.min(axis=0) - CROP_MARGIN_MM, inner.max(axis=0) + CROP_MARGIN_MM)
        triangles = scan_triangles(scan, points, region, subject_id)
        if len(triangles) == 0:
            raise ResampleError(f"{who}the scan has no surface to resample (no triangles)")
    caster = VerticalCaster(points, triangles)
    z0 = float(points[:, 2].max()) + RAY_START_MARGIN_MM

    def cast(q: np.ndarray):
        return caster.first_hits(q, z0)

    if start is None:
        lattice, xy = _keep_edges_on_scan(lattice, xy, layout, cast, z0)
    share = None  # the refinement moves the region kept on the scan (the crop margin covers its few mm)
    if displacement is not None:
        xy, lat_xy, share = displaced_positions(xy, lattice.xy, displacement, layout)
        lattice = Lattice(lat_xy, tuple(tuple(f"{d}, refined" for d in row) for row in lattice.derivation))

    # the lattice must lie over the scan (a lattice point in a small hole is filled like a sample,
    # one off the scan whose mirror image lies over it is mirrored with the samples round it)
    lat_xy = lattice.flat_xy
    lf, ld, _ = cast(lat_xy)
    lattice_z = z0 - ld
    off_scan = np.zeros(len(lat_xy), bool)
    if (lf < 0).any():
        used = np.zeros(len(points), bool)
        used[triangles.ravel()] = True  # the points of the surface, in order (as np.unique gives them)
        near = points[used]
        tree = cKDTree(near[:, :2], balanced_tree=False, compact_nodes=False)  # exact; 2x faster to build
        step = max(1, len(near) // 4000)
        spacing = float(np.median(tree.query(near[::step, :2], k=2)[0][:, 1]))
        reach = max(OFF_SCAN_DISTANCE_MM, OFF_SCAN_SPACINGS * spacing)
        if reach >= CROP_MARGIN_MM:  # a very coarse scan: search all its points
            near = points
            tree = cKDTree(near[:, :2], balanced_tree=False, compact_nodes=False)
        dist, nearest = tree.query(lat_xy)
        off_scan = (lf < 0) & (dist > reach)
        mirror_k = _lattice_mirror(lattice.xy.shape)
        for k in np.flatnonzero(lf < 0):
            d, j = dist[k], nearest[k]
            if d > reach and mirror and not off_scan[mirror_k[k]]:
                continue  # mirrored: z from the resampled surface below
            if d > reach:
                lo, hi = points[:, :2].min(axis=0), points[:, :2].max(axis=0)
                where = ("outside the scan's x-y extent" if np.any(lat_xy[k] < lo) or np.any(lat_xy[k] > hi)
                         else f"no scan point within {reach:.1f} mm" if d >= CROP_MARGIN_MM
                         else f"the nearest scan point is {d:.1f} mm away, limit {reach:.1f} mm")
                raise ResampleError(f"{who}lattice point {LATTICE_NAMES[k]!r} at x={lat_xy[k, 0]:.1f}, "
                                    f"y={lat_xy[k, 1]:.1f} mm has no scan surface under it ({where}); "
                                    f"it is {lattice.describe(k)}")
            lattice_z[k] = near[j, 2]
    lattice_points = np.column_stack([lat_xy, lattice_z])

    face, dist, bary = cast(xy)
    hit = face >= 0
    z = np.where(hit, z0 - dist, 0.0)
    hit &= _main_surface(layout, hit, z)
    filled = ~hit
    mirrored = filled & hit[layout.mirror_index] if mirror else np.zeros(layout.n_points, bool)
    holes = filled & ~mirrored
    fraction = float(holes.mean())
    if fraction > max_filled_fraction:
        raise ResampleError(
            f"{who}{100 * fraction:.1f} % of points found no scan surface (limit {100 * max_filled_fraction:g} %), "
            f"mostly in patches {_describe_patches(holes, layout)}")
    fraction = float(mirrored.mean())
    if fraction > max_mirrored_fraction:
        raise ResampleError(
            f"{who}{100 * fraction:.1f} % of points found no scan surface where their mirror image did (limit "
            f"{100 * max_mirrored_fraction:g} %; the face is turned too far from the scanner), mostly in patches "
            f"{_describe_patches(mirrored, layout)}")
    col = np.zeros((layout.n_points, 3))
    col[hit] = np.einsum("pk,pkc->pc", bary[hit], colors[triangles[face[hit]]])
    values = np.column_stack([z, col])
    if mirrored.any():
        values, _ = fill_mirrored(layout, values, hit)
    values = fill_harmonic(layout, values, hit | mirrored)
    face = np.where(hit, face, -1)
    bary[~hit] = np.nan
    for k in np.flatnonzero(off_scan):  # mirrored lattice points: z of the nearest sample
        lattice_points[k, 2] = values[np.argmin(((xy - lat_xy[k]) ** 2).sum(axis=1)), 0]
    return Resampling(np.column_stack([xy, values[:, 0]]), np.clip(values[:, 1:], 0.0, 1.0).astype(np.float32),
                      filled, mirrored, lattice, lattice_points, face, bary, triangles, layout, share)


def _surface_reach(segments: list[tuple[np.ndarray, np.ndarray]], cast, z0: float) -> list[float]:
    """How far (fraction of the way from a to b, x-y mm) the scan surface reaches along each
    segment (a, b): the last hit of the run that starts at the first hit from a, each hit within
    STEP_MM in depth of the one before and no gap longer than EDGE_WALK_GAP_MM; 0 when nothing is
    hit. All the segments' rays are cast together."""
    ts = [np.linspace(0.0, 1.0, int(np.ceil(float(np.linalg.norm(b - a)) / EDGE_WALK_STEP_MM)) + 1)
          for a, b in segments]
    face, dist, _ = cast(np.concatenate([a + t[:, None] * (b - a) for (a, b), t in zip(segments, ts)]))
    z = z0 - dist
    out, start = [], 0
    for (a, b), t in zip(segments, ts):
        length = float(np.linalg.norm(b - a))
        f, zz = face[start:start + len(t)], z[start:start + len(t)]
        start += len(t)
        last, reached = None, 0.0
        for i in range(len(t)):
            if f[i] < 0:
                if last is not None and (t[i] - t[last]) * length > EDGE_WALK_GAP_MM:
                    break
                continue
            if last is not None and abs(zz[i] - zz[last]) > STEP_MM:
                break
            last, reached = i, float(t[i])
        out.append(reached)
    return out


def _keep_edges_on_scan(lattice: Lattice, xy: np.ndarray, layout: GridLayout, cast, z0: float):
    """Pull the region's sides and the outer part of its lower edge in where the scan surface ends
    before them on both sides of the face (module docstring)."""
    lat = lattice.xy.copy()
    rows, cols = lat.shape[:2]
    notes = [list(r) for r in lattice.derivation]
    # the side columns, row by row: along the row line from the outer column out
    pairs = ((0, 1), (cols - 1, cols - 2))
    reach = np.array(_surface_reach([(lat[r, inner], lat[r, side]) for r in range(rows) for side, inner in pairs],
                                    cast, z0)).reshape(rows, 2).max(axis=1)
    new = np.stack([lat[:, 0], lat[:, -1]], axis=1)                       # (rows, 2 sides, 2)
    for r, t in enumerate(reach):
        if 0.0 < t < 1.0:
            for k, (side, inner) in enumerate(pairs):
                new[r, k] = lat[r, inner] + t * (lat[r, side] - lat[r, inner])
                notes[r][side] += (f"; pulled in to {t:.2f} of the way from {LATTICE_NAMES[r * cols + inner]} "
                                   "(the scan surface ends there on both sides)")
    xy = move_side_columns(layout, xy, lat, new)
    lat[:, 0], lat[:, -1] = new[:, 0], new[:, 1]
    # the lower edge's outer part (the jaw's side), column by column: down from the mouth row
    low = lat[-1].copy()
    columns = ((0, cols - 1), (1, cols - 2))
    reach = np.array(_surface_reach([(lat[-2, k], lat[-1, k]) for pair in columns for k in pair],
                                    cast, z0)).reshape(len(columns), 2).max(axis=1)
    for pair, t in zip(columns, reach):
        if 0.0 < t < 1.0:
            for k in pair:
                low[k] = lat[-2, k] + t * (lat[-1, k] - lat[-2, k])
                notes[-1][k] += (f"; pulled up to {t:.2f} of the way from {LATTICE_NAMES[(rows - 2) * cols + k]} "
                                 "(the scan surface ends there on both sides)")
    xy = move_bottom_row(layout, xy, lat, low)
    lat[-1] = low
    return Lattice(lat, tuple(tuple(r) for r in notes)), xy


def move_bottom_row(layout: GridLayout, xy: np.ndarray, lattice_xy: np.ndarray, new_bottom: np.ndarray) -> np.ndarray:
    """Samples with the lattice's lowest row moved (as :func:`move_side_columns`, down the
    columns): the lowest patch row's samples shift by the points' displacement, linear in u
    between the columns and weighted by v. new_bottom : (cols, 2) float64, mm."""
    out = np.array(xy, np.float64, copy=True)
    pr, pc = np.divmod(layout.patch_of, layout.patch_cols)
    u, v = layout.patch_uv[:, 0], layout.patch_uv[:, 1]
    delta = np.asarray(new_bottom, np.float64) - lattice_xy[-1]                  # (cols, 2)
    sel = pr == layout.patch_rows - 1
    d = (1.0 - u[sel])[:, None] * delta[pc[sel]] + u[sel][:, None] * delta[pc[sel] + 1]
    out[sel] += v[sel][:, None] * d
    return out


def _lattice_mirror(shape: tuple[int, ...]) -> np.ndarray:
    """(rows * cols,) int64: the flat index of each lattice point's mirror image (column line k
    <-> cols - 1 - k, same row line)."""
    index = np.arange(shape[0] * shape[1]).reshape(shape[0], shape[1])
    return index[:, ::-1].ravel()
