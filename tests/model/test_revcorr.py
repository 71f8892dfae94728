"""Reverse correlation maths (pipeline.model.revcorr): seeded noise, pairs, AU clipping, the
classification image against its formula, recovery of a planted template (issue 11 validity),
the dynamic AU-curve variant, and responses that do not match the stimuli (one line each)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.model import facs
from pipeline.model import revcorr as rc
from pipeline.model.revcorr import RevcorrError

LABELS = [f"shape_pc{i + 1}" for i in range(20)]


def shape_study(n=2000, pairs=True, k=20, seed=0, sigma=1.0):
    return rc.make_stimuli("shape", np.zeros(k), LABELS[:k], n, sigma, seed, pairs)


def test_noise_is_seeded_and_pairs_are_anti_correlated():
    a, b = shape_study(50, seed=7), shape_study(50, seed=7)
    assert a.noise.tobytes() == b.noise.tobytes()
    np.testing.assert_array_equal(a.noise, np.random.default_rng(7).standard_normal((50, 20)))
    assert not np.array_equal(a.noise, shape_study(50, seed=8).noise)
    np.testing.assert_array_equal(a.vectors(1), -a.vectors(0))
    assert a.images[0].tolist() == ["trial0001_plus.png", "trial0001_minus.png"]
    assert shape_study(3, pairs=False).images[:, 0].tolist() == ["trial0001.png", "trial0002.png", "trial0003.png"]
    assert rc.image_names(12345, False)[-1, 0] == "trial12345.png"


def test_au_stimuli_are_clipped_and_applied_noise_is_what_they_differ_by():
    base = np.array([0.0, 0.5, 1.0])
    s = rc.make_stimuli("au", base, ["AU01", "AU12", "AU26"], 500, 0.4, 1, pairs=True)
    for side in (0, 1):
        v = s.vectors(side)
        assert v.min() >= 0 and v.max() <= 1
        np.testing.assert_allclose(s.applied(side), v - base)
    assert (s.applied(0)[:, 0] >= 0).all() and (s.applied(0)[:, 2] <= 0).all()
    with pytest.raises(RevcorrError, match=r"base weight AU12=1.5 is outside \[0, 1\]"):
        rc.make_stimuli("au", [0.0, 1.5], ["AU01", "AU12"], 10)
    with pytest.raises(RevcorrError, match="space must be one of shape, texture, au, got 'colour'"):
        rc.make_stimuli("colour", [0.0], ["x"], 10)
    with pytest.raises(RevcorrError, match="sigma must be a finite number > 0, got -1"):
        rc.make_stimuli("shape", [0.0], ["x"], 10, sigma=-1)


def test_classification_image_is_the_written_out_formula():
    s = shape_study(300, k=5)
    choice = np.random.default_rng(3).integers(0, 2, 300)
    chosen = np.where(choice[:, None] == 0, s.applied(0), s.applied(1))
    unchosen = np.where(choice[:, None] == 0, s.applied(1), s.applied(0))
    ci = rc.classification_image(s, choice)
    np.testing.assert_allclose(ci.ci, chosen.mean(0) - unchosen.mean(0), atol=1e-12)
    np.testing.assert_allclose(ci.ci, 2 * chosen.mean(0), atol=1e-12)          # symmetric pairs
    single = shape_study(300, pairs=False, k=5)
    yes = np.random.default_rng(4).integers(0, 2, 300).astype(float)
    ci = rc.classification_image(single, yes)
    n = single.noise
    np.testing.assert_allclose(ci.ci, n[yes == 1].mean(0) - n[yes == 0].mean(0), atol=1e-12)
    rating = np.random.default_rng(5).normal(size=300)                      # a rating: the regression slope
    slope = ((n - n.mean(0)) * (rating - rating.mean())[:, None]).sum(0) / ((rating - rating.mean()) ** 2).sum()
    np.testing.assert_allclose(rc.classification_image(single, rating).ci, slope, atol=1e-12)


def test_z_is_standard_normal_when_answers_ignore_the_noise():
    s = rc.make_stimuli("texture", np.zeros(400), [f"t{i}" for i in range(400)], 1000, 1.0, 2, pairs=True)
    z = rc.classification_image(s, np.random.default_rng(9).integers(0, 2, 1000)).z
    assert abs(z.mean()) < 0.15 and 0.85 < z.std() < 1.15


@pytest.mark.parametrize("pairs, method", [(True, "difference"), (True, "regression"), (False, "difference")])
def test_simulated_observer_template_is_recovered(pairs, method):
    """Issue 11 validity: 2,000 trials, internal noise as strong as the external (1), r >= 0.8."""
    s = shape_study(2000, pairs=pairs)
    template = np.random.default_rng(11).standard_normal(20)
    curve = rc.recovery_curve(s, template, internal_noise=1.0, seed=1, method=method)
    assert list(curve) == [100, 200, 500, 1000, 2000]
    assert curve[2000] >= 0.8, curve
    assert curve[2000] > curve[100]


def test_observer_with_more_internal_noise_is_recovered_worse():
    s = shape_study(2000)
    template = np.random.default_rng(11).standard_normal(20)
    sharp = rc.recovery_curve(s, template, (500,), internal_noise=0.0, seed=1)[500]
    noisy = rc.recovery_curve(s, template, (500,), internal_noise=8.0, seed=1)[500]
    assert sharp > noisy
    # internal noise 0 on a pair: the chosen image is exactly the one with the larger template response
    answers = rc.simulate_observer(s, template, 0.0)
    np.testing.assert_array_equal(answers, (s.applied(1) @ template > s.applied(0) @ template).astype(int))


def test_dynamic_variant_recovers_a_template_in_one_time_bin():
    fps, duration = 30, 1.0
    timeline = facs.Timeline.from_expression("12C + 1B", facs.Envelope(0.1, 0.4, 0.6, 0.9))
    tokens = ("AU01", "AU04", "AU12")
    base = timeline.sample(fps, duration, tokens).weights                     # (31, 3)
    s = rc.make_dynamic_stimuli(tokens, base, n_bins=4, n_trials=2000, sigma=0.2, seed=0)
    assert s.bins.tolist()[:9] == [0] * 8 + [1] and s.bins[-1] == 3
    curves = s.curves(5, 1)
    assert curves.shape == (31, 3) and curves.min() >= 0 and curves.max() <= 1
    np.testing.assert_allclose(curves, np.clip(base - s.noise[4][s.bins], 0, 1))
    template = np.zeros((4, 3))
    template[2, 2] = 1.0                                                      # AU12 in the third quarter
    template[1, 0] = -0.5                                                     # less AU01 in the second
    answers = rc.simulate_observer(s, template.ravel(), internal_noise=1.0, seed=2)
    ci = rc.classification_image(s, answers)
    assert rc.correlation(ci.ci, template.ravel()) >= 0.8
    per_bin = s.per_bin(ci.ci)
    assert per_bin.shape == (4, 3) and np.unravel_index(np.abs(per_bin).argmax(), (4, 3)) == (2, 2)
    assert s.labels[:4].tolist() == ["AU01@bin0", "AU04@bin0", "AU12@bin0", "AU01@bin1"]
    samples = s.samples(5, 1)                                                # ready for a rig's animation
    assert samples.tokens == tokens and samples.fps == 30 and samples.times[-1] == 1.0
    np.testing.assert_array_equal(samples.weights, curves)


def test_table_round_trip(tmp_path):
    s = rc.make_stimuli("au", [0.2, 0.0], ["AU01", "AU12"], 7, 0.3, 4, pairs=True, meta={"base": "face_a"})
    _, table = rc.write_stimulus_table(tmp_path, s)
    back = rc.read_stimulus_table(tmp_path)
    assert back.noise.tobytes() == s.noise.tobytes() and back.meta == {"base": "face_a"}
    assert back.pairs and back.bounds == (0.0, 1.0) and back.labels.tolist() == ["AU01", "AU12"]
    lines = table.read_text().splitlines()
    assert lines[0] == "trial,side,image,AU01,AU12" and len(lines) == 1 + 2 * 7
    row = lines[2].split(",")
    assert row[:3] == ["1", "minus", "trial0001_minus.png"]
    np.testing.assert_array_equal([float(v) for v in row[3:]], s.applied(1)[0])
    with pytest.raises(RevcorrError, match=r"no stimulus table \(run `facestim revcorr stimuli` first\)"):
        rc.read_stimulus_table(tmp_path / "nothing")


def test_responses_by_name_side_or_path_match_the_simulated_answers():
    s = shape_study(6, k=3)
    answers = np.array([0, 1, 1, 0, 0, 1])
    trials, got = rc.parse_responses(rc.responses_csv(s, answers), s)
    np.testing.assert_array_equal(got, answers)
    text = "Trial,Chosen\n3,minus\n1,+\n2,images/trial0002_minus.png\n4,-\n5,plus\n6,C:\\x\\trial0006_minus.png\n"
    trials, got = rc.parse_responses(text, s)
    assert trials.tolist() == [3, 1, 2, 4, 5, 6] and got.tolist() == [1, 0, 1, 1, 0, 1]
    # a design render's file name holds the stimulus's stem
    text = "trial,chosen\n" + "".join(f"{t},face_a_trial000{t}_minus_none_upright_frontal_studio.png\n"
                                       for t in range(1, 7))
    assert rc.parse_responses(text, s)[1].tolist() == [1] * 6


@pytest.mark.parametrize("text, message", [
    ("trial,chosen\n1,plus\n9,minus\n", r"r.csv: line 3: trial 9 is not in the stimuli \(trials 1-3\)"),
    ("trial,chosen\n1,plus\n1,minus\n", r"r.csv: line 3: trial 1 is answered twice \(first on line 2\)"),
    ("trial,chosen\n1,plus\n2,trial0003_plus.png\n",
     (r"r.csv: line 3: trial 2: chosen 'trial0003_plus.png' is neither of its images "
      r"\(trial0002_plus.png / trial0002_minus.png\) nor plus/minus")),
    ("trial,chosen\n1,plus\n3,minus\n", r"r.csv: trial 2 of the stimuli has no response \(2 of 3 trials answered\)"),
    ("trial,chosen\nx,plus\n", r"r.csv: line 2: trial 'x' is not a trial number"),
    ("trial,response\n1,1\n", r"r.csv: needs columns trial and chosen \(pairs: trial,chosen"),
    ("trial,chosen\n", r"r.csv: holds no responses"),
])
def test_responses_that_do_not_match_the_stimuli_are_one_line(text, message):
    with pytest.raises(RevcorrError, match=message) as info:
        rc.parse_responses(text, shape_study(3, k=2), "r.csv")
    assert "\n" not in str(info.value)


def test_single_image_responses_and_missing_trials():
    s = shape_study(4, pairs=False, k=2)
    with pytest.raises(RevcorrError, match=r"r.csv: line 3: trial 2: response 'yes' is not a number"):
        rc.parse_responses("trial,response\n1,1\n2,yes\n", s, "r.csv")
    trials, answers = rc.parse_responses("trial,response\n1,1\n4,0\n", s, "r.csv", allow_missing=True)
    ci = rc.classification_image(s, answers, trials)
    np.testing.assert_allclose(ci.ci, s.noise[0] - s.noise[3])
    with pytest.raises(RevcorrError, match=r"all 2 responses are equal \(1\)"):
        rc.classification_image(s, [1, 1], [1, 2])
