"""Reverse correlation ("classification images") in model space (issue 11 item 3), pure numpy.

A study draws seeded white noise in one low-dimensional **space** around a **base** face, shows
the observer faces made from ``base + noise`` and recovers, from the observer's answers, the
direction in that space that drove them (the classification image, CI).

Conventions (stated once, used by every public function here):

* **Spaces** (:data:`SPACES`): ``shape`` / ``texture``: the first ``k`` shape or texture
  components of the morphable model, **SD units** (:mod:`pipeline.model.pca`: +1 is one standard
  deviation of the training faces along that component); ``au``: blend-shape weights of a rig's AU
  tokens (0 neutral, 1 full action; :mod:`pipeline.model.facs`). Dimensions are named by
  ``labels``: ``shape_pc1`` ..., ``texture_pc1`` ..., or the AU tokens (``AU12_L``).
* **Noise**: ``noise = sigma * z``, ``z ~ N(0, I_k)`` from ``numpy.random.default_rng(seed)``, one
  row per trial (trial t = 1 ... n uses row t - 1), drawn as one ``(n, k)`` block, so the same seed
  and sizes give the same bytes; ``sigma`` is in the space's unit (SD units; AU weight).
* **Stimuli**: single images show ``base + noise``; two-alternative pairs (``pairs=True``) show
  the ``plus`` image ``base + noise`` and the ``minus`` image ``base - noise`` (the standard
  anti-correlated pair, Dotsch & Todorov 2012). In ``au`` space each stimulus is clipped to the
  weight range [0, 1] (a weight outside it is not an expression, :mod:`pipeline.model.facs`), so
  the **applied noise** of an image (what it really differs from the base by, ``clip(base +/-
  noise) - base``) may be smaller than the drawn noise; every analysis uses the applied noise,
  and the stimulus table lists it. In shape and texture space applied = drawn, and it is not
  clipped (faces far out look far out; choose ``sigma`` accordingly, ~1 SD is usual).
* **Classification image** (:func:`classification_image`), method ``"difference"`` (default):
  pairs: ``CI = mean(applied noise of the chosen image) - mean(applied noise of the unchosen
  image)`` over trials (for symmetric pairs that is twice the mean chosen noise, the CI of Dotsch
  & Todorov up to the factor 2); single images with a numeric response r (1 / 0 = yes / no, or a
  rating): ``CI = cov(noise, r) / var(r)``, which for 0/1 answers is ``mean(noise | 1) - mean(noise
  | 0)`` and for ratings the regression slope of the noise on the rating. Method
  ``"regression"``: ordinary least squares of the answer on the noise (pairs: y = +1 when the plus
  image was chosen, -1 otherwise, regressed on the plus-minus difference; single: the response
  regressed on the noise with an intercept), which undoes chance correlations between the drawn
  noise dimensions; it needs more trials than dimensions. Method ``"whitened"``: the difference CI
  through the inverse of the noise's covariance, ridged: ``CI_w = s (1 + l) (C + l s I)^-1 CI``,
  ``C`` the covariance of the applied noise over every image of the study (known by design, not
  estimated from the answers: :func:`noise_covariance`), ``s = trace(C) / k`` its mean variance,
  ``l =`` :data:`WHITEN_RIDGE`; for white noise (``C = s I``) it is the difference CI, for
  correlated noise (AU pulses) it undoes the correlation with less noise than ``regression``. All
  are in the space's unit and point toward the choices. ``z`` is each dimension of the difference
  CI divided by its standard error under the null hypothesis that the answers do not depend on the noise
  (``sqrt(sum_t w_t^2 x_t^2)`` for ``CI = sum_t w_t x_t``), so |z| > 1.96 is p < .05 per dimension.
* **Simulated observer** (:func:`simulate_observer`): the decision variable of an image is
  ``template . applied_noise + e`` with ``e ~ N(0, (internal_noise * sigma * ||template||)^2)``:
  ``internal_noise`` is the SD of the observer's internal noise in units of the SD of the
  template response to the external noise (0: a perfect template matcher; 1: internal as strong
  as external). Pairs: it chooses the image with the larger decision variable; single images: it
  answers 1 when its decision variable exceeds ``criterion``.
* **Dynamic variant** (:class:`DynamicStimulusSet`): noise on AU time curves. The clip's frames
  (:func:`pipeline.model.facs.frame_times`) are cut into ``n_bins`` equal time bins (frame k of n
  in bin ``floor(k * n_bins / n)``); each trial draws one noise value per bin and AU token, held
  constant over the bin's frames (a step at bin edges), added to the base curves (e.g. a
  :class:`pipeline.model.facs.Timeline` sample) and clipped to [0, 1]. The applied noise of a bin
  is the mean over its frames of ``clip(base + noise) - base``; the CI is computed as above on the
  flattened ``(n_bins * n_tokens)`` vector and reshaped to one row per time bin
  (:meth:`DynamicStimulusSet.per_bin`). That is the ``bins`` kind of noise.
* **Pulses** (:func:`make_pulse_stimuli`, the ``pulses`` kind; in the manner of Jack et al. 2012's
  4D generative face grammar): each image of a trial gets its own random AU curves, drawn in this
  order from ``default_rng(seed)`` per trial and side: the number of active AUs ``k`` uniform in
  1 ... ``max_aus``, the ``k`` tokens without replacement, then per active token (in token order)
  its peak weight ``U(min_peak, 1)``, apex time ``U(0, D)`` (``D`` the clip's last frame time, s),
  rise ``U(0.1, 0.5) D``, hold ``U(0, 0.25) D`` and fall ``U(0.1, 0.5) D``: the
  :class:`pipeline.model.facs.Envelope` ``(apex - rise, apex, apex + hold, apex + hold + fall,
  peak)`` (smoothstep), sampled at the frame times and added to the base curves, clipped to [0, 1].
  A pair's two images are independent draws (not ``+/-`` of one draw: a pulse has no negative).
  ``pulses`` keeps each (trial, side, token)'s envelope times and peak (peak 0: inactive);
  applied noise and the CI per time bin as for the bins kind. ``sigma`` is then not a drawing
  parameter but the SD of the applied per-bin values (recorded), and the simulated observer's
  internal noise is scaled by the SD of its template response over the trials
  (:meth:`DynamicStimulusSet.response_sd`), since pulse values correlate across bins. The
  difference CI of correlated noise is the template seen through that correlation (``cov @
  template``); the ``whitened`` and ``regression`` methods undo it (benchmarks/bench_revcorr.py
  measures all three).

Files (:func:`write_stimulus_table`, :func:`read_stimulus_table`, :func:`read_responses`):
``stimuli.npz`` holds the study (the authority for analysis); ``stimuli.csv`` lists one row per
image, ``trial,side,image,<label>...`` with the applied noise (side ``plus`` / ``minus``, or
``single``). A responses CSV has a ``trial`` column and ``chosen`` (pairs: the chosen image's file
name, with or without a folder, or a file name that holds its stem between ``_`` / ``.``, as a
design render's ``<identity>_trial0001_plus_...png`` does, or its side ``plus`` / ``minus`` / ``+`` /
``-``) or ``response`` (single images: a number). A dynamic study's ``stimuli.npz`` holds the
:class:`DynamicStimulusSet`; its ``stimuli.csv`` lists one row per video with the AU curves' recipe
(:func:`dynamic_csv`) and ``curves.csv`` every frame's weights (:func:`curves_csv`); responses name
the chosen video (``trial0001_plus.mp4``) or its side as for images.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

#: Noise spaces.
SPACES = ("shape", "texture", "au")
#: Image sides of a pair, in column order of ``StimulusSet.images``; ``single`` for single images.
SIDES = ("plus", "minus")
SINGLE = "single"
#: Classification-image methods.
METHODS = ("difference", "regression", "whitened")
#: Ridge of the whitened CI, in units of the noise's mean variance (module conventions): of 0, 0.05,
#: 0.1 and 0.3, 0.3 gave the highest worst-seed recovery over the dynamic pulse studies of
#: benchmarks/bench_revcorr.py (6 and 12 AUs x 4 bins, internal noise 1 and 2, 2,000 pairs).
WHITEN_RIDGE = 0.3
#: What a responses CSV may say for a side.
_SIDE_WORDS = {"plus": 0, "+": 0, "minus": 1, "-": 1}
#: Version of the stimuli.npz layout.
FORMAT = 1


class RevcorrError(InputError):
    """A reverse-correlation study, stimulus table or responses file that cannot be used (one line)."""


def _check_positive(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) or \
            not math.isfinite(value) or value <= 0:
        raise RevcorrError(f"{what} must be a finite number > 0, got {value!r}")
    return float(value)


def _check_trials(n_trials) -> int:
    if isinstance(n_trials, bool) or not isinstance(n_trials, (int, np.integer)) or n_trials < 1:
        raise RevcorrError(f"number of trials must be an integer >= 1, got {n_trials!r}")
    return int(n_trials)


def image_names(n_trials: int, pairs: bool, prefix: str = "trial", suffix: str = ".png") -> np.ndarray:
    """(n, 2) or (n, 1) str file names: ``trial0001_plus.png`` / ``trial0001_minus.png`` or
    ``trial0001.png`` (at least 4 digits, more when n needs them)."""
    digits = max(4, len(str(n_trials)))
    if pairs:
        return np.array([[f"{prefix}{t:0{digits}d}_{s}{suffix}" for s in SIDES] for t in range(1, n_trials + 1)])
    return np.array([[f"{prefix}{t:0{digits}d}{suffix}"] for t in range(1, n_trials + 1)])


def draw_noise(n_trials: int, k: int, sigma: float, seed: int) -> np.ndarray:
    """(n, k) float64 ``sigma * N(0, 1)`` from ``default_rng(seed)`` (module conventions)."""
    return _check_positive(sigma, "sigma") * np.random.default_rng(seed).standard_normal((n_trials, k))


class _Trials:
    """What both kinds of study derive from ``noise`` (first axis: trials) and ``pairs``."""

    @property
    def n_trials(self) -> int:
        return len(self.noise)

    @property
    def trials(self) -> np.ndarray:
        """(n,) int64 trial numbers 1 ... n."""
        return np.arange(1, self.n_trials + 1, dtype=np.int64)

    @property
    def sides(self) -> tuple[str, ...]:
        return SIDES if self.pairs else (SINGLE,)


@dataclass(frozen=True, eq=False)
class StimulusSet(_Trials):
    """A static study.

    space : one of :data:`SPACES`; labels : (k,) str dimension names; base : (k,) float64 the base
    face in the space (SD-unit coefficients or AU weights); noise : (n, k) float64 drawn noise
    (row t - 1 = trial t); sigma, seed : how it was drawn; pairs : two-alternative pairs or single
    images; images : (n, 2) str (plus, minus) or (n, 1) file names; bounds : (lo, hi) the space's
    clip range ((0, 1) for au, (-inf, inf) otherwise); meta : free text recorded with the study
    (base face, model), str -> str.
    """

    space: str
    labels: np.ndarray
    base: np.ndarray
    noise: np.ndarray
    sigma: float
    seed: int
    pairs: bool
    images: np.ndarray
    bounds: tuple[float, float] = (-math.inf, math.inf)
    meta: dict = field(default_factory=dict)

    def vectors(self, side: int = 0) -> np.ndarray:
        """(n, k) float64 the stimuli in the space: ``clip(base + noise)`` (side 0) or
        ``clip(base - noise)`` (side 1, pairs only)."""
        sign = -1.0 if side else 1.0
        return np.clip(self.base + sign * self.noise, *self.bounds)

    def applied(self, side: int = 0) -> np.ndarray:
        """(n, k) float64 applied noise of side ``side``: ``vectors(side) - base``."""
        return self.vectors(side) - self.base

    def response_sd(self, template: np.ndarray) -> float:
        """SD of the template response to the drawn noise, ``sigma * ||template||`` (the unit of the
        simulated observer's internal noise)."""
        return self.sigma * float(np.linalg.norm(template))


def make_stimuli(space: str, base, labels, n_trials: int, sigma: float = 1.0, seed: int = 0,
                 pairs: bool = False, meta: dict | None = None) -> StimulusSet:
    """Seeded noise stimuli around ``base`` (k,) in ``space`` (module conventions).

    For ``au`` the base weights must lie in [0, 1]. RevcorrError naming the bad value."""
    if space not in SPACES:
        raise RevcorrError(f"space must be one of {', '.join(SPACES)}, got {space!r}")
    n_trials = _check_trials(n_trials)
    base = np.asarray(base, np.float64).reshape(-1)
    labels = np.asarray([str(x) for x in labels])
    if len(labels) != len(base) or len(base) == 0:
        raise RevcorrError(f"{len(labels)} labels for a base of {len(base)} dimensions (need equal, >= 1)")
    if len(set(labels.tolist())) != len(labels):
        raise RevcorrError("dimension labels must be unique")
    if not np.isfinite(base).all():
        raise RevcorrError(f"base {labels[np.flatnonzero(~np.isfinite(base))[0]]} is not finite")
    bounds = (0.0, 1.0) if space == "au" else (-math.inf, math.inf)
    outside = np.flatnonzero((base < bounds[0]) | (base > bounds[1]))
    if outside.size:
        raise RevcorrError(f"base weight {labels[outside[0]]}={base[outside[0]]:g} is outside [0, 1]")
    noise = draw_noise(n_trials, len(base), sigma, seed)
    return StimulusSet(space, labels, base, noise, float(sigma), int(seed), bool(pairs),
                       image_names(n_trials, pairs), bounds, dict(meta or {}))


# ----------------------------------------------------------------------------- dynamic variant


def frame_bins(n_frames: int, n_bins: int) -> np.ndarray:
    """(n_frames,) int64 bin of each frame: ``floor(k * n_bins / n_frames)`` (equal time bins)."""
    if isinstance(n_bins, bool) or not isinstance(n_bins, (int, np.integer)) or n_bins < 1 or n_bins > n_frames:
        raise RevcorrError(f"{n_bins} time bins for {n_frames} frames (need 1 <= bins <= frames)")
    return (np.arange(n_frames, dtype=np.int64) * n_bins) // n_frames


#: Kinds of dynamic noise (module conventions): per-bin white noise, or random AU pulses.
DYNAMIC_KINDS = ("pulses", "bins")
#: Pulse timing ranges, in units of the clip's duration D (module conventions, Pulses).
PULSE_RISE, PULSE_HOLD, PULSE_FALL = (0.1, 0.5), (0.0, 0.25), (0.1, 0.5)
#: Smallest peak weight of a pulse (peaks are U(PULSE_MIN_PEAK, 1) unless asked otherwise).
PULSE_MIN_PEAK = 0.25


@dataclass(frozen=True, eq=False)
class DynamicStimulusSet(_Trials):
    """A study on AU time curves (module conventions, "Dynamic variant" and "Pulses").

    tokens : (m,) str AU tokens; base_curves : (f, m) float64 base weights per frame in [0, 1];
    bins : (f,) int64 time bin of each frame; noise : bins kind: (n, n_bins, m) float64 drawn noise
    per trial, bin and token; pulses kind: (n, sides, f, m) float64 the drawn pulse weights per
    frame; fps : frame rate (str, exact, e.g. "30" or "30000/1001"); sigma, seed, pairs, images as
    in :class:`StimulusSet`; pulses : pulses kind only, (n, sides, m, 5) float64 each envelope's
    onset start, apex start, apex end, offset end (s) and peak (0: the token is not active);
    meta : free text recorded with the study (base rig, expression), str -> str.
    """

    tokens: np.ndarray
    base_curves: np.ndarray
    bins: np.ndarray
    noise: np.ndarray
    sigma: float
    seed: int
    pairs: bool
    images: np.ndarray
    fps: str = "30"
    pulses: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return "bins" if self.pulses is None else "pulses"

    @property
    def n_frames(self) -> int:
        return len(self.base_curves)

    @property
    def n_bins(self) -> int:
        return int(self.bins[-1]) + 1

    @property
    def labels(self) -> np.ndarray:
        """(n_bins * m,) str ``AU12@bin0`` ... in flattened (bin, token) order."""
        return np.array([f"{t}@bin{b}" for b in range(self.n_bins) for t in self.tokens])

    def _frame_noise(self, side: int) -> np.ndarray:
        """(n, f, m) float64 what is added to the base curves per frame, before the clip."""
        if self.pulses is not None:
            return self.noise[:, side]
        return (-1.0 if side else 1.0) * self.noise[:, self.bins]

    def curves(self, trial: int, side: int = 0) -> np.ndarray:
        """(f, m) float64 weights per frame of ``trial`` (1-based), side 0 (plus / single) or 1."""
        return np.clip(self.base_curves + self._frame_noise(side)[trial - 1], 0.0, 1.0)

    def samples(self, trial: int, side: int = 0):
        """:meth:`curves` as :class:`pipeline.model.facs.Samples` (exact fps, the tokens as columns), so
        ``.usd_time_samples()`` animates a rig with them (``SkelAnimation.blendShapeWeights``)."""
        from pipeline.model.facs import Samples, parse_fps

        return Samples(parse_fps(self.fps), tuple(self.tokens.tolist()), self.curves(trial, side))

    def bin_means(self, per_frame: np.ndarray) -> np.ndarray:
        """(..., f, m) per-frame values -> (..., n_bins, m) their mean over each time bin's frames."""
        per_frame = np.asarray(per_frame, np.float64)
        counts = np.bincount(self.bins, minlength=self.n_bins).astype(np.float64)
        sums = np.zeros(per_frame.shape[:-2] + (self.n_bins, per_frame.shape[-1]))
        np.add.at(sums, (..., self.bins, slice(None)), per_frame)
        return sums / counts[:, None]

    def applied(self, side: int = 0) -> np.ndarray:
        """(n, n_bins * m) float64 per-bin mean of the applied noise (flattened bin-major)."""
        per_frame = np.clip(self.base_curves + self._frame_noise(side), 0.0, 1.0) - self.base_curves
        return self.bin_means(per_frame).reshape(self.n_trials, -1)

    def per_bin(self, flat: np.ndarray) -> np.ndarray:
        """A flattened (n_bins * m,) vector (a CI) as (n_bins, m)."""
        return np.asarray(flat).reshape(self.n_bins, len(self.tokens))

    def frame_curves(self, per_bin: np.ndarray) -> np.ndarray:
        """(n_bins, m) values per time bin -> (f, m) per frame (constant within a bin)."""
        return np.asarray(per_bin, np.float64).reshape(self.n_bins, len(self.tokens))[self.bins]

    def bin_edges(self) -> np.ndarray:
        """(n_bins, 2) float64 seconds: the first and last frame time of each bin."""
        from pipeline.model.facs import parse_fps

        times = np.arange(self.n_frames) / float(parse_fps(self.fps))
        return np.array([[times[self.bins == b][0], times[self.bins == b][-1]] for b in range(self.n_bins)])

    def response_sd(self, template: np.ndarray) -> float:
        """SD of the template response to the external noise (the unit of the simulated
        observer's internal noise): bins kind ``sigma * ||template||``; pulses: its SD over the
        trials' (first-side) applied noise."""
        if self.pulses is None:
            return self.sigma * float(np.linalg.norm(template))
        return float(np.std(self.applied(0) @ template))


def _check_curves(tokens, base_curves) -> tuple[np.ndarray, np.ndarray]:
    tokens = np.asarray([str(t) for t in tokens])
    base_curves = np.asarray(base_curves, np.float64)
    if len(tokens) == 0 or len(set(tokens.tolist())) != len(tokens):
        raise RevcorrError(f"the AU tokens must be unique and at least one, got {', '.join(tokens) or 'none'}")
    if base_curves.ndim != 2 or base_curves.shape[1] != len(tokens) or len(base_curves) == 0:
        raise RevcorrError(f"base curves {base_curves.shape} must be (frames, {len(tokens)} tokens)")
    if not (np.isfinite(base_curves).all() and (base_curves >= 0).all() and (base_curves <= 1).all()):
        raise RevcorrError("base curve weights must lie in [0, 1]")
    return tokens, base_curves


def make_dynamic_stimuli(tokens, base_curves, n_bins: int, n_trials: int, sigma: float = 0.2, seed: int = 0,
                         pairs: bool = True, fps="30", meta: dict | None = None) -> DynamicStimulusSet:
    """Noise on AU time curves: ``base_curves`` (f, m) weights in [0, 1] per frame for ``tokens``
    (e.g. ``facs.Timeline(...).sample(fps, duration, tokens).weights``), ``n_bins`` time bins."""
    tokens, base_curves = _check_curves(tokens, base_curves)
    n_trials = _check_trials(n_trials)
    bins = frame_bins(len(base_curves), int(n_bins))
    noise = draw_noise(n_trials, int(n_bins) * len(tokens), sigma, seed).reshape(n_trials, int(n_bins), len(tokens))
    return DynamicStimulusSet(tokens, base_curves, bins, noise, float(sigma), int(seed), bool(pairs),
                              image_names(n_trials, pairs, suffix=".mp4"), str(fps), None, dict(meta or {}))


def make_pulse_stimuli(tokens, base_curves, n_bins: int, n_trials: int, seed: int = 0, pairs: bool = True,
                       fps="30", max_aus: int | None = None, min_peak: float = PULSE_MIN_PEAK,
                       meta: dict | None = None) -> DynamicStimulusSet:
    """Random AU pulses on ``base_curves`` (f, m) for ``tokens`` (module conventions, Pulses):
    1 ... ``max_aus`` (default min(3, m)) active AUs per image, peaks ``U(min_peak, 1)``."""
    from pipeline.model.facs import Envelope, parse_fps

    tokens, base_curves = _check_curves(tokens, base_curves)
    n_trials = _check_trials(n_trials)
    bins = frame_bins(len(base_curves), int(n_bins))
    m = len(tokens)
    max_aus = min(3, m) if max_aus is None else max_aus
    if isinstance(max_aus, bool) or not isinstance(max_aus, (int, np.integer)) or not 1 <= max_aus <= m:
        raise RevcorrError(f"active AUs per image must be an integer 1-{m} (the study's AUs), got {max_aus!r}")
    if not 0 <= min_peak <= 1:
        raise RevcorrError(f"smallest pulse peak must lie in [0, 1], got {min_peak!r}")
    rate = parse_fps(fps)
    times = np.arange(len(base_curves)) / float(rate)
    duration = float(times[-1]) if len(times) > 1 else 1.0 / float(rate)
    sides = 2 if pairs else 1
    rng = np.random.default_rng(seed)
    pulses = np.zeros((n_trials, sides, m, 5))
    noise = np.zeros((n_trials, sides, len(times), m))
    for t in range(n_trials):
        for side in range(sides):
            k = int(rng.integers(1, max_aus + 1))
            for j in np.sort(rng.choice(m, size=k, replace=False)):
                peak = rng.uniform(min_peak, 1.0)
                apex = rng.uniform(0.0, duration)
                rise, hold, fall = (rng.uniform(*r) * duration for r in (PULSE_RISE, PULSE_HOLD, PULSE_FALL))
                envelope = Envelope(apex - rise, apex, apex + hold, apex + hold + fall, peak)
                pulses[t, side, j] = (envelope.onset_start, envelope.apex_start, envelope.apex_end,
                                      envelope.offset_end, peak)
                noise[t, side, :, j] = envelope(times)
    stimuli = DynamicStimulusSet(tokens, base_curves, bins, noise, 0.0, int(seed), bool(pairs),
                                 image_names(n_trials, pairs, suffix=".mp4"), str(fps), pulses, dict(meta or {}))
    sigma = float(np.std(np.concatenate([stimuli.applied(s) for s in range(sides)])))
    return replace(stimuli, sigma=sigma)


# ----------------------------------------------------------------------------- observer and CI


def _template(stimuli, template) -> np.ndarray:
    template = np.asarray(template, np.float64).reshape(-1)
    k = stimuli.applied(0).shape[1]
    if template.shape != (k,):
        raise RevcorrError(f"template has {template.size} values, the stimuli {k} dimensions")
    if not np.isfinite(template).all() or not np.any(template):
        raise RevcorrError("template must be finite and not all zero")
    return template


def simulate_observer(stimuli, template, internal_noise: float = 1.0, seed: int = 0,
                      criterion: float | None = None) -> np.ndarray:
    """Answers of a template observer (module conventions) to ``stimuli`` (a :class:`StimulusSet`
    or :class:`DynamicStimulusSet`); template : (k,) in the stimuli's (flattened) space. criterion
    (single images; None: 0 for a static study, whose noise is centred on the base, and the median
    template response over the trials for a dynamic one, whose clipped or pulse noise is not).

    Returns (n,) int64: pairs: the chosen side (0 plus, 1 minus); single: the response 1 / 0."""
    template = _template(stimuli, template)
    if internal_noise < 0 or not math.isfinite(internal_noise):
        raise RevcorrError(f"internal noise must be a finite number >= 0, got {internal_noise!r}")
    rng = np.random.default_rng(seed)
    sd = float(internal_noise) * stimuli.response_sd(template)
    n = stimuli.n_trials
    if stimuli.pairs:
        d = np.stack([stimuli.applied(s) @ template for s in (0, 1)], 1) + sd * rng.standard_normal((n, 2))
        return (d[:, 1] > d[:, 0]).astype(np.int64)
    response = stimuli.applied(0) @ template
    if criterion is None:
        criterion = 0.0 if isinstance(stimuli, StimulusSet) else float(np.median(response))
    d = response + sd * rng.standard_normal(n)
    return (d > criterion).astype(np.int64)


@dataclass(frozen=True, eq=False)
class ClassificationImage:
    """ci : (k,) float64 the classification image in the space's unit (module conventions);
    z : (k,) float64 its per-dimension z under the null (difference weights); labels : (k,) str;
    method; n_trials : trials used."""

    ci: np.ndarray
    z: np.ndarray
    labels: np.ndarray
    method: str
    n_trials: int


def _weights(stimuli, answers, rows) -> tuple[np.ndarray, np.ndarray]:
    """(w (n,), x (n, k)) with difference CI = w @ x (module conventions)."""
    answers = np.asarray(answers, np.float64)
    if stimuli.pairs:
        x = stimuli.applied(0)[rows] - stimuli.applied(1)[rows]
        if not np.isin(answers, (0, 1)).all():
            raise RevcorrError("pair answers must be sides 0 (plus) or 1 (minus)")
        return (1.0 - 2.0 * answers) / len(rows), x
    x = stimuli.applied(0)[rows]
    centred = answers - answers.mean()
    ss = float(centred @ centred)
    if ss == 0:
        raise RevcorrError(f"all {len(rows)} responses are equal ({answers[0]:g}): no classification image")
    return centred / ss, x


def classification_image(stimuli, answers, trials=None, method: str = "difference") -> ClassificationImage:
    """The CI of ``answers`` (n,) to ``stimuli`` (module conventions).

    answers : pairs: chosen side 0 (plus) / 1 (minus); single: numeric responses. trials : (n,)
    1-based trial numbers of the answers (None: all trials in order, answers[t - 1] for trial t)."""
    if method not in METHODS:
        raise RevcorrError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    answers = np.asarray(answers, np.float64).reshape(-1)
    rows = stimuli.trials - 1 if trials is None else np.asarray(trials, np.int64) - 1
    if len(rows) != len(answers) or len(rows) == 0:
        raise RevcorrError(f"{len(answers)} answers for {len(rows)} trials (need equal, >= 1)")
    w, x = _weights(stimuli, answers, rows)
    ci = w @ x
    se = np.sqrt((w[:, None] ** 2 * x**2).sum(0))
    z = np.divide(ci, se, out=np.zeros_like(ci), where=se > 0)
    if method == "regression":
        if len(rows) <= x.shape[1] + 1:
            raise RevcorrError(f"regression needs more trials than dimensions ({len(rows)} trials, "
                               f"{x.shape[1]} dimensions); use the difference method")
        if stimuli.pairs:
            y, design = 1.0 - 2.0 * answers, x
            beta = np.linalg.lstsq(design, y, rcond=None)[0]
        else:
            design = np.column_stack([np.ones(len(rows)), x])
            beta = np.linalg.lstsq(design, answers, rcond=None)[0][1:]
        ci = beta
    if method == "whitened":
        cov = noise_covariance(stimuli)
        scale = float(np.trace(cov)) / len(cov)
        if scale > 0:
            ci = scale * (1.0 + WHITEN_RIDGE) * np.linalg.solve(cov + WHITEN_RIDGE * scale * np.eye(len(cov)), ci)
    return ClassificationImage(ci, z, stimuli.labels, method, len(rows))


def noise_covariance(stimuli) -> np.ndarray:
    """(k, k) float64 covariance of the applied noise over every image of the study (all trials,
    every side): what the whitened CI divides out (module conventions)."""
    x = np.concatenate([stimuli.applied(s) for s in range(len(stimuli.sides))])
    return np.atleast_2d(np.cov(x, rowvar=False))


def correlation(a, b) -> float:
    """Pearson correlation of two vectors (the template-recovery figure)."""
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    a, b = a - a.mean(), b - b.mean()
    denom = float(np.linalg.norm(a) * np.linalg.norm(b))
    return float(a @ b / denom) if denom > 0 else 0.0


def recovery_curve(stimuli, template, trial_counts=(100, 200, 500, 1000, 2000), internal_noise: float = 1.0,
                   seed: int = 0, method: str = "difference") -> dict[int, float]:
    """{n: correlation of the CI from the first n trials with the template} for a simulated observer."""
    answers = simulate_observer(stimuli, template, internal_noise, seed)
    out = {}
    for n in trial_counts:
        if n > stimuli.n_trials:
            raise RevcorrError(f"{n} trials asked, the stimuli have {stimuli.n_trials}")
        ci = classification_image(stimuli, answers[:n], np.arange(1, n + 1), method)
        out[int(n)] = correlation(ci.ci, template)
    return out


# ----------------------------------------------------------------------------- files


def stimulus_csv(stimuli: StimulusSet) -> str:
    """One row per image: ``trial,side,image,<labels...>`` with the applied noise (exact repr)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["trial", "side", "image", *stimuli.labels.tolist()])
    applied = [stimuli.applied(s) for s in range(len(stimuli.sides))]
    for t in stimuli.trials:
        for s, side in enumerate(stimuli.sides):
            writer.writerow([int(t), side, stimuli.images[t - 1, s], *(repr(float(v)) for v in applied[s][t - 1])])
    return buffer.getvalue()


def _meta_arrays(meta: dict) -> dict:
    return {"meta_keys": np.array(list(meta), dtype=str), "meta_values": np.array([str(v) for v in meta.values()],
                                                                                  dtype=str)}


def dynamic_csv(stimuli: DynamicStimulusSet) -> str:
    """One row per video: ``trial,side,video,frames,fps,aus``; ``aus`` is JSON {token: [onset
    start, apex start, apex end, offset end (s), peak]} of the active pulses (pulses kind) or
    {token: [noise per bin]} (bins kind; the minus side's is the negated noise). The per-frame
    weights are in ``curves.csv`` (:func:`curves_csv`)."""
    import json

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["trial", "side", "video", "frames", "fps", "aus"])
    for t in stimuli.trials:
        for s, side in enumerate(stimuli.sides):
            if stimuli.pulses is not None:
                aus = {tok: [float(v) for v in p] for tok, p in zip(stimuli.tokens.tolist(), stimuli.pulses[t - 1, s])
                       if p[4] > 0}
            else:
                sign = -1.0 if s else 1.0
                aus = {tok: [sign * float(v) for v in stimuli.noise[t - 1, :, j]]
                       for j, tok in enumerate(stimuli.tokens.tolist())}
            writer.writerow([int(t), side, stimuli.images[t - 1, s], stimuli.n_frames, stimuli.fps, json.dumps(aus)])
    return buffer.getvalue()


def curves_csv(stimuli: DynamicStimulusSet) -> str:
    """The weights every video shows: ``trial,side,frame,time_s,bin,<tokens>`` (exact repr)."""
    from pipeline.model.facs import parse_fps

    rate = float(parse_fps(stimuli.fps))
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["trial", "side", "frame", "time_s", "bin", *stimuli.tokens.tolist()])
    for t in stimuli.trials:
        for s, side in enumerate(stimuli.sides):
            for k, row in enumerate(stimuli.curves(int(t), s)):
                writer.writerow([int(t), side, k, repr(k / rate), int(stimuli.bins[k]), *(repr(float(v)) for v in row)])
    return buffer.getvalue()


def save_stimulus_npz(path: str | os.PathLike, stimuli) -> None:
    """Write the study's ``.npz`` to ``path`` (not atomic: callers stage it, as
    :func:`write_stimulus_table` does)."""
    if isinstance(stimuli, DynamicStimulusSet):
        with open(path, "wb") as handle:
            np.savez(handle, format=np.int64(FORMAT), dynamic=np.array(stimuli.kind), tokens=stimuli.tokens,
                     base_curves=stimuli.base_curves, bins=stimuli.bins, noise=stimuli.noise,
                     sigma=np.float64(stimuli.sigma), seed=np.int64(stimuli.seed), pairs=np.bool_(stimuli.pairs),
                     images=stimuli.images, fps=np.array(stimuli.fps),
                     pulses=stimuli.pulses if stimuli.pulses is not None else np.zeros(0),
                     **_meta_arrays(stimuli.meta))
        return
    with open(path, "wb") as handle:
        np.savez(handle, format=np.int64(FORMAT), space=np.array(stimuli.space), labels=stimuli.labels,
                 base=stimuli.base, noise=stimuli.noise, sigma=np.float64(stimuli.sigma),
                 seed=np.int64(stimuli.seed), pairs=np.bool_(stimuli.pairs), images=stimuli.images,
                 bounds=np.array(stimuli.bounds, np.float64), meta_keys=np.array(list(stimuli.meta), dtype=str),
                 meta_values=np.array([str(v) for v in stimuli.meta.values()], dtype=str))


def write_stimulus_table(folder: str | os.PathLike, stimuli, staging=None) -> tuple[Path, Path]:
    """Write ``folder/stimuli.npz`` (the study) and ``folder/stimuli.csv`` together, atomically
    (into ``staging``, a :class:`pipeline.atomic.Staging`, when given: they then appear with the
    rest of that batch); returns both paths. A dynamic study's table is :func:`dynamic_csv`, and
    ``folder/curves.csv`` (:func:`curves_csv`) is written with it."""
    from pipeline.atomic import Staging

    if staging is None:
        with Staging() as batch:
            return write_stimulus_table(folder, stimuli, batch)
    folder = Path(folder)
    dynamic = isinstance(stimuli, DynamicStimulusSet)
    text = (dynamic_csv(stimuli) if dynamic else stimulus_csv(stimuli)).encode("utf-8")
    if dynamic:
        curves = curves_csv(stimuli).encode("utf-8")
        staging.write(folder / "curves.csv", lambda tmp: tmp.write_bytes(curves))
    npz = staging.write(folder / "stimuli.npz", lambda tmp: save_stimulus_npz(tmp, stimuli))
    table = staging.write(folder / "stimuli.csv", lambda tmp: tmp.write_bytes(text))
    return npz, table


def read_stimulus_table(path: str | os.PathLike):
    """A study written by :func:`write_stimulus_table` (``stimuli.npz`` or its folder): a
    :class:`StimulusSet` or a :class:`DynamicStimulusSet`."""
    path = Path(path)
    if path.is_dir():
        path = path / "stimuli.npz"
    if not path.is_file():
        raise RevcorrError("no stimulus table (run `facestim revcorr stimuli` first)", path)
    try:
        with np.load(path, allow_pickle=False) as data:
            if int(data["format"]) != FORMAT:
                raise RevcorrError(f"stimulus table format {int(data['format'])} (this facestim reads {FORMAT})", path)
            meta = dict(zip(data["meta_keys"].tolist(), data["meta_values"].tolist()))
            if "dynamic" in data:
                pulses = data["pulses"] if str(data["dynamic"]) == "pulses" else None
                return DynamicStimulusSet(data["tokens"], data["base_curves"], data["bins"], data["noise"],
                                          float(data["sigma"]), int(data["seed"]), bool(data["pairs"]),
                                          data["images"], str(data["fps"]), pulses, meta)
            return StimulusSet(str(data["space"]), data["labels"], data["base"], data["noise"], float(data["sigma"]),
                               int(data["seed"]), bool(data["pairs"]), data["images"],
                               tuple(float(b) for b in data["bounds"]), meta)
    except (OSError, ValueError, KeyError) as exc:
        raise RevcorrError(f"not a stimulus table ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})",
                           path) from None


def responses_csv(stimuli, answers) -> str:
    """A responses CSV for ``answers`` (simulated or collected): ``trial,chosen`` with the chosen
    image's file name (pairs) or ``trial,response`` (single)."""
    lines = ["trial,chosen" if stimuli.pairs else "trial,response"]
    for t, a in zip(stimuli.trials, np.asarray(answers)):
        lines.append(f"{t},{stimuli.images[t - 1, int(a)]}" if stimuli.pairs else f"{t},{float(a):g}")
    return "\n".join(lines) + "\n"


def _chosen_side(value: str, names: list[str]) -> int | None:
    """Index of the image ``value`` names (module docstring, Files), None when it names neither."""
    base = os.path.basename(value.replace("\\", "/"))
    if base in names:
        return names.index(base)
    padded = "_" + os.path.splitext(base)[0] + "_"
    hits = [i for i, n in enumerate(names) if f"_{os.path.splitext(n)[0]}_" in padded]
    return hits[0] if len(hits) == 1 else None


def parse_responses(text: str, stimuli, path: str | os.PathLike = "responses.csv",
                    allow_missing: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(trials (n,) int64, answers (n,) float64) of a responses CSV checked against ``stimuli``.

    RevcorrError naming ``path`` and the first row whose trial does not match the stimuli: an
    unknown or repeated trial, a chosen image that is not one of the trial's, a non-numeric
    response; or the first stimulus trial without an answer (unless ``allow_missing``)."""
    reader = csv.DictReader(io.StringIO(text))
    columns = [c.strip().lower() for c in (reader.fieldnames or [])]
    want = "chosen" if stimuli.pairs else "response"
    if "trial" not in columns or want not in columns:
        kind = "pairs: trial,chosen (image file or plus/minus)" if stimuli.pairs else "single images: trial,response"
        raise RevcorrError(f"needs columns trial and {want} ({kind}); has {', '.join(columns) or 'none'}", path)
    reader.fieldnames = columns
    n = stimuli.n_trials
    seen: dict[int, int] = {}
    trials, answers = [], []
    for line, row in enumerate(reader, start=2):
        raw = (row.get("trial") or "").strip()
        try:
            trial = int(raw)
        except ValueError:
            raise RevcorrError(f"line {line}: trial {raw!r} is not a trial number (the stimuli have trials "
                               f"1-{n})", path) from None
        if not 1 <= trial <= n:
            raise RevcorrError(f"line {line}: trial {trial} is not in the stimuli (trials 1-{n})", path)
        if trial in seen:
            raise RevcorrError(f"line {line}: trial {trial} is answered twice (first on line {seen[trial]})", path)
        seen[trial] = line
        value = (row.get(want) or "").strip()
        if stimuli.pairs:
            names = [str(x) for x in stimuli.images[trial - 1]]
            answer = _SIDE_WORDS.get(value.lower(), _chosen_side(value, names))
            if answer is None:
                raise RevcorrError(f"line {line}: trial {trial}: chosen {value!r} is neither of its images "
                                   f"({' / '.join(names)}) nor plus/minus", path)
        else:
            try:
                answer = float(value)
            except ValueError:
                raise RevcorrError(f"line {line}: trial {trial}: response {value!r} is not a number", path) from None
            if not math.isfinite(answer):
                raise RevcorrError(f"line {line}: trial {trial}: response {value!r} is not finite", path)
        trials.append(trial)
        answers.append(answer)
    if not trials:
        raise RevcorrError("holds no responses", path)
    if not allow_missing and len(trials) < n:
        missing = next(t for t in range(1, n + 1) if t not in seen)
        raise RevcorrError(f"trial {missing} of the stimuli has no response ({len(trials)} of {n} trials answered)",
                           path)
    return np.array(trials, np.int64), np.array(answers, np.float64)


def read_responses(path: str | os.PathLike, stimuli, allow_missing: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """:func:`parse_responses` of the file ``path`` (RevcorrError when unreadable)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise RevcorrError(f"cannot read the responses ({getattr(exc, 'strerror', None) or type(exc).__name__})",
                           path) from None
    return parse_responses(text, stimuli, path, allow_missing)
