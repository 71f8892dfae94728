"""The FACS rig of one identity (issue 8 item 3), numpy and scipy.sparse: the identity-fitted head with the
generic expression model's Action Units as linear blend shapes, its evaluation, and the checks of
an animation (AU weights over time) before it is written (:mod:`pipeline.usd.rig_layer`).

Conventions (those of :mod:`pipeline.model.expression`, stated there once):

* **Frame and units**: the normalised face frame, millimetres, +x the subject's own left, +Y up,
  +Z out of the face.
* **Evaluation**: ``points = vertices + sum_au w_au * aus[au]`` with weights 0-1 (0 neutral, 1
  the source model's full action), in float64 (:func:`evaluate_rig`); UsdSkel evaluates the same
  sum in float32 from the written layer (tests compare the two within 1e-4 mm).
* **Tokens**: canonical AU tokens (``AU01``, ``AU12_L``, ``AU12_R``; :func:`~pipeline.model.
  expression.au_token`); :attr:`RigHead.tokens` is the order of the blend shapes in the layer and of
  weight vectors.
* **Identity coefficients**: SD units of the morphable model (:mod:`pipeline.model.pca`), empty
  when the identity was not made from it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from pipeline.errors import InputError
from pipeline.model.expression import ActionUnitError, GenericExpressionModel, au_token
from pipeline.model.facs import DEFAULT_SCALE, IntensityScale, Samples

#: faceStim:rig:intensityScale order: the IntensityScale fields it holds.
INTENSITY_FIELDS = ("a", "b", "c", "d", "e", "unscored")


class RigError(InputError):
    """A rig head or an animation that cannot be written or evaluated (one line; the writer adds
    the file's name)."""


def _float32_vector(values, what: str) -> np.ndarray:
    array = np.asarray(values if values is not None else [], np.float64)
    if array.ndim != 1:
        raise RigError(f"{what} must be a 1-D array, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise RigError(f"{what}[{int(np.flatnonzero(~np.isfinite(array))[0])}] is not finite")
    return array.astype(np.float32)


@dataclass(frozen=True, eq=False)
class RigHead:
    """An identity-fitted head with AU blend shapes (conventions: module docstring).

    vertices : (n, 3) float32, mm, normalised frame, the neutral head
    faces : (m, 3) int64 triangle vertex indices
    aus : token (``AU12_L``) -> (n, 3) float32 offsets, mm at weight 1, in blend-shape order
    uv : (k, 2) float32 texture coordinates and uv_faces : (m, 3) int64 indices into ``uv`` per
        triangle corner (face-varying, so UV seams are kept), or both None
    intensity_scale : the weights of the FACS intensity letters for this rig
    source_model : the generic expression model the AUs come from (name and source)
    shape_coefficients : (p,) float32, texture_coefficients : (q,) float32 -- the identity in the
        morphable model, SD units (empty when not made from it)

    Arrays are taken as given (float32 copies where another dtype is passed); nothing is checked
    on construction, so a bad head can reach :func:`pipeline.usd.rig_layer.write_rig_layer`, which
    names the file in its error. :func:`check_rig_head` does the checks; :func:`evaluate_rig`
    calls it once per head.
    """

    vertices: np.ndarray
    faces: np.ndarray
    aus: dict[str, np.ndarray]
    uv: np.ndarray | None = None
    uv_faces: np.ndarray | None = None
    intensity_scale: IntensityScale = DEFAULT_SCALE
    source_model: str = ""
    shape_coefficients: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    texture_coefficients: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

    def __post_init__(self):
        def as32(value):
            array = np.asarray(value)
            return array.astype(np.float32) if array.dtype != np.float32 else array

        object.__setattr__(self, "vertices", as32(self.vertices))
        object.__setattr__(self, "faces", np.asarray(self.faces))
        object.__setattr__(self, "aus", {k: as32(v) for k, v in dict(self.aus).items()})
        if self.uv is not None:
            object.__setattr__(self, "uv", as32(self.uv))
        if self.uv_faces is not None:
            object.__setattr__(self, "uv_faces", np.asarray(self.uv_faces))
        for name in ("shape_coefficients", "texture_coefficients"):
            value = getattr(self, name)
            object.__setattr__(self, name, as32(value if value is not None else np.zeros(0)))

    @classmethod
    def from_expression_model(cls, model: GenericExpressionModel, vertices: np.ndarray | None = None,
                              aus: Mapping[str, np.ndarray] | None = None, **kwargs) -> RigHead:
        """A rig head on the topology of ``model``: its neutral ``vertices`` and AU offsets unless
        others are given (an identity-fitted head keeps the model's faces and UVs), its name and
        source as ``source_model``; ``kwargs`` set the other fields."""
        kwargs.setdefault("source_model", f"{model.name}: {model.source}" if model.name else model.source)
        return cls(vertices=model.vertices if vertices is None else vertices, faces=model.faces,
                   aus=dict(model.aus if aus is None else aus), uv=model.uv, uv_faces=model.uv_faces, **kwargs)

    @property
    def tokens(self) -> tuple[str, ...]:
        """The AU tokens in blend-shape order (the order of weight vectors)."""
        return tuple(self.aus)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @cached_property
    def _basis(self) -> sp.csr_matrix:
        """(3n, n_aus) float64 sparse: column j the offsets of AU j, xyz interleaved, zeros left out
        (an AU moves a part of the face), so a frame is one sparse matrix-vector product."""
        check_rig_head(self)
        rows, cols, values = [], [], []
        for j, offsets in enumerate(self.aus.values()):
            flat = offsets.reshape(-1)
            nonzero = np.flatnonzero(flat)
            rows.append(nonzero)
            cols.append(np.full(len(nonzero), j))
            values.append(flat[nonzero].astype(np.float64))
        return sp.csr_matrix((np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(self.vertices.size, len(self.aus)))

    @cached_property
    def _neutral(self) -> np.ndarray:
        return self.vertices.reshape(-1).astype(np.float64)


def check_rig_head(head: RigHead) -> None:
    """Raise :class:`RigError` (one line) unless ``head`` is a usable rig: finite (n, 3) vertices,
    (m, 3) faces within them, at least one AU, every token a canonical AU token (``AU12_L``), every
    offset array (n, 3) and finite, UVs and their per-corner indices together and in range, an
    IntensityScale, finite 1-D identity coefficients."""
    v = head.vertices
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise RigError(f"head vertices must have shape (n, 3) with n >= 3, got {v.shape}")
    n = len(v)
    if not np.isfinite(v).all():
        raise RigError(f"head vertex {int(np.flatnonzero(~np.isfinite(v).all(1))[0])} is not finite")
    f = head.faces
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
        raise RigError(f"head faces must be (m, 3) integer vertex indices, got {f.shape} {f.dtype}")
    if f.min() < 0 or f.max() >= n:
        raise RigError(f"head faces hold vertex {int(f[(f < 0) | (f >= n)][0])}, outside the {n} vertices")
    if not head.aus:
        raise RigError("the head has no AU blend shapes (a rig needs at least one)")
    for token, offsets in head.aus.items():
        try:
            canonical = au_token(token)
        except ActionUnitError as exc:
            raise RigError(f"blend shape {exc.problem}") from None
        if canonical != token:
            raise RigError(f"blend shape {token!r} is not a canonical AU token (write {canonical!r})")
        if offsets.ndim != 2 or offsets.shape[1] != 3 or len(offsets) != n:
            count = len(offsets) if offsets.ndim == 2 and offsets.shape[1] == 3 else f"shape {offsets.shape}"
            raise RigError(f"blend shape {token!r} has {count} offsets for the {n} points of the head")
        if not np.isfinite(offsets).all():
            raise RigError(f"blend shape {token!r} has non-finite offsets "
                           f"(vertex {int(np.flatnonzero(~np.isfinite(offsets).all(1))[0])})")
    if (head.uv is None) != (head.uv_faces is None):
        raise RigError("uv and uv_faces come together (give both or neither)")
    if head.uv is not None:
        uv, uvf = head.uv, head.uv_faces
        if uv.ndim != 2 or uv.shape[1] != 2 or not np.isfinite(uv).all():
            raise RigError(f"uv must be finite (k, 2) texture coordinates, got shape {uv.shape}")
        if uvf.shape != f.shape or not np.issubdtype(uvf.dtype, np.integer) or uvf.min() < 0 or uvf.max() >= len(uv):
            raise RigError(f"uv_faces must be {f.shape} indices into the {len(uv)} uvs (one per triangle corner)")
    if not isinstance(head.intensity_scale, IntensityScale):
        raise RigError(f"intensity_scale must be a pipeline.model.facs.IntensityScale, got "
                       f"{type(head.intensity_scale).__name__}")
    for name in ("shape_coefficients", "texture_coefficients"):
        _float32_vector(getattr(head, name), name.replace("_", " "))


def intensity_values(scale: IntensityScale) -> list[float]:
    """The scale as faceStim:rig:intensityScale stores it: weights of A, B, C, D, E, unscored."""
    return [float(getattr(scale, name)) for name in INTENSITY_FIELDS]


def intensity_scale_of(values) -> IntensityScale:
    """The inverse of :func:`intensity_values`; RigError unless six valid weights."""
    values = [float(x) for x in values]
    if len(values) != len(INTENSITY_FIELDS):
        raise RigError(f"intensity scale has {len(values)} values (six: A, B, C, D, E, unscored)")
    try:
        return IntensityScale(**dict(zip(INTENSITY_FIELDS, values)))
    except InputError as exc:
        raise RigError(f"intensity scale: {exc.problem}") from None


def weight_vector(head: RigHead, weights, where: str = "weights") -> np.ndarray:
    """(n_aus,) float64 weights in :attr:`RigHead.tokens` order from a mapping AU -> weight (any
    spelling :func:`au_token` reads; AUs not named are 0) or an array-like of one weight per AU.
    RigError naming ``where`` for an unknown AU, one the rig lacks, an AU given twice, a wrong
    length or a non-finite weight (weights outside 0-1 are allowed here: they extrapolate)."""
    tokens = head.tokens
    if isinstance(weights, Mapping):
        column = {t: i for i, t in enumerate(tokens)}
        out = np.zeros(len(tokens))
        named: dict[str, object] = {}
        for au, w in weights.items():
            try:
                token = au_token(au)
            except ActionUnitError as exc:
                raise RigError(f"{where}: {exc.problem}") from None
            if token not in column:
                raise RigError(f"{where}: {token} is not among the rig's {len(tokens)} AUs ({', '.join(tokens)})")
            if token in named:
                raise RigError(f"{where}: {named[token]!r} and {au!r} are both {token}")
            named[token] = au
            out[column[token]] = float(w)
    else:
        out = np.asarray(weights, np.float64)
        if out.shape != (len(tokens),):
            raise RigError(f"{where}: {out.shape[0] if out.ndim == 1 else out.shape} weights for the rig's "
                           f"{len(tokens)} AUs (one per AU, in the order {', '.join(tokens[:3])}, ...)")
    if not np.isfinite(out).all():
        bad = int(np.flatnonzero(~np.isfinite(out))[0])
        raise RigError(f"{where}: the weight of {tokens[bad]} is {out[bad]} (must be finite)")
    return out


def mouth_triangles(vertices: np.ndarray, faces: np.ndarray, model: GenericExpressionModel,
                    lips_only: bool = False) -> np.ndarray:
    """(t,) int64 ids of the triangles of a head in ``model``'s topology (``vertices`` (n, 3),
    ``faces`` (m, 3)) whose corners all lie within 0.8 mouth widths of its mouth corners'
    midpoint: the region of the lip check (issue 8; tests and benchmarks/bench_fit.py --lips).
    lips_only : only those whose corners all lie below the model's subnasale in the model's own
    shape (the lips, not the nostrils)."""
    ids = model.landmark_ids
    v = np.asarray(vertices, np.float64)
    corners = v[[ids["mouth_corner_r"], ids["mouth_corner_l"]]]
    near = np.linalg.norm(v - corners.mean(axis=0), axis=1) < 0.8 * np.linalg.norm(corners[1] - corners[0])
    if lips_only:
        near &= model.below_nose()
    return np.flatnonzero(near[np.asarray(faces)].all(axis=1))


def evaluate_rig(head: RigHead, weights) -> np.ndarray:
    """The posed head ``vertices + sum_au w_au * aus[au]``: (n, 3) float64, mm, normalised frame.

    weights : mapping AU -> weight or (n_aus,) array in :attr:`RigHead.tokens` order
    (:func:`weight_vector`). One float64 sparse matrix-vector product over the offsets' non-zero
    entries (the matrix built and the head checked on the first call; ~0.2 ms for 60 AUs on 5k
    vertices, benchmarks/bench_rig.py). RigError for a bad head or bad weights."""
    w = weight_vector(head, weights)
    return (head._neutral + head._basis @ w).reshape(-1, 3)


def animation_weights(head: RigHead, animation) -> dict[float, np.ndarray]:
    """USD time code -> (n_aus,) float32 weights in :attr:`RigHead.tokens` order, sorted by time.

    animation : a mapping time code -> weights (a mapping AU -> weight, AUs not named 0, or one
    weight per AU in token order), e.g. :meth:`pipeline.model.facs.Timeline.usd_time_samples` on
    ``head.tokens``; or :class:`~pipeline.model.facs.Samples` (its tokens mapped onto the rig's,
    time code = frame). RigError (one line, naming the time code and the AU) for a non-finite time
    code, an unknown AU, one the rig lacks, or a weight outside [0, 1]."""
    if isinstance(animation, Samples):
        animation = {float(k): dict(zip(animation.tokens, row)) for k, row in enumerate(animation.weights)}
    if not isinstance(animation, Mapping):
        raise RigError(f"animation must map time codes to weights, got {type(animation).__name__}")
    if not animation:
        raise RigError("animation has no time samples (give None for the neutral pose)")
    out: dict[float, np.ndarray] = {}
    for time, weights in animation.items():
        try:
            t = float(time)
        except (TypeError, ValueError):
            raise RigError(f"animation time code {time!r} is not a number") from None
        if not math.isfinite(t):
            raise RigError(f"animation time code {time!r} is not finite")
        if t in out:
            raise RigError(f"animation time code {t:g} is given twice")
        where = f"animation at time code {t:g}"
        w = weight_vector(head, weights, where)
        outside = np.flatnonzero((w < 0.0) | (w > 1.0))
        if outside.size:
            j = int(outside[0])
            raise RigError(f"{where}: {head.tokens[j]} weight {w[j]:g} is outside [0, 1]")
        out[t] = w.astype(np.float32)
    return dict(sorted(out.items()))


def neutral_animation(head: RigHead) -> dict[float, np.ndarray]:
    """The animation written when none is given: every weight 0 at time code 0."""
    return {0.0: np.zeros(len(head.aus), np.float32)}


def _face_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) float64 area-weighted (unnormalised) triangle normals."""
    a, b, c = (points[faces[:, i]] for i in range(3))
    return np.cross(b - a, c - a)


def _unit(vectors: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(vectors, axis=1, keepdims=True)
    return np.divide(vectors, length, out=np.zeros_like(vectors), where=length > 0)


@dataclass(frozen=True)
class SparseShapes:
    """The head's normals and each AU as a sparse blend shape.

    normals : (n, 3) float32 unit area-weighted vertex normals of the neutral head
    shapes : token -> (indices (k,) int64 ascending, offsets (k, 3) float32 mm, normal_offsets
        (k, 3) float32 or None). With normal offsets: the vertices whose position or normal the AU
        changes (the moved vertices and their one-ring), their offsets (zero on the ring) and the
        change of their unit normal at weight 1 (UsdSkel adds ``w * normalOffsets`` to the normals
        as it adds ``w * offsets`` to the points). Without: the moved vertices only."""

    normals: np.ndarray
    shapes: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]


def sparse_shapes(head: RigHead, normal_offsets: bool = True) -> SparseShapes:
    """:class:`SparseShapes` of a checked head. Each AU re-derives the normals only of the
    triangles it moves (the vertex sums of the neutral head updated by their change), so the cost
    grows with the moved region, not the head."""
    points = head.vertices.astype(np.float64)
    faces = np.asarray(head.faces, np.int64)
    face_normals = _face_normals(points, faces)
    sums = np.zeros_like(points)
    for i in range(3):
        np.add.at(sums, faces[:, i], face_normals)
    normals = _unit(sums)
    shapes = {}
    for token, offsets in head.aus.items():
        moved_mask = np.any(offsets != 0, axis=1)
        moved = np.flatnonzero(moved_mask)
        if not normal_offsets:
            shapes[token] = (moved, offsets[moved].astype(np.float32), None)
            continue
        touched = np.flatnonzero(moved_mask[faces].any(axis=1))
        tri = faces[touched]
        ring = np.unique(np.concatenate([tri.ravel(), moved]))
        delta = np.zeros_like(points)
        if len(tri):
            change = _face_normals(points + offsets.astype(np.float64), tri) - face_normals[touched]
            for i in range(3):
                np.add.at(delta, tri[:, i], change)
        new = _unit(sums[ring] + delta[ring])
        shapes[token] = (ring, offsets[ring].astype(np.float32), (new - normals[ring]).astype(np.float32))
    return SparseShapes(normals.astype(np.float32), shapes)


# --------------------------------------------------------------------------- deformation transfer


#: One-ring averaging rounds of :func:`deformation_gradients` (about 30 edge rings, ~4 cm on the
#: CC0 head). With 2 rounds the maps still jumped between the jaw's underside and the neck and
#: between the cheek skin and the mouth lining behind it, so the transferred jaw opening (AU26)
#: crossed them: 239 / 184 / 77 piercing pairs in the mouth region of the demo's average female /
#: average male / sample face, 83 / 77 / 19 with 8 rounds, 27 / 23 / 12 with 14, none with 30
#: (and none with AU26 + AU12); the generic model itself has none. A uniform stretch (a narrower
#: face) is a constant map, unchanged by the averaging.
GRADIENT_SMOOTHING = 30

#: Gaussian sigma (mm, in the source shape) over which :func:`deformation_gradients` then averages
#: the maps in space (vertices within 3 sigma): tissue that is near in space but far along the
#: mesh -- the mouth lining and the lip skin in front of it, apart by the lip margin -- must carry
#: an AU the same way, or the transferred jaw opening moves the lower lip through the lining. On
#: 10-subject default cohorts (the rig of every subject and the two averages, AU26 / AU27 / AU26 +
#: AU12, seed 1, which chose it): 264 piercing lip pairs with the one-ring averaging alone; with
#: an exact Gaussian over vertex pairs on top of it 97 / 56 / 82 / 96 at sigma 6 / 10 / 15 / 20 mm,
#: 170 at 10 mm without the one-ring rounds; the grid version used here, 10 mm: 48.
GRADIENT_SIGMA_MM = 10.0


def deformation_gradients(source: np.ndarray, target: np.ndarray, faces: np.ndarray,
                          smoothing: int = GRADIENT_SMOOTHING, sigma_mm: float = GRADIENT_SIGMA_MM) -> np.ndarray:
    """(n, 3, 3) float64 per-vertex linear maps ``A_i`` with ``A_i (s_j - s_i) ~ t_j - t_i`` over
    the one-ring of vertex i (least squares; the deformation gradient of Sumner & Popovic 2004,
    "Deformation transfer for triangle meshes", taken per vertex instead of per triangle).

    source, target : (n, 3) the same mesh (``faces``) in two shapes. A one-ring is nearly flat, so
    each vertex also contributes its unit vertex normal scaled by its mean one-ring edge length
    (in each shape), as Sumner's fourth vertex does per triangle: the map then carries the normal
    direction with the local scale. The maps are then averaged ``smoothing`` times with their
    one-ring neighbours (less noise where a ring is degenerate), then with Gaussian weights
    (``sigma_mm``, 0: not) over the vertices near in the source shape (:data:`GRADIENT_SIGMA_MM`).
    A vertex on no triangle gets the identity (and takes no part in the averaging)."""
    from pipeline.geometry.mesh import vertex_normals

    s = np.asarray(source, np.float64)
    t = np.asarray(target, np.float64)
    faces = np.asarray(faces, np.int64)
    n = len(s)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    i, j = np.concatenate([edges[:, 0], edges[:, 1]]), np.concatenate([edges[:, 1], edges[:, 0]])
    es, et = s[j] - s[i], t[j] - t[i]
    degree = np.bincount(i, minlength=n).astype(np.float64)
    ls = np.bincount(i, np.linalg.norm(es, axis=1), minlength=n) / np.maximum(degree, 1)
    lt = np.bincount(i, np.linalg.norm(et, axis=1), minlength=n) / np.maximum(degree, 1)
    ns = vertex_normals(s, faces) * ls[:, None]
    nt = vertex_normals(t, faces) * lt[:, None]
    outer_ts = np.einsum("ea,eb->eab", et, es)
    outer_ss = np.einsum("ea,eb->eab", es, es)
    m = np.zeros((n, 3, 3))
    q = np.zeros((n, 3, 3))
    np.add.at(m, i, outer_ts)
    np.add.at(q, i, outer_ss)
    m += np.einsum("na,nb->nab", nt, ns)
    q += np.einsum("na,nb->nab", ns, ns)
    ok = np.linalg.cond(q) < 1e8
    a = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    a[ok] = m[ok] @ np.linalg.inv(q[ok])
    adjacency = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n)) + sp.identity(n, format="csr")
    adjacency = sp.diags(1.0 / np.asarray(adjacency.sum(axis=1)).ravel()) @ adjacency
    for _ in range(smoothing):
        a = (adjacency @ a.reshape(n, 9)).reshape(n, 3, 3)
    if sigma_mm > 0:
        used = np.flatnonzero(np.bincount(faces.ravel(), minlength=n))
        a[used] = _smoothed_in_space(s[used], a[used].reshape(len(used), 9), sigma_mm).reshape(-1, 3, 3)
    return a


def _smoothed_in_space(points: np.ndarray, values: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian-weighted means (sigma, the points' unit) of per-point ``values`` (n, k) over the
    points near each, (n, k): the values and their weights splatted trilinearly onto a grid of
    sigma / 2 cells, both blurred (:func:`scipy.ndimage.gaussian_filter`, 3 sigma) and read back
    trilinearly -- O(n + cells), where pairs within 3 sigma are ~10^7 on a 17k-vertex head."""
    from scipy import ndimage

    cell = sigma / 2.0
    margin = 3.0 * sigma
    low = points.min(axis=0) - margin
    g = (points - low) / cell
    shape = tuple(int(x) for x in np.ceil(g.max(axis=0) + margin / cell) + 2)
    base = np.floor(g).astype(np.int64)
    frac = g - base
    channels = np.concatenate([values, np.ones((len(points), 1))], axis=1)
    grid = np.zeros((channels.shape[1], int(np.prod(shape))))
    for corner in np.ndindex(2, 2, 2):
        offset = np.array(corner)
        weight = np.prod(np.where(offset, frac, 1.0 - frac), axis=1)
        flat = np.ravel_multi_index((base + offset).T, shape)
        for c in range(channels.shape[1]):
            grid[c] += np.bincount(flat, weight * channels[:, c], minlength=grid.shape[1])
    out = np.empty_like(channels)
    for c in range(channels.shape[1]):
        blurred = ndimage.gaussian_filter(grid[c].reshape(shape), sigma / cell, mode="constant", truncate=3.0)
        out[:, c] = ndimage.map_coordinates(blurred, g.T, order=1)
    return out[:, :-1] / out[:, -1:]


def transfer_offsets(offsets: Mapping[str, np.ndarray], gradients: np.ndarray,
                     linear: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Each AU's offsets carried onto another identity: ``gradients[i] @ linear @ d_i`` per vertex
    (float32, same order). linear : (3, 3) the linear part of a map that takes the offsets' frame to
    the one the gradients start from (e.g. the fit's similarity generic -> fit), identity when None."""
    lin = np.eye(3) if linear is None else np.asarray(linear, np.float64)
    full = gradients @ lin
    return {token: np.einsum("nab,nb->na", full, np.asarray(d, np.float64)).astype(np.float32)
            for token, d in offsets.items()}


#: An AU whose largest generic offset exceeds this many mouth widths of the generic model is a
#: large motion (:func:`large_motion_aus`), carried by :func:`transfer_by_triangles`: the jaw
#: opening (AU26 / AU27: 0.79 on the CC0 head, 0.83 on ICT-FaceKit's); the next largest AUs are
#: AU12 (0.37) and AU12 / AU28 (0.31 / 0.28). A per-vertex map that is off by a few per cent moves
#: a 40 mm offset by more than the lower lip's small triangles are wide, and they fold.
LARGE_MOTION_MOUTH_WIDTHS = 0.5

#: Weight (dimensionless, per unit vertex area against the triangles' edge energy) of the
#: per-vertex transfer as the positional prior of :func:`transfer_by_triangles`: the triangles'
#: shape follows the generic's motion over a few edge lengths, the placement beyond follows the
#: per-vertex maps (which keep the lower lip and the lining behind it moving alike,
#: GRADIENT_SIGMA_MM). Piercing lip pairs at neutral, AU26, AU27 and AU26 + AU12 summed over the
#: 12 faces (every subject's fitted head and the two averages) of 10-subject default cohorts,
#: seeds 0-6: per-vertex only 9 / 52 / 32 / 61 / 0 / 18 / 28 (200; at AU26 and AU27 alone 86),
#: with 1.0 4 / 9 / 44 / 62 / 2 / 5 / 11 (137; 72). Worse on seeds 2-4: on seed 2's s003 the lining
#: already pierces the upper lip at neutral, and its AU26 pairs go 8 -> 16. 0.2, tried first on
#: seed 3, did worse on seeds 4-6 (24 / 47 / 42 against 4 / 20 / 16 with 1.0, both with an under-skin
#: guard since reverted); 1.0 was chosen after seeing seeds 0-5, seed 6 was new to it.
TRIANGLE_PRIOR_WEIGHT = 1.0


def large_motion_aus(model: GenericExpressionModel) -> list[str]:
    """The tokens of the model's AUs whose largest offset exceeds :data:`LARGE_MOTION_MOUTH_WIDTHS`
    of its mouth width (:attr:`GenericExpressionModel.mouth_width`), in the model's order."""
    limit = LARGE_MOTION_MOUTH_WIDTHS * model.mouth_width
    return [token for token, d in model.aus.items()
            if float(np.linalg.norm(np.asarray(d, np.float64), axis=1).max()) > limit]


#: The AUs that part the lips (FACS 25 lips part, 26 jaw drop, 27 mouth stretch): the issue's lip
#: check poses them, and the rig stage untangles their poses (:func:`mouth_opening_aus`).
LIPS_PART_AUS = ("AU25", "AU26", "AU27")


def mouth_opening_aus(model: GenericExpressionModel) -> list[str]:
    """The tokens of the model's AUs that open the mouth: its large motions
    (:func:`large_motion_aus`) and those of :data:`LIPS_PART_AUS` it has, in the model's order."""
    large = set(large_motion_aus(model))
    return [token for token in model.aus if token in large or token in LIPS_PART_AUS]


def _triangle_frames(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(m, 3, 3) columns e1, e2 and the normal scaled by sqrt(|e1 x e2|) (Sumner & Popovic's fourth
    vertex) of each triangle, and (m,) areas."""
    e1 = points[faces[:, 1]] - points[faces[:, 0]]
    e2 = points[faces[:, 2]] - points[faces[:, 0]]
    cross = np.cross(e1, e2)
    length = np.linalg.norm(cross, axis=1)
    normal = cross / np.sqrt(np.maximum(length, 1e-12))[:, None]
    return np.stack([e1, e2, normal], axis=2), 0.5 * length


def transfer_by_triangles(source: np.ndarray, target: np.ndarray, faces: np.ndarray,
                          offsets: Mapping[str, np.ndarray], prior: Mapping[str, np.ndarray],
                          weight: float = TRIANGLE_PRIOR_WEIGHT) -> dict[str, np.ndarray]:
    """AUs carried onto another identity by deformation transfer (Sumner & Popovic 2004) with a
    positional prior: each triangle's deformation gradient S_t of the generic pose (its frame of
    two edges and the scaled normal, posed times neutral^-1) is applied to the identity's own
    edges, and the posed vertices x minimise ``sum_t a_t |E_t(x) - S_t E_t| ^2 + weight *
    sum_i m_i |x_i - (target_i + prior_i)| ^2`` (a_t, m_i: the identity's triangle and vertex
    areas): a rotating patch (the lower lip as the jaw opens) rotates the identity's shape
    rather than a mapped copy of the generic offsets.

    source : (n, 3) float64 the generic neutral in the target's frame; target : (n, 3) the
    identity's neutral; faces : (m, 3); offsets : token -> (n, 3) the generic offsets in the same
    frame; prior : token -> (n, 3) their per-vertex transfer (:func:`transfer_offsets`). Returns
    token -> (n, 3) float32 offsets. One sparse factorisation for all tokens. Triangles degenerate
    in the source take no part; vertices on no triangle keep the prior."""
    from scipy.sparse.linalg import splu

    src = np.asarray(source, np.float64)
    tgt = np.asarray(target, np.float64)
    f = np.asarray(faces, np.int64)
    n, m = len(tgt), len(f)
    frames, source_area = _triangle_frames(src, f)
    sound = source_area > 1e-10 * max(float(np.median(source_area)), 1e-300)
    inverse = np.zeros_like(frames)
    inverse[sound] = np.linalg.inv(frames[sound])
    edges, area = _triangle_frames(tgt, f)
    edges = edges[:, :, :2]
    rows = np.arange(2 * m)
    ones = np.ones(m)
    gradient = sp.csr_matrix((np.concatenate([-ones, ones, -ones, ones]),
                              (np.concatenate([rows[:m], rows[:m], rows[m:], rows[m:]]),
                               np.concatenate([f[:, 0], f[:, 1], f[:, 0], f[:, 2]]))), shape=(2 * m, n))
    w = np.where(sound, area, 0.0)
    edge_weight = sp.diags(np.concatenate([w, w]))
    mass = np.zeros(n)
    np.add.at(mass, f.ravel(), np.repeat(w / 3.0, 3))
    lone = mass <= 0
    mass_matrix = sp.diags(np.where(lone, 1.0, weight * mass))
    lu = splu((gradient.T @ edge_weight @ gradient + mass_matrix).tocsc())
    out = {}
    for token, d in offsets.items():
        posed, _ = _triangle_frames(src + np.asarray(d, np.float64), f)
        wanted = (posed @ inverse) @ edges                                   # (m, 3, 2) posed edges
        rhs = gradient.T @ (edge_weight @ np.concatenate([wanted[:, :, 0], wanted[:, :, 1]]))
        rhs += mass_matrix @ (tgt + np.asarray(prior[token], np.float64))
        x = np.column_stack([lu.solve(np.ascontiguousarray(rhs[:, k])) for k in range(3)])
        out[token] = (x - tgt).astype(np.float32)
    return out


def untangled_poses(source: np.ndarray, target: np.ndarray, faces: np.ndarray, triangles: np.ndarray,
                    source_offsets: Mapping[str, np.ndarray], offsets: Mapping[str, np.ndarray],
                    movable: np.ndarray, rings: int) -> tuple[dict[str, np.ndarray], dict[str, tuple[int, int, int]]]:
    """Transferred AU offsets with the self-intersections of each AU's pose at weight 1 undone.

    source : (n, 3) float64 the generic neutral in the target's frame; target : (n, 3) the
    identity's neutral; faces : (m, 3); triangles : (t,) the triangles tested (the lip check's,
    :func:`mouth_triangles`); source_offsets : token -> (n, 3) the generic offsets in the same
    frame; offsets : token -> (n, 3) their transfer; movable : (n,) bool. Each pose ``target +
    offsets[token]`` is untangled (:func:`pipeline.geometry.untangle.untangled`) against the
    generic's pose ``source + source_offsets[token]``, which does not pierce itself. Returns
    (token -> (n, 3) float32 offsets, token -> (piercing pairs before, after, vertices moved) for
    the poses that pierced)."""
    from pipeline.geometry.untangle import untangled

    tgt = np.asarray(target, np.float64)
    out, report, done = {}, {}, []
    for token, d in offsets.items():
        same = [r for t, r in done if np.array_equal(offsets[t], d) and np.array_equal(source_offsets[t],
                                                                                   source_offsets[token])]
        result = same[0] if same else untangled(   # CC0's AU26 and AU27 are both jawOpen: one pose
            np.asarray(source, np.float64) + np.asarray(source_offsets[token], np.float64),
            tgt + np.asarray(d, np.float64), faces, triangles, movable, rings)
        done.append((token, result))
        out[token] = np.asarray(d, np.float32) if not result.rounds else (result.vertices - tgt).astype(np.float32)
        if result.pairs_before:
            report[token] = (result.pairs_before, result.pairs_after, int(result.moved.sum()))
    return out, report


def remove_vertices(head: RigHead, remove: np.ndarray) -> tuple[RigHead, np.ndarray]:
    """The head without the vertices under the (n,) bool mask ``remove`` and every triangle that
    uses one (e.g. the generic model's eyeball helpers, region ``eyes``, before the anatomical
    eyes go in): vertices, AU offsets and faces reindexed, UVs no triangle uses any more dropped.
    Returns (the new head, (n,) int64 old -> new vertex id, -1 for a removed vertex). RigError
    when the mask has the wrong length or nothing would be left."""
    remove = np.asarray(remove, bool)
    n = head.n_vertices
    if remove.shape != (n,):
        raise RigError(f"the vertex mask has shape {remove.shape} for the head's {n} vertices")
    keep_faces = ~remove[head.faces].any(axis=1)
    if not keep_faces.any():
        raise RigError("removing these vertices leaves no triangle")
    new_id = np.full(n, -1, np.int64)
    new_id[~remove] = np.arange(int((~remove).sum()))
    faces = new_id[head.faces[keep_faces]]
    uv, uv_faces = head.uv, head.uv_faces
    if uv is not None:
        used, local = np.unique(uv_faces[keep_faces], return_inverse=True)
        uv, uv_faces = uv[used], local.reshape(-1, 3).astype(np.int64)
    keep = ~remove
    return replace(head, vertices=head.vertices[keep], faces=faces, aus={k: v[keep] for k, v in head.aus.items()},
                   uv=uv, uv_faces=uv_faces), new_id
