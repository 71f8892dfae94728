"""The seeded default cohort: determinism, anatomy, configuration errors."""

import numpy as np
import pytest

from pipeline.cohort.config import CohortConfig
from pipeline.cohort.hm08_head import head_template
from pipeline.cohort.subjects import age_weights, generate_subject
from pipeline.errors import InputError

SMALL = CohortConfig(groups=(("female", 2), ("male", 2)), texture_size=256)


def test_same_seed_same_subject(makehuman):
    a = generate_subject(makehuman, SMALL, 1)
    b = generate_subject(makehuman, SMALL, 1)
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert np.array_equal(a.mesh.texture, b.mesh.texture)
    c = generate_subject(makehuman, CohortConfig(groups=SMALL.groups, texture_size=256, seed=7), 1)
    assert not np.allclose(a.mesh.vertices, c.mesh.vertices)


def test_subjects_differ_and_follow_the_requested_sex(makehuman):
    subjects = [generate_subject(makehuman, SMALL, i) for i in range(4)]
    assert [s.sex for s in subjects] == ["female", "female", "male", "male"]
    assert all(20 <= s.age_years <= 29 for s in subjects)
    assert not np.allclose(subjects[0].mesh.vertices, subjects[1].mesh.vertices)


def test_men_have_larger_faces_than_women(makehuman):
    """Known answer from anthropometry (and MakeHuman's macro targets): male faces are larger."""
    config = CohortConfig(groups=(("female", 6), ("male", 6)), texture_size=64, detail_sd=0.0)
    width = lambda s: np.linalg.norm(s.landmarks["contour_mouth_l"] - s.landmarks["contour_mouth_r"])  # noqa: E731
    height = lambda s: np.linalg.norm(s.landmarks["nasion"] - s.landmarks["chin"])  # noqa: E731
    subjects = [generate_subject(makehuman, config, i) for i in range(12)]
    women, men = subjects[:6], subjects[6:]
    assert np.mean([height(s) for s in men]) > np.mean([height(s) for s in women])
    assert np.mean([width(s) for s in men]) > np.mean([width(s) for s in women])


def test_head_is_metric_and_centred(makehuman):
    s = generate_subject(makehuman, SMALL, 0)
    v = s.mesh.vertices
    extent = v.max(axis=0) - v.min(axis=0)
    assert 130 < extent[0] < 200 and 180 < extent[1] < 280  # head + neck, mm
    lm = s.landmarks
    eye_width = np.linalg.norm(lm["eye_outer_l"] - lm["eye_outer_r"])
    assert 70 < eye_width < 110
    assert lm["eye_outer_l"][0] > lm["eye_outer_r"][0]  # x toward the subject's left
    assert lm["nose_tip"][2] > lm["eye_outer_l"][2]  # face toward +Z
    assert lm["forehead_top"][1] > lm["nasion"][1] > lm["nose_tip"][1] > lm["subnasale"][1] \
        > lm["lip_upper_mid"][1] > lm["lip_lower_mid"][1] > lm["chin"][1]


def test_landmark_ids_are_mirror_symmetric_on_the_template(makehuman):
    t = head_template(makehuman)
    v = makehuman.base.vertices[t.base_ids]
    for name, i in t.landmark_ids.items():
        if name.endswith("_l"):
            j = t.landmark_ids[name[:-2] + "_r"]
            assert np.allclose(v[i] * [-1, 1, 1], v[j], atol=1e-3), name
        elif not name.endswith("_r"):
            assert abs(v[i, 0]) < 1e-6, name


def test_age_weights_follow_makehuman():
    assert age_weights(25.0) == {"young": 1.0, "old": 0.0}
    assert age_weights(90.0)["old"] == pytest.approx(1.0)
    assert age_weights(11.0)["child"] == pytest.approx(1.0)


@pytest.mark.parametrize("kwargs, message", [
    ({"groups": (("female", 0), ("male", 0))}, "the cohort has no subjects"),
    ({"groups": (("woman", 3),)}, "unknown sex 'woman'"),
    ({"ethnicity": (("asian", 0.5),)}, "ethnicity shares sum to 0.500, not 1"),
    ({"ethnicity": (("martian", 1.0),)}, "unknown ethnicity 'martian'"),
    ({"age_years": (20.0, 120.0)}, "outside MakeHuman's 1-90"),
])
def test_config_errors(kwargs, message):
    with pytest.raises(InputError, match=message):
        CohortConfig(**kwargs)
