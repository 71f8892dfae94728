"""Morph continua and key-frame animation (issue 11 item 1), pure numpy.

Conventions (stated once; :mod:`pipeline.render.morph` renders what this module computes):

* **Normalised time** ``t`` runs over [0, 1] from the first frame to the last: frame ``k`` of
  ``n`` is at ``t = k / (n - 1)`` (``t = 0`` for a single frame) and at ``k / fps`` seconds, with
  ``fps`` an exact rational (:func:`pipeline.model.facs.parse_fps`).
* A **track** animates one feature (identity, shape, texture, expression, gaze, pose, camera) by
  **key frames** ``(t_i, value_i)`` with ``0 <= t_0 < t_1 < ... <= 1``. Between two keys the value
  is ``v_i + e((t - t_i) / (t_{i+1} - t_i)) (v_{i+1} - v_i)`` with ``e`` the segment's easing
  (:data:`EASINGS`; the key's own, else the track's); before the first key the first value holds,
  after the last the last. Key frames out of order, at the same time or outside [0, 1] are
  refused (:class:`MorphError`, one line naming the track and the entry).
* **Per-feature timing** (:class:`Window`): a channel of a track (an AU of the expression track,
  or all AUs of a face region, :data:`AU_REGIONS`) may run on its own clock ``u = (t - start) /
  (end - start)`` clipped to [0, 1], so e.g. the brows reach apex (u = 1 at t = 0.6) before the
  mouth (window 0.3 to 1). A per-AU window beats its region's.
* **Identity** is an affine combination of *sources* (named faces, or points of the morphable
  model given by coefficients): a key names one source (weight 1) or a source at a **strength**
  ``s`` relative to a reference source (weights ``s`` on the face, ``1 - s`` on the reference:
  ``reference + s (face - reference)``; with the model mean as reference, ``s = -1`` is the
  anti-face, 0 the mean, 1 the face, 1.5 a caricature). Weights interpolate like any value, so
  they always sum to 1 and the face at any time is ``sum_j w_j source_j`` -- in coefficients
  (:func:`mix_coefficients`) and, because synthesis (eq. 2) is affine, in the model's mesh and
  texture. Shape and texture have their own tracks (``shape``, ``texture``), each defaulting to
  the ``identity`` track, so they morph separately.
* **Model (Mahalanobis) distance**: coefficients are in SD units (:mod:`pipeline.model.pca`), so
  the Mahalanobis distance between faces x and y under the model's covariance restricted to its
  kept components, ``sqrt((x - y)^T Sigma^+ (x - y))``, is the Euclidean distance of their
  coefficient vectors, ``||c(x) - c(y)||`` -- computed for shape and texture separately
  (:func:`mahalanobis`), and ``sqrt(d_shape^2 + d_texture^2)`` for both (the two PCAs are
  independent). An identity-strength continuum ``reference + s (face - reference)`` at equally
  spaced ``s`` therefore has equal steps ``|s_{i+1} - s_i| * d(face, reference)`` in all three
  (:func:`continuum`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from itertools import pairwise

import numpy as np

from pipeline.errors import InputError
from pipeline.model.facs import EASINGS as _FACS_EASINGS
from pipeline.model.facs import parse_token
from pipeline.model.synthesis import Coefficients


class MorphError(InputError):
    """A morph specification or key frame that cannot be used (one line naming the entry)."""


def _cubic(x: np.ndarray) -> np.ndarray:
    return np.where(x < 0.5, 4.0 * x**3, 1.0 - 0.5 * (2.0 - 2.0 * x) ** 3)


#: Easings e(x) on x in [0, 1], e(0) = 0, e(1) = 1, non-decreasing: those of
#: :data:`pipeline.model.facs.EASINGS` (linear x; smoothstep 3x^2 - 2x^3; cosine (1 - cos pi x) / 2;
#: smootherstep 6x^5 - 15x^4 + 10x^3) and cubic ease-in-out (4x^3 below 1/2, 1 - (2 - 2x)^3 / 2
#: above), ease-in x^3 (starts slowly), ease-out 1 - (1 - x)^3 (ends slowly).
EASINGS = {**_FACS_EASINGS, "cubic": _cubic, "ease-in": lambda x: x**3, "ease-out": lambda x: 1.0 - (1.0 - x) ** 3}

#: Face regions of the AUs for per-region timing (FACS numbers; Ekman, Friesen & Hager 2002's
#: upper / lower face split, the lower face parted into nose, mouth and jaw).
AU_REGIONS = {
    "brows": (1, 2, 4),
    "eyes": (5, 6, 7, 41, 42, 43, 44, 45, 46),
    "nose": (9, 38, 39, 40),
    "mouth": (8, 10, 11, 12, 13, 14, 15, 16, 17, 18, 20, 22, 23, 24, 25, 28),
    "jaw": (26, 27, 29, 30, 31),
}

TRACKS = ("identity", "shape", "texture", "expression", "gaze", "pose", "camera")


def check_easing(name: str, where: str) -> str:
    if name not in EASINGS:
        raise MorphError(f"{where}: unknown easing {name!r} (easings: {', '.join(EASINGS)})")
    return name


@dataclass(frozen=True)
class Key:
    """A key frame: normalised time ``t`` in [0, 1], ``value`` (d,) float64, and the easing of the
    segment that starts here (None: the track's)."""

    t: float
    value: np.ndarray
    easing: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "value", np.asarray(self.value, np.float64).reshape(-1))


def check_times(times: Sequence[float], where: str) -> None:
    """MorphError unless ``times`` are finite, in [0, 1] and strictly increasing (one line naming
    ``where`` and the key, numbered from 1)."""
    if not len(times):
        raise MorphError(f"{where}: no key frames")
    for i, t in enumerate(times, 1):
        if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t):
            raise MorphError(f"{where}: key {i} has time {t!r} (a number in [0, 1])")
        if not 0.0 <= t <= 1.0:
            raise MorphError(f"{where}: key {i} at t = {t:g} is outside [0, 1] (normalised time: 0 = first frame, "
                             "1 = last)")
        if i > 1 and t <= times[i - 2]:
            same = "at the same time as" if t == times[i - 2] else "before"
            raise MorphError(f"{where}: key {i} at t = {t:g} is {same} key {i - 1} at t = {times[i - 2]:g} "
                             "(key frames must be in time order)")


@dataclass(frozen=True)
class Track:
    """A feature's key frames (module docstring). keys : in time order; easing : the default."""

    name: str
    keys: tuple[Key, ...]
    easing: str = "linear"

    def __post_init__(self):
        object.__setattr__(self, "keys", tuple(self.keys))
        check_times([k.t for k in self.keys], self.name)
        check_easing(self.easing, self.name)
        sizes = {k.value.shape for k in self.keys}
        if len(sizes) != 1:
            raise MorphError(f"{self.name}: key frames hold values of different lengths {sorted(sizes)}")
        for i, k in enumerate(self.keys, 1):
            if k.easing is not None:
                check_easing(k.easing, f"{self.name}: key {i}")
            if not np.isfinite(k.value).all():
                raise MorphError(f"{self.name}: key {i} holds a value that is not finite")

    @property
    def dim(self) -> int:
        return int(self.keys[0].value.size)

    def __call__(self, t) -> np.ndarray:
        """Values at normalised times ``t``: scalar -> (d,), (m,) -> (m, d) float64."""
        scalar = np.ndim(t) == 0
        t = np.atleast_1d(np.asarray(t, np.float64))
        times = np.array([k.t for k in self.keys])
        values = np.stack([k.value for k in self.keys])
        out = np.empty((len(t), self.dim))
        out[t <= times[0]] = values[0]
        out[t >= times[-1]] = values[-1]
        for i, ti in enumerate(times):
            out[t == ti] = values[i]
        for i in range(len(times) - 1):
            inside = (t > times[i]) & (t < times[i + 1])
            if not inside.any():
                continue
            ease = EASINGS[self.keys[i].easing or self.easing]
            x = ease((t[inside] - times[i]) / (times[i + 1] - times[i]))
            out[inside] = values[i] + np.asarray(x)[:, None] * (values[i + 1] - values[i])
        return out[0] if scalar else out


@dataclass(frozen=True)
class Window:
    """A channel's own clock: u = (t - start) / (end - start) clipped to [0, 1] (0 <= start < end <= 1)."""

    start: float = 0.0
    end: float = 1.0

    def __post_init__(self):
        if not (0.0 <= self.start < self.end <= 1.0):
            raise MorphError(f"timing window [{self.start:g}, {self.end:g}] must satisfy 0 <= start < end <= 1")

    def __call__(self, t) -> np.ndarray:
        return np.clip((np.asarray(t, np.float64) - self.start) / (self.end - self.start), 0.0, 1.0)


def region_of(token: str) -> str | None:
    """The :data:`AU_REGIONS` region of an AU token (``AU12_L`` -> ``mouth``), None for others."""
    number = parse_token(token)[0]
    return next((name for name, numbers in AU_REGIONS.items() if number in numbers), None)


def channel_windows(tokens: Sequence[str], timing: Mapping[str, Window], where: str = "timing") -> list[Window]:
    """One window per token: ``timing[token]`` (the canonical token, or its bilateral form for a
    sided token), else ``timing[region]``, else the whole clip. MorphError for a key of ``timing``
    that is neither a region nor an AU token among ``tokens``."""
    known = set(tokens) | {t.split("_")[0] for t in tokens}
    for key in timing:
        if key not in AU_REGIONS and key not in known:
            raise MorphError(f"{where}: {key!r} is neither a face region ({', '.join(AU_REGIONS)}) nor an AU of "
                             f"the expression keys ({', '.join(sorted(known)) or 'none'})")
    out = []
    for token in tokens:
        window = timing.get(token) or timing.get(token.split("_")[0]) or timing.get(region_of(token) or "")
        out.append(window or Window())
    return out


@dataclass(frozen=True)
class ExpressionTrack:
    """AU weights over time: a :class:`Track` of (n_tokens,) weight vectors, each channel on its
    :class:`Window` clock (module docstring)."""

    tokens: tuple[str, ...]
    track: Track
    windows: tuple[Window, ...] = ()

    def __post_init__(self):
        if not self.windows:
            object.__setattr__(self, "windows", tuple(Window() for _ in self.tokens))
        if len(self.windows) != len(self.tokens) or self.track.dim != len(self.tokens):
            raise MorphError("expression: one value and one timing window per AU token")

    @classmethod
    def from_weights(cls, times: Sequence[float], weights: Sequence[Mapping[str, float]], easing: str = "linear",
                     easings: Sequence[str | None] | None = None, timing: Mapping[str, Window] | None = None,
                     where: str = "expression") -> ExpressionTrack:
        """From one AU-weight mapping per key (AUs a key leaves out are 0 there)."""
        tokens = tuple(sorted({t for w in weights for t in w},
                              key=lambda t: (parse_token(t)[0], parse_token(t)[1] or "")))
        easings = easings or [None] * len(times)
        keys = tuple(Key(t, [float(w.get(tok, 0.0)) for tok in tokens], e) for t, w, e in zip(times, weights, easings))
        track = Track(where, keys, easing)
        return cls(tokens, track, tuple(channel_windows(tokens, timing or {}, f"{where}.timing")))

    def __call__(self, t: float) -> dict[str, float]:
        """token -> weight at normalised time ``t``."""
        return {tok: float(self.track(float(w(t)))[j]) for j, (tok, w) in enumerate(zip(self.tokens, self.windows))}


# ----------------------------------------------------------------------------- identity


@dataclass(frozen=True)
class IdentityKey:
    """An identity key frame: ``face`` (a source name) at ``strength`` relative to ``reference``
    (a source name; None with strength 1)."""

    t: float
    face: str
    strength: float = 1.0
    reference: str | None = None
    easing: str | None = None


def identity_track(name: str, keys: Sequence[IdentityKey], easing: str = "linear") -> tuple[tuple[str, ...], Track]:
    """(sources, Track of (n_sources,) affine weights) of identity key frames (module docstring).
    MorphError for a strength other than 1 without a reference, or a non-finite strength."""
    sources: list[str] = []
    for i, k in enumerate(keys, 1):
        if not math.isfinite(k.strength):
            raise MorphError(f"{name}: key {i} strength {k.strength!r} is not finite")
        if k.strength != 1.0 and k.reference is None:
            raise MorphError(f"{name}: key {i} has strength {k.strength:g} but no reference face (give reference = "
                             "\"mean\" or a face name)")
        for s in (k.face, k.reference):
            if s is not None and s not in sources:
                sources.append(s)
    out = []
    for k in keys:
        w = np.zeros(len(sources))
        w[sources.index(k.face)] += k.strength
        if k.reference is not None:
            w[sources.index(k.reference)] += 1.0 - k.strength
        out.append(Key(k.t, w, k.easing))
    return tuple(sources), Track(name, tuple(out), easing)


def mix_coefficients(weights: np.ndarray, sources: Sequence[Coefficients]) -> Coefficients:
    """``sum_j w_j c_j`` (affine weights (n,), sources' coefficients). Two sources at weights
    (0.5, 0.5) give exactly (bit for bit) the mean of the two coefficient vectors."""
    w = np.asarray(weights, np.float64)
    if len(w) != len(sources):
        raise MorphError(f"{len(w)} identity weights for {len(sources)} sources")
    shape = sum((wj * s.shape for wj, s in zip(w, sources)), np.zeros_like(sources[0].shape))
    texture = sum((wj * s.texture for wj, s in zip(w, sources)), np.zeros_like(sources[0].texture))
    return Coefficients(shape, texture)


def mix_arrays(weights: np.ndarray, arrays: Sequence[np.ndarray]) -> np.ndarray:
    """``sum_j w_j a_j`` in float64 (vertices, AU offsets, eye centres, textures of the sources);
    sources of weight 0 are skipped."""
    w = np.asarray(weights, np.float64)
    out = np.zeros(np.shape(arrays[0]), np.float64)
    for wj, a in zip(w, arrays):
        if wj != 0.0:
            out += wj * np.asarray(a, np.float64)
    return out


def mahalanobis(a: Coefficients, b: Coefficients, part: str = "both") -> float:
    """Model distance between two faces (module docstring): ``||c_a - c_b||`` of the shape
    coefficients (``part="shape"``), of the texture ones (``"texture"``) or of both together
    (``"both"``: ``sqrt(d_shape^2 + d_texture^2)``), in SD units."""
    if part not in ("both", "shape", "texture"):
        raise MorphError(f"part must be both, shape or texture, got {part!r}")
    ds = float(np.linalg.norm(a.shape - b.shape))
    dt = float(np.linalg.norm(a.texture - b.texture))
    return {"shape": ds, "texture": dt, "both": math.hypot(ds, dt)}[part]


def strengths(start: float, stop: float, steps: int) -> np.ndarray:
    """(steps,) equally spaced identity strengths from ``start`` to ``stop`` (e.g. -1, 1.5, 6:
    anti-face ... caricature), which give equal model-distance steps (:func:`continuum`)."""
    if not (isinstance(steps, int) and steps >= 2):
        raise MorphError(f"a continuum needs at least 2 steps, got {steps!r}")
    if not (math.isfinite(start) and math.isfinite(stop)) or start == stop:
        raise MorphError(f"continuum strengths must be finite and differ, got {start!r} .. {stop!r}")
    return np.linspace(float(start), float(stop), steps)


@dataclass(frozen=True)
class Continuum:
    """An identity-strength continuum ``reference + s (face - reference)``.

    strengths : (m,) float64; faces : the m coefficient pairs; distances : (m,) model distance of
    each step from the reference (both parts, SD units; ``|s| d(face, reference)``); steps :
    (m - 1,) distance between consecutive steps."""

    strengths: np.ndarray
    faces: tuple[Coefficients, ...]
    distances: np.ndarray = field(default_factory=lambda: np.zeros(0))
    steps: np.ndarray = field(default_factory=lambda: np.zeros(0))


def continuum(face: Coefficients, reference: Coefficients | None, values: Sequence[float]) -> Continuum:
    """The faces of an identity-strength continuum at strengths ``values`` (reference None: the
    model mean, zero coefficients). Equally spaced strengths give equal Mahalanobis steps."""
    values = np.asarray(values, np.float64)
    if values.ndim != 1 or not len(values) or not np.isfinite(values).all():
        raise MorphError("continuum strengths must be a non-empty list of finite numbers")
    if reference is None:
        reference = Coefficients(np.zeros_like(face.shape), np.zeros_like(face.texture))
    faces = tuple(reference + (face - reference).scaled(float(s)) for s in values)
    distances = np.array([mahalanobis(f, reference) for f in faces])
    steps = np.array([mahalanobis(a, b) for a, b in pairwise(faces)])
    return Continuum(values, faces, distances, steps)


# ----------------------------------------------------------------------------- frames


def frame_times(frames: int) -> np.ndarray:
    """(frames,) normalised times k / (frames - 1) (0 for a single frame)."""
    if not (isinstance(frames, int) and not isinstance(frames, bool) and frames >= 1):
        raise MorphError(f"frames must be an integer >= 1, got {frames!r}")
    if frames == 1:
        return np.zeros(1)
    return np.arange(frames) / (frames - 1)
