"""Expression specification: FACS action units, intensities, presets and time curves, pure Python/numpy.

Independent of any mesh: this module says *which* action units (AUs) move and *how much, when*; the
AU blend-shape model says what they look like, and the rig stage writes the weights this module
computes to a ``SkelAnimation.blendShapeWeights``.

Conventions (stated once, used by every public function here):

* **AU numbers and names** are those of the Facial Action Coding System, Ekman, Friesen & Hager
  (2002), *Facial Action Coding System: The Manual* (Salt Lake City: Research Nexus), :data:`ACTION_UNITS`:
  the action units and action descriptors 1-46, head positions 51-58 and eye positions 61-66
  (FACS has no 3, 47-50 or 59-60 in this range).
* **Tokens** are the blend-shape names of ``pipeline/usd``: ``AU01``, ``AU12``, ``AU12_L``, ``AU12_R``,
  i.e. ``AU`` + the zero-padded FACS number + an optional side. "L" / "R" are always the subject's
  own left / right (for AU30 jaw sideways, the direction the jaw moves). An AU without a side is
  *bilateral*. Head (51-58) and eye (61-66) positions take no side: the number says the direction.
* **Weights** are blend-shape weights in [0, 1]: 0 is neutral, 1 the shape's full action. A weight
  outside [0, 1] is an error, never clamped: a weight > 1 extrapolates the shape past its
  modelled apex, and a typo (``12:5`` meant as 0.5) should not silently become a full smile.
* **Intensities** A-E (FACS trace, slight, marked/pronounced, severe/extreme, maximum) map to
  weights through an :class:`IntensityScale` (default A 0.15, B 0.3, C 0.5, D 0.75, E 1.0); an AU
  written without intensity gets ``IntensityScale.unscored`` (default 1.0).
* An **expression** (the result of :func:`parse_expression`) is a ``dict`` token -> weight, sorted
  by AU number, bilateral before left before right. When an AU is named both without side and
  with a side, the bilateral weight is split into ``_L`` and ``_R`` and the sided term then changes
  its side only. Terms are applied left to right and a later term replaces an earlier weight of the
  same token (``happiness + 12B`` is happiness with a slighter smile).

Expression syntax (:func:`parse_expression`; terms separated by ``+``, ``,`` or spaces)::

    AU12  AU01  12  1          AU 12 at the unscored weight (1.0)
    AU12_L  12L  12_L  L12     left side only
    5B  AU12E  R12A  12LB      FACS intensity letter
    12_L:0.4  AU45:0.2  12:C   explicit weight (0-1) or letter after a colon
    happiness  fear:0.5        a preset, optionally scaled by a factor (every scaled weight <= 1)

**Presets** (:data:`BUILTIN_PRESETS`): neutral and the EMFACS prototypes of the six basic
emotions in the simplified form commonly tabulated (after Friesen & Ekman 1983, EMFACS-7; the full
prototype and variant tables are in the FACS 2002 Investigator's Guide), plus the commonly cited
unilateral contempt R12A+R14A. The table gives the AUs, not their intensities, except 5B in surprise
(a wider eye reads as fear) and A in contempt; every other AU is at D (0.75): clearly visible, below
the shape's maximum. User presets live in a TOML file (:func:`load_presets`,
:func:`save_presets`) and override or extend the built-ins.

**Time curves** (:class:`Envelope`, :class:`Timeline`): per AU an onset-apex-offset envelope
(onset start <= apex start <= apex end <= offset end, seconds) rising from 0 to its peak and back
with an easing (:data:`EASINGS`), sampled at exact frame times ``t_k = k / fps`` (``fps`` a rational
number, e.g. 30000/1001). Curves of the same token overlap by their **maximum** (default): an AU's
weight is one muscle's contraction level, not an additive displacement, so two events of the same
AU never exceed the stronger one and each event's peak is reached exactly; ``combine="sum"`` adds them
instead. Either way the result is clipped to [0, 1].
"""

from __future__ import annotations

import json
import logging
import math
import numbers
import re
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from fractions import Fraction
from pathlib import Path
from itertools import pairwise
from typing import Literal

import numpy as np

from pipeline.config import option
from pipeline.errors import ExpressionError, read_text_file

log = logging.getLogger(__name__)

# ============================================================================ AU vocabulary

SIDES = ("L", "R")
#: Groups of FACS codes. Head positions take no side; eye positions may (``AU61_L``: the left
#: eye's part of "eyes turn left", as ARKit's per-eye eyeLook shapes and per-eye gaze need).
GROUPS = ("upper face", "lower face", "miscellaneous", "head position", "eye position")
_UNSIDED_GROUPS = ("head position",)


@dataclass(frozen=True)
class ActionUnit:
    """One FACS code: its number, name (Ekman, Friesen & Hager 2002) and group (:data:`GROUPS`)."""

    number: int
    name: str
    group: str

    @property
    def sided(self) -> bool:
        """Whether the AU may be given a side (``_L`` / ``_R``)."""
        return self.group not in _UNSIDED_GROUPS

    def token(self, side: str | None = None) -> str:
        return token_of(self.number, side)


_U, _L, _M, _H, _E = GROUPS
_TABLE = (
    (1, "inner brow raiser", _U), (2, "outer brow raiser", _U), (4, "brow lowerer", _U),
    (5, "upper lid raiser", _U), (6, "cheek raiser", _U), (7, "lid tightener", _U),
    (8, "lips toward each other", _L), (9, "nose wrinkler", _L), (10, "upper lip raiser", _L),
    (11, "nasolabial deepener", _L), (12, "lip corner puller", _L), (13, "sharp lip puller", _L),
    (14, "dimpler", _L), (15, "lip corner depressor", _L), (16, "lower lip depressor", _L),
    (17, "chin raiser", _L), (18, "lip pucker", _L), (19, "tongue show", _M), (20, "lip stretcher", _L),
    (21, "neck tightener", _M), (22, "lip funneler", _L), (23, "lip tightener", _L), (24, "lip pressor", _L),
    (25, "lips part", _L), (26, "jaw drop", _L), (27, "mouth stretch", _L), (28, "lip suck", _L),
    (29, "jaw thrust", _M), (30, "jaw sideways", _M), (31, "jaw clencher", _M), (32, "lip bite", _M),
    (33, "cheek blow", _M), (34, "cheek puff", _M), (35, "cheek suck", _M), (36, "tongue bulge", _M),
    (37, "lip wipe", _M), (38, "nostril dilator", _M), (39, "nostril compressor", _M), (40, "sniff", _M),
    (41, "lid droop", _U), (42, "slit", _U), (43, "eyes closed", _U), (44, "squint", _U),
    (45, "blink", _U), (46, "wink", _U),
    (51, "head turn left", _H), (52, "head turn right", _H), (53, "head up", _H), (54, "head down", _H),
    (55, "head tilt left", _H), (56, "head tilt right", _H), (57, "head forward", _H), (58, "head back", _H),
    (61, "eyes turn left", _E), (62, "eyes turn right", _E), (63, "eyes up", _E), (64, "eyes down", _E),
    (65, "walleye", _E), (66, "cross-eye", _E),
)
#: FACS number -> :class:`ActionUnit` (Ekman, Friesen & Hager 2002).
ACTION_UNITS: dict[int, ActionUnit] = {n: ActionUnit(n, name, group) for n, name, group in _TABLE}
#: FACS number -> name.
AU_NAMES: dict[int, str] = {n: au.name for n, au in ACTION_UNITS.items()}
KNOWN_NUMBERS = "1, 2, 4-46, 51-58, 61-66"

# A key is (FACS number, side or None); tokens are its string form.
Key = tuple[int, "str | None"]
_SIDE_ORDER = {None: 0, "L": 1, "R": 2}
_TOKEN_RE = re.compile(r"^AU(\d\d)(?:_([LR]))?$")
_AU_RE = re.compile(r"^(?:(?P<pre>[LR])|AU)?(?P<num>\d{1,3})(?:_?(?P<post>[LR]))?$", re.IGNORECASE)
_TERM_RE = re.compile(r"^(?:(?P<pre>[LR])|AU)?(?P<num>\d{1,3})(?:_?(?P<post>[LR]))?"
                      r"(?:(?P<letter>[A-E])|:(?P<value>[^:]*))?$", re.IGNORECASE)
_AU_LIKE = re.compile(r"^(?:[LR]|AU)?\d", re.IGNORECASE)
_PRESET_NAME = re.compile(r"^[a-z][a-z0-9_-]*$")
_FORMS = "AU12, AU12_L, 12, 12L, L12, 12C, 12_L:0.4"


def token_of(number: int, side: str | None = None) -> str:
    """The blend-shape token of a FACS number and side: ``token_of(12, "L") == "AU12_L"``."""
    return f"AU{number:02d}" + (f"_{side}" if side else "")


def _sort_key(key: Key) -> tuple[int, int]:
    return key[0], _SIDE_ORDER[key[1]]


def _key(number: int, side: str | None, text: str) -> Key:
    au = ACTION_UNITS.get(number)
    if au is None:
        raise ExpressionError(f"unknown FACS action unit {number} in {text!r} (FACS 2002 numbers: {KNOWN_NUMBERS})")
    if side and not au.sided:
        raise ExpressionError(f"{text!r}: AU{number} ({au.name}) takes no side (its direction is in its number)")
    return number, side


def _match_key(m: re.Match, text: str) -> Key:
    pre, post = m["pre"], m["post"]
    if pre and post:
        raise ExpressionError(f"{text!r} gives two sides")
    side = (pre or post or "").upper() or None
    return _key(int(m["num"]), side, text)


def parse_au(text: str) -> str:
    """The canonical token of an AU name: ``AU12``, ``12``, ``AU12_L``, ``12L``, ``12_L``, ``L12``
    (case-insensitive) -> ``AU12`` / ``AU12_L``; ``AU1`` and ``AU01`` -> ``AU01``.
    ExpressionError (one line naming it) for an unknown name or number."""
    m = _AU_RE.match(str(text).strip())
    if not m:
        raise ExpressionError(f"{text!r} is not an action unit (forms: AU12, AU12_L, 12, 12L, L12)")
    return token_of(*_match_key(m, text))


def parse_token(token: str) -> Key:
    """(FACS number, side or None) of a canonical token (``AU12_L`` -> ``(12, "L")``)."""
    m = _TOKEN_RE.match(token)
    if not m:
        raise ExpressionError(f"{token!r} is not a canonical AU token (AU01, AU12_L, ...)")
    return _key(int(m[1]), m[2], token)


def describe(token: str) -> str:
    """A token's FACS name and side: ``"lip corner puller, left"``."""
    number, side = parse_token(token)
    return AU_NAMES[number] + {None: "", "L": ", left", "R": ", right"}[side]


# ============================================================================ intensities


def _check_weight(value: float, what: str) -> float:
    if not isinstance(value, numbers.Real) or isinstance(value, bool) or not math.isfinite(value):
        raise ExpressionError(f"{what}: weight {value!r} is not a finite number")
    if not 0.0 <= value <= 1.0:
        raise ExpressionError(f"{what}: weight {value:g} is outside [0, 1]")
    return float(value)


@dataclass(frozen=True)
class IntensityScale:
    """Blend-shape weight of each FACS intensity letter (A trace ... E maximum; non-decreasing, in
    [0, 1]) and of an AU given without intensity."""

    a: float = option(0.15, "weight of FACS intensity A (trace)", flag="--letter-a", metavar="W")
    b: float = option(0.3, "weight of intensity B (slight)", flag="--letter-b", metavar="W")
    c: float = option(0.5, "weight of intensity C (marked or pronounced)", flag="--letter-c", metavar="W")
    d: float = option(0.75, "weight of intensity D (severe or extreme)", flag="--letter-d", metavar="W")
    e: float = option(1.0, "weight of intensity E (maximum)", flag="--letter-e", metavar="W")
    unscored: float = option(1.0, "weight of an AU given without intensity (e.g. 12)", flag="--unscored",
                             metavar="W")

    def __post_init__(self):
        for f in fields(self):
            _check_weight(getattr(self, f.name), f"intensity {f.name.upper() if len(f.name) == 1 else f.name}")
        letters = [self.a, self.b, self.c, self.d, self.e]
        if any(lo > hi for lo, hi in pairwise(letters)):
            raise ExpressionError("intensity letters must not decrease from A to E, got "
                                  + ", ".join(f"{k} {v:g}" for k, v in zip("ABCDE", letters)))

    def weight(self, letter: str | None) -> float:
        """The weight of an intensity letter (case-insensitive); None: the unscored weight."""
        if letter is None:
            return self.unscored
        if len(letter) != 1 or letter.upper() not in "ABCDE":
            raise ExpressionError(f"intensity {letter!r} is not a FACS letter A-E")
        return getattr(self, letter.lower())


DEFAULT_SCALE = IntensityScale()

# ============================================================================ expressions


@dataclass(frozen=True)
class Preset:
    """A named expression: ``spec`` in the expression syntax (may name other presets)."""

    name: str
    spec: str
    description: str = ""
    #: Where it came from: "built-in" or the presets file (not part of equality).
    source: str = field(default="built-in", compare=False)


#: Intensity of every EMFACS AU that the prototype gives no letter.
BUILTIN_INTENSITY = "D"
#: The built-in presets (EMFACS prototypes, module docstring): name -> Preset.
BUILTIN_PRESETS: dict[str, Preset] = {p.name: p for p in (
    Preset("neutral", "", "no action: every AU weight 0"),
    Preset("happiness", "6D+12D", "EMFACS happiness 6+12 (cheek raiser, lip corner puller)"),
    Preset("sadness", "1D+4D+15D", "EMFACS sadness 1+4+15 (inner brow raiser, brow lowerer, lip corner depressor)"),
    Preset("surprise", "1D+2D+5B+26D", "EMFACS surprise 1+2+5B+26 (brows raised, upper lid raiser B, jaw drop)"),
    Preset("fear", "1D+2D+4D+5D+7D+20D+26D",
           "EMFACS fear 1+2+4+5+7+20+26 (brows raised and drawn together, lids raised and tightened, "
           "lip stretcher, jaw drop)"),
    Preset("anger", "4D+5D+7D+23D", "EMFACS anger 4+5+7+23 (brow lowerer, upper lid raiser, lid tightener, "
                                    "lip tightener)"),
    Preset("disgust", "9D+15D+16D", "EMFACS disgust 9+15+16 (nose wrinkler, lip corner depressor, "
                                    "lower lip depressor)"),
    Preset("contempt", "R12A+R14A", "contempt R12A+R14A (unilateral lip corner puller and dimpler, "
                                    "the subject's right)"),
)}


def _assign(acc: dict[Key, float], key: Key, weight: float) -> None:
    """Set one weight in an accumulating expression, splitting a bilateral AU where a side is named."""
    number, side = key
    if side is None:
        if (number, "L") in acc or (number, "R") in acc:
            acc[(number, "L")] = acc[(number, "R")] = weight
        else:
            acc[key] = weight
        return
    if (number, None) in acc:
        both = acc.pop((number, None))
        acc[(number, "L")] = acc[(number, "R")] = both
    acc[key] = weight


def _parse_number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ExpressionError(f"{what}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ExpressionError(f"{what}: {text!r} is not a finite number")
    return value


def _parse_keys(spec: str, presets: Mapping[str, Preset], scale: IntensityScale,
                stack: tuple[str, ...]) -> dict[Key, float]:
    acc: dict[Key, float] = {}
    text = re.sub(r"\s*:\s*", ":", spec.strip())
    for term in (t for t in re.split(r"[\s+,]+", text) if t):
        if _AU_LIKE.match(term):
            m = _TERM_RE.match(term)
            if not m:
                raise ExpressionError(f"{term!r} is not an action unit term (forms: {_FORMS})")
            key = _match_key(m, term)
            value = m["value"]
            if value is None:
                weight = scale.weight(m["letter"])
            elif len(value) == 1 and value.upper() in "ABCDE":
                weight = scale.weight(value)
            else:
                weight = _check_weight(_parse_number(value, repr(term)), repr(term))
            _assign(acc, key, weight)
            continue
        name, colon, factor_text = term.partition(":")
        name = name.lower()
        if name not in presets:
            known = ", ".join(sorted(presets))
            raise ExpressionError(f"{term!r} is neither an action unit nor a preset (presets: {known})")
        if name in stack:
            raise ExpressionError(f"preset {stack[0]!r} refers to itself: {' -> '.join(stack + (name,))}")
        factor = _parse_number(factor_text, repr(term)) if colon else 1.0
        if factor < 0:
            raise ExpressionError(f"{term!r}: preset factor {factor:g} is negative")
        inner = _parse_keys(presets[name].spec, presets, scale, stack + (name,))
        for key in sorted(inner, key=_sort_key):
            weight = inner[key] * factor
            if weight > 1.0:
                raise ExpressionError(f"{term!r}: {token_of(*key)} becomes {weight:g} (> 1; weights are 0-1)")
            _assign(acc, key, weight)
    return acc


def parse_expression(spec: str, presets: Mapping[str, Preset] | None = None,
                     scale: IntensityScale = DEFAULT_SCALE) -> dict[str, float]:
    """Token -> weight of an expression (syntax and rules in the module docstring), sorted.

    ``presets``: name -> Preset (default :data:`BUILTIN_PRESETS`; see :func:`all_presets`).
    ExpressionError (one line naming the term) for an unknown AU or preset, a bad intensity or a
    weight outside [0, 1]. ``"neutral"`` gives ``{}``; an empty spec is an error."""
    if not isinstance(spec, str) or not spec.strip():
        raise ExpressionError("empty expression (give FACS codes such as 6C+12E, or a preset such as happiness)")
    keys = _parse_keys(spec, BUILTIN_PRESETS if presets is None else presets, scale, ())
    return {token_of(*k): keys[k] for k in sorted(keys, key=_sort_key)}


def _as_keys(expression: str | Mapping[str, float], presets, scale) -> dict[Key, float]:
    """Keys -> weights of a spec or of a mapping (AU names in any accepted form -> weights)."""
    if isinstance(expression, str):
        expression = parse_expression(expression, presets, scale)
    acc: dict[Key, float] = {}
    items = [(parse_token(parse_au(name)), name, w) for name, w in expression.items()]
    for key, name, weight in sorted(items, key=lambda item: _sort_key(item[0])):
        _assign(acc, key, _check_weight(weight, str(name)))
    return acc


def split_sides(expression: str | Mapping[str, float], presets: Mapping[str, Preset] | None = None,
                scale: IntensityScale = DEFAULT_SCALE) -> dict[str, float]:
    """The expression with every bilateral AU that takes a side given as ``_L`` and ``_R`` (as a
    model with left and right shapes for every AU sees it); head and eye positions stay."""
    acc: dict[Key, float] = {}
    for (number, side), weight in _as_keys(expression, presets, scale).items():
        if side is None and ACTION_UNITS[number].sided:
            acc[(number, "L")] = acc[(number, "R")] = weight
        else:
            acc[(number, side)] = weight
    return {token_of(*k): acc[k] for k in sorted(acc, key=_sort_key)}


# ============================================================================ resolving onto a model


class _Targets:
    """Where each expression key lands among a model's blend-shape tokens."""

    def __init__(self, tokens: Sequence[str], on_missing: Literal["error", "warn"]):
        if on_missing not in ("error", "warn"):
            raise ExpressionError(f"on_missing must be 'error' or 'warn', got {on_missing!r}")
        self.tokens = tuple(tokens)
        if len(set(self.tokens)) != len(self.tokens):
            dup = sorted({t for t in self.tokens if self.tokens.count(t) > 1})
            raise ExpressionError(f"the model's tokens repeat {', '.join(dup)}")
        self.available = {}
        for token in self.tokens:
            m = _TOKEN_RE.match(token)
            if m and int(m[1]) in ACTION_UNITS:
                self.available[(int(m[1]), m[2])] = token
        self.on_missing = on_missing

    def __call__(self, key: Key) -> list[str]:
        number, side = key
        token, have = token_of(*key), self.available
        if key in have:
            return [have[key]]
        sides = [(number, s) for s in SIDES if (number, s) in have]
        if side is None and len(sides) == 2:
            return [have[k] for k in sides]
        if side is None and sides:
            problem = f"{token}: the model has only {have[sides[0]]}, not both sides"
        elif side is not None and (number, None) in have:
            problem = f"{token}: the model's {have[(number, None)]} has no left/right shapes"
        else:
            problem = f"{token} ({AU_NAMES[number]}) is not among the model's {len(have)} AU blend shapes"
        if self.on_missing == "error":
            raise ExpressionError(problem)
        log.warning("%s; left out", problem)
        return []


def resolve(expression: str | Mapping[str, float], tokens: Sequence[str], *,
            presets: Mapping[str, Preset] | None = None, scale: IntensityScale = DEFAULT_SCALE,
            on_missing: Literal["error", "warn"] = "error") -> dict[str, float]:
    """An expression on a model's blend-shape tokens: token -> weight, in ``tokens`` order.

    ``expression``: a spec (:func:`parse_expression`) or a mapping AU name -> weight. A bilateral AU
    goes to the model's bilateral token if it has one, else to both its ``_L`` and ``_R`` tokens; a
    sided AU needs the sided token. Tokens that are not canonical AU tokens are ignored. An AU the
    model cannot show is an ExpressionError naming it (``on_missing="warn"``: logged and left out)."""
    targets = _Targets(tokens, on_missing)
    out: dict[str, float] = {}
    for key, weight in _as_keys(expression, presets, scale).items():
        for token in targets(key):
            out[token] = weight
    return {t: out[t] for t in targets.tokens if t in out}


def weight_vector(expression: str | Mapping[str, float], tokens: Sequence[str], **kwargs) -> np.ndarray:
    """(len(tokens),) float64 weights of :func:`resolve` in ``tokens`` order (0 for tokens not used)."""
    resolved = resolve(expression, tokens, **kwargs)
    return np.array([resolved.get(t, 0.0) for t in tokens], dtype=np.float64)


# ============================================================================ preset files

PRESET_KEYS = ("spec", "weights", "description")


def all_presets(path: str | Path | None = None, scale: IntensityScale = DEFAULT_SCALE) -> dict[str, Preset]:
    """The built-in presets, overridden and extended by those of a presets file (if given)."""
    return {**BUILTIN_PRESETS, **(load_presets(path, scale) if path is not None else {})}


def _spec_of_weights(weights: Mapping[str, float | str]) -> str:
    """Spec text holding AU name -> weight (0-1, printed exactly) or intensity letter."""
    terms = []
    for name, value in weights.items():
        token = parse_au(name)
        if isinstance(value, str):
            if len(value) != 1 or value.upper() not in "ABCDE":
                raise ExpressionError(f"{name}: intensity {value!r} is not a FACS letter A-E")
            terms.append(f"{token}:{value.upper()}")
        else:
            terms.append(f"{token}:{_check_weight(value, str(name))!r}")
    return " + ".join(terms)


def preset_from_weights(name: str, weights: Mapping[str, float], description: str = "") -> Preset:
    """A preset holding an expression (token -> weight, e.g. from :func:`parse_expression`) exactly."""
    return Preset(_check_name(name), _spec_of_weights(weights), description)


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not _PRESET_NAME.match(name.lower()) or _AU_LIKE.match(name):
        raise ExpressionError(f"preset name {name!r} must start with a letter, hold only letters, digits, "
                              f"'_' and '-', and not read as an action unit")
    return name.lower()


def presets_from_toml(text: str, path: str | Path | None = None,
                      scale: IntensityScale = DEFAULT_SCALE) -> dict[str, Preset]:
    """The presets of a presets file's text (format in :func:`presets_to_toml`), each checked
    against the built-ins and the file's others. ExpressionError naming ``path`` and the preset."""
    source = str(path) if path is not None else "<presets>"

    def fail(message: str):
        return ExpressionError(message, path)

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise fail(f"not a TOML file: {str(exc).splitlines()[0]}") from None
    extra = sorted(set(data) - {"presets"})
    if extra:
        raise fail(f"unknown table {extra[0]!r} (a presets file holds one table, [presets])")
    table = data.get("presets", {})
    if not isinstance(table, dict):
        raise fail("'presets' must be a table ([presets])")
    presets: dict[str, Preset] = {}
    for raw_name, entry in table.items():
        try:
            name = _check_name(raw_name)
        except ExpressionError as exc:
            raise fail(exc.problem) from None
        if name in presets:
            raise fail(f"preset {name!r} is given twice (names are case-insensitive)")
        where = f"preset {name!r}"
        if isinstance(entry, str):
            entry = {"spec": entry}
        if not isinstance(entry, dict):
            raise fail(f"{where} must be a string or a table with spec or weights")
        unknown = sorted(set(entry) - set(PRESET_KEYS))
        if unknown:
            raise fail(f"{where}: unknown key {unknown[0]!r} (keys: {', '.join(PRESET_KEYS)})")
        if ("spec" in entry) == ("weights" in entry):
            raise fail(f"{where} needs exactly one of spec (\"6C+12E\") or weights ({{AU12 = 0.5}})")
        description = entry.get("description", "")
        if not isinstance(description, str):
            raise fail(f"{where}: description must be a string")
        try:
            if "spec" in entry:
                spec = entry["spec"]
                if not isinstance(spec, str):
                    raise ExpressionError("spec must be a string such as \"6C+12E\"")
            else:
                if not isinstance(entry["weights"], dict):
                    raise ExpressionError("weights must be a table such as {AU12 = 0.5}")
                spec = _spec_of_weights(entry["weights"])
        except ExpressionError as exc:
            raise fail(f"{where}: {exc.problem}") from None
        presets[name] = Preset(name, spec, description, source)
    merged = {**BUILTIN_PRESETS, **presets}
    for name, preset in presets.items():
        try:
            _parse_keys(preset.spec, merged, scale, (name,))
        except ExpressionError as exc:
            raise fail(f"preset {name!r}: {exc.problem}") from None
    return presets


def load_presets(path: str | Path, scale: IntensityScale = DEFAULT_SCALE) -> dict[str, Preset]:
    """The presets of a TOML presets file (only the file's; :func:`all_presets` adds the built-ins)."""
    path = Path(path)
    text = read_text_file(path, ExpressionError, "presets file")
    return presets_from_toml(text, path, scale)


def _toml_string(text: str) -> str:
    """A TOML basic string (JSON's escapes are TOML's; DEL must be escaped too)."""
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def presets_to_toml(presets: Iterable[Preset]) -> str:
    """A presets file::

        # facestim expression presets ...
        [presets.happiness]
        spec = "6D+12D"
        description = "..."

    A preset may instead be ``name = "6C+12E"`` under ``[presets]``, or give
    ``weights = {AU06 = 0.5, AU12 = "D"}`` (weights 0-1 or letters) instead of ``spec``."""
    lines = ["# facestim expression presets: [presets.NAME] with spec = FACS codes (\"6C+12E\", \"happiness:0.5\")",
             "# or weights = {AU12 = 0.5}; they override and extend the built-ins (facestim expression presets)."]
    for preset in presets:
        lines += ["", f"[presets.{_check_name(preset.name)}]", f"spec = {_toml_string(preset.spec)}"]
        if preset.description:
            lines.append(f"description = {_toml_string(preset.description)}")
    return "\n".join(lines) + "\n"


def save_presets(path: str | Path, presets: Iterable[Preset]) -> Path:
    """Write a presets file atomically (:func:`presets_to_toml`); returns ``path``."""
    from pipeline.atomic import atomic_write_bytes

    return atomic_write_bytes(path, presets_to_toml(presets).encode("utf-8"))


# ============================================================================ time curves


def _smoothstep(x: np.ndarray) -> np.ndarray:
    return x * x * (3.0 - 2.0 * x)


def _smootherstep(x: np.ndarray) -> np.ndarray:
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def _cosine(x: np.ndarray) -> np.ndarray:
    return 0.5 - 0.5 * np.cos(np.pi * x)


#: Easings e(x) on x in [0, 1], e(0) = 0, e(1) = 1, non-decreasing: linear x; smoothstep
#: 3x^2 - 2x^3 (zero slope at both ends); cosine (1 - cos(pi x)) / 2 (zero slope at both ends);
#: smootherstep 6x^5 - 15x^4 + 10x^3 (zero slope and curvature at both ends).
EASINGS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "smoothstep": _smoothstep, "linear": lambda x: x, "cosine": _cosine, "smootherstep": _smootherstep,
}
Easing = Literal["smoothstep", "linear", "cosine", "smootherstep"]


@dataclass(frozen=True)
class Envelope:
    """An onset-apex-offset curve (seconds): 0 before ``onset_start``; rises as ``peak * e(x)`` to
    ``apex_start``; ``peak`` up to and including ``apex_end``; falls as ``peak * (1 - e(x))`` to 0 at
    ``offset_end``; 0 after. ``e`` is the easing (:data:`EASINGS`). A zero-length onset or offset is
    a step (the apex value holds at its ends). ``apex_end = offset_end = inf`` holds the apex."""

    onset_start: float
    apex_start: float
    apex_end: float
    offset_end: float
    peak: float = 1.0
    easing: Easing = "smoothstep"

    def __post_init__(self):
        times = (self.onset_start, self.apex_start, self.apex_end, self.offset_end)
        names = ("onset start", "apex start", "apex end", "offset end")
        for name, t in zip(names, times):
            if not isinstance(t, (int, float)) or math.isnan(t) or (t == -math.inf):
                raise ExpressionError(f"envelope: {name} {t!r} is not a time in seconds")
        if not math.isfinite(self.onset_start) or not math.isfinite(self.apex_start):
            raise ExpressionError("envelope: onset start and apex start must be finite")
        if any(a > b for a, b in pairwise(times)):
            raise ExpressionError("envelope: times must not decrease (onset start <= apex start <= apex end <= "
                                  "offset end), got " + ", ".join(f"{t:g}" for t in times))
        if math.isfinite(self.apex_end) and not math.isfinite(self.offset_end):
            raise ExpressionError("envelope: an infinite offset end needs an infinite apex end (a held apex)")
        _check_weight(self.peak, "envelope peak")
        if self.easing not in EASINGS:
            raise ExpressionError(f"envelope: unknown easing {self.easing!r} (easings: {', '.join(EASINGS)})")

    def __call__(self, t) -> np.ndarray:
        """Weights at times ``t`` (array-like, s) -> same shape, float64, in [0, peak]."""
        t = np.asarray(t, dtype=np.float64)
        t0, t1, t2, t3 = self.onset_start, self.apex_start, self.apex_end, self.offset_end
        ease = EASINGS[self.easing]
        out = np.zeros(t.shape)
        rising = (t >= t0) & (t < t1)
        if t1 > t0:
            out[rising] = ease((t[rising] - t0) / (t1 - t0))
        out[(t >= t1) & (t <= t2)] = 1.0
        falling = (t > t2) & (t < t3)
        if math.isfinite(t3) and t3 > t2:
            out[falling] = 1.0 - ease((t[falling] - t2) / (t3 - t2))
        return self.peak * np.clip(out, 0.0, 1.0)


#: Longest clip sampled (frames): a guard against a mistyped duration.
MAX_FRAMES = 1_000_000


def parse_fps(fps: int | float | str | Fraction) -> Fraction:
    """A frame rate as an exact fraction: 30, 25.0, "30", "29.97" (= 2997/100), "30000/1001"."""
    try:
        if isinstance(fps, bool):
            raise ValueError
        text = repr(float(fps)) if isinstance(fps, float) else fps.strip() if isinstance(fps, str) else None
        value = Fraction(text) if text is not None else Fraction(fps)
    except (ValueError, ZeroDivisionError, TypeError):
        raise ExpressionError(f"frame rate {fps!r} is not a number or a ratio such as 30000/1001") from None
    if value <= 0:
        raise ExpressionError(f"frame rate {fps!r} must be > 0")
    return value


def _as_fraction(seconds: int | float | Fraction, what: str) -> Fraction:
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float, Fraction)) or (
            isinstance(seconds, float) and not math.isfinite(seconds)):
        raise ExpressionError(f"{what} {seconds!r} is not a finite number of seconds")
    return Fraction(repr(float(seconds))) if isinstance(seconds, float) else Fraction(seconds)


def frame_count(fps: int | float | str | Fraction, duration: int | float | Fraction) -> int:
    """Frames of a clip: ``floor(duration * fps) + 1`` (k = 0 ... floor(duration * fps)), so every
    frame time ``k / fps`` is <= ``duration`` and the first is 0; exact rational arithmetic (a float
    duration is taken as the decimal it prints as: 0.29 s is 29/100 s). When ``duration * fps`` is a
    whole number this is ``round(duration * fps) + 1``: 2 s at 30 fps are 61 frames, 0 ... 2 s."""
    fps, duration = parse_fps(fps), _as_fraction(duration, "duration")
    if duration < 0:
        raise ExpressionError(f"duration {float(duration):g} s is negative")
    n = math.floor(duration * fps) + 1
    if n > MAX_FRAMES:
        raise ExpressionError(f"{n} frames ({float(duration):g} s at {fps} fps) exceed the limit of {MAX_FRAMES}")
    return n


def frame_times(fps: int | float | str | Fraction, duration: int | float | Fraction) -> np.ndarray:
    """(n,) float64 frame times ``t_k = k / fps`` in seconds, each the float nearest the exact
    fraction (k * den / num with exact integers, one rounding), n = :func:`frame_count`."""
    fps_q = parse_fps(fps)
    k = np.arange(frame_count(fps_q, duration), dtype=np.int64)
    if fps_q.denominator * max(len(k) - 1, 1) < 2**53 and fps_q.numerator < 2**53:
        return (k * fps_q.denominator).astype(np.float64) / float(fps_q.numerator)
    return np.array([float(Fraction(int(i), 1) / fps_q) for i in k])


@dataclass(frozen=True)
class Event:
    """One AU's curve: a canonical token (bilateral or sided, :func:`parse_au`) and its envelope."""

    token: str
    envelope: Envelope

    def __post_init__(self):
        object.__setattr__(self, "token", parse_au(self.token))


@dataclass(frozen=True, eq=False)
class Samples:
    """Weights sampled at frames ``k = 0 ... n - 1``.

    ``weights``: (n, len(tokens)) float64 in [0, 1]; ``tokens``: the columns; ``fps``: exact rate."""

    fps: Fraction
    tokens: tuple[str, ...]
    weights: np.ndarray

    @property
    def frames(self) -> np.ndarray:
        """(n,) int64 frame indices."""
        return np.arange(len(self.weights), dtype=np.int64)

    @property
    def times(self) -> np.ndarray:
        """(n,) float64 frame times k / fps, seconds (:func:`frame_times`)."""
        return frame_times(self.fps, Fraction(len(self.weights) - 1) / self.fps)

    def usd_time_samples(self, start_time_code: float = 0.0) -> dict[float, np.ndarray]:
        """USD time code -> (len(tokens),) float32 weights (USD's ``float[]``) in ``tokens`` order.

        Time code = ``start_time_code + k``, for a stage whose ``timeCodesPerSecond`` (and
        ``framesPerSecond``) is ``float(fps)``; end time code ``start_time_code + n - 1``."""
        w = self.weights.astype(np.float32)
        return {float(start_time_code + k): w[k].copy() for k in range(len(w))}

    def to_csv(self) -> str:
        """``frame,time_s,<tokens...>`` then one row per frame; numbers printed exactly (shortest
        repr that reads back to the same float64)."""
        rows = [",".join(("frame", "time_s", *self.tokens))]
        for k, (t, w) in enumerate(zip(self.times, self.weights)):
            rows.append(",".join((str(k), repr(float(t)), *(repr(float(x)) for x in w))))
        return "\n".join(rows) + "\n"


@dataclass(frozen=True)
class Timeline:
    """Events (AU curves) that together make a dynamic expression."""

    events: tuple[Event, ...] = ()

    @classmethod
    def from_expression(cls, expression: str | Mapping[str, float], envelope: Envelope, *,
                        presets: Mapping[str, Preset] | None = None,
                        scale: IntensityScale = DEFAULT_SCALE) -> Timeline:
        """Every AU of an expression on one envelope, its weight as the peak."""
        keys = _as_keys(expression, presets, scale)
        return cls(tuple(Event(token_of(*k), replace(envelope, peak=w)) for k, w in keys.items()))

    def __add__(self, other: Timeline) -> Timeline:
        return Timeline(self.events + other.events)

    def channels(self) -> tuple[str, ...]:
        """The tokens sampled without a model: each AU's token, split into _L and _R where any event
        names a side (as :func:`parse_expression` does)."""
        acc: dict[Key, float] = {}
        for event in self.events:
            _assign(acc, parse_token(event.token), 0.0)
        return tuple(token_of(*k) for k in sorted(acc, key=_sort_key))

    def sample(self, fps: int | float | str | Fraction, duration: int | float | Fraction,
               tokens: Sequence[str] | None = None, *, combine: Literal["max", "sum"] = "max",
               on_missing: Literal["error", "warn"] = "error") -> Samples:
        """Weights at frame times k / fps (k = 0 ... floor(duration * fps), :func:`frame_count`).

        ``tokens``: the model's blend-shape tokens (columns in that order; AUs land on them as in
        :func:`resolve`); None: :meth:`channels`. Events of the same column combine by their
        maximum (``combine="sum"``: their sum), then are clipped to [0, 1]."""
        if combine not in ("max", "sum"):
            raise ExpressionError(f"combine must be 'max' or 'sum', got {combine!r}")
        times = frame_times(fps, duration)
        if tokens is None:
            tokens = self.channels()
            split = {parse_token(t)[0] for t in tokens if parse_token(t)[1]}

            def targets(key: Key) -> list[str]:
                number, side = key
                return [token_of(number, s) for s in SIDES] if side is None and number in split else [token_of(*key)]
        else:
            targets = _Targets(tokens, on_missing)
        tokens = tuple(tokens)
        column = {t: i for i, t in enumerate(tokens)}
        weights = np.zeros((len(times), len(tokens)))
        for event in self.events:
            curve = event.envelope(times)
            for token in targets(parse_token(event.token)):
                j = column[token]
                weights[:, j] = np.maximum(weights[:, j], curve) if combine == "max" else weights[:, j] + curve
        clipped = int(np.count_nonzero(weights > 1.0))
        if clipped:
            log.info("%d summed weights above 1 clipped to 1", clipped)
        return Samples(parse_fps(fps), tokens, np.clip(weights, 0.0, 1.0))

    def usd_time_samples(self, fps, duration, tokens: Sequence[str], start_time_code: float = 0.0,
                         **kwargs) -> dict[float, np.ndarray]:
        """:meth:`sample` on the model's ``tokens``, as USD time samples (:meth:`Samples.usd_time_samples`)."""
        return self.sample(fps, duration, tokens, **kwargs).usd_time_samples(start_time_code)


@dataclass(frozen=True)
class CurveConfig:
    """One envelope for every AU of an expression, and the sampling (``facestim expression curve``)."""

    onset: float = option(0.0, "onset start: the AUs begin to rise (s)", metavar="S")
    apex: float = option(0.5, "apex start: the AUs reach their weights (s)", metavar="S")
    apex_end: float = option(1.5, "apex end: the AUs begin to fall (s; inf holds the apex)", metavar="S")
    offset_end: float = option(2.0, "offset end: the AUs are back at 0 (s; inf with --apex-end inf)", metavar="S")
    easing: Easing = option("smoothstep", "easing of onset and offset")
    fps: str = option("30", "frame rate, a number or a ratio such as 30000/1001", metavar="FPS")
    duration: float = option(2.0, "clip length (s): frames at k / fps <= duration", metavar="S")

    def __post_init__(self):
        self.envelope()
        frame_count(self.fps, self.duration)

    def envelope(self, peak: float = 1.0) -> Envelope:
        return Envelope(self.onset, self.apex, self.apex_end, self.offset_end, peak, self.easing)


# ============================================================================ text tables


def format_weights(weights: Mapping[str, float]) -> str:
    """A token / weight / name table of an expression (one line per token; neutral says so)."""
    if not weights:
        return "neutral: no action units"
    width = max(len(t) for t in weights)
    return "\n".join(f"{t:<{width}}  {w:<6.4g}  {describe(t)}" for t, w in weights.items())


def format_presets(presets: Mapping[str, Preset], scale: IntensityScale = DEFAULT_SCALE) -> str:
    """One line per preset: name, source, spec and the resolved tokens."""
    width = max((len(n) for n in presets), default=0)
    lines = []
    for name, preset in presets.items():
        resolved = parse_expression(name, presets, scale)
        weights = ", ".join(f"{t} {w:.4g}" for t, w in resolved.items()) or "no action units"
        lines.append(f"{name:<{width}}  {preset.source}  {preset.spec or '-'}  ->  {weights}")
    return "\n".join(lines)
