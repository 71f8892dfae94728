"""ICT-FaceKit Light (MIT, USC ICT) identities as textured meshes, for validation only.

The kit is read from a path the user gives (tests use ``../shared/data/ict-facekit-light``); it
is never bundled. An identity is ``neutral + w @ identity_deltas`` with w ~ N(0, 1) per mode,
converted from cm to mm. The scanned surface keeps the face, the back of the head and the
eyeballs (sclera and iris); the kit has no skin texture, so skin gets a plain albedo.
Landmarks: the kit's 68 Multi-PIE vertices, named ``ibug:N`` and mapped to canonical names.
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

KIT_FILE = "ict_facekit_light.npz"
CM_TO_MM = 10.0
SCANNED_MATERIALS = ("M_Face", "M_BackHead", "M_ScleraLeft", "M_IrisLeft", "M_ScleraRight", "M_IrisRight")
SKIN_ALBEDO = (0.55, 0.38, 0.30)
SCLERA_ALBEDO = (0.70, 0.66, 0.60)
IRIS_ALBEDO = (0.06, 0.035, 0.02)


@dataclass(frozen=True)
class FaceKit:
    """neutral : (n, 3) mm; identity_deltas : (100, n, 3) mm; faces : (m, 3) scanned triangles;
    vertex_colors : (n, 3) linear; landmark_ids : name -> vertex id."""

    neutral: np.ndarray
    identity_deltas: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray
    landmark_ids: dict[str, int]


@lru_cache(maxsize=2)
def load_face_kit(folder: str | os.PathLike) -> FaceKit:
    """Read the kit's npz from ``folder``; InputError naming the file when absent or malformed."""
    path = Path(folder) / KIT_FILE
    if not path.is_file():
        raise InputError("ICT-FaceKit Light file not found", path)
    data = np.load(path)
    triangles, polygon = triangulate_polygons(data["face_vertex_counts"], data["face_vertex_indices"])
    names = [str(n) for n in data["material_names"]]
    keep = np.isin(data["face_material"][polygon], [names.index(m) for m in SCANNED_MATERIALS])
    colours = np.tile(np.array(SKIN_ALBEDO, np.float32), (len(data["neutral"]), 1))
    parts = {str(n): r for n, r in zip(data["part_names"], data["part_vertex_ranges"])}
    for part, albedo in (("sclera_left", SCLERA_ALBEDO), ("sclera_right", SCLERA_ALBEDO),
                         ("iris_left", IRIS_ALBEDO), ("iris_right", IRIS_ALBEDO)):
        lo, hi = parts[part]
        colours[lo:hi + 1] = albedo
    landmarks = {canonical_name(f"ibug:{i}"): int(v) for i, v in enumerate(data["landmarks_multipie68"])}
    return FaceKit(data["neutral"].astype(np.float64) * CM_TO_MM,
                   data["identity_deltas"].astype(np.float64) * CM_TO_MM,
                   triangles[keep], colours, landmarks)


def identity(kit: FaceKit, seed: int, name: str = "") -> tuple[TexturedMesh, dict[str, np.ndarray], np.ndarray]:
    """A random identity (weights ~ N(0, 1), seeded): (mesh mm, landmarks mm, weights (100,))."""
    weights = np.random.default_rng(seed).standard_normal(len(kit.identity_deltas))
    vertices = kit.neutral + np.tensordot(weights, kit.identity_deltas, axes=1)
    mesh = TexturedMesh(vertices=vertices, faces=kit.faces, vertex_colors=kit.vertex_colors,
                        name=name or f"ict-{seed}")
    return mesh, {n: vertices[i].copy() for n, i in kit.landmark_ids.items()}, weights
