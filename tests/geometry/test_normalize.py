"""Normalisation: invariance to rigid transforms and scale, axes, degenerate and swapped input."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.geometry.normalize import GENERIC_MOUTH_WIDTH_MM, NormalizationError, normalization, protrusion

FACE = {  # a frontal face in mm, looking down +Z
    "eye_outer_r": np.array([-45.0, 30.0, 0.0]), "eye_outer_l": np.array([45.0, 31.0, 1.0]),
    "mouth_corner_r": np.array([-25.0, -40.0, 5.0]), "mouth_corner_l": np.array([24.0, -41.0, 4.0]),
    "nose_tip": np.array([0.0, 0.0, 30.0]),
}


def moved(points, rotation, scale, shift):
    return {n: scale * rotation.apply(p) + shift for n, p in points.items()}


def test_axes_follow_the_paper():
    n = normalization(FACE)
    lm = {k: n.apply(v) for k, v in FACE.items()}
    assert lm["eye_outer_l"][0] > 0 > lm["eye_outer_r"][0]  # P_R -> P_L along +X
    assert abs(lm["eye_outer_l"][2] - lm["eye_outer_r"][2]) < 1e-9 < lm["nose_tip"][2]  # +Z out of the face
    assert lm["eye_outer_l"][1] > 0 > lm["mouth_corner_l"][1]  # Y up
    assert np.linalg.norm(lm["mouth_corner_l"] - lm["mouth_corner_r"]) == pytest.approx(GENERIC_MOUTH_WIDTH_MM)
    centre = sum(lm[k] for k in ("eye_outer_r", "eye_outer_l", "mouth_corner_r", "mouth_corner_l")) / 4
    assert np.allclose(centre, 0, atol=1e-9)
    assert np.allclose(n.rotation @ n.rotation.T, np.eye(3)) and np.linalg.det(n.rotation) > 0


@pytest.mark.parametrize("seed", range(5))
def test_invariant_to_a_random_similarity_transform(seed):
    rng = np.random.default_rng(seed)
    rotation = Rotation.random(random_state=seed)
    scale = float(rng.uniform(0.01, 20))
    shift = rng.normal(0, 500, 3)
    cloud = np.random.default_rng(99).normal(0, 50, (200, 3))
    ref = normalization(FACE)
    other_lm = moved(FACE, rotation, scale, shift)
    other = normalization(other_lm)
    a = ref.apply(cloud)
    b = other.apply(scale * rotation.apply(cloud) + shift)
    assert np.abs(a - b).max() <= 1e-6 * np.abs(a).max()


def test_rigid_keeps_size():
    n = normalization(FACE, method="rigid")
    assert n.scale == 1.0
    lm = {k: n.apply(v) for k, v in FACE.items()}
    assert np.linalg.norm(lm["eye_outer_l"] - lm["eye_outer_r"]) == pytest.approx(
        np.linalg.norm(FACE["eye_outer_l"] - FACE["eye_outer_r"]))


def test_coincident_and_collinear_reference_points():
    same = {**FACE, "eye_outer_l": FACE["eye_outer_r"].copy()}
    with pytest.raises(NormalizationError, match="reference points coincide"):
        normalization(same)
    line = {**FACE, "mouth_corner_r": np.array([-1.0, 30.5, 0.5]), "mouth_corner_l": np.array([1.0, 30.5, 0.5])}
    with pytest.raises(NormalizationError, match="reference points are collinear"):
        normalization(line)


def test_swapped_sides_flip_the_protrusion():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-40, 40, (2, 2000))
    face = np.stack([x, y, 30 * np.exp(-(x**2 + y**2) / 800)], 1)  # a bump toward +Z
    good = normalization(FACE)
    lm = {k: good.apply(v) for k, v in FACE.items()}
    assert protrusion(good.apply(face), lm) > 5
    swapped = {**FACE, "eye_outer_r": FACE["eye_outer_l"], "eye_outer_l": FACE["eye_outer_r"],
               "mouth_corner_r": FACE["mouth_corner_l"], "mouth_corner_l": FACE["mouth_corner_r"]}
    bad = normalization(swapped)
    lm_bad = {k: bad.apply(v) for k, v in swapped.items()}
    assert protrusion(bad.apply(face), lm_bad) < -5
