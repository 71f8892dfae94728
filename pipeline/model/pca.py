"""Shape and texture PCA of resampled faces (paper section 4.4), pure numpy.

Conventions (stated once, used by every public function of ``pipeline.model`` and the model layer):

* A face is two data vectors in the shared layout (:mod:`pipeline.geometry.layout`): its **shape**
  ``(n, 3)`` points in mm (normalised frame) flattened ``x0 y0 z0 x1 y1 z1 ...`` (d = 3n), and its
  **texture**, the ``(n, 3)`` linear Rec.709 colours flattened ``r0 g0 b0 r1 ...``. Shape and texture
  are analysed *independently* (two :class:`PCA` objects).
* Eigenvalues are variances of the sample covariance (divisor M - 1): ``lambda_k = sigma_k**2``,
  in mm^2 for shape and linear-RGB^2 for texture, descending; components ``U_k`` are orthonormal.
* **Coefficients are in SD units** everywhere in the public API: ``c_k = f_k / sigma_k`` with
  ``f_k = U_k^T (X - mu)`` (eq. 1). Synthesis is ``X = mu + sum_k c_k sigma_k U_k`` (eq. 2); the
  paper's eq. 3, ``mu + P_c sigma_k U_k``, is the coefficient vector with ``c_k = P_c``, all others
  0. A training face's coefficients have sample variance 1 per component, and the Mahalanobis
  distance of a face from the mean is ``||c||``.
* Component signs are fixed: the training face farthest from the mean along ``U_k`` has a
  positive coefficient. The same data give the same model bit for bit.

The decomposition works on the M x M Gram matrix of the centred data (M faces, M << d): for
60 faces x 270,000 values it costs about as much as one matrix product, never a d x d covariance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.geometry.layout import GridLayout
from pipeline.records import SEXES
from pipeline.tolerances import RANK_TOLERANCE

#: Default share of the total variance the kept components must reach.
DEFAULT_VARIANCE = 0.98


@dataclass(frozen=True)
class PCA:
    """A principal component model of data vectors of length d.

    mean : (d,) float64, the average training vector mu
    components : (k, d) float64, orthonormal rows U_k, by decreasing variance
    eigenvalues : (k,) float64, sigma_k^2 (data units squared), descending
    total_variance : float, trace of the training covariance (sum of *all* eigenvalues, kept or not)
    coefficients : (M, k) float64, training vectors' coefficients in SD units (row m = face m)
    """

    mean: np.ndarray
    components: np.ndarray
    eigenvalues: np.ndarray
    total_variance: float
    coefficients: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    @property
    def n_components(self) -> int:
        return int(len(self.eigenvalues))

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    @property
    def sigmas(self) -> np.ndarray:
        """(k,) float64 standard deviations sigma_k (data units)."""
        return np.sqrt(self.eigenvalues)

    @property
    def explained_variance_ratio(self) -> np.ndarray:
        """(k,) float64 share of the total variance each kept component explains (0-1)."""
        if self.total_variance <= 0:
            return np.zeros_like(self.eigenvalues)
        return self.eigenvalues / self.total_variance

    @property
    def scaled_components(self) -> np.ndarray:
        """(k, d) float64 sigma_k U_k: the change of the data for +1 SD of component k."""
        return self.components * self.sigmas[:, None]

    def project(self, data: np.ndarray) -> np.ndarray:
        """Eq. 1 in SD units: coefficients (k,) or (m, k) of data (d,) or (m, d)."""
        data = np.asarray(data, np.float64)
        return ((data - self.mean) @ self.components.T) / self.sigmas

    def reconstruct(self, coefficients: np.ndarray) -> np.ndarray:
        """Eq. 2: data (d,) or (m, d) from SD-unit coefficients (k,) or (m, k).

        Fewer than k coefficients are allowed (the rest are 0); more raise ValueError.
        """
        c = np.asarray(coefficients, np.float64)
        k = c.shape[-1]
        if k > self.n_components:
            raise ValueError(f"{k} coefficients given but the model has {self.n_components} components")
        return self.mean + (c * self.sigmas[:k]) @ self.components[:k]

    def component_face(self, k: int, sd: float) -> np.ndarray:
        """Eq. 3: mu + sd sigma_k U_k (k counts from 0), (d,) float64."""
        return self.mean + sd * self.sigmas[k] * self.components[k]

    def residual_rms(self, data: np.ndarray, per: int = 1) -> np.ndarray | float:
        """RMS of data - reconstruct(project(data)) over groups of ``per`` values.

        ``per=3`` with shape data gives the RMS Euclidean point distance in mm; ``per=1`` the RMS
        over all values (used for texture). data (d,) -> float, (m, d) -> (m,).
        """
        data = np.asarray(data, np.float64)
        residual = data - self.reconstruct(self.project(data))
        return np.sqrt(np.mean(residual**2, axis=-1) * per)

    def truncated(self, k: int) -> "PCA":
        """The same model with only its first ``k`` components (1 <= k <= n_components)."""
        if not 1 <= k <= self.n_components:
            raise ValueError(f"cannot keep {k} of {self.n_components} components")
        coefficients = self.coefficients[:, :k] if self.coefficients.size else self.coefficients
        return PCA(self.mean, self.components[:k], self.eigenvalues[:k], self.total_variance, coefficients)


# ----------------------------------------------------------------------------- decomposition


def _as_data(data: np.ndarray, what: str = "data") -> np.ndarray:
    data = np.asarray(data, np.float64)
    if data.ndim != 2:
        raise ValueError(f"{what} must be (M, d) training vectors, got shape {data.shape}")
    if len(data) < 2:
        raise ValueError(f"{what}: PCA needs at least 2 training vectors, got {len(data)}")
    if not np.isfinite(data).all():
        raise ValueError(f"{what} holds non-finite values")
    return data


def _sign_convention(v: np.ndarray) -> np.ndarray:
    """(k,) +-1 flipping Gram eigenvector columns so that each one's entry of largest magnitude is
    positive: the training face farthest from the mean along U_k has a positive coefficient."""
    if v.size == 0:
        return np.ones(v.shape[1])
    idx = np.argmax(np.abs(v), axis=0)
    return np.where(v[idx, np.arange(v.shape[1])] < 0, -1.0, 1.0)


def gram_decomposition(data: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, np.ndarray]:
    """All non-zero principal components of ``data`` via its M x M Gram matrix.

    data : (M, d) float, one training vector per row. Returns ``(mean (d,), components (r, d)
    orthonormal, eigenvalues (r,) descending, total_variance, coefficients (M, r) SD units)``
    with r <= M - 1 the numerical rank of the centred data. With G = Xc Xc^T = V W V^T the
    components are U = W^(-1/2) V^T Xc, the covariance eigenvalues W / (M - 1) and the training
    coefficients (Xc U^T) / sigma = V sqrt(M - 1): no second pass over the data.
    """
    data = _as_data(data)
    m = len(data)
    mean = data.mean(axis=0)
    centred = data - mean
    gram = centred @ centred.T
    w, v = np.linalg.eigh(gram)
    w, v = w[::-1], v[:, ::-1]
    total = float(np.trace(gram)) / (m - 1)
    keep = w > RANK_TOLERANCE * max(float(w[0]), np.finfo(float).tiny)
    w, v = w[keep], v[:, keep]
    v = v * _sign_convention(v)
    components = (v / np.sqrt(w)).T @ centred
    return mean, components, w / (m - 1), total, v * np.sqrt(m - 1)


def choose_components(eigenvalues: np.ndarray, total_variance: float, variance: float) -> int:
    """Smallest k whose first k eigenvalues reach ``variance`` (0 < variance <= 1) of the total.

    Returns at least 1 and at most len(eigenvalues) (all components when the share is unreachable
    by rounding).
    """
    if not 0 < variance <= 1:
        raise ValueError(f"variance share must be in (0, 1], got {variance}")
    if len(eigenvalues) == 0:
        return 0
    cumulative = np.cumsum(eigenvalues) / total_variance
    k = int(np.searchsorted(cumulative, variance * (1 - 1e-12))) + 1
    return min(max(k, 1), len(eigenvalues))


def fit_pca(data: np.ndarray, variance: float | None = DEFAULT_VARIANCE,
            n_components: int | None = None) -> PCA:
    """PCA of (M, d) training vectors, keeping ``n_components`` components when given, else the
    fewest that reach ``variance`` of the total (``variance=None`` with no count: all of them).

    ``n_components`` larger than the data's rank (at most M - 1) keeps all non-zero components.
    Raises ValueError for fewer than 2 vectors, non-finite data or constant data (rank 0).
    """
    mean, components, eigenvalues, total, coefficients = gram_decomposition(data)
    if len(eigenvalues) == 0:
        raise ValueError("all training vectors are identical: there is no variance to model")
    if n_components is not None:
        if n_components < 1:
            raise ValueError(f"component count must be >= 1, got {n_components}")
        k = min(int(n_components), len(eigenvalues))
    elif variance is not None:
        k = choose_components(eigenvalues, total, variance)
    else:
        k = len(eigenvalues)
    return PCA(mean, components[:k], eigenvalues[:k], total, coefficients[:, :k])


def compactness(eigenvalues: np.ndarray, total_variance: float) -> np.ndarray:
    """Compactness curve: (k,) cumulative share of the total variance of the first 1..k components."""
    return np.cumsum(np.asarray(eigenvalues, np.float64)) / float(total_variance)


def components_for(eigenvalues: np.ndarray, total_variance: float, shares=(0.9, 0.95, 0.98)) -> dict:
    """{share: components needed} for each share (None when the kept components do not reach it)."""
    curve = compactness(eigenvalues, total_variance)
    out = {}
    for share in shares:
        hit = np.flatnonzero(curve >= share * (1 - 1e-12))
        out[share] = int(hit[0]) + 1 if hit.size else None
    return out


# ----------------------------------------------------------------------------- generalisation


def leave_one_out_residuals(data: np.ndarray, max_components: int | None = None) -> np.ndarray:
    """Leave-one-out reconstruction: squared residual norms, (M, K + 1) float64.

    For each training vector m, a PCA is built from the other M - 1 vectors; entry [m, k] is
    ``||x_m - reconstruct_k(project(x_m))||^2`` with its first k components (k = 0: the mean of the
    others alone), in data units squared summed over all d values. K = ``max_components``
    (default and at most M - 2, the rank of M - 1 centred vectors); folds of lower rank repeat
    their last value. Everything follows from the one M x M Gram matrix of the data (the held-out
    vector's projections are inner products), so this costs one Gram product, not M PCAs.
    """
    data = _as_data(data)
    m = len(data)
    if m < 3:
        raise ValueError(f"leave-one-out needs at least 3 training vectors, got {m}")
    centred = data - data.mean(axis=0)
    gram = centred @ centred.T
    kmax = m - 2 if max_components is None else min(int(max_components), m - 2)
    out = np.empty((m, kmax + 1))
    for i in range(m):
        others = np.delete(np.arange(m), i)
        k_ss = gram[np.ix_(others, others)]
        k_si = gram[others, i]
        n = m - 1
        row_mean = k_ss.mean(axis=1)
        # Gram of the others centred on their own mean
        g = k_ss - row_mean[:, None] - row_mean[None, :] + row_mean.mean()
        w, v = np.linalg.eigh(g)
        w, v = w[::-1], v[:, ::-1]
        keep = w > RANK_TOLERANCE * max(float(w[0]), np.finfo(float).tiny)
        w, v = w[keep], v[:, keep]
        # residual r = x_i - mean(others); J Xs r^T = J (K_si - K_ss 1 / n)
        b = k_si - row_mean
        b = b - b.mean()
        f = (v.T @ b) / np.sqrt(w)
        r2 = gram[i, i] - 2 * k_si.sum() / n + k_ss.sum() / n**2
        curve = r2 - np.concatenate([[0.0], np.cumsum(f**2)])
        curve = np.maximum(curve, 0.0)
        if len(curve) < kmax + 1:
            curve = np.concatenate([curve, np.full(kmax + 1 - len(curve), curve[-1])])
        out[i] = curve[: kmax + 1]
    return out


def leave_one_out_rms(data: np.ndarray, per: int = 1, max_components: int | None = None) -> np.ndarray:
    """Leave-one-out RMS reconstruction error, (M, K + 1): see :func:`leave_one_out_residuals`.

    ``per=3`` on shape vectors gives the RMS Euclidean point distance (mm) per held-out face,
    ``per=1`` the RMS over all values (texture, linear RGB).
    """
    data = np.asarray(data)
    return np.sqrt(leave_one_out_residuals(data, max_components) * per / data.shape[1])


# ----------------------------------------------------------------------------- the morphable model


@dataclass(frozen=True)
class TrainingSet:
    """M faces in one layout, the input of :func:`fit_morphable_model`.

    points : (M, n, 3) float64, mm; colors : (M, n, 3) float64, linear RGB; layout : their layout;
    subjects : M ids; sex : M of pipeline.records.SEXES (default unknown); age_years : (M,) float64
    (-1 unknown); lattice_names / lattice_points : the faces' mean patch lattice, (k,) and (k, 3) mm.
    """

    points: np.ndarray
    colors: np.ndarray
    layout: GridLayout
    subjects: tuple[str, ...]
    sex: tuple[str, ...] | None = None
    age_years: np.ndarray | None = None
    lattice_names: tuple[str, ...] = ()
    lattice_points: np.ndarray | None = None

    def __post_init__(self):
        points = np.asarray(self.points, np.float64)
        colors = np.asarray(self.colors, np.float64)
        m = len(self.subjects)
        if points.shape[0] != m or colors.shape != points.shape or points.ndim != 3 or points.shape[2] != 3:
            raise ValueError(f"points {points.shape} and colors {colors.shape} must both be ({m}, n, 3)")
        sex = tuple(str(s) for s in (self.sex if self.sex is not None else ["unknown"] * m))
        bad = [s for s in sex if s not in SEXES]
        if bad or len(sex) != m:
            raise ValueError(f"sex must list {m} of {SEXES}, got {bad[:1] or len(sex)}")
        age = np.asarray(self.age_years if self.age_years is not None else np.full(m, -1.0), np.float64)
        if age.shape != (m,):
            raise ValueError(f"age_years must be ({m},), got {age.shape}")
        lattice = np.zeros((0, 3)) if self.lattice_points is None else np.asarray(self.lattice_points, np.float64)
        for name, value in (("points", points), ("colors", colors), ("subjects", tuple(str(s) for s in self.subjects)),
                            ("sex", sex), ("age_years", age), ("lattice_names", tuple(self.lattice_names)),
                            ("lattice_points", lattice.reshape(-1, 3))):
            object.__setattr__(self, name, value)


@dataclass(frozen=True)
class MorphableModel:
    """Independent shape and texture PCA of M faces in one layout (a 3D morphable model).

    shape : PCA of (M, 3n) point vectors, mm. texture : PCA of (M, 3n) linear RGB vectors.
    layout : the shared sample layout (pipeline.geometry.layout.GridLayout); n = layout.n_points.
    subjects : (M,) training subject ids, in the order of the coefficient rows.
    sex : (M,) "female" / "male" / "unknown". age_years : (M,) float64 (-1 unknown).
    variance_kept : share of variance the components were chosen to reach (0: a fixed count).
    lattice_names, lattice_points : the training faces' mean patch lattice (k,), (k, 3) mm, or empty.
    """

    shape: PCA
    texture: PCA
    layout: GridLayout
    subjects: tuple[str, ...]
    sex: tuple[str, ...]
    age_years: np.ndarray
    variance_kept: float = DEFAULT_VARIANCE
    lattice_names: tuple[str, ...] = ()
    lattice_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def n_subjects(self) -> int:
        return len(self.subjects)

    @property
    def n_points(self) -> int:
        return self.shape.dim // 3

    def mean_face(self) -> tuple[np.ndarray, np.ndarray]:
        """(points (n, 3) float64 mm, colors (n, 3) float64 linear) of the mean face."""
        return self.shape.mean.reshape(-1, 3), self.texture.mean.reshape(-1, 3)

    def index_of(self, subject_id: str) -> int:
        """Row of a training subject; ValueError naming the known ids if absent."""
        try:
            return self.subjects.index(subject_id)
        except ValueError:
            shown = ", ".join(self.subjects[:5]) + (", ..." if len(self.subjects) > 5 else "")
            raise ValueError(f"subject {subject_id!r} is not in the model (subjects: {shown})") from None


def fit_morphable_model(training: TrainingSet, variance: float | None = DEFAULT_VARIANCE,
                        n_components: int | None = None, texture_variance: float | None = None,
                        texture_components: int | None = None) -> MorphableModel:
    """Fit shape and texture PCA to the faces of ``training``.

    Components are chosen by ``variance``/``n_components`` (see :func:`fit_pca`);
    ``texture_variance``/``texture_components`` override them for texture (default: the same
    rule). ``variance_kept`` records the shape rule (0 for a fixed count).
    """
    m = len(training.subjects)
    tex_rule = (texture_variance, texture_components)
    if tex_rule == (None, None):
        tex_rule = (variance, n_components)
    shape = fit_pca(training.points.reshape(m, -1), variance, n_components)
    texture = fit_pca(training.colors.reshape(m, -1), *tex_rule)
    kept = 0.0 if n_components is not None else float(variance or 0.0)
    return MorphableModel(shape, texture, training.layout, training.subjects, training.sex, training.age_years, kept,
                          training.lattice_names, training.lattice_points)
