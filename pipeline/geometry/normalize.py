"""Pose and scale normalisation of a face from four landmarks (paper section 4.2), pure numpy.

Reference points: P_R, P_L (outer eye corners ``eye_outer_r`` / ``eye_outer_l``), M_R, M_L
(mouth corners), P_M and M_M their midpoints. The unit normal of triangle (P_R, P_L, M_M),
pointing out of the face, becomes +Z; P_R -> P_L with its Z component removed becomes +X;
Y = Z x X. Origin (our choice; the paper leaves it open): the centre of the four reference
points, i.e. the midpoint of P_M and M_M. Scale ("paper" method): |M_R M_L| becomes the generic
expression model's mouth width; the "rigid" method keeps metric size.

    p_normalised = scale * R @ (p_scan - origin)          R rows = (X, Y, Z) in scan coordinates
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry.landmarks import REQUIRED_LANDMARKS

#: Mouth width |M_R M_L| of the generic expression model, mm: the MakeHuman hm08 base mesh
#: (whose FACS targets the expression stage uses), measured between its mouth-corner vertices.
GENERIC_MOUTH_WIDTH_MM = 49.32
REFERENCE_POINTS = REQUIRED_LANDMARKS  # the four points every scan must carry
#: Reference triangles flatter than this (sine of the smallest angle) are degenerate.
MIN_TRIANGLE_SINE = 0.05
METHODS = ("paper", "rigid")


class NormalizationError(ValueError):
    """Degenerate or mirrored reference points; the message names the problem (no file)."""


@dataclass(frozen=True)
class Normalization:
    """A similarity transform into the normalised face frame.

    rotation : (3, 3) float64, rows are the normalised X, Y, Z axes in scan coordinates
    origin : (3,) float64, scan units; scale : normalised mm per scan unit
    """

    rotation: np.ndarray
    origin: np.ndarray
    scale: float
    method: str
    mouth_width_before: float
    reference_mouth_width: float

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) column-vector matrix: [p_n, 1] = M @ [p_scan, 1]."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = -self.scale * self.rotation @ self.origin
        return m

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Normalise points. points : (n, 3) scan units -> (n, 3) mm, normalised frame."""
        return self.scale * (np.asarray(points, np.float64) - self.origin) @ self.rotation.T


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def reference_triangle_check(p_r: np.ndarray, p_l: np.ndarray, m_m: np.ndarray) -> None:
    """Raise NormalizationError when the reference points coincide or are collinear."""
    sides = [np.linalg.norm(p_l - p_r), np.linalg.norm(m_m - p_l), np.linalg.norm(p_r - m_m)]
    if min(sides) <= 1e-9 * max(max(sides), 1e-300):
        raise NormalizationError("reference points coincide (eye corners and mouth midpoint are not distinct)")
    area2 = np.linalg.norm(np.cross(p_l - p_r, m_m - p_r))
    # smallest-angle sine = 2 area / (product of the two longest sides)
    longest = sorted(sides)[1:]
    if area2 / (longest[0] * longest[1]) < MIN_TRIANGLE_SINE:
        raise NormalizationError("reference points are collinear (eye corners and mouth midpoint lie on a line)")


def normalization(landmarks: dict[str, np.ndarray], method: str = "paper",
                  mouth_width_mm: float = GENERIC_MOUTH_WIDTH_MM) -> Normalization:
    """The normalising transform of a face from its landmarks (scan frame, scan units)."""
    if method not in METHODS:
        raise NormalizationError(f"unknown normalisation method {method!r} (use {' or '.join(METHODS)})")
    p_r, p_l, m_r, m_l = (np.asarray(landmarks[n], np.float64) for n in REFERENCE_POINTS)
    p_m, m_m = (p_r + p_l) / 2, (m_r + m_l) / 2
    reference_triangle_check(p_r, p_l, m_m)
    mouth = float(np.linalg.norm(m_l - m_r))
    if mouth <= 1e-9 * np.linalg.norm(p_l - p_r):
        raise NormalizationError("mouth corners coincide")
    # (M_M - P_R) x (P_L - P_R) points out of the face for a face whose right is the subject's right
    z = _unit(np.cross(m_m - p_r, p_l - p_r))
    x = p_l - p_r
    x = _unit(x - (x @ z) * z)
    y = np.cross(z, x)
    scale = mouth_width_mm / mouth if method == "paper" else 1.0
    return Normalization(np.stack([x, y, z]), (p_m + m_m) / 2, float(scale), method, mouth, float(mouth_width_mm))


def protrusion(points_normalised: np.ndarray, landmarks_normalised: dict[str, np.ndarray]) -> float:
    """Mean signed depth (mm, along +Z) of the scan surface near the face centre.

    A face protrudes toward the viewer (nose, cheeks, lips in front of the eye-corner / mouth-corner
    plane), so this is clearly positive when right and left are annotated correctly and negative
    when they are swapped (the computed normal then points into the head).
    points_normalised : (n, 3) mm; uses the points within 0.6 x the outer-canthal distance of the
    origin.
    """
    eye = np.linalg.norm(landmarks_normalised["eye_outer_l"] - landmarks_normalised["eye_outer_r"])
    near = np.linalg.norm(points_normalised, axis=1) < 0.6 * eye
    if near.sum() < 10:
        return float("nan")
    return float(points_normalised[near, 2].mean())
