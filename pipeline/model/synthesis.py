"""Synthesising faces from a morphable model (paper sections 4.4 and 5.3), pure numpy.

Coefficients are in SD units (see :mod:`pipeline.model.pca`). Every operation works on a
:class:`Coefficients` pair (shape, texture) and :func:`synthesize` turns one into a face in the
model's layout, so averages, caricatures, attribute edits and random faces are all points of the
same coefficient space:

* **average** of a subset of training subjects: the mean of their coefficients. With all components
  kept this is exactly the arithmetic mean of their faces (shape and texture); with fewer, its
  projection into the model.
* **caricature** / anti-caricature: ``reference + factor (face - reference)`` with the reference the
  overall mean (coefficients 0) or a subgroup's average; factor 1 is the face itself, 0 the
  reference, 1.5 a caricature, 0.5 an anti-caricature.
* **attribute directions**: ordinary least squares of the training coefficients on the design
  ``[1, sex, age_years]`` (sex coded female = 0, male = 1), separately for shape and texture, over
  the subjects whose attributes are known (:func:`fit_attributes`). The slope row of an attribute
  is the coefficient change per attribute unit with the other attribute held fixed (the sex
  direction is male minus female at equal age, the age direction is per year within sex). An
  attribute that does not vary among the known subjects is left out of the design. Moving a face
  by ``amount`` attribute units adds ``amount * slope``; because the model is linear this is the
  same as regressing the face vectors themselves and projecting the slope into the model.
* **random faces**: a direction uniform on the unit sphere (a normalised standard normal draw from
  ``numpy.random.default_rng(seed)``) times the Mahalanobis radius, drawn separately for shape and
  for texture, so ``||shape|| = ||texture|| = radius``. Training faces lie at a radius of about
  ``sqrt(k)`` for k components.
* **projection** of a new face (eq. 1) and its reconstruction error: the face is first put in the
  model's frame (:func:`to_model_frame`: divided by its normalisation scale for a metric model,
  Procrustes-aligned to the mean for a procrustes one); its hole-filled texels can be replaced by
  the model mean (they then do not change its coefficients), and the texture error leaves out
  those texels and the eye region the model's texture PCA excluded.

"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.model.pca import MorphableModel, centroid_size, rotation_onto

#: Coding of the sex attribute in the regression.
SEX_CODE = {"female": 0.0, "male": 1.0}
#: Attributes :func:`fit_attributes` can learn, in design-matrix order.
ATTRIBUTES = ("sex", "age")
#: Reference groups for caricatures.
GROUPS = ("all", "female", "male")


@dataclass(frozen=True)
class Coefficients:
    """A face in model space. shape : (k_shape,) float64, texture : (k_texture,) float64, SD units."""

    shape: np.ndarray
    texture: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "shape", np.asarray(self.shape, np.float64).reshape(-1))
        object.__setattr__(self, "texture", np.asarray(self.texture, np.float64).reshape(-1))

    def __add__(self, other: "Coefficients") -> "Coefficients":
        return Coefficients(self.shape + other.shape, self.texture + other.texture)

    def __sub__(self, other: "Coefficients") -> "Coefficients":
        return Coefficients(self.shape - other.shape, self.texture - other.texture)

    def scaled(self, factor: float) -> "Coefficients":
        return Coefficients(self.shape * factor, self.texture * factor)

    @property
    def radius(self) -> tuple[float, float]:
        """Mahalanobis distances (shape, texture) from the mean face."""
        return float(np.linalg.norm(self.shape)), float(np.linalg.norm(self.texture))


def zeros(model: MorphableModel) -> Coefficients:
    """The mean face."""
    return Coefficients(np.zeros(model.shape.n_components), np.zeros(model.texture.n_components))


def check(model: MorphableModel, coefficients: Coefficients) -> Coefficients:
    """Pad shorter coefficient vectors with zeros; ValueError when one is longer than the model's."""
    out = []
    for what, pca, c in (("shape", model.shape, coefficients.shape), ("texture", model.texture, coefficients.texture)):
        if len(c) > pca.n_components:
            raise ValueError(f"{len(c)} {what} coefficients given but the model has {pca.n_components} "
                             f"{what} components")
        if not np.isfinite(c).all():
            raise ValueError(f"{what} coefficients must be finite")
        out.append(np.concatenate([c, np.zeros(pca.n_components - len(c))]))
    return Coefficients(*out)


def synthesize(model: MorphableModel, coefficients: Coefficients) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 2 for shape and texture: (points (n, 3) float64 mm, colors (n, 3) float64 linear RGB).

    Colours are not clipped (a face far from the mean may leave [0, 1]).
    """
    c = check(model, coefficients)
    return model.shape.reconstruct(c.shape).reshape(-1, 3), model.texture.reconstruct(c.texture).reshape(-1, 3)


def training_coefficients(model: MorphableModel, index: int) -> Coefficients:
    """Coefficients of training subject ``index`` (row of the model)."""
    return Coefficients(model.shape.coefficients[index], model.texture.coefficients[index])


def select_subjects(model: MorphableModel, sex: str | None = None, subjects=None) -> np.ndarray:
    """Rows of the training subjects with the given ids (in that order) and/or sex; (m,) int64.

    ValueError naming an unknown id or sex, or when nothing is selected.
    """
    rows = np.arange(model.n_subjects)
    if subjects is not None:
        rows = np.array([model.index_of(str(s)) for s in subjects], np.int64)
        if len(set(rows.tolist())) != len(rows):
            raise ValueError("a subject is listed twice")
    if sex is not None:
        if sex not in SEX_CODE:
            raise ValueError(f"sex must be one of {', '.join(SEX_CODE)}, got {sex!r}")
        rows = rows[[model.sex[i] == sex for i in rows]]
    if len(rows) == 0:
        what = f" of sex {sex}" if sex else ""
        raise ValueError(f"no training subject{what} selected (the model's subjects: "
                         f"{sum(s == 'female' for s in model.sex)} female, {sum(s == 'male' for s in model.sex)} "
                         f"male, {sum(s == 'unknown' for s in model.sex)} unknown)")
    return rows.astype(np.int64)


def average(model: MorphableModel, rows) -> Coefficients:
    """The average face of the training subjects ``rows`` (mean of their coefficients)."""
    rows = np.asarray(rows, np.int64)
    if rows.size == 0:
        raise ValueError("cannot average an empty set of subjects")
    return Coefficients(model.shape.coefficients[rows].mean(0), model.texture.coefficients[rows].mean(0))


def group_mean(model: MorphableModel, group: str = "all") -> Coefficients:
    """Reference face of a group: 'all' (the model mean, zero coefficients) or a sex's average."""
    if group not in GROUPS:
        raise ValueError(f"reference group must be one of {', '.join(GROUPS)}, got {group!r}")
    if group == "all":
        return zeros(model)
    return average(model, select_subjects(model, sex=group))


def caricature(face: Coefficients, reference: Coefficients, factor: float) -> Coefficients:
    """``reference + factor (face - reference)``: factor > 1 caricature, < 1 anti-caricature."""
    if not np.isfinite(factor):
        raise ValueError(f"caricature factor must be finite, got {factor}")
    return reference + (face - reference).scaled(float(factor))


# ----------------------------------------------------------------------------- attributes


@dataclass(frozen=True)
class AttributeRegression:
    """Least-squares regression of coefficients on subject attributes (see the module docstring).

    attributes : the attributes in the design after the intercept, e.g. ("sex", "age").
    shape, texture : (1 + len(attributes), k) float64; row 0 the intercept, row 1 + j the change of
    the coefficients per unit of attribute j (sex: female 0 -> male 1; age: per year).
    rows : (m,) training rows used. r2 : {"shape": ..., "texture": ...} share of the coefficients'
    variance the attributes explain (0-1).
    """

    attributes: tuple[str, ...]
    shape: np.ndarray
    texture: np.ndarray
    rows: np.ndarray
    r2: dict

    def direction(self, attribute: str) -> Coefficients:
        """Coefficient change per unit of ``attribute``; ValueError if it was not learnt."""
        if attribute not in self.attributes:
            raise ValueError(f"no {attribute} direction: {attribute} does not vary among the training subjects "
                             f"whose attributes are known")
        j = 1 + self.attributes.index(attribute)
        return Coefficients(self.shape[j], self.texture[j])

    def predict(self, values: dict) -> Coefficients:
        """Coefficients the regression predicts for attribute values {name: value}."""
        x = np.array([1.0] + [float(values[a]) for a in self.attributes])
        return Coefficients(x @ self.shape, x @ self.texture)


def attribute_values(model: MorphableModel) -> dict[str, np.ndarray]:
    """{"sex": (M,) 0/1 or NaN, "age": (M,) years or NaN} of the training subjects, plus
    "size": (M,) centroid size in mm or NaN when the model records it (scales metric and
    procrustes; :attr:`MorphableModel.subject_centroid_size`), a covariate callers may add
    (``fit_attributes(model, ("sex", "age", "size"))``: the sex and age directions at equal size)."""
    sex = np.array([SEX_CODE.get(s, np.nan) for s in model.sex])
    age = np.where(np.asarray(model.age_years) >= 0, np.asarray(model.age_years, np.float64), np.nan)
    out = {"sex": sex, "age": age}
    sizes = np.asarray(model.subject_centroid_size, np.float64)
    if sizes.shape == (model.n_subjects,):
        out["size"] = np.where(sizes > 0, sizes, np.nan)
    return out


def fit_attributes(model: MorphableModel, attributes=ATTRIBUTES) -> AttributeRegression:
    """Regress shape and texture coefficients on ``[1, sex, age]`` (``attributes``; "size" may be
    added where the model records centroid sizes, see :func:`attribute_values`) by ordinary least squares.

    Uses the subjects whose included attributes are all known; attributes without variation
    among them are dropped. ValueError when no attribute can be learnt or there are not more
    subjects than design columns.
    """
    values = attribute_values(model)
    use = [a for a in attributes if a in values]
    while True:
        known = np.all([np.isfinite(values[a]) for a in use], axis=0) if use else np.ones(model.n_subjects, bool)
        varying = [a for a in use if np.ptp(values[a][known]) > 0] if known.any() else []
        if varying == use:
            break
        use = varying
    rows = np.flatnonzero(known)
    if not use:
        raise ValueError("no attribute direction can be learnt: sex and age are unknown or constant across "
                         "the training subjects")
    if len(rows) <= len(use) + 1:
        raise ValueError(f"{len(rows)} subjects with known {' and '.join(use)} are too few to regress on "
                         f"{len(use)} attribute(s)")
    design = np.column_stack([np.ones(len(rows))] + [values[a][rows] for a in use])
    betas, r2 = {}, {}
    for what, pca in (("shape", model.shape), ("texture", model.texture)):
        y = pca.coefficients[rows]
        beta, *_ = np.linalg.lstsq(design, y, rcond=None)
        residual = y - design @ beta
        total = ((y - y.mean(0)) ** 2).sum()
        betas[what] = beta
        r2[what] = float(1 - (residual**2).sum() / total) if total > 0 else 0.0
    return AttributeRegression(tuple(use), betas["shape"], betas["texture"], rows, r2)


def move_along(face: Coefficients, regression: AttributeRegression, attribute: str, amount: float) -> Coefficients:
    """The face moved by ``amount`` units of ``attribute`` (e.g. age +10 years, sex +1)."""
    return face + regression.direction(attribute).scaled(float(amount))


# ----------------------------------------------------------------------------- random faces


def random_coefficients(model: MorphableModel, radius: float, seed: int) -> Coefficients:
    """A random face at Mahalanobis distance ``radius`` from the mean, in shape and in texture.

    Directions are uniform on the sphere (normalised standard normal draws, shape first, then
    texture, from ``numpy.random.default_rng(seed)``); the same seed gives the same face.
    """
    if not np.isfinite(radius) or radius < 0:
        raise ValueError(f"radius must be a finite number >= 0, got {radius}")
    rng = np.random.default_rng(seed)
    out = []
    for pca in (model.shape, model.texture):
        z = rng.standard_normal(pca.n_components)
        out.append(radius * z / np.linalg.norm(z))
    return Coefficients(*out)


# ----------------------------------------------------------------------------- projection


@dataclass(frozen=True)
class Projection:
    """A face projected into the model (eq. 1).

    coefficients : its SD-unit coefficients. shape_rms_mm : RMS Euclidean distance between the
    face's points and the model reconstruction (mm; for a procrustes model the unitless residual
    times the face's centroid size, i.e. at the face's own size). texture_rms : RMS over the
    colour values of the reconstruction's difference (linear RGB), over the texels the model
    describes (not its excluded eye region, not the face's filled texels when given).
    """

    coefficients: Coefficients
    shape_rms_mm: float
    texture_rms: float


def to_model_frame(model: MorphableModel, points: np.ndarray, scale: float | None = None) -> tuple[np.ndarray, float]:
    """A resampled face's points in the frame and units of the model's shape PCA.

    points : (n, 3) float64, mm, as resampled (the paper's normalised frame); scale : the face's
    normalisation scale (``faceStim:normalize:scale``; None: the points are already at true size).
    "paper": the points as given; "metric": points / scale; "procrustes": the true-size points
    centred, at unit centroid size and rotated onto the model mean (:func:`pipeline.model.pca.rotation_onto`).
    Returns (points (n, 3) float64, unit) with unit the length of one model unit in the face's mm
    (1 for paper and metric, its centroid size for procrustes).
    """
    points = np.asarray(points, np.float64)
    if scale is not None and not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"normalisation scale must be a finite number > 0, got {scale}")
    if model.scale == "paper":
        return points, 1.0
    true = points if scale is None else points / float(scale)
    if model.scale == "metric":
        return true, 1.0
    size = centroid_size(true)
    unit = (true - true.mean(axis=0)) / size
    return unit @ rotation_onto(unit, model.shape.mean.reshape(-1, 3)), size


def project(model: MorphableModel, points: np.ndarray, colors: np.ndarray, *, scale: float | None = None,
            filled: np.ndarray | None = None) -> Projection:
    """Project a face (points (n, 3) mm as resampled, colors (n, 3) linear, in the model's layout).

    scale : the face's normalisation scale for a metric or procrustes model (:func:`to_model_frame`;
    None: the points are at true size). filled : (n,) bool, the face's hole-filled samples: their
    colours are replaced by the model mean before eq. 1 (so they do not change the coefficients,
    as in training) and left out of the texture error.
    """
    n = model.n_points
    points = np.asarray(points, np.float64)
    colors = np.asarray(colors, np.float64)
    if points.shape != (n, 3) or colors.shape != (n, 3):
        raise ValueError(f"face has {points.shape} points / {colors.shape} colours, the model {n} points")
    framed, unit = to_model_frame(model, points, scale)
    skip = model.texture_excluded
    if filled is not None:
        filled = np.asarray(filled, bool)
        if filled.shape != (n,):
            raise ValueError(f"filled must be ({n},), got {filled.shape}")
        colors = np.where(filled[:, None], model.texture.mean.reshape(-1, 3), colors)
        skip = skip | filled
    x, t = framed.reshape(-1), colors.reshape(-1)
    c = Coefficients(model.shape.project(x), model.texture.project(t))
    shape_rms = float(model.shape.residual_rms(x, per=3)) * unit
    if skip.any():
        residual = (t - model.texture.reconstruct(c.texture)).reshape(-1, 3)[~skip]
        texture_rms = float(np.sqrt(np.mean(residual**2))) if residual.size else 0.0
    else:
        texture_rms = float(model.texture.residual_rms(t))
    return Projection(c, shape_rms, texture_rms)
