"""Morph maths (pipeline.model.morph): easing, key frames, per-feature timing, identity mixing and
strength continua, checked exactly in coefficients and in the model's mesh."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.geometry.layout import GridLayout
from pipeline.model import morph, synthesis
from pipeline.model.morph import IdentityKey, Key, MorphError, Track, Window
from pipeline.model.pca import TrainingSet, fit_morphable_model
from tests.synthetic_faces import synthetic_training_faces

SMALL = GridLayout(2, 3, 6, 5)


@pytest.fixture(scope="module")
def model():
    points, colors, subjects, sex, age = synthetic_training_faces(SMALL, 5, 5, seed=2)
    return fit_morphable_model(TrainingSet(points, colors, SMALL, subjects, sex, age), variance=None)


@pytest.mark.parametrize("name", list(morph.EASINGS))
def test_easings_run_from_0_to_1_without_going_back(name):
    x = np.linspace(0, 1, 101)
    e = np.asarray(morph.EASINGS[name](x))
    assert e[0] == pytest.approx(0, abs=1e-12) and e[-1] == pytest.approx(1, abs=1e-12)
    assert np.all(np.diff(e) >= -1e-12)


def test_cubic_easing_is_the_written_formula():
    x = np.array([0.25, 0.5, 0.75])
    assert np.allclose(morph.EASINGS["cubic"](x), [4 * 0.25**3, 0.5, 1 - 0.5 * 0.5**3])


def test_track_interpolates_with_the_segment_easing_and_holds_outside_the_keys():
    track = Track("pose", (Key(0.2, [0.0]), Key(0.6, [10.0], "smoothstep"), Key(1.0, [20.0])))
    assert track(0.0)[0] == 0.0 and track(0.2)[0] == 0.0
    assert track(0.4)[0] == pytest.approx(5.0)                     # linear first segment
    assert track(0.7)[0] == pytest.approx(10 + 10 * (3 * 0.25**2 - 2 * 0.25**3))   # smoothstep second
    assert np.allclose(track([0.6, 1.0]), [[10.0], [20.0]])


@pytest.mark.parametrize("times, message", [
    ([0.0, 0.6, 0.4], r"pose: key 3 at t = 0.4 is before key 2 at t = 0.6 \(key frames must be in time order\)"),
    ([0.0, 1.2], r"pose: key 2 at t = 1.2 is outside \[0, 1\]"),
    ([-0.1, 1.0], r"pose: key 1 at t = -0.1 is outside \[0, 1\]"),
    ([0.5, 0.5], r"pose: key 2 at t = 0.5 is at the same time as key 1"),
])
def test_bad_key_times_are_one_line_errors(times, message):
    with pytest.raises(MorphError, match=message):
        Track("pose", tuple(Key(t, [0.0]) for t in times))


def test_unknown_easing_names_the_choices():
    with pytest.raises(MorphError, match="pose: unknown easing 'bouncy'"):
        Track("pose", (Key(0, [0.0]),), "bouncy")


def test_brows_reach_apex_before_the_mouth():
    expr = morph.ExpressionTrack.from_weights(
        [0.0, 1.0], [{}, {"AU01": 1.0, "AU12": 1.0}],
        timing={"brows": Window(0.0, 0.5), "mouth": Window(0.25, 1.0)})
    at = expr(0.5)
    assert at["AU01"] == 1.0 and at["AU12"] == pytest.approx(1 / 3)
    assert expr(0.2)["AU12"] == 0.0 and expr(1.0)["AU12"] == 1.0
    per_au = morph.ExpressionTrack.from_weights([0.0, 1.0], [{}, {"AU12_L": 1.0, "AU12_R": 1.0}],
                                                timing={"mouth": Window(0.5, 1.0), "AU12_L": Window(0.0, 0.5)})
    assert per_au(0.5) == {"AU12_L": 1.0, "AU12_R": 0.0}   # the AU's window beats its region's


def test_timing_on_an_unknown_region_is_refused():
    with pytest.raises(MorphError, match="expression.timing: 'ears' is neither a face region"):
        morph.ExpressionTrack.from_weights([0, 1], [{}, {"AU12": 1}], timing={"ears": Window(0, 1)})
    with pytest.raises(MorphError, match=r"timing window \[0.6, 0.2\]"):
        Window(0.6, 0.2)


def test_midpoint_of_a_two_face_morph_is_the_model_average_exactly(model):
    _, track = morph.identity_track("identity", [IdentityKey(0, "s0"), IdentityKey(1, "s7")])
    faces = [synthesis.training_coefficients(model, 0), synthesis.training_coefficients(model, 7)]
    mid = morph.mix_coefficients(track(0.5), faces)
    avg = synthesis.average(model, [0, 7])
    assert np.array_equal(mid.shape, avg.shape) and np.array_equal(mid.texture, avg.texture)   # bit for bit
    points, colours = synthesis.synthesize(model, mid)
    (pa, ca), (pb, cb) = (synthesis.synthesize(model, f) for f in faces)
    assert np.abs(points - 0.5 * (pa + pb)).max() < 1e-9        # mm
    assert np.abs(colours - 0.5 * (ca + cb)).max() < 1e-12
    # with every component kept, the training faces themselves: the arithmetic mean of the meshes
    data = synthetic_training_faces(SMALL, 5, 5, seed=2)
    assert np.abs(points - 0.5 * (data[0][0] + data[0][7])).max() < 1e-6


def test_anti_face_mirrors_the_face_through_the_mean(model):
    face = synthesis.training_coefficients(model, 3)
    sources, track = morph.identity_track("identity", [IdentityKey(0, "s3", -1.0, "mean"), IdentityKey(1, "s3")])
    assert sources == ("s3", "mean")
    anti = morph.mix_coefficients(track(0.0), [face, synthesis.zeros(model)])
    assert np.array_equal(anti.shape, -face.shape) and np.array_equal(anti.texture, -face.texture)
    mean_points, mean_colours = synthesis.synthesize(model, synthesis.zeros(model))
    p, c = synthesis.synthesize(model, face)
    pa, ca = synthesis.synthesize(model, anti)
    assert np.abs((pa - mean_points) + (p - mean_points)).max() < 1e-9
    assert np.abs((ca - mean_colours) + (c - mean_colours)).max() < 1e-12


def test_continuum_steps_are_equal_in_mahalanobis_distance(model):
    face = synthesis.training_coefficients(model, 2)
    values = morph.strengths(-1.0, 1.5, 6)
    c = morph.continuum(face, None, values)
    d = morph.mahalanobis(face, synthesis.zeros(model))
    assert np.allclose(c.steps, 0.5 * d) and np.allclose(c.distances, np.abs(values) * d)
    assert np.allclose(c.faces[0].shape, -face.shape) and np.allclose(c.faces[3].shape, 0.5 * face.shape)
    ref = synthesis.group_mean(model, "female")
    c2 = morph.continuum(face, ref, values)
    assert np.allclose(c2.steps, c2.steps[0])
    ds, dt = morph.mahalanobis(face, ref, "shape"), morph.mahalanobis(face, ref, "texture")
    assert morph.mahalanobis(face, ref) == pytest.approx(np.hypot(ds, dt))


def test_strength_without_reference_is_refused():
    with pytest.raises(MorphError, match="identity: key 1 has strength 1.5 but no reference face"):
        morph.identity_track("identity", [IdentityKey(0, "a", 1.5)])


def test_frame_times():
    assert np.array_equal(morph.frame_times(5), [0, 0.25, 0.5, 0.75, 1])
    with pytest.raises(MorphError, match="frames must be an integer >= 1, got 0"):
        morph.frame_times(0)
