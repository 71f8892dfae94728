"""Fitting the generic expression model through a sample face, and the correspondence that lets
any face of the morphable model get a whole fitted head (paper sections 5.1-5.2), numpy/scipy.

The paper clicks 73 points on a frontal image of a real person (the "sample face"), fits the
generic wireframe in x-y and takes z from the range data; then each wireframe vertex is given
the Euclidean-nearest of the sample's 90,000 resampled points, once, so every face in the same
layout (a subject, an average, a caricature) yields a fitted wireframe. Here:

1. **Landmark alignment**: the similarity (rotation, translation, uniform scale) that best maps
   the generic model's landmarks onto the sample's (every name both carry; at least the four
   reference points; outliers, such as a contour landmark detected on the mouth corner, left
   out: :func:`landmark_alignment`) -- :attr:`FitCorrespondence.generic_to_fit`. Only the
   landmarks kept pull in the registration.
2. **Non-rigid registration** (:func:`pipeline.geometry.registration.register`): affine ICP, then
   a smooth displacement field stepped from stiff to supple, pulling the generic vertices onto the
   resampled surface (and its landmarks onto the sample's), no hand-clicked points. Only vertices
   a frontal view sees (:func:`frontal`) pair with the surface: never the eyeballs (region
   ``eyes``), the mouth interior, the socket behind an eyeball or the nasal cavity.
3. **Correspondence, registered once**: every generic vertex that paired with the surface at the
   end (its closest point on the resampled mesh not on the grid's outer ring, within the capture
   distance, normals within 60 deg) is an *inside* vertex, stored with
   - the triangle of the layout's triangulation (:attr:`GridLayout.faces
     <pipeline.geometry.layout.GridLayout.faces>`) holding its closest point, barycentric
     coordinates there and its signed offset along the surface normal (``barycentric`` rule,
     the default: fine generic detail off the surface survives), and
   - the index of the nearest of the 90,000 points (``nearest`` rule, the paper's).
4. **Whole head**: the other vertices (back of the head, ears, neck, mouth interior, nostrils,
   eye sockets, the face beyond the resampled region) follow the inside vertices smoothly: the
   best similarity of the inside vertices (a similarity, not an affine map: the face alone does
   not fix the depth of the back of the head), plus their residual extended as a thin-plate field
   over the generic mesh that fades over ``decay_mm``
   (:func:`pipeline.geometry.registration.smoothness_operator`; C1 across the seam, so the head
   stays seamless). Vertices *under the skin* -- behind the inside surface (within 60 deg of its
   inward normal) and within ``shell_mm`` of it: the mouth interior behind the lips, the nasal
   cavity, the eye-socket lining behind the lids, the underside of the nose behind the resampled
   surface -- are also tied (softly, fading to nothing at ``shell_mm``) to the displacement of the
   skin in front of them (the mean of the inside vertices around it, over a patch as wide as the
   vertex is deep), so they stay behind the skin instead of following it only along the mesh
   (through the lip margin or the nostril rim) and poking through it. Eyeballs (region ``eyes``)
   and any other part with no inside vertex move as rigid bodies: each keeps its shape, takes the
   rotation of the head's similarity (so the eyes keep looking straight ahead when the face
   changes) and the translation and uniform scale of the similarity that best follows its
   *anchors* (the deformable vertices just in front of it: an eyeball's eyelids). For the sample
   itself, outside vertices that a frontal view would see in front of its scanned surface (a
   generic nose larger than the sample's) are held just behind it, as inside vertices with a
   small negative offset, in the sample's head only: the correspondence leaves them to follow on
   other faces (:class:`FitRules`). Where the sample's head then pierces itself around the mouth
   and nose (the generic's mouth-corner crease pressed onto a flatter sample), the deformation of
   the piercing triangles and two rings around them is re-interpolated from around them
   (:mod:`pipeline.geometry.untangle`), and the correspondence carries those vertices as
   neither inside nor shell vertices.

:func:`fitted_head` repeats steps 3-4 for any face in the layout: inside vertices are placed on
that face by the stored rule (their displacement from the sample's head, beyond the best affine
map, averaged over :data:`PLACEMENT_SIGMA_MM`) and the rest follow the same way, starting from the sample's fitted
head (:attr:`FitCorrespondence.head`), so ``fitted_head(c, sample_points)`` returns that head;
:func:`untangled_head` then undoes what pierces itself around that face's mouth and nose (the rig
stage does).

**Frame**: the fit is made in the frame of the sample face's points as given -- for a subject's
``resample.usdc`` the paper's normalised frame (mm, mouth width 49.32 mm,
:mod:`pipeline.geometry.normalize`). :func:`fitted_head` is covariant: give it a face in another
frame related by a similarity or affine map (e.g. a metric model's face,
:func:`pipeline.model.synthesis.to_model_frame` divides a resampled face by its normalisation
scale) and the head comes back in that face's frame, the affine part carrying the outside
vertices and eyes along; only the normal offsets stay in mm as fitted.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from pipeline.errors import InputError
from pipeline.geometry.layout import GridLayout
from pipeline.geometry.mesh import vertex_normals
from pipeline.geometry.registration import RegistrationRules, Surface, register, similarity, smoothness_operator
from pipeline.geometry.untangle import Untangled, untangled
from pipeline.model.expression import GenericExpressionModel
from pipeline.model.rig import mouth_triangles
from pipeline.tolerances import FIT_MAX_RESIDUAL_MM, FIT_MIN_COVERAGE

log = logging.getLogger(__name__)

#: Correspondence rules: "barycentric" (barycentric coordinates on the resampled surface plus the
#: normal offset; the default) and "nearest" (the nearest of the resampled points; the paper's).
RULES = ("barycentric", "nearest")


class FitError(InputError):
    """The generic model cannot be fitted through the sample face (one line with the residual)."""


@dataclass(frozen=True)
class FitRules:
    """Constants of the fit (lengths in mm).

    registration : the non-rigid registration's (its ``decay_mm`` is also the fade length of the
        outside vertices' residual field). anchor_gap_mm : a rigid part's anchors are the
        deformable vertices in front of it (+z, out of the face) within this distance of its
        bounding sphere (centroid, largest vertex distance): an eyeball's eyelids;
        min_anchors : at least this many (else the nearest ones).
        max_stretch : a vertex whose closest point lies on a resampled triangle with an edge longer
        than this many times the median is not inside (it follows): such triangles bridge depth
        steps the frontal resampling sees at a grazing angle (the eyelid margin over the eyeball,
        the underside of the nose), where the layout's correspondence across faces is weakest.
        shell_mm, shell_full_mm, shell_weight : a vertex under the skin (module docstring, step 4)
        within ``shell_full_mm`` of it follows the skin point in front of it with weight
        ``shell_weight`` (mm^-4, against the thin-plate energy: 1 ties it to within ~1 %), the
        weight falling linearly to 0 at ``shell_mm``. 14 / 6 mm: the whole mouth socket behind the
        lips and the nasal cavity are tied; with 20 / 8 mm the deeper interior (teeth, tongue
        side) also followed the skin and changed the transferred AU26 near the mouth corners
        (a 4-subject cohort's average face: 3 piercing pairs at AU26, 0 with 14 / 6); on 10-subject
        cohorts of seeds 0-2 the two gave the same counts within a few pairs.
        lip_shell_rise_mm : under the lips (below the model's subnasale,
        :meth:`~pipeline.model.expression.GenericExpressionModel.below_nose`) the correspondence's
        shell tie rises linearly from 0 at the sample's skin to full at this depth (0: full at
        every depth, as above the nose). The shallow shell there is skin on the underside of the
        sample's lip (its overhang over the chin groove, the vermilion's roll into the mouth line):
        on a face whose lip does not overhang, a broad skin patch dragged it above its inside
        neighbours and folded the lower lip's border (normals 95 deg off the generic's), and the
        jaw opening pierced there. With a weak tie it bends with those neighbours (the thin-plate
        field). Lip pairs (neutral, AU26, AU27, AU26+AU12) over the 12 faces of 10-subject CC0
        cohorts, seeds 0-6 (seen) -> 7, 8 (held out) -> 9, 10 (built after it landed), 0 -> 6 mm:
        137 -> 103, 34 -> 17 and 41 -> 19; at AU26/AU27 alone 72 -> 54, 22 -> 4 and 16 -> 12 (3 /
        1.5 mm: 105 / 129 on seeds 0-6). The nostrils are left as they were: the same rise above
        the nose moved their neutral pairs 564 -> 555 with seed 5 180 -> 237. The sample's own head
        keeps the full tie (the rise there too: no change on seeds 9, 10 nor the ICT ground truth).
        poke_mm, poke_depth_mm, poke_iterations : an outside vertex of the sample's head that a
        frontal view sees (:func:`frontal`) more than ``poke_mm`` in front of the resampled
        surface (over its interior) becomes an inside vertex ``poke_depth_mm`` behind it (its
        normal offset), for up to ``poke_iterations`` rounds: the scan shows no surface there, so
        nothing of the head may stand in front of it (the underside of a nose larger than the
        sample's). That hold is the sample's own head's: the correspondence does not carry those
        vertices as inside (nor shell) vertices, so on other faces they follow the thin-plate field
        instead of being laid onto the sample's stretched triangles under the nose (109 of the 113
        held on seeds 0-10 sit on one), which on those faces bridge other anatomy. Neutral nostril
        pairs over the 12 faces of 10-subject CC0 cohorts, seeds 0-10 (seen), carried -> not: 59 /
        5 / 0 / 121 / 147 / 180 / 52 / 73 / 41 / 1333 / 86 -> 59 / 0 / 0 / 38 / 7 / 44 / 54 / 73 /
        3 / 501 / 23 (2,097 -> 802; seeds 0, 2 and 7 hold none; seeds 11 and 12, built afterwards,
        hold none either: 73 / 57); lip pairs unchanged.
        eye_opening_margin_mm : the eye openings given to :func:`fit_generic_model` (the scanned
        eyeball surface and the lid margins over it) grow by this much (in the x-y plane of the
        sample's frame) before they are left out of the data term: the openings of the other faces
        the correspondence serves lie a little apart from the sample's, and a lid vertex paired
        with the sample's eyeball surface just outside them would be laid onto theirs. On the
        demo (average female / male rigs) 0 mm left AU-offset corrections of 1.84 / 1.71 mm,
        1 mm 1.89 / 1.41 mm, 3 mm 2.62 / 2.82 mm (the lids then lose too much of the scan).
    """

    registration: RegistrationRules = field(default_factory=RegistrationRules)
    anchor_gap_mm: float = 4.0
    min_anchors: int = 12
    max_stretch: float = 3.0
    shell_mm: float = 14.0
    shell_full_mm: float = 6.0
    shell_weight: float = 1.0
    lip_shell_rise_mm: float = 6.0
    poke_mm: float = 1.0
    poke_depth_mm: float = 0.5
    poke_iterations: int = 3
    eye_opening_margin_mm: float = 1.0

    def __post_init__(self):
        if not 0 <= self.shell_full_mm <= self.shell_mm or not self.shell_weight >= 0:
            raise ValueError(f"shell lengths must satisfy 0 <= shell_full_mm <= shell_mm, and shell_weight >= 0, got "
                             f"{self.shell_full_mm}, {self.shell_mm}, {self.shell_weight}")
        if not self.lip_shell_rise_mm >= 0:
            raise ValueError(f"lip_shell_rise_mm must be >= 0, got {self.lip_shell_rise_mm}")
        if not self.eye_opening_margin_mm >= 0:
            raise ValueError(f"eye_opening_margin_mm must be >= 0, got {self.eye_opening_margin_mm}")
        if not self.anchor_gap_mm > 0 or self.min_anchors < 4:
            raise ValueError(f"anchor_gap_mm must be > 0 and min_anchors >= 4, got {self.anchor_gap_mm}, "
                             f"{self.min_anchors}")


@dataclass(frozen=True)
class FitResidual:
    """How well the registered generic vertices lie on the sample's resampled surface.

    Over the *face-region* inside vertices (the model's ``face`` region, or every vertex outside
    the eyes and mouth interior when it has none, that paired with the surface): mean, p95 and
    max distance (mm) of the registered vertex to the resampled surface (the magnitude of its
    normal offset); count : how many; coverage : their share of the face region (the rest lies
    beyond the resampled area or in the eye openings left out of the fit, and follows smoothly).
    iterations : ICP iterations run.
    """

    mean_mm: float
    p95_mm: float
    max_mm: float
    count: int
    coverage: float
    iterations: int


@dataclass(frozen=True, eq=False)
class FitCorrespondence:
    """The generic model <-> resampled layout correspondence (module docstring; ``fit.usdc``).

    head : (n, 3) float64 mm, the sample face's fitted head, in the sample's frame
    faces : (m, 3) int64, the generic model's triangles
    layout : the resampled faces' layout (faces given to :func:`fitted_head` have its n_points)
    inside : (k,) int64 ascending, generic vertices placed on the face surface
    triangles : (k,) int64 rows of ``layout.faces`` holding each inside vertex's closest point
    barycentric : (k, 3) float64 its barycentric coordinates there
    offsets : (k,) float64 mm, signed distance of the registered vertex from the surface along
        the surface normal (+: outside)
    nearest : (k,) int64 index of its nearest resampled point (the paper's rule)
    shell : (s,) int64 vertices under the face surface (module docstring, step 4);
        shell_triangles : (s,) int64 rows of ``layout.faces`` holding the closest surface point
        of each; shell_barycentric : (s, 3) float64 its barycentric coordinates there;
        shell_offsets : (s, 3) float64 mm, the vertex minus that point on the sample (in the
        sample's frame: the foot is the vertex minus it); shell_weights : (s,) float64 mm^-4, how
        strongly each follows the skin around its foot
    rule : the correspondence rule :func:`fitted_head` uses unless told otherwise (:data:`RULES`)
    groups : (n,) int64 rigid part of each vertex (-1: deformable)
    anchors : per rigid part, the (a,) int64 deformable vertices it follows
    face_region : (n,) bool, the vertices the residual is measured over
    generic_to_fit : (4, 4) float64 column-vector similarity, the model's frame -> the fit's
        (landmark alignment; the registration's deformation comes on top of it)
    decay_mm : fade length of the outside vertices' residual field
    residual : :class:`FitResidual`; model : the model's source description; sample : the
        sample face's id
    """

    head: np.ndarray
    faces: np.ndarray
    layout: GridLayout
    inside: np.ndarray
    triangles: np.ndarray
    barycentric: np.ndarray
    offsets: np.ndarray
    nearest: np.ndarray
    shell: np.ndarray
    shell_triangles: np.ndarray
    shell_barycentric: np.ndarray
    shell_offsets: np.ndarray
    shell_weights: np.ndarray
    rule: str
    groups: np.ndarray
    anchors: tuple[np.ndarray, ...]
    face_region: np.ndarray
    generic_to_fit: np.ndarray
    decay_mm: float
    residual: FitResidual
    model: str = ""
    sample: str = ""

    def __post_init__(self):
        n, k = len(self.head), len(self.inside)
        if self.head.shape != (n, 3) or self.groups.shape != (n,) or self.face_region.shape != (n,):
            raise ValueError(f"head {self.head.shape}, groups {self.groups.shape} and face region "
                             f"{self.face_region.shape} must all have one row per vertex")
        for name, shape in (("triangles", (k,)), ("barycentric", (k, 3)), ("offsets", (k,)), ("nearest", (k,))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, expected {shape}")
        if k < 4:
            raise ValueError(f"{k} inside vertices; the deformation needs at least 4")
        s = len(self.shell)
        for name, shape in (("shell_triangles", (s,)), ("shell_barycentric", (s, 3)), ("shell_offsets", (s, 3)),
                            ("shell_weights", (s,))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, expected {shape}")
        if s and (self.shell.min() < 0 or self.shell.max() >= n or self.shell_triangles.min() < 0
                  or self.shell_triangles.max() >= len(self.layout.faces) or np.isin(self.shell, self.inside).any()):
            raise ValueError("shell vertices or triangles out of range, or shell vertices also inside")
        if self.rule not in RULES:
            raise ValueError(f"correspondence rule {self.rule!r} is not one of {', '.join(RULES)}")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= n):
            raise ValueError(f"faces index vertices outside 0..{n - 1}")
        if k and (self.inside.min() < 0 or self.inside.max() >= n or self.triangles.min() < 0
                  or self.triangles.max() >= len(self.layout.faces) or self.nearest.min() < 0
                  or self.nearest.max() >= self.layout.n_points):
            raise ValueError("inside vertices, triangles or nearest points out of range")
        if len(self.anchors) != (int(self.groups.max()) + 1 if n else 0):
            raise ValueError(f"{len(self.anchors)} anchor sets for {int(self.groups.max()) + 1} rigid parts")

    @property
    def n_vertices(self) -> int:
        return len(self.head)

    @cached_property
    def _smoothing(self) -> sp.csr_matrix:
        return _gaussian_rows(self.head[self.inside], PLACEMENT_SIGMA_MM)

    @cached_property
    def _follower(self) -> _Follower:
        return _Follower(self.head, self.faces, self.inside, self.groups, self.anchors, self.decay_mm, self.shell,
                         self.shell_weights, self.head[self.shell] - self.shell_offsets)


# --------------------------------------------------------------------------- deformation


class _Follower:
    """The smooth deformation of a reference head that puts its inside vertices at new places
    (module docstring, step 4), factorised once.

    Unknowns: the residual r (after the similarity) of every deformable vertex that is not inside;
    energy ``r^T Q r + sum_shell w_s M_s |r_s - t_s|^2`` (Q the thin-plate operator of
    :func:`~pipeline.geometry.registration.smoothness_operator`, M vertex areas), inside residuals
    held. A shell vertex's target t_s is the Gaussian-weighted mean residual of the inside vertices
    around the surface point in front of it (``feet``), sigma = half its depth, at least
    ``SHELL_SIGMA_MM``: the deeper the vertex, the broader the patch of skin it follows."""

    def __init__(self, reference: np.ndarray, faces: np.ndarray, inside: np.ndarray, groups: np.ndarray,
                 anchors: tuple[np.ndarray, ...], decay_mm: float, shell: np.ndarray, shell_weights: np.ndarray,
                 feet: np.ndarray):
        self.reference = ref = np.asarray(reference, np.float64)
        n = len(ref)
        self.inside, self.anchors, self.shell = inside, anchors, shell
        free = groups < 0
        free[inside] = False
        self.free = np.flatnonzero(free)
        operator, mass = smoothness_operator(ref, faces, decay_mm)
        row = np.full(n, -1, np.int64)
        row[self.free] = np.arange(len(self.free))
        if (row[shell] < 0).any():
            raise ValueError("shell vertices must be deformable and not inside")
        tie = sp.csr_matrix((shell_weights * mass[shell], (row[shell], np.arange(len(shell)))),
                            shape=(len(self.free), len(shell)))
        diagonal = sp.diags(np.asarray(tie.sum(axis=1)).ravel())
        self.lu = splu((operator[self.free][:, self.free] + diagonal).tocsc()) if len(self.free) else None
        self.coupling = (tie @ _skin_weights(ref[inside], ref[shell], feet) - operator[self.free][:, inside]).tocsr()
        self.parts = [np.flatnonzero(groups == g) for g in range(len(anchors))]

    def __call__(self, targets: np.ndarray) -> np.ndarray:
        """New positions of the inside vertices (k, 3) -> (n, 3) float64 head."""
        ref = self.reference
        sim = similarity(ref[self.inside], targets)
        out = sim.apply(ref)
        residual = targets - out[self.inside]
        out[self.inside] = targets
        if self.lu is not None:
            out[self.free] += self.lu.solve(np.asarray(self.coupling @ residual))
        for part, anchor in zip(self.parts, self.anchors):
            local = similarity(ref[anchor], out[anchor])
            centre = ref[part].mean(axis=0)
            out[part] = local.apply(centre[None])[0] + local.scale * (ref[part] - centre) @ sim.rotation.T
        return out


#: Narrowest patch of skin (Gaussian sigma, mm) a shell vertex follows. The shallow shell under
#: the nose (0.1-1.6 mm behind the sample's surface, on the stretched triangles kept out of the
#: inside set) followed patches too narrow to agree between neighbours on other faces, and the
#: nostrils crossed: neutral piercing pairs above the subnasale over the 12 faces of a 10-subject
#: cohort (seed 3, which chose it) 567 / 140 / 121 / 87 with sigma 2 / 4 / 6 / 8 mm; seeds 0-2 with
#: 2 -> 6 mm: 66 -> 59, 16 -> 5, 13 -> 3 (lip pairs 4 -> 9, 48 -> 52, 60 -> 33). Following the surface
#: at the foot instead made it worse (869).
SHELL_SIGMA_MM = 6.0


def _skin_weights(inside: np.ndarray, shell: np.ndarray, feet: np.ndarray) -> sp.csr_matrix:
    """(s, k) rows summing to 1: Gaussian weights of the inside vertices around each shell
    vertex's foot, sigma = max(depth / 2, SHELL_SIGMA_MM), within 3 sigma (else the 4 nearest)."""
    s = len(shell)
    if not s:
        return sp.csr_matrix((0, len(inside)))
    sigma = np.maximum(np.linalg.norm(shell - feet, axis=1) / 2, SHELL_SIGMA_MM)
    tree = cKDTree(inside)
    rows, cols, vals = [], [], []
    for i, hits in enumerate(tree.query_ball_point(feet, 3 * sigma)):
        hits = np.asarray(hits, np.int64)
        if len(hits) < 4:
            _, hits = tree.query(feet[i], min(4, len(inside)))
            hits = np.atleast_1d(hits)
        w = np.exp(-((inside[hits] - feet[i]) ** 2).sum(axis=1) / (2 * sigma[i] ** 2)) + 1e-12
        rows.append(np.full(len(hits), i))
        cols.append(hits)
        vals.append(w / w.sum())
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(s, len(inside)))


def surface_normals(points: np.ndarray, layout: GridLayout) -> np.ndarray:
    """(n_points, 3) float64 unit vertex normals of a face in the layout (out of the face, +z)."""
    return vertex_normals(points, layout.faces)


def placed(correspondence: FitCorrespondence, face_points: np.ndarray, rule: str | None = None) -> np.ndarray:
    """Where the inside vertices go on a face: (k, 3) float64 mm, the face's frame.

    face_points : (layout.n_points, 3) the face in the correspondence's layout; rule : one of
    :data:`RULES` (None: the correspondence's own). ``barycentric``: the stored barycentric point
    of the face's triangle plus the stored offset along the face's interpolated normal there;
    ``nearest``: the stored nearest resampled point itself (the paper's rule).
    """
    c = correspondence
    rule = c.rule if rule is None else rule
    points = _face_points(c, face_points)
    if rule == "nearest":
        return points[c.nearest].copy()
    if rule != "barycentric":
        raise ValueError(f"correspondence rule {rule!r} is not one of {', '.join(RULES)}")
    corners = c.layout.faces[c.triangles]
    foot = np.einsum("ij,ijk->ik", c.barycentric, points[corners])
    normals = surface_normals(points, c.layout)
    normal = np.einsum("ij,ijk->ik", c.barycentric, normals[corners])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    return foot + c.offsets[:, None] * normal


def _face_points(c: FitCorrespondence, face_points: np.ndarray) -> np.ndarray:
    points = np.asarray(face_points, np.float64)
    if points.shape != (c.layout.n_points, 3):
        raise ValueError(f"face points have shape {points.shape}; the correspondence's layout has "
                         f"{c.layout.n_points} points")
    if not np.isfinite(points).all():
        raise ValueError(f"{int((~np.isfinite(points)).any(axis=1).sum())} face points are not finite")
    return points


def fitted_head(correspondence: FitCorrespondence, face_points: np.ndarray, rule: str | None = None) -> np.ndarray:
    """The generic model's whole head fitted to any face in the layout.

    face_points : (layout.n_points, 3) float64 mm -- a subject's resampled face, an average, a
    caricature, any face of the morphable model -- in the frame of the sample face or one related
    to it by an affine map (module docstring, Frame). rule : :data:`RULES` (None: the stored one).
    Returns (n_vertices, 3) float64 mm in the face's frame, vertex order and topology of the
    generic model (``correspondence.faces``). ``fitted_head(c, sample's points)`` is ``c.head``.
    The deformation's factorisation is cached on the correspondence (about 10 ms per face after
    the first).
    """
    c = correspondence
    return c._follower(smoothed_placement(c.head[c.inside], placed(c, face_points, rule), c._smoothing))


#: Rings of neighbours around the piercing triangles that :func:`untangled_head` (and the fit, on
#: the sample's own head) re-interpolates (:func:`pipeline.geometry.untangle.untangled`; one more
#: each further round). Chosen on the one cohort whose sample pierced itself (CC0, seed 11, sample
#: s001: 6 lip pairs at a mouth corner): untangling the sample's head alone, the lip check over
#: the cohort's 12 faces gave 96 -> 46 pairs with 1 ring, 33 with 2 (one round each).
UNTANGLE_RINGS = 2


def untangled_head(correspondence: FitCorrespondence, model: GenericExpressionModel, head: np.ndarray) -> Untangled:
    """A fitted head (:func:`fitted_head`, (n, 3) mm) with its self-intersections around the mouth
    and nose undone (:func:`pipeline.model.rig.mouth_triangles`, the lip check's region): the
    deformation from the sample's fitted head (which does not pierce itself there) of the piercing
    triangles' vertices and ``UNTANGLE_RINGS`` rings around them is re-interpolated from around
    them (:func:`pipeline.geometry.untangle.untangled`; rigid parts stay). Where the layout's
    correspondence carries neighbouring inside vertices of the nostrils or the mouth corners to
    places that fold the head through itself, those vertices leave the face's surface and take the
    sample's shape, moved like their surroundings."""
    c = correspondence
    return untangled_mouth(c.head, head, c.faces, model, c.groups < 0)


def untangled_mouth(reference: np.ndarray, head: np.ndarray, faces: np.ndarray, model: GenericExpressionModel,
                    movable: np.ndarray) -> Untangled:
    """:func:`pipeline.geometry.untangle.untangled` of a head (n, 3) mm against a reference that
    does not pierce itself, over the lip check's triangles (:func:`pipeline.model.rig.mouth_triangles`)
    with ``UNTANGLE_RINGS`` rings; movable : (n,) bool (not a rigid part)."""
    return untangled(reference, head, faces, mouth_triangles(head, faces, model), movable, UNTANGLE_RINGS)


#: Gaussian sigma (mm) over which :func:`fitted_head` averages the inside vertices' displacement
#: from the sample's fitted head (after the best affine map): where the layout's triangles are
#: small and skewed (the mouth corners), neighbouring inside vertices a fraction of a millimetre
#: apart land on different triangles and moved up to 0.5 mm apart on the demo's average faces,
#: folding the thin lip commissure through itself. 0 disables.
PLACEMENT_SIGMA_MM = 1.0


def _gaussian_rows(points: np.ndarray, sigma: float) -> sp.csr_matrix:
    """(k, k) rows summing to 1: Gaussian weights (sigma mm, within 3 sigma) of the points around
    each point; the identity when sigma <= 0."""
    k = len(points)
    if sigma <= 0 or k == 0:
        return sp.identity(k, format="csr")
    pairs = cKDTree(points).query_pairs(3 * sigma, output_type="ndarray")
    i = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(k)])
    j = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(k)])
    w = np.exp(-((points[i] - points[j]) ** 2).sum(axis=1) / (2 * sigma ** 2))
    m = sp.csr_matrix((w, (i, j)), shape=(k, k))
    return (sp.diags(1.0 / np.asarray(m.sum(axis=1)).ravel()) @ m).tocsr()


def smoothed_placement(reference: np.ndarray, targets: np.ndarray, weights: sp.csr_matrix) -> np.ndarray:
    """The targets (k, 3) with their displacement from ``reference`` (k, 3) averaged by ``weights``
    (k, k), after the best affine map of reference -> targets (an affine-related face stays exactly
    affine; the sample's own placement, zero displacement, stays as it is)."""
    from pipeline.geometry.registration import affine, apply_affine

    if len(reference) < 4:
        return targets
    try:
        m = affine(reference, targets)
    except ValueError:
        return targets
    base = apply_affine(m, reference)
    return base + weights @ (targets - base)


# --------------------------------------------------------------------------- the fit


def _parts(faces: np.ndarray, n: int, eyes: np.ndarray, inside: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(n,) int64 rigid part of each vertex (-1: deformable): each eyeball (the connected pieces
    of the eyes region, those whose centroid lies within another's bounding sphere merged: a
    sclera and its iris move as one), then each connected piece of the rest that holds no inside
    vertex."""
    groups = np.full(n, -1, np.int64)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    used = np.zeros(n, bool)
    used[faces.ravel()] = True
    count = 0
    for mask, needs_no_inside in ((eyes, False), (~eyes, True)):
        keep = mask[edges].all(axis=1)
        e = edges[keep]
        graph = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
        _, labels = connected_components(graph, directed=False)
        has_inside = np.zeros(labels.max() + 1, bool)
        has_inside[labels[inside]] = True
        pieces = [labels == label for label in np.unique(labels[mask & used])
                  if not (needs_no_inside and has_inside[label])]
        pieces = [p & mask for p in pieces]
        if not needs_no_inside:
            pieces = _merge_nested(pieces, reference)
        for piece in pieces:
            groups[piece] = count
            count += 1
    return groups


def _merge_nested(pieces: list[np.ndarray], reference: np.ndarray) -> list[np.ndarray]:
    """Merge vertex masks whose centroid lies within another's bounding sphere."""
    merged = True
    while merged and len(pieces) > 1:
        merged = False
        spheres = []
        for p in pieces:
            centre = reference[p].mean(axis=0)
            spheres.append((centre, float(np.linalg.norm(reference[p] - centre, axis=1).max())))
        for i in range(len(pieces)):
            for j in range(i + 1, len(pieces)):
                gap = np.linalg.norm(spheres[i][0] - spheres[j][0])
                if gap < max(spheres[i][1], spheres[j][1]):
                    pieces[i] = pieces[i] | pieces.pop(j)
                    merged = True
                    break
            if merged:
                break
    return pieces


def _anchors(reference: np.ndarray, groups: np.ndarray, rules: FitRules) -> tuple[np.ndarray, ...]:
    """Per rigid part, the deformable vertices it follows: those in front of it (+z) within
    ``anchor_gap_mm`` of its bounding sphere (for an eyeball: the eyelids around it), else its
    ``min_anchors`` nearest deformable vertices."""
    deformable = np.flatnonzero(groups < 0)
    if len(deformable) < rules.min_anchors:
        raise FitError(f"only {len(deformable)} deformable vertices; rigid parts need {rules.min_anchors} to follow")
    tree = cKDTree(reference[deformable])
    out = []
    for g in range(int(groups.max()) + 1 if len(groups) else 0):
        part = reference[groups == g]
        centre = part.mean(axis=0)
        radius = float(np.linalg.norm(part - centre, axis=1).max())
        offset = reference[deformable] - centre
        near = np.flatnonzero((np.linalg.norm(offset, axis=1) <= radius + rules.anchor_gap_mm) & (offset[:, 2] > 0))
        if len(near) < rules.min_anchors:
            _, near = tree.query(centre, rules.min_anchors)
        out.append(np.sort(deformable[np.asarray(near, np.int64)]))
    return tuple(out)


def _under(surface: Surface, points: np.ndarray, rules: FitRules) -> tuple:
    """Which points lie under a surface (behind it, within 60 deg of its inward normal, nearer
    than ``shell_mm``, foot not at its border): (mask, foot, weights mm^-4 of those kept)."""
    foot = surface.closest(points, rules.shell_mm)
    with np.errstate(invalid="ignore"):
        behind = np.einsum("ij,ij->i", points - foot.point, foot.normal) < -0.5 * foot.distance
    keep = behind & (foot.distance < rules.shell_mm) & ~foot.border
    span = max(rules.shell_mm - rules.shell_full_mm, 1e-9)
    weight = rules.shell_weight * np.clip((rules.shell_mm - foot.distance[keep]) / span, 0.0, 1.0)
    return keep, foot, weight


def _skin_shell(reference: np.ndarray, faces: np.ndarray, inside: np.ndarray, groups: np.ndarray,
                rules: FitRules):
    """Vertices under the generic model's own inside skin, for the fit: (ids (s,), their feet on
    that skin (s, 3), weights (s,))."""
    n = len(reference)
    is_inside = np.zeros(n, bool)
    is_inside[inside] = True
    skin = faces[is_inside[faces].all(axis=1)]
    candidates = np.flatnonzero(~is_inside & (groups < 0))
    if not len(skin) or not len(candidates) or rules.shell_weight <= 0:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)
    keep, foot, weight = _under(Surface(reference, skin), reference[candidates], rules)
    return candidates[keep], foot.point[keep], weight


def frontal(points: np.ndarray, faces: np.ndarray, lift_mm: float = 0.2) -> np.ndarray:
    """(n,) bool: the vertices a frontal view (along -z, as the resampling casts its rays) sees,
    i.e. whose ray toward +z, started ``lift_mm`` in front of them, hits no triangle of the mesh:
    not the socket behind an eyeball, the nasal cavity, the lining behind the lips. Only those
    can pair with a resampled surface."""
    from pipeline.geometry.raycast import RayCaster

    p = np.asarray(points, np.float64)
    up = np.array([0.0, 0.0, 1.0])
    hit, _, _ = RayCaster(p, faces).first_hits(p + lift_mm * up, np.broadcast_to(up, p.shape))
    return hit < 0


def grown(points: np.ndarray, mask: np.ndarray, margin_mm: float) -> np.ndarray:
    """(n,) bool: the points within ``margin_mm`` (x-y distance; the layout is a height field over
    x-y) of a point of ``mask``, the mask itself included."""
    mask = np.asarray(mask, bool)
    if not margin_mm > 0 or not mask.any() or mask.all():
        return mask.copy()
    xy = np.asarray(points, np.float64)[:, :2]
    distance, _ = cKDTree(xy[mask]).query(xy[~mask], distance_upper_bound=margin_mm)
    out = mask.copy()
    out[np.flatnonzero(~mask)[np.isfinite(distance)]] = True
    return out


def grid_border(layout: GridLayout) -> np.ndarray:
    """(n_points,) bool: the points on the outer ring of the layout's global grid."""
    rc = layout.index_to_global
    rows, cols = layout.global_shape
    return (rc[:, 0] == 0) | (rc[:, 0] == rows - 1) | (rc[:, 1] == 0) | (rc[:, 1] == cols - 1)


#: Landmark outliers (:func:`landmark_alignment`): a landmark whose residual after the similarity
#: exceeds both this many times the median residual and ``OUTLIER_MIN_MM`` is left out. A sample's
#: contour landmarks (the face's outline at eye and mouth height) are the least sure: on the demo's
#: s038 normalize.usda ``contour_mouth_l`` lies on the mouth corner, 51 mm from where the generic
#: model puts it (the median landmark is 7 mm off), which tilted the alignment, and the affine
#: stage of the registration, pulled to it, flattened the head's depth to 0.52 with a shear that
#: dragged the side of the jaw onto the front of the face (crossing skin at the mouth corners).
OUTLIER_FACTOR = 3.0
OUTLIER_MIN_MM = 10.0


def landmark_alignment(model: GenericExpressionModel, landmarks: dict[str, np.ndarray]):
    """The similarity from the model's landmarks to the face's and the names used: every name both
    have, less outliers (residual above ``OUTLIER_FACTOR`` x the median and ``OUTLIER_MIN_MM``,
    the worst dropped first and the similarity refitted; the four reference points are always
    kept). FitError when the four reference points are not among them."""
    from pipeline.geometry.landmarks import REQUIRED_LANDMARKS

    names = sorted(n for n in model.landmark_ids if n in landmarks)
    missing = [n for n in REQUIRED_LANDMARKS if n not in names]
    if missing:
        raise FitError(f"the sample face has no landmark {missing[0]!r} (needed to align the generic model)")
    source = np.array([model.vertices[model.landmark_ids[n]] for n in names], np.float64)
    target = np.array([landmarks[n] for n in names], np.float64)
    keep = np.ones(len(names), bool)
    try:
        while True:
            sim = similarity(source[keep], target[keep])
            residual = np.linalg.norm(sim.apply(source) - target, axis=1)
            limit = max(OUTLIER_FACTOR * float(np.median(residual[keep])), OUTLIER_MIN_MM)
            worst = np.where(keep & ~np.isin(names, REQUIRED_LANDMARKS), residual, -np.inf)
            i = int(np.argmax(worst))
            if worst[i] <= limit or keep.sum() <= len(REQUIRED_LANDMARKS):
                break
            log.info("landmark %r is %.1f mm from the aligned generic model's (limit %.1f mm): left out",
                     names[i], residual[i], limit)
            keep[i] = False
    except ValueError as exc:
        raise FitError(f"landmarks give no alignment: {exc}") from None
    return sim, [n for n, k in zip(names, keep) if k]


def fit_generic_model(model: GenericExpressionModel, face_points: np.ndarray, layout: GridLayout,
                      landmarks: dict[str, np.ndarray], *, rule: str = RULES[0], rules: FitRules = FitRules(),
                      max_residual_mm: float = FIT_MAX_RESIDUAL_MM, min_coverage: float = FIT_MIN_COVERAGE,
                      sample: str = "", eye_openings: np.ndarray | None = None) -> FitCorrespondence:
    """Fit the generic model through a sample face and register the correspondence (module docstring).

    face_points : (layout.n_points, 3) float64 mm, the sample face; landmarks : name -> (3,) mm in
    the same frame (at least the four reference points; every name the model also has is used);
    rule : the correspondence rule recorded as default; max_residual_mm : the fit fails when the
    face region's mean residual exceeds it; min_coverage : or when a smaller share of the face
    region found the surface. Raises :class:`FitError` (one line, with the residual) then.
    eye_openings : (layout.n_points,) bool, the sample's eye openings
    (:func:`pipeline.model.pca.eye_region_mask` of its lattice), or None: those points, grown by
    ``rules.eye_opening_margin_mm`` (:func:`grown`), give no correspondence targets -- a triangle
    touching one is treated like the grid's outer ring -- so the generic lids' inner margins, eye
    sockets and eyeball helpers are not laid onto the scanned eyeball surface (where the
    anatomical eyeball will sit) but follow their fitted surroundings (step 4), and no vertex is
    held behind that surface or tied under it. Landmarks there (the eye corners) still pull.
    """
    if rule not in RULES:
        raise ValueError(f"correspondence rule {rule!r} is not one of {', '.join(RULES)}")
    points = np.asarray(face_points, np.float64)
    if points.shape != (layout.n_points, 3) or not np.isfinite(points).all():
        raise FitError(f"the sample face must be {layout.n_points} finite points, got {points.shape}")
    who = f"sample {sample}: " if sample else ""
    n = model.n_vertices
    faces = np.asarray(model.faces, np.int64)
    alignment, names = landmark_alignment(model, landmarks)
    x = alignment.apply(model.vertices)
    eyes = model.regions.get("eyes", np.zeros(n, bool))
    interior = model.regions.get("mouth_interior", np.zeros(n, bool))
    data = ~eyes & ~interior & frontal(x, faces)
    region = model.regions.get("face", ~eyes & ~interior) & ~eyes & ~interior
    border = grid_border(layout)
    left_out = np.zeros(layout.n_points, bool)
    if eye_openings is not None:
        left_out = np.asarray(eye_openings, bool)
        if left_out.shape != (layout.n_points,):
            raise ValueError(f"eye openings have shape {left_out.shape}; the layout has {layout.n_points} points")
        left_out = grown(points, left_out, rules.eye_opening_margin_mm)
        log.info("%s%d resampled points in the eye openings (grown by %g mm) give no fit targets", who,
                 int(left_out.sum()), rules.eye_opening_margin_mm)
    surface = Surface(points, layout.faces, border | left_out)
    # landmarks pull only where the surface is (contour points on the sides of the head are beyond
    # it); those in the eye openings (the corners) too: they are points of the scan, not targets of it
    ids = np.array([model.landmark_ids[nm] for nm in names], np.int64)
    targets = np.array([landmarks[nm] for nm in names], np.float64)
    near = Surface(points, layout.faces, border).closest(targets, rules.registration.capture_mm) \
        if left_out.any() else surface.closest(targets, rules.registration.capture_mm)
    pull = data[ids] & ~near.border & (near.distance < rules.registration.capture_mm)
    try:
        reg = register(x, faces, surface, data=data, deformable=~eyes, landmarks=(ids[pull], targets[pull]),
                       rules=rules.registration)
    except ValueError as exc:
        raise FitError(f"{who}the non-rigid fit found no surface: {exc}") from None
    foot = reg.foot
    corners = points[layout.faces]
    longest = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(axis=1)
    limit = rules.max_stretch * float(np.median(longest))
    with np.errstate(invalid="ignore"):
        sound = np.zeros(n, bool)
        sound[reg.paired] = longest[foot.triangle[reg.paired]] <= limit
    inside = np.flatnonzero(reg.paired & sound)
    offsets = np.einsum("ij,ij->i", reg.points[inside] - foot.point[inside], foot.normal[inside])
    _, nearest = cKDTree(points).query(reg.points[inside])
    measured = region[inside]
    count = int(measured.sum())
    coverage = count / max(int(region.sum()), 1)
    distance = np.abs(offsets[measured])
    residual = FitResidual(float(distance.mean()) if count else float("inf"),
                           float(np.percentile(distance, 95)) if count else float("inf"),
                           float(distance.max()) if count else float("inf"), count, float(coverage), reg.iterations)
    log.info("%sfit: mean residual %.3f mm, p95 %.3f mm, max %.3f mm over %d face vertices (%.0f%% of the face "
             "region), %d ICP iterations", who, residual.mean_mm, residual.p95_mm, residual.max_mm, count,
             100 * coverage, reg.iterations)
    if coverage < min_coverage or count < 4:
        raise FitError(f"{who}the non-rigid fit did not converge: only {100 * coverage:.0f}% of the generic face "
                       f"region ({count} vertices) reached the resampled surface (limit {100 * min_coverage:.0f}%)")
    if not residual.mean_mm <= max_residual_mm:
        raise FitError(f"{who}the non-rigid fit did not converge: mean residual {residual.mean_mm:.2f} mm over "
                       f"{count} face-region vertices (p95 {residual.p95_mm:.2f} mm, max {residual.max_mm:.2f} mm; "
                       f"limit {max_residual_mm:g} mm)")
    groups = _parts(faces, n, eyes, inside, x)
    anchors = _anchors(x, groups, rules)
    triangles, bary, nearest = foot.triangle[inside].astype(np.int64), foot.bary[inside], nearest.astype(np.int64)
    tree = cKDTree(points)
    paired = inside.copy()
    # 1. the sample's head: the aligned generic model deformed onto the sample, with the vertices
    # under its own skin following the skin in front of them; vertices that then poke out through
    # the resampled surface (the scan shows nothing there) are put just behind it and held there
    for attempt in range(rules.poke_iterations + 1):
        shell, feet, weights = _skin_shell(x, faces, inside, groups, rules)
        follower = _Follower(x, faces, inside, groups, anchors, rules.registration.decay_mm, shell, weights, feet)
        empty = np.zeros(0, np.int64)
        provisional = FitCorrespondence(
            head=x, faces=faces, layout=layout, inside=inside, triangles=triangles, barycentric=bary, offsets=offsets,
            nearest=nearest, shell=empty, shell_triangles=empty, shell_barycentric=np.zeros((0, 3)),
            shell_offsets=np.zeros((0, 3)), shell_weights=np.zeros(0), rule=rule, groups=groups, anchors=anchors,
            face_region=region, generic_to_fit=alignment.matrix, decay_mm=rules.registration.decay_mm,
            residual=residual, model=model.source or model.name, sample=sample)
        head = follower(placed(provisional, points))
        if attempt == rules.poke_iterations:
            break
        candidates = np.flatnonzero((groups < 0) & ~np.isin(np.arange(n), inside) & frontal(head, faces))
        out = surface.closest(head[candidates], rules.shell_mm)
        with np.errstate(invalid="ignore"):
            poking = ~out.border & (np.einsum("ij,ij->i", head[candidates] - out.point, out.normal) > rules.poke_mm)
        if not poking.any():
            break
        log.debug("%s%d outside vertices poke through the resampled surface; held behind it", who, poking.sum())
        order = np.argsort(np.concatenate([inside, candidates[poking]]), kind="stable")
        inside = np.concatenate([inside, candidates[poking]])[order]
        triangles = np.concatenate([triangles, out.triangle[poking]])[order]
        bary = np.concatenate([bary, out.bary[poking]])[order]
        offsets = np.concatenate([offsets, np.full(int(poking.sum()), -rules.poke_depth_mm)])[order]
        nearest = np.concatenate([nearest, tree.query(out.point[poking])[1].astype(np.int64)])[order]
    # 1b. where the sample's head pierces itself around the mouth and nose (the generic's mouth
    # corner crease pressed onto a flatter sample), the deformation there is re-interpolated from
    # around it (untangled_head); those vertices are carried as neither inside nor shell
    tangle = untangled_mouth(x, head, faces, model, groups < 0)
    head = tangle.vertices
    if tangle.pairs_before:
        log.info("%sthe fitted head pierced itself %d times around the mouth and nose: %d vertices re-interpolated "
                 "(%d left)", who, tangle.pairs_before, int(tangle.moved.sum()), tangle.pairs_after)
    # 2. the correspondence's shell: vertices under the sample's resampled surface keep their
    # offset from the surface point in front of them on every face (under the lips, the shallower
    # the looser: FitRules.lip_shell_rise_mm). The vertices held behind the sample's surface are
    # neither inside nor shell: that hold is the sample's alone (FitRules.poke_mm), and on other
    # faces they follow the rest of the outside.
    candidates = np.flatnonzero((groups < 0) & ~np.isin(np.arange(n), inside) & ~tangle.moved)
    keep, under, weight = _under(surface, head[candidates], rules)
    shell = candidates[keep]
    if rules.lip_shell_rise_mm > 0:
        rise = np.clip(under.distance[keep] / rules.lip_shell_rise_mm, 0.0, 1.0)
        weight = np.where(model.below_nose()[shell], weight * rise, weight)
    carried = np.isin(inside, paired) & ~tangle.moved[inside]
    return FitCorrespondence(**{**_fields(provisional), "head": head, "inside": inside[carried],
                                "triangles": triangles[carried], "barycentric": bary[carried],
                                "offsets": offsets[carried], "nearest": nearest[carried], "shell": shell,
                                "shell_triangles": under.triangle[keep].astype(np.int64),
                                "shell_barycentric": under.bary[keep], "shell_offsets": head[shell] - under.point[keep],
                                "shell_weights": weight})


def _fields(c: FitCorrespondence) -> dict:
    from dataclasses import fields

    return {f.name: getattr(c, f.name) for f in fields(c)}
