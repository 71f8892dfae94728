"""pipeline.model.fit on a known answer: the CC0 generic model fitted through a face that IS the
generic model, resampled into the layout and moved by a known similarity, recovers the similarity
(whole head, eyes included) with a near-zero residual; the correspondence places any face's
head (covariant, both rules), keeps the outside smooth, and fails loudly with its residual."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from pipeline.geometry.mesh import ScanData
from pipeline.geometry.registration import Similarity, similarity
from pipeline.geometry.resample import resample_scan
from pipeline.geometry.surface import distance_to_surface
from pipeline.model.fit import FitError, fit_generic_model, fitted_head, placed
from tests.geometry.test_registration import rotation

TRUTH = Similarity(1.07, rotation([0.3, 1.0, 0.2], 4.0), np.array([2.0, -3.0, 1.5]))


@pytest.fixture(scope="module")
def generic(anny):
    from pipeline.assets.expression import anny_expression_model

    return anny_expression_model(anny)


@pytest.fixture(scope="module")
def resampled(generic):
    """The generic model's own head resampled into the layout (its own patch lattice)."""
    v = generic.vertices.astype(np.float64)
    scan = ScanData(points=v, colors=np.full((len(v), 3), 0.5, np.float32), has_color=False, source=Path("generic"),
                    faces=generic.faces)
    return resample_scan(scan, generic.landmarks(), subject_id="generic")


@pytest.fixture(scope="module")
def known(generic, resampled):
    """(sample points, correspondence) for the generic model moved by TRUTH."""
    points = TRUTH.apply(resampled.points)
    landmarks = {name: TRUTH.apply(p[None])[0] for name, p in generic.landmarks().items()}
    return points, fit_generic_model(generic, points, resampled.layout, landmarks, sample="generic")


def _edges(faces):
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def test_fitting_the_generic_model_to_itself_recovers_the_transform(generic, known):
    _, c = known
    v = generic.vertices.astype(np.float64)
    error = np.linalg.norm(c.head - TRUTH.apply(v), axis=1)
    assert c.residual.mean_mm < 0.05 and c.residual.p95_mm < 0.2
    assert error.mean() < 0.15 and error.max() < 1.0
    assert error[c.groups >= 0].max() < 0.2                # the eyeballs, rigidly with their lids
    recovered = similarity(v, c.head)
    assert recovered.scale == pytest.approx(TRUTH.scale, abs=1e-3)
    angle = np.degrees(np.arccos(np.clip((np.trace(recovered.rotation @ TRUTH.rotation.T) - 1) / 2, -1, 1)))
    assert angle < 0.1
    np.testing.assert_allclose(recovered.translation, TRUTH.translation, atol=0.1)
    np.testing.assert_allclose(c.generic_to_fit[:3, :3], TRUTH.scale * TRUTH.rotation, atol=1e-9)
    assert c.sample == "generic" and c.rule == "barycentric"


def test_the_sample_face_gives_back_its_fitted_head(known):
    points, c = known
    np.testing.assert_allclose(fitted_head(c, points), c.head, atol=1e-9)
    inside = c.head[c.inside]
    region = c.face_region[c.inside]
    distance = distance_to_surface(inside[region], points, c.layout.faces)
    assert distance.mean() == pytest.approx(c.residual.mean_mm, abs=1e-3)


def test_fitted_head_is_covariant_under_a_similarity(known):
    points, c = known
    move = Similarity(0.9, rotation([1.0, 0.0, 0.3], 12.0), np.array([-5.0, 7.0, 20.0]))
    # exact but for the normal offsets, which stay in mm: off by (1 - 0.9) x the largest offset
    tolerance = 0.1 * np.abs(c.offsets).max() + 1e-3
    np.testing.assert_allclose(fitted_head(c, move.apply(points)), move.apply(c.head), atol=tolerance)


def test_both_correspondence_rules_place_the_inside_on_the_face(known):
    points, c = known
    nearest = dataclasses.replace(c, rule="nearest")
    np.testing.assert_array_equal(placed(nearest, points), points[c.nearest])
    np.testing.assert_allclose(placed(c, points, rule="nearest"), points[c.nearest])
    spacing = float(np.median(np.linalg.norm(points[c.layout.faces[:, 0]] - points[c.layout.faces[:, 1]], axis=1)))
    head = fitted_head(nearest, points)
    moved = np.linalg.norm(head[c.inside] - c.head[c.inside], axis=1)
    assert moved.max() < 2 * spacing                        # the paper's rule: within a grid cell
    assert np.isfinite(head).all()
    with pytest.raises(ValueError, match="rule 'closest' is not one of barycentric, nearest"):
        placed(c, points, rule="closest")
    with pytest.raises(ValueError, match=r"face points have shape \(10, 3\); the correspondence's layout has 90000"):
        fitted_head(c, np.zeros((10, 3)))


def test_a_changed_face_keeps_the_outside_smooth_and_the_inside_on_it(known):
    """A smoothly deformed face (wider, longer chin, a bump on the cheek): the outside vertices'
    edges change length by no more than the face does, and the inside vertices lie on it."""
    points, c = known
    p = points - points.mean(axis=0)
    warped = points + np.c_[0.06 * p[:, 0], 0.04 * np.minimum(p[:, 1], 0.0),
                            3.0 * np.exp(-((p[:, 0] - 35) ** 2 + (p[:, 1] + 10) ** 2) / 400.0)]
    head = fitted_head(c, warped)
    e = _edges(c.faces)
    ratio = np.linalg.norm(head[e[:, 0]] - head[e[:, 1]], axis=1) / np.linalg.norm(c.head[e[:, 0]] - c.head[e[:, 1]],
                                                                                    axis=1)
    inside = np.zeros(c.n_vertices, bool)
    inside[c.inside] = True
    outside = ~inside[e].any(axis=1)
    assert 0.8 < ratio[outside].min() and ratio[outside].max() < 1.25
    distance = distance_to_surface(head[c.inside], warped, c.layout.faces)
    assert np.abs(distance - np.abs(c.offsets)).max() < 0.1  # each at its offset from the new surface
    eyes = c.groups >= 0
    for part in range(c.groups.max() + 1):                   # rigid: distances within the eyeball kept
        ids = np.flatnonzero(c.groups == part)
        d0 = np.linalg.norm(c.head[ids] - c.head[ids].mean(0), axis=1)
        d1 = np.linalg.norm(head[ids] - head[ids].mean(0), axis=1)
        np.testing.assert_allclose(d1 / d0, (d1 / d0).mean(), atol=1e-9)
    assert eyes.sum() == 144


def test_a_fit_above_the_residual_limit_fails_with_its_residual(generic, resampled):
    landmarks = generic.landmarks()
    with pytest.raises(FitError, match=r"^sample g: the non-rigid fit did not converge: mean residual 0\.0\d mm "
                                       r"over \d+ face-region vertices \(p95 0\.\d\d mm, max 0\.\d\d mm; "
                                       r"limit 0\.001 mm\)$"):
        fit_generic_model(generic, resampled.points, resampled.layout, landmarks, max_residual_mm=0.001, sample="g")


def test_landmarks_that_miss_the_surface_fail_in_one_line(generic, resampled):
    landmarks = {name: p + [0, 0, 60.0] for name, p in generic.landmarks().items()}
    with pytest.raises(FitError, match=r"^the non-rigid fit found no surface: only 0 template vertices found the "
                                       r"target surface within 10 mm \(the initial alignment is off\)$"):
        fit_generic_model(generic, resampled.points, resampled.layout, landmarks)
    del landmarks["mouth_corner_l"]
    with pytest.raises(FitError, match="^the sample face has no landmark 'mouth_corner_l'"):
        fit_generic_model(generic, resampled.points, resampled.layout, landmarks)


def test_another_generic_model_fits_too(shared_data, generic, resampled):
    """ICT-FaceKit Light (17,202 vertices, its own face region, two-part eyeballs) through the CC0
    model's resampled head: within the validity criterion, whole, eyeballs rigid (sclera and iris
    as one part)."""
    from pipeline.assets.expression import load_expression_model

    ict = load_expression_model(shared_data / "ict-facekit-light")
    c = fit_generic_model(ict, resampled.points, resampled.layout, generic.landmarks())
    assert c.residual.mean_mm < 0.5 and np.isfinite(c.head).all()
    assert c.groups.max() + 1 == 2 and ((c.groups >= 0) == ict.regions["eyes"]).all()
    assert not np.isin(c.inside, np.flatnonzero(ict.regions["eyes"])).any()


def test_a_misplaced_landmark_is_left_out_of_the_alignment(generic, caplog):
    """A sample landmark far from where the rest put it (the demo's s038 has contour_mouth_l on the
    mouth corner, 51 mm off) is dropped, and the alignment is the one the others give; the four
    reference points are always kept."""
    from pipeline.model.fit import landmark_alignment

    landmarks = {name: TRUTH.apply(p[None])[0] for name, p in generic.landmarks().items()}
    landmarks["contour_mouth_l"] = landmarks["mouth_corner_l"].copy()
    with caplog.at_level("INFO", logger="pipeline.model.fit"):
        sim, names = landmark_alignment(generic, landmarks)
    assert "contour_mouth_l" not in names and len(names) == len(landmarks) - 1
    assert "landmark 'contour_mouth_l' is" in caplog.text
    np.testing.assert_allclose(sim.matrix, TRUTH.matrix, atol=1e-6)
    landmarks["mouth_corner_l"] = landmarks["mouth_corner_l"] + [40.0, 0, 0]
    _, names = landmark_alignment(generic, landmarks)
    assert "mouth_corner_l" in names


def test_placement_smoothing_keeps_affine_faces_and_averages_jitter():
    """fitted_head averages the inside vertices' displacement over PLACEMENT_SIGMA_MM after the
    best affine map: an affine-moved placement comes back exactly, sub-millimetre jitter between
    neighbours (what folded the lip commissure) is averaged away."""
    from pipeline.model.fit import _gaussian_rows, smoothed_placement

    rng = np.random.default_rng(3)
    reference = rng.uniform(-10, 10, (3000, 3)) * [1, 1, 0.1]      # ~0.4 mm apart, like a face's vertices
    weights = _gaussian_rows(reference, 1.0)
    assert np.allclose(weights.sum(axis=1), 1.0)
    a = np.array([[1.1, 0.05, 0.0], [-0.02, 0.9, 0.1], [0.0, 0.03, 0.8]])
    moved = reference @ a.T + [3.0, -2.0, 1.0]
    np.testing.assert_allclose(smoothed_placement(reference, moved, weights), moved, atol=1e-9)
    jitter = rng.normal(0, 0.3, reference.shape)
    out = smoothed_placement(reference, moved + jitter, weights)
    assert np.sqrt(((out - moved) ** 2).mean()) < 0.5 * np.sqrt((jitter ** 2).mean())


def test_the_lips_stay_apart_on_a_changed_face(generic, resampled):
    """The rig's lip check (tests/stages/test_rig.py) on a quick fixture: the generic model's own
    resampled face with a narrower mouth, a longer chin and 0.8 of its depth, whose sample
    landmarks put contour_mouth_l on the mouth corner (as the demo's s038 has it), gets a head
    whose mouth region has no piercing edge, neutral and with the generic AU26 (+ AU12) carried
    onto it as the rig stage does (before the fix: 124, 220 and 302 piercing pairs; 0, 62 and 69
    with the landmark right)."""
    from pipeline.geometry.mesh import self_intersections
    from pipeline.model.rig import deformation_gradients, transfer_offsets

    v = generic.vertices.astype(np.float64)
    ids = generic.landmark_ids
    corners = v[[ids["mouth_corner_r"], ids["mouth_corner_l"]]]
    centre, width = corners.mean(axis=0), float(np.linalg.norm(corners[1] - corners[0]))
    p = resampled.points - centre
    near_mouth = np.exp(-(p[:, 0] ** 2 + p[:, 1] ** 2) / (2 * 25.0 ** 2))
    points = resampled.points + np.c_[-0.12 * p[:, 0] * near_mouth, 0.05 * np.minimum(p[:, 1], 0.0), 1.5 * near_mouth]
    shallower = np.array([1.0, 1.0, 0.8])
    points = centre + (points - centre) * shallower
    landmarks = dict(generic.landmarks())
    landmarks["contour_mouth_l"] = landmarks["mouth_corner_l"].copy()
    landmarks = {name: centre + (q - centre) * shallower for name, q in landmarks.items()}
    c = fit_generic_model(generic, points, resampled.layout, landmarks, sample="q")
    source = v @ c.generic_to_fit[:3, :3].T + c.generic_to_fit[:3, 3]
    aus = transfer_offsets({k: generic.aus[k] for k in ("AU26", "AU12")},
                           deformation_gradients(source, c.head, generic.faces), c.generic_to_fit[:3, :3])
    mid = c.head[[ids["mouth_corner_r"], ids["mouth_corner_l"]]].mean(axis=0)
    mouth = np.flatnonzero((np.linalg.norm(c.head - mid, axis=1) < 0.8 * width)[c.faces].all(axis=1))
    assert len(mouth) > 200
    for pose in ((), ("AU26",), ("AU26", "AU12")):
        posed = c.head + sum((aus[k] for k in pose), np.zeros_like(c.head))
        assert len(self_intersections(posed, c.faces, mouth)) == 0, pose


def test_the_shell_under_the_lips_is_tied_the_more_loosely_the_shallower_it_lies(generic, known):
    """FitRules.lip_shell_rise_mm: below the nose the correspondence's shell tie rises from 0 at
    the sample's skin to full at that depth (then falls to 0 at shell_mm as everywhere); above it
    (the nostrils) it is full from the skin on. The rule off gives the full tie below too."""
    from pipeline.model.fit import FitRules

    points, c = known
    rules = FitRules()
    below = generic.below_nose()[c.shell]
    depth = np.linalg.norm(c.shell_offsets, axis=1)
    assert below.sum() > 100 and (below & (depth < 3)).sum() > 20 and (~below).sum() > 100
    full = rules.shell_weight * np.clip((rules.shell_mm - depth) / (rules.shell_mm - rules.shell_full_mm), 0, 1)
    np.testing.assert_allclose(c.shell_weights[~below], full[~below])
    np.testing.assert_allclose(c.shell_weights[below], full[below] * np.clip(depth[below] / 6.0, 0, 1))
    off = fit_generic_model(generic, points, c.layout, {n: TRUTH.apply(p[None])[0] for n, p in generic.landmarks().items()},
                            rules=FitRules(lip_shell_rise_mm=0.0), sample="generic")
    np.testing.assert_array_equal(off.shell, c.shell)
    np.testing.assert_allclose(off.shell_weights, full)
    with pytest.raises(ValueError, match="lip_shell_rise_mm must be >= 0, got -1"):
        FitRules(lip_shell_rise_mm=-1.0)


def test_a_model_without_a_subnasale_finds_the_parts_below_the_nose_from_its_mouth(generic):
    """GenericExpressionModel.below_nose without a subnasale landmark: the height 0.3 mouth widths
    above the mouth corners (CC0's subnasale lies 0.28 above) splits the head almost as the
    landmark does, the mouth corners below and the nose tip above."""
    ids = dict(generic.landmark_ids)
    del ids["subnasale"]
    bare = dataclasses.replace(generic, landmark_ids=ids)
    mask = bare.below_nose()
    assert (mask == generic.below_nose()).mean() > 0.99
    assert mask[[ids["mouth_corner_r"], ids["mouth_corner_l"]]].all() and not mask[ids["nose_tip"]]


def test_the_eye_openings_give_no_targets_and_their_vertices_follow(generic, resampled, known):
    """Issue 9 item 3: with the sample's eye openings (pca.eye_region_mask of its lattice) left out,
    no inside vertex lands on a triangle touching them (grown by the margin), vertices that sat on
    the scanned eyeball surface before now follow their surroundings, and the fit still recovers
    the known similarity (the generic head through itself)."""
    from pipeline.model.fit import FitRules, grown
    from pipeline.model.pca import eye_region_mask

    points, plain = known
    lattice = TRUTH.apply(np.asarray(resampled.lattice_points, np.float64).reshape(-1, 3))
    openings = eye_region_mask(points, list(resampled.lattice.names), lattice)
    assert 500 < openings.sum() < 0.1 * len(points)
    landmarks = {name: TRUTH.apply(p[None])[0] for name, p in generic.landmarks().items()}
    c = fit_generic_model(generic, points, resampled.layout, landmarks, sample="generic", eye_openings=openings)
    left_out = grown(points, openings, FitRules().eye_opening_margin_mm)
    assert left_out.sum() > openings.sum()
    assert not left_out[c.layout.faces[c.triangles]].any()
    before = np.isin(plain.inside, c.inside, invert=True)
    assert before.sum() > 20                                   # lid margins that lay on the eyeball
    truth = TRUTH.apply(generic.vertices.astype(np.float64))
    error = np.linalg.norm(c.head - truth, axis=1)
    assert error.max() < np.linalg.norm(plain.head - truth, axis=1).max() + 0.05   # 0.51 mm either way
    assert np.linalg.norm(c.head[plain.inside[before]] - truth[plain.inside[before]], axis=1).max() < 0.2  # 0.10
    with pytest.raises(ValueError, match="eye openings have shape"):
        fit_generic_model(generic, points, resampled.layout, landmarks, eye_openings=openings[:-1])
