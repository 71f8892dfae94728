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


PULSE_TOKENS = ("AU01", "AU04", "AU12", "AU15", "AU26", "AU45")


def pulse_study(n=2000, seed=0, n_bins=4, pairs=True, max_aus=None, base=None):
    base = np.zeros((13, len(PULSE_TOKENS))) if base is None else base      # 1 s at 12 fps
    return rc.make_pulse_stimuli(PULSE_TOKENS, base, n_bins, n, seed, pairs, "12", max_aus)


def test_pulse_stimuli_are_seeded_envelopes_on_the_base_curves():
    s, again = pulse_study(40, seed=3), pulse_study(40, seed=3)
    assert s.kind == "pulses" and s.noise.shape == (40, 2, 13, 6) and s.pulses.shape == (40, 2, 6, 5)
    assert s.noise.tobytes() == again.noise.tobytes() and s.pulses.tobytes() == again.pulses.tobytes()
    assert not np.array_equal(s.noise, pulse_study(40, seed=4).noise)
    active = (s.pulses[..., 4] > 0).sum(-1)
    assert active.min() == 1 and active.max() == 3                           # 1 ... min(3, m) AUs per clip
    assert s.pulses[..., 4][s.pulses[..., 4] > 0].min() >= 0.25              # peaks U(0.25, 1)
    times = np.arange(13) / 12
    cells = [(1, 0, 0), (7, 1, 2), (40, 0, 5)]
    cells += [(i + 1, side, j) for i, side, j in np.argwhere(s.pulses[..., 4] > 0)[:5]]
    for t, side, j in cells:
        onset, apex, apex_end, offset, peak = s.pulses[t - 1, side, j]
        expected = facs.Envelope(onset, apex, apex_end, offset, peak)(times) if peak > 0 else np.zeros(13)
        np.testing.assert_array_equal(s.noise[t - 1, side, :, j], expected)
    assert not np.array_equal(s.curves(1, 0), s.curves(1, 1))                # a pair's clips: independent draws
    base = np.full((13, 6), 0.6)
    held = pulse_study(40, seed=3, base=base)
    np.testing.assert_array_equal(held.curves(2, 1), np.clip(0.6 + held.noise[1, 1], 0, 1))
    assert held.curves(2, 1).max() <= 1.0
    # applied noise: the per-bin mean of clip(base + pulse) - base, bins of 4, 3, 3, 3 frames
    assert s.bins.tolist() == [0, 0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]
    applied = held.applied(1).reshape(40, 4, 6)
    np.testing.assert_allclose(applied[5, 0], (held.curves(6, 1) - 0.6)[:4].mean(0))
    np.testing.assert_allclose(applied[5, 3], (held.curves(6, 1) - 0.6)[10:].mean(0))
    single = pulse_study(1000, pairs=False)
    assert single.images[:, 0].tolist()[:2] == ["trial0001.mp4", "trial0002.mp4"] and single.noise.shape[1] == 1
    # single clips: the observer says yes above its median template response (pulses are never negative)
    template = np.zeros((4, 6))
    template[2:, 2] = 1.0
    answers = rc.simulate_observer(single, template.ravel(), 0.5, seed=1)
    assert 0.3 < answers.mean() < 0.7                                         # (many clips have no AU12: ties at 0)
    assert rc.correlation(rc.classification_image(single, answers, method="whitened").ci, template) > 0.8


def test_pulse_study_recovers_a_planted_au_by_time_template():
    """Issue 11 validity for the dynamic variant: 2,000 pairs, 6 AUs x 4 bins, seed 0 (the benchmark
    reports more seeds)."""
    s = pulse_study(2000, seed=0)
    template = np.zeros((4, 6))
    template[2:, 2] = 1.0                     # AU12 in the second half
    template[:2, 1] = -0.6                    # less AU04 in the first half
    answers = rc.simulate_observer(s, template.ravel(), internal_noise=1.0, seed=1)
    for method in rc.METHODS:
        ci = rc.classification_image(s, answers, method=method)
        assert rc.correlation(ci.ci, template.ravel()) >= 0.8, method
    difference = rc.classification_image(s, answers).ci
    per_bin = s.per_bin(difference)
    assert per_bin[2:, 2].min() > 0 and per_bin[:2, 1].max() < 0
    # whitened: s (1 + l) (C + l s I)^-1 CI, C the covariance of every clip's applied noise
    c = np.cov(np.concatenate([s.applied(0), s.applied(1)]).T)
    v = np.trace(c) / 24
    np.testing.assert_allclose(rc.classification_image(s, answers, method="whitened").ci,
                               v * 1.3 * np.linalg.solve(c + 0.3 * v * np.eye(24), difference))
    assert rc.correlation(rc.classification_image(s, answers, method="whitened").ci, template) > \
        rc.correlation(difference, template)
    # white noise: the whitened CI is (nearly) the difference CI
    white = shape_study(2000, k=8)
    guess = rc.simulate_observer(white, np.arange(8.0), seed=3)
    assert rc.correlation(rc.classification_image(white, guess, method="whitened").ci,
                          rc.classification_image(white, guess).ci) > 0.99
    # the internal noise is in units of the template response's SD over the trials
    assert np.isclose(s.response_sd(template.ravel()), np.std(s.applied(0) @ template.ravel()))
    sharp = rc.recovery_curve(s, template.ravel(), (500,), internal_noise=0.0, seed=1)[500]
    noisy = rc.recovery_curve(s, template.ravel(), (500,), internal_noise=8.0, seed=1)[500]
    assert sharp > noisy


@pytest.mark.parametrize("kwargs, message", [
    ({"n_bins": 0}, r"0 time bins for 13 frames \(need 1 <= bins <= frames\)"),
    ({"n_bins": 14}, r"14 time bins for 13 frames"),
    ({"max_aus": 7}, r"active AUs per image must be an integer 1-6 \(the study's AUs\), got 7"),
    ({"max_aus": 0}, r"active AUs per image must be an integer 1-6"),
    ({"base": np.full((13, 6), 1.5)}, r"base curve weights must lie in \[0, 1\]"),
    ({"base": np.zeros((13, 5))}, r"base curves \(13, 5\) must be \(frames, 6 tokens\)"),
])
def test_bad_pulse_studies_are_one_line(kwargs, message):
    with pytest.raises(RevcorrError, match=message):
        pulse_study(5, **kwargs)


def test_dynamic_table_round_trip(tmp_path):
    import csv
    import io
    import json

    s = pulse_study(3, seed=2)
    s = rc.DynamicStimulusSet(s.tokens, s.base_curves, s.bins, s.noise, s.sigma, s.seed, s.pairs, s.images, s.fps,
                              s.pulses, {"base": "face_a"})
    rc.write_stimulus_table(tmp_path, s)
    back = rc.read_stimulus_table(tmp_path)
    assert isinstance(back, rc.DynamicStimulusSet) and back.kind == "pulses" and back.meta == {"base": "face_a"}
    assert back.noise.tobytes() == s.noise.tobytes() and back.pulses.tobytes() == s.pulses.tobytes()
    assert back.fps == "12" and back.pairs and back.tokens.tolist() == list(PULSE_TOKENS)
    rows = list(csv.DictReader(io.StringIO((tmp_path / "stimuli.csv").read_text())))
    assert [(r["trial"], r["side"], r["video"]) for r in rows[:2]] == [("1", "plus", "trial0001_plus.mp4"),
                                                                       ("1", "minus", "trial0001_minus.mp4")]
    recipe = json.loads(rows[3]["aus"])                              # trial 2, minus
    active = [t for t, p in zip(PULSE_TOKENS, s.pulses[1, 1]) if p[4] > 0]
    assert list(recipe) == active and recipe[active[0]] == s.pulses[1, 1, PULSE_TOKENS.index(active[0])].tolist()
    curves = list(csv.DictReader(io.StringIO((tmp_path / "curves.csv").read_text())))
    assert len(curves) == 3 * 2 * 13
    row = curves[13 + 5]                                             # trial 1, minus, frame 5
    assert (row["trial"], row["side"], row["frame"], row["bin"]) == ("1", "minus", "5", "1")
    np.testing.assert_array_equal([float(row[t]) for t in PULSE_TOKENS], s.curves(1, 1)[5])
    bins = rc.make_dynamic_stimuli(PULSE_TOKENS[:2], np.zeros((5, 2)), 2, 4, 0.3, 1, True, "30000/1001")
    rc.write_stimulus_table(tmp_path / "b", bins)
    back = rc.read_stimulus_table(tmp_path / "b")
    assert back.kind == "bins" and back.pulses is None and back.fps == "30000/1001"
    np.testing.assert_array_equal(back.applied(1), bins.applied(1))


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
