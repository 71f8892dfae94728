"""The canonical landmark vocabulary and the iBUG / Multi-PIE 68-point mapping.

Names are snake_case; a side suffix ``_r`` / ``_l`` is always the *subject's own* right / left
(so ``eye_outer_r`` appears on the image left of a frontal photograph). iBUG points are written
``ibug:0`` ... ``ibug:67`` (0-based, the usual 68-point order: 0-16 jaw contour from the subject's
right, 17-21 right brow outer->inner, 22-26 left brow inner->outer, 27-30 nose bridge, 31-35
nostril base, 36-41 right eye from the outer corner, 42-47 left eye from the inner corner,
48-59 outer lip from the right corner, 60-67 inner lip). A landmark file may mix both schemes;
an iBUG point that has a canonical equivalent is stored under its canonical name.
"""

from __future__ import annotations

import re

#: Canonical landmarks with a one-line anatomical definition each.
CANONICAL_LANDMARKS: dict[str, str] = {
    "eye_outer_r": "exocanthion: outer corner of the right eye",
    "eye_outer_l": "exocanthion: outer corner of the left eye",
    "eye_inner_r": "endocanthion: inner corner of the right eye",
    "eye_inner_l": "endocanthion: inner corner of the left eye",
    "eye_upper_r": "highest point of the right upper eyelid margin",
    "eye_upper_l": "highest point of the left upper eyelid margin",
    "eye_lower_r": "lowest point of the right lower eyelid margin",
    "eye_lower_l": "lowest point of the left lower eyelid margin",
    "brow_outer_r": "lateral end of the right eyebrow",
    "brow_outer_l": "lateral end of the left eyebrow",
    "brow_mid_r": "highest point of the right eyebrow",
    "brow_mid_l": "highest point of the left eyebrow",
    "brow_inner_r": "medial end of the right eyebrow",
    "brow_inner_l": "medial end of the left eyebrow",
    "nasion": "deepest point of the nose bridge between the eyes, on the midline",
    "nose_tip": "pronasale: most protruding point of the nose",
    "subnasale": "junction of the columella and the upper lip, on the midline",
    "alar_r": "alar base: where the right nostril wing meets the face",
    "alar_l": "alar base: where the left nostril wing meets the face",
    "mouth_corner_r": "cheilion: right corner of the mouth",
    "mouth_corner_l": "cheilion: left corner of the mouth",
    "lip_upper_mid": "labrale superius: upper vermilion border on the midline",
    "lip_lower_mid": "labrale inferius: lower vermilion border on the midline",
    "chin": "menton / gnathion: lowest point of the chin on the midline",
    "contour_eye_r": "right face contour (silhouette in frontal view) at the height of the eye corners",
    "contour_eye_l": "left face contour (silhouette in frontal view) at the height of the eye corners",
    "contour_mouth_r": "right face contour (silhouette in frontal view) at the height of the mouth corners",
    "contour_mouth_l": "left face contour (silhouette in frontal view) at the height of the mouth corners",
    "forehead_top": "trichion: hairline (top of the forehead) on the midline",
}

#: The landmarks every scan must carry: the paper's normalisation reference points.
REQUIRED_LANDMARKS: tuple[str, ...] = ("eye_outer_r", "eye_outer_l", "mouth_corner_r", "mouth_corner_l")

#: iBUG 68 index -> canonical name, where one exists.
IBUG_TO_CANONICAL: dict[int, str] = {
    8: "chin",
    17: "brow_outer_r", 19: "brow_mid_r", 21: "brow_inner_r",
    22: "brow_inner_l", 24: "brow_mid_l", 26: "brow_outer_l",
    27: "nasion", 30: "nose_tip", 31: "alar_r", 33: "subnasale", 35: "alar_l",
    36: "eye_outer_r", 39: "eye_inner_r", 42: "eye_inner_l", 45: "eye_outer_l",
    48: "mouth_corner_r", 51: "lip_upper_mid", 54: "mouth_corner_l", 57: "lip_lower_mid",
}

LANDMARK_SOURCES: tuple[str, ...] = ("manual", "virtual", "automatic")

_IBUG = re.compile(r"^ibug:(\d{1,2})$")


def canonical_name(name: str) -> str:
    """Map a landmark name as written in a file to the stored name.

    Canonical names pass through; ``ibug:N`` becomes the canonical equivalent where one exists,
    else stays ``ibug:N``. Raises ``KeyError`` with the offending name for anything else.
    """
    if not is_known(name):
        raise KeyError(name)
    name = name.strip()
    if name in CANONICAL_LANDMARKS:
        return name
    index = _ibug_index(name)
    return IBUG_TO_CANONICAL.get(index, f"ibug:{index}")


def _ibug_index(name: str) -> int | None:
    """N of a valid ``ibug:N`` (0-67), else None."""
    match = _IBUG.match(name.strip().lower())
    return int(match.group(1)) if match and int(match.group(1)) <= 67 else None


def is_known(name: str) -> bool:
    """True when ``name`` is a canonical name or a valid ``ibug:N`` point."""
    return name.strip() in CANONICAL_LANDMARKS or _ibug_index(name) is not None
