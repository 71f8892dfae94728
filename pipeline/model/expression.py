"""The generic expression model (paper section 3.1, the Galatea role): a neutral head with FACS
Action Units as linear blend shapes, pure numpy.

Conventions (stated once; every source and the USD format follow them):

* **Frame**: the normalised face frame of :mod:`pipeline.geometry.normalize`, rigid method (no
  scaling): millimetres, origin at the centre of the four reference points (outer eye corners and
  mouth corners), +Z out of the face, +X from the subject's right outer eye corner toward the left
  one, +Y = Z x X (up). So **+x is the subject's own left**. Each source is put there from its own
  reference landmarks by :func:`to_normalised_frame` (a rotation and a translation; offsets are
  rotated only).
* **Vertices** ``(n, 3) float32`` mm and **AU offsets** ``(n, 3) float32`` mm per unit weight:
  ``points = vertices + sum_au w_au * aus[au]`` (:meth:`GenericExpressionModel.evaluate`, float64).
  Weights are 0-1 (0 neutral, 1 the source's full action).
* **Tokens** (DESIGN.md): ``AU01`` ... ``AU66``, zero-padded FACS number, with ``_L`` / ``_R`` for
  the subject's own left / right side: ``AU12_L`` pulls the subject's left mouth corner (the one
  at +x). Where a source has both sides of an AU, the bilateral token is their sum
  (``AU12 = AU12_L + AU12_R``): weight either the bilateral token or its sides, not both. For
  ``AU30`` (jaw sideways) the side is the direction the jaw moves; for ``AU61``-``AU64`` it names
  the eye (``AU61_L`` is the left eye's part of "eyes turn left"). :func:`au_token` reads the
  spellings users write (``12``, ``"AU1"``, ``"au12_l"``) and names what is wrong with any other.
* **Landmarks** are vertex ids under the canonical names of :mod:`pipeline.geometry.landmarks`
  (or ``ibug:N``), so they move with the blend shapes; the four reference points are required.
* **Regions** (optional): ``(n,) bool`` vertex masks named in :data:`REGION_NAMES`.

ARKit sources (the CC0 default's MakeHuman face units, ICT-FaceKit) are combined into AUs with
:data:`ARKIT_TO_FACS`. FACSHuman targets are FACS-numbered already (:mod:`pipeline.assets.expression`).
Sides: Apple's ARKit names ``...Left`` / ``...Right`` (ICT writes ``_L`` / ``_R``) after the face's
own side, not the viewer's: in the anny face units and in ICT the ``Left`` shapes move +x vertices
(the subject's left), as do FACSHuman's ``L`` targets (tested on the data), so
``mouthSmileLeft`` -> ``AU12_L`` and ``L12`` -> ``AU12_L`` without a swap.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import ExpressionError
from pipeline.geometry.landmarks import REQUIRED_LANDMARKS, is_known
from pipeline.geometry.normalize import Normalization, normalization
from pipeline.model.facs import ACTION_UNITS, KNOWN_NUMBERS, SIDES, parse_token, token_of


#: FACS token -> the ARKit blend shapes (Apple's spelling) summed to make it.
#:
#: Source: the ICT-FaceKit README, "Expression Shapes" (github.com/ICT-VGL/ICT-FaceKit, MIT):
#: "Our expression shapes closest relation to FACS units". Bilateral rows are the README's (AU1
#: browInnerUp_L + _R, AU12 mouthSmile_L + _R, AU61 eyeLookOut_L + eyeLookIn_R, ...); the sided
#: rows split them (one ARKit side each, side = the subject's own); AU30 has sides only (jawLeft
#: moves the jaw to the subject's left). Our additions: AU26 = jawOpen as well as the README's
#: AU27 (ARKit has one jaw-opening shape: the same offsets under both tokens, weight one of them).
#: A bilateral ARKit shape that a source splits (ICT: browInnerUp_L/_R, cheekPuff_L/_R) is the sum
#: of its two halves (:func:`arkit_to_facs`). ARKit shapes no AU uses: mouthClose, mouthLeft,
#: mouthRight, tongueOut.
ARKIT_TO_FACS: dict[str, tuple[str, ...]] = {
    "AU01": ("browInnerUp",),
    "AU01_L": ("browInnerUpLeft",),
    "AU01_R": ("browInnerUpRight",),
    "AU02": ("browOuterUpLeft", "browOuterUpRight"),
    "AU02_L": ("browOuterUpLeft",),
    "AU02_R": ("browOuterUpRight",),
    "AU04": ("browDownLeft", "browDownRight"),
    "AU04_L": ("browDownLeft",),
    "AU04_R": ("browDownRight",),
    "AU05": ("eyeWideLeft", "eyeWideRight"),
    "AU05_L": ("eyeWideLeft",),
    "AU05_R": ("eyeWideRight",),
    "AU06": ("cheekSquintLeft", "cheekSquintRight"),
    "AU06_L": ("cheekSquintLeft",),
    "AU06_R": ("cheekSquintRight",),
    "AU07": ("eyeSquintLeft", "eyeSquintRight"),
    "AU07_L": ("eyeSquintLeft",),
    "AU07_R": ("eyeSquintRight",),
    "AU09": ("noseSneerLeft", "noseSneerRight"),
    "AU09_L": ("noseSneerLeft",),
    "AU09_R": ("noseSneerRight",),
    "AU10": ("mouthShrugUpper",),
    "AU11": ("mouthUpperUpLeft", "mouthUpperUpRight"),
    "AU11_L": ("mouthUpperUpLeft",),
    "AU11_R": ("mouthUpperUpRight",),
    "AU12": ("mouthSmileLeft", "mouthSmileRight"),
    "AU12_L": ("mouthSmileLeft",),
    "AU12_R": ("mouthSmileRight",),
    "AU14": ("mouthDimpleLeft", "mouthDimpleRight"),
    "AU14_L": ("mouthDimpleLeft",),
    "AU14_R": ("mouthDimpleRight",),
    "AU15": ("mouthFrownLeft", "mouthFrownRight"),
    "AU15_L": ("mouthFrownLeft",),
    "AU15_R": ("mouthFrownRight",),
    "AU16": ("mouthLowerDownLeft", "mouthLowerDownRight"),
    "AU16_L": ("mouthLowerDownLeft",),
    "AU16_R": ("mouthLowerDownRight",),
    "AU17": ("mouthShrugLower",),
    "AU18": ("mouthPucker",),
    "AU20": ("mouthStretchLeft", "mouthStretchRight"),
    "AU20_L": ("mouthStretchLeft",),
    "AU20_R": ("mouthStretchRight",),
    "AU22": ("mouthFunnel",),
    "AU24": ("mouthPressLeft", "mouthPressRight"),
    "AU24_L": ("mouthPressLeft",),
    "AU24_R": ("mouthPressRight",),
    "AU26": ("jawOpen",),
    "AU27": ("jawOpen",),
    "AU28": ("mouthRollLower", "mouthRollUpper"),
    "AU29": ("jawForward",),
    "AU30_L": ("jawLeft",),
    "AU30_R": ("jawRight",),
    "AU33": ("cheekPuff",),
    "AU33_L": ("cheekPuffLeft",),
    "AU33_R": ("cheekPuffRight",),
    "AU45": ("eyeBlinkLeft", "eyeBlinkRight"),
    "AU45_L": ("eyeBlinkLeft",),
    "AU45_R": ("eyeBlinkRight",),
    "AU61": ("eyeLookOutLeft", "eyeLookInRight"),
    "AU61_L": ("eyeLookOutLeft",),
    "AU61_R": ("eyeLookInRight",),
    "AU62": ("eyeLookInLeft", "eyeLookOutRight"),
    "AU62_L": ("eyeLookInLeft",),
    "AU62_R": ("eyeLookOutRight",),
    "AU63": ("eyeLookUpLeft", "eyeLookUpRight"),
    "AU63_L": ("eyeLookUpLeft",),
    "AU63_R": ("eyeLookUpRight",),
    "AU64": ("eyeLookDownLeft", "eyeLookDownRight"),
    "AU64_L": ("eyeLookDownLeft",),
    "AU64_R": ("eyeLookDownRight",),
}

#: AU numbers every shipped source provides (bilateral or per side); tests check each source.
REQUIRED_AUS: tuple[int, ...] = (1, 2, 4, 5, 6, 7, 9, 10, 11, 12, 14, 15, 16, 17, 18, 20, 22, 24, 26, 28, 29,
                                 30, 33, 45, 61, 62, 63, 64)

#: Region masks a model may carry: "face" (the facial skin), "eyes" (eyeballs: sclera, iris,
#: cornea), "mouth_interior" (the mouth cavity lining behind the lips).
REGION_NAMES: tuple[str, ...] = ("face", "eyes", "mouth_interior")

class ActionUnitError(ExpressionError):
    """An AU name or number that is not a FACS action unit, or one a model does not have."""


_TOKEN = re.compile(r"^(?:AU)?0*(\d{1,3})(?:_(.*))?$", re.IGNORECASE)


def au_token(au: str | int) -> str:
    """The canonical token of an AU in a model or file: ``12`` / ``"AU12"`` / ``"au12"`` ->
    ``"AU12"``, ``"AU1_l"`` -> ``"AU01_L"`` (stricter than the expression syntax of
    :func:`pipeline.model.facs.parse_expression`, whose vocabulary it shares).

    Raises :class:`ActionUnitError` naming the value for anything that is not a FACS action unit
    (``AU99``, ``AU03``), has a side other than ``_L`` / ``_R`` (``AU12_X``), or a side on a code
    that takes none (head positions).
    """
    text = str(au).strip()
    match = _TOKEN.match(text) if not isinstance(au, bool) else None
    if match is None:
        raise ActionUnitError(f"{text!r} is not an action unit (write AU12, AU12_L or AU12_R)")
    number, side = int(match.group(1)), match.group(2)
    unit = ACTION_UNITS.get(number)
    if unit is None:
        raise ActionUnitError(f"{text!r}: {number} is not a FACS action unit number (FACS numbers are {KNOWN_NUMBERS})")
    if side is not None and side.upper() not in SIDES:
        raise ActionUnitError(f"{text!r}: side {side!r} is not L or R (the subject's own left or right)")
    if side is not None and not unit.sided:
        raise ActionUnitError(f"{text!r}: AU{number} ({unit.name}) takes no side")
    return token_of(number, side.upper() if side is not None else None)


def au_number(token: str) -> int:
    """The FACS number of a token: ``"AU12_L"`` -> 12."""
    return parse_token(au_token(token))[0]


def au_sort_key(token: str) -> tuple[int, str]:
    """Order tokens by FACS number, the bilateral token before its sides."""
    canonical = au_token(token)
    return parse_token(canonical)[0], canonical[4:]


def arkit_name(name: str) -> str:
    """Apple's ARKit spelling of a shape name: ICT's ``mouthSmile_L`` -> ``mouthSmileLeft``."""
    for suffix, side in (("_L", "Left"), ("_R", "Right")):
        if name.endswith(suffix):
            return name[: -len(suffix)] + side
    return name


def arkit_to_facs(shapes: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Combine ARKit-named shapes into AU offsets with :data:`ARKIT_TO_FACS`.

    shapes : name (Apple's ``mouthSmileLeft`` or ICT's ``mouthSmile_L``) -> (n, 3) offsets, mm.
    Returns token -> (n, 3) float32, for every token whose shapes the source has (a bilateral
    shape may be given as its two halves ``<name>Left`` + ``<name>Right``), in :func:`au_sort_key`
    order. The sum is taken in float64.
    """
    by_name = {arkit_name(k): np.asarray(v, np.float64) for k, v in shapes.items()}
    out: dict[str, np.ndarray] = {}
    for token, names in ARKIT_TO_FACS.items():
        parts = []
        for name in names:
            if name in by_name:
                parts.append(by_name[name])
            elif f"{name}Left" in by_name and f"{name}Right" in by_name:
                parts += [by_name[f"{name}Left"], by_name[f"{name}Right"]]
            else:
                break
        else:
            out[token] = np.sum(parts, axis=0).astype(np.float32)
    return dict(sorted(out.items(), key=lambda kv: au_sort_key(kv[0])))


def to_normalised_frame(vertices: np.ndarray, aus: Mapping[str, np.ndarray],
                        landmark_ids: Mapping[str, int]) -> tuple[np.ndarray, dict[str, np.ndarray], Normalization]:
    """Move a model from its source frame (mm) into the normalised frame (rigid, see the module doc).

    vertices : (n, 3) mm; aus : token -> (n, 3) mm offsets; landmark_ids must hold the four
    reference points. Returns (vertices (n, 3) float32, aus rotated, float32, the Normalization).
    Raises :class:`pipeline.geometry.normalize.NormalizationError` for degenerate or mirrored
    reference points.
    """
    v = np.asarray(vertices, np.float64)
    n = normalization({name: v[landmark_ids[name]] for name in REQUIRED_LANDMARKS}, method="rigid")
    moved = n.apply(v).astype(np.float32)
    rotated = {k: (np.asarray(o, np.float64) @ n.rotation.T).astype(np.float32) for k, o in aus.items()}
    return moved, rotated, n


#: The subnasale's height above the mouth corners' midpoint, in mouth widths, for a model that has no
#: ``subnasale`` landmark (:meth:`GenericExpressionModel.below_nose`): CC0 and FACSHuman 0.28, ICT 0.39.
SUBNASALE_MOUTH_WIDTHS = 0.3


@dataclass(frozen=True)
class GenericExpressionModel:
    """A neutral head with FACS AU blend shapes (conventions: module docstring).

    vertices : (n, 3) float32, mm, normalised frame (neutral expression)
    faces : (m, 3) int64 triangle vertex indices
    aus : token (``AU12_L``) -> (n, 3) float32 offsets, mm at weight 1, in :func:`au_sort_key` order
    landmark_ids : landmark name (canonical or ``ibug:N``) -> vertex index; the four reference
        points of :data:`pipeline.geometry.landmarks.REQUIRED_LANDMARKS` always present
    uv : (k, 2) float32 texture coordinates and uv_faces : (m, 3) int64 indices into ``uv`` per
        triangle corner (every face has UVs), or both None
    regions : name in :data:`REGION_NAMES` -> (n,) bool vertex mask (only those the source has)
    name : short source id (``anny``, ``facshuman``, ``ict``, ``usd``); source : where it was read
        from; licence : the licence of the data it was made from
    """

    vertices: np.ndarray
    faces: np.ndarray
    aus: dict[str, np.ndarray]
    landmark_ids: dict[str, int]
    uv: np.ndarray | None = None
    uv_faces: np.ndarray | None = None
    regions: dict[str, np.ndarray] = field(default_factory=dict)
    name: str = ""
    source: str = ""
    licence: str = ""

    def __post_init__(self):
        n = len(self.vertices)
        if self.vertices.shape != (n, 3) or self.vertices.dtype != np.float32:
            raise ValueError(f"vertices must be (n, 3) float32, got {self.vertices.shape} {self.vertices.dtype}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or (self.faces.size and
                                                               (self.faces.min() < 0 or self.faces.max() >= n)):
            raise ValueError(f"faces must be (m, 3) indices below {n}")
        for token, offsets in self.aus.items():
            if token != au_token(token):
                raise ValueError(f"AU token {token!r} is not canonical ({au_token(token)!r})")
            if offsets.shape != (n, 3) or offsets.dtype != np.float32:
                raise ValueError(f"{token} offsets must be ({n}, 3) float32, got {offsets.shape} {offsets.dtype}")
        missing = [name for name in REQUIRED_LANDMARKS if name not in self.landmark_ids]
        bad = [name for name in self.landmark_ids if not is_known(name)]
        outside = [name for name, i in self.landmark_ids.items() if not 0 <= i < n]
        if missing or bad or outside:
            raise ValueError(f"landmarks: missing {missing}, unknown names {bad}, vertex ids out of range {outside}")
        if (self.uv is None) != (self.uv_faces is None):
            raise ValueError("uv and uv_faces come together")
        if self.uv is not None and (self.uv_faces.shape != self.faces.shape or self.uv_faces.min() < 0
                                    or self.uv_faces.max() >= len(self.uv)):
            raise ValueError(f"uv_faces must be {self.faces.shape} indices into the {len(self.uv)} uvs")
        for region, mask in self.regions.items():
            if region not in REGION_NAMES or mask.shape != (n,) or mask.dtype != bool:
                raise ValueError(f"region {region!r} must be one of {REGION_NAMES} with an ({n},) bool mask")

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def au_numbers(self) -> tuple[int, ...]:
        """FACS numbers the model has, bilateral or per side, ascending."""
        return tuple(sorted({au_number(t) for t in self.aus}))

    def missing_aus(self, required: tuple[int, ...] = REQUIRED_AUS) -> list[int]:
        """Numbers of ``required`` that the model has neither bilaterally nor per side."""
        have = set(self.au_numbers)
        return [n for n in required if n not in have]

    def offsets(self, au: str | int) -> np.ndarray:
        """(n, 3) float32 offsets of one AU (any spelling :func:`au_token` reads)."""
        token = au_token(au)
        if token not in self.aus:
            raise ActionUnitError(f"{token} is not in the {self.name or 'expression'} model (it has "
                                  f"{', '.join(self.aus)})")
        return self.aus[token]

    def evaluate(self, weights: Mapping[str | int, float]) -> np.ndarray:
        """The posed head: ``vertices + sum w * offsets``, (n, 3) float64 mm, normalised frame.

        weights : AU (token, number or spelling :func:`au_token` reads) -> weight (0-1 spans the
        source's action; other finite values extrapolate). Raises :class:`ActionUnitError` for an
        unknown AU, one the model lacks, an AU named twice, or a non-finite weight.
        """
        points = self.vertices.astype(np.float64)
        seen: dict[str, str | int] = {}
        for au, weight in weights.items():
            offsets = self.offsets(au)
            token = au_token(au)
            if token in seen:
                raise ActionUnitError(f"{au!r} and {seen[token]!r} are both {token}")
            seen[token] = au
            w = float(weight)
            if not np.isfinite(w):
                raise ActionUnitError(f"weight of {token} is {weight!r} (must be finite)")
            if w:
                points += w * offsets.astype(np.float64)
        return points

    def landmarks(self, points: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Landmark positions (3,) float64 mm on ``points`` (default: the neutral vertices)."""
        p = self.vertices if points is None else points
        return {name: np.asarray(p[i], np.float64) for name, i in self.landmark_ids.items()}

    @property
    def mouth_width(self) -> float:
        """|M_R M_L| of the neutral head, mm (the normalisation's reference mouth width)."""
        lm = self.landmarks()
        return float(np.linalg.norm(lm["mouth_corner_l"] - lm["mouth_corner_r"]))

    def below_nose(self) -> np.ndarray:
        """(n,) bool: the vertices below the subnasale in the neutral head, along the model's +y
        (the lips, the chin, the mouth socket; not the nostrils). A model without a ``subnasale`` landmark takes the
        height SUBNASALE_MOUTH_WIDTHS mouth widths above its mouth corners' midpoint instead."""
        lm = self.landmarks()
        if "subnasale" in lm:
            height = float(lm["subnasale"][1])
        else:
            height = float((lm["mouth_corner_l"][1] + lm["mouth_corner_r"][1]) / 2) + \
                SUBNASALE_MOUTH_WIDTHS * self.mouth_width
        return self.vertices[:, 1] < height
