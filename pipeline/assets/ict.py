"""ICT-FaceKit Light (MIT, USC ICT) identities as textured meshes, for validation only.

The kit is read from a path the user gives (tests use ``../shared/data/ict-facekit-light``); it
is never bundled. An identity is ``neutral + w @ identity_deltas``, converted from cm to mm, with
explicit weights w (the model's SD units) or w ~ N(0, 1) per mode from a seed
(:func:`identity_weights`).

Scanned surface: triangles are selected by the kit's part vertex ranges. Kept are the skin (the
``face`` and ``head_and_neck`` parts: every corner in them) and the eyeballs (``sclera_*`` and
``iris_*``: all three corners in one of them), so the scanner sees an eye through the lid
opening; the mouth and eye sockets, gums, teeth, lashes and the lacrimal / blend / occlusion
shells are dropped. :attr:`FaceKit.eye_face` marks the eyeball triangles (validation excludes the
eye openings by it). The kit has no skin texture, so skin gets a plain albedo; sclera and iris
their own (both above the range finder's dark-dropout luminance).

Landmarks: the kit's 68 Multi-PIE vertices, named ``ibug:N`` and stored under their canonical
names where one exists (:func:`pipeline.geometry.landmarks.canonical_name`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.geometry.landmarks import canonical_name
from pipeline.geometry.mesh import TexturedMesh, triangulate_polygons

__all__ = ["FaceKit", "load_face_kit", "identity", "identity_weights", "KIT_FILE", "SKIN_PARTS", "EYE_PARTS"]

KIT_FILE = "ict_facekit_light.npz"
CM_TO_MM = 10.0
#: Parts whose triangles are kept: skin (all corners in these parts) and eyeballs (all corners
#: in one of these parts).
SKIN_PARTS = ("face", "head_and_neck")
EYE_PARTS = ("sclera_left", "iris_left", "sclera_right", "iris_right")
SKIN_ALBEDO = (0.55, 0.38, 0.30)
SCLERA_ALBEDO = (0.70, 0.66, 0.60)
IRIS_ALBEDO = (0.06, 0.035, 0.02)


@dataclass(frozen=True)
class FaceKit:
    """neutral : (n, 3) float64 mm; identity_deltas : (100, n, 3) float64 mm per unit weight;
    faces : (m, 3) int64 scanned triangles; eye_face : (m,) bool, True for eyeball triangles;
    vertex_colors : (n, 3) float32 linear albedo; landmark_ids : name -> vertex id (68, iBUG order)."""

    neutral: np.ndarray
    identity_deltas: np.ndarray
    faces: np.ndarray
    eye_face: np.ndarray
    vertex_colors: np.ndarray
    landmark_ids: dict[str, int]

    @property
    def n_modes(self) -> int:
        return len(self.identity_deltas)


@lru_cache(maxsize=2)
def load_face_kit(folder: str | os.PathLike) -> FaceKit:
    """Read the kit's npz from ``folder``; InputError naming the file when absent or malformed."""
    path = Path(folder) / KIT_FILE
    if not path.is_file():
        raise InputError("ICT-FaceKit Light file not found", path)
    try:
        data = np.load(path)
        neutral = data["neutral"]
        parts = {str(n): (int(r[0]), int(r[1])) for n, r in zip(data["part_names"], data["part_vertex_ranges"])}
        triangles, _ = triangulate_polygons(data["face_vertex_counts"], data["face_vertex_indices"])
        deltas = data["identity_deltas"].astype(np.float64) * CM_TO_MM
        landmark_vertices = data["landmarks_multipie68"]
        missing = [p for p in SKIN_PARTS + EYE_PARTS if p not in parts]
    except (KeyError, ValueError, OSError) as exc:
        raise InputError(f"not an ICT-FaceKit Light file ({str(exc).splitlines()[0]})", path) from None
    if missing:
        raise InputError(f"not an ICT-FaceKit Light file (no part {missing[0]!r})", path)
    part_of = np.full(len(neutral), "", dtype=object)
    for name, (lo, hi) in parts.items():
        if name != "narrow_face":  # a subset of "face"
            part_of[lo:hi + 1] = name
    tri_part = part_of[triangles]
    skin = np.isin(tri_part, SKIN_PARTS).all(axis=1)
    eye = (tri_part[:, 0] == tri_part[:, 1]) & (tri_part[:, 1] == tri_part[:, 2]) & np.isin(tri_part[:, 0], EYE_PARTS)
    keep = skin | eye
    colours = np.tile(np.array(SKIN_ALBEDO, np.float32), (len(neutral), 1))
    for part, albedo in (("sclera_left", SCLERA_ALBEDO), ("sclera_right", SCLERA_ALBEDO),
                         ("iris_left", IRIS_ALBEDO), ("iris_right", IRIS_ALBEDO)):
        lo, hi = parts[part]
        colours[lo:hi + 1] = albedo
    landmarks = {canonical_name(f"ibug:{i}"): int(v) for i, v in enumerate(landmark_vertices)}
    return FaceKit(neutral.astype(np.float64) * CM_TO_MM, deltas, triangles[keep].astype(np.int64), eye[keep],
                   colours, landmarks)


def identity_weights(seed: int, n_modes: int = 100) -> np.ndarray:
    """Identity weights ~ N(0, 1) (the model's SD units), seeded: (n_modes,) float64."""
    return np.random.default_rng(seed).standard_normal(n_modes)


def identity(kit: FaceKit, seed: int | None = None, name: str = "", *,
             weights: np.ndarray | None = None) -> tuple[TexturedMesh, dict[str, np.ndarray], np.ndarray]:
    """An identity ``neutral + weights @ identity_deltas``: (mesh mm, landmarks mm, weights).

    Either ``seed`` (weights ~ N(0, 1) over all modes, :func:`identity_weights`) or ``weights``
    ((k,) SD units for the first k <= 100 modes; the rest are 0). The mesh is named ``name``, else
    ``ict-<seed>`` (``ict`` for explicit weights).
    """
    if (seed is None) == (weights is None):
        raise ValueError("identity needs exactly one of seed and weights")
    if weights is None:
        w = identity_weights(seed, kit.n_modes)
    else:
        w = np.asarray(weights, np.float64).ravel()
        if len(w) > kit.n_modes or not np.all(np.isfinite(w)):
            raise ValueError(f"identity weights: need at most {kit.n_modes} finite values, got {len(w)}")
    vertices = kit.neutral + np.tensordot(w, kit.identity_deltas[:len(w)], axes=1)
    mesh = TexturedMesh(vertices=vertices, faces=kit.faces, vertex_colors=kit.vertex_colors,
                        name=name or (f"ict-{seed}" if seed is not None else "ict"))
    return mesh, {n: vertices[i].copy() for n, i in kit.landmark_ids.items()}, w
