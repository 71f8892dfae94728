"""Gaze (pipeline.model.gaze): issue 9's validity criteria on known answers, limits, lids, saccades."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.model.facs import Samples
from pipeline.model.gaze import (GazeError, GazeRules, GazeWarning, MainSequence, angles_of, combine_lids,
                                 cyclopean, eye_rotation, fixation_sequence, gaze, interpupillary_distance,
                                 lid_weights, quat_multiply, saccade_duration_ms, saccade_peak_velocity,
                                 saccade_position, target_from_angles, to_head)

#: Rotation centres of a typical adult (IPD 63 mm), head frame, mm: above and behind the origin.
CENTRES = {"L": np.array([31.5, 32.0, -12.0]), "R": np.array([-31.5, 32.0, -12.0])}
KAPPA_OFF = GazeRules(kappa_deg=0.0)


def rotation_matrix(q: np.ndarray) -> np.ndarray:
    """3 x 3 matrix of a unit quaternion (w, x, y, z), written out (independent of quat_rotate)."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def visual_axis_local(side: str, kappa_deg: float) -> np.ndarray:
    """The visual axis in the eye-local frame: +Z turned kappa nasally (-X for L, +X for R)."""
    k = math.radians(kappa_deg)
    return np.array([(-1 if side == "L" else 1) * math.sin(k), 0.0, math.cos(k)])


def miss_distance(centre, direction, target) -> float:
    """Distance (mm) from the target to the ray centre + s * direction, s >= 0."""
    offset = np.asarray(target) - centre
    s = offset @ direction
    assert s > 0, "the axis points away from the target"
    return float(np.linalg.norm(offset - s * direction))


def random_targets(seed: int = 9, n: int = 50) -> list[np.ndarray]:
    """Half near (200-1000 mm), half far (5-100 m) from the cyclopean point, within the limits."""
    rng = np.random.default_rng(seed)
    near = rng.uniform(200.0, 1000.0, n // 2)
    far = 10 ** rng.uniform(np.log10(5e3), np.log10(1e5), n - n // 2)
    az, el = rng.uniform(-30.0, 30.0, n), rng.uniform(-40.0, 28.0, n)
    return [target_from_angles(a, e, d, CENTRES) for a, e, d in zip(az, el, np.concatenate([near, far]))]


TARGETS = random_targets()


# ---------------------------------------------------------------- validity (issue 9)

@pytest.mark.parametrize("kappa", [5.0, 3.0, 8.0])
def test_visual_axis_of_each_eye_passes_within_0_1_mm_of_50_random_targets(kappa):
    rules = GazeRules(kappa_deg=kappa)
    worst = 0.0
    for target in TARGETS:
        g = gaze(CENTRES, target, rules)
        for side in ("L", "R"):
            r = g.rotations[side]
            assert not r.clamped
            axis = rotation_matrix(r.quaternion) @ visual_axis_local(side, kappa)
            worst = max(worst, miss_distance(CENTRES[side], axis, target))
    assert worst < 0.1
    assert worst < 1e-6  # in fact exact to rounding


def test_kappa_off_the_optical_axis_passes_through_the_target():
    for target in TARGETS:
        for side in ("L", "R"):
            r = eye_rotation(CENTRES[side], target, side, KAPPA_OFF)
            optical = rotation_matrix(r.quaternion) @ [0.0, 0.0, 1.0]
            assert miss_distance(CENTRES[side], optical, target) < 1e-6


def test_kappa_on_the_optical_axis_is_turned_temporally():
    g = gaze(CENTRES, target_from_angles(0, 0, 1e6, CENTRES))
    for side, temporal in (("L", 1.0), ("R", -1.0)):
        optical = rotation_matrix(g.rotations[side].quaternion) @ [0.0, 0.0, 1.0]
        azimuth = math.degrees(math.atan2(optical[0], optical[2]))
        assert azimuth == pytest.approx(temporal * 5.0, abs=0.01)  # less the 0.002 deg convergence


@pytest.mark.parametrize("distance", [200.0, 350.0, 500.0, 1000.0, 3000.0, 1e5])
@pytest.mark.parametrize("rules", [GazeRules(), KAPPA_OFF])
def test_vergence_straight_ahead_is_2_atan_ipd_over_2d(distance, rules):
    target = cyclopean(CENTRES) + (0.0, 0.0, distance)
    ipd = interpupillary_distance(CENTRES)
    assert ipd == pytest.approx(63.0)
    expected = math.degrees(2 * math.atan(ipd / (2 * distance)))
    assert abs(gaze(CENTRES, target, rules).vergence_deg - expected) < 0.05
    assert abs(gaze(CENTRES, target, rules).vergence_deg - expected) < 1e-9


def test_listing_law_kappa_off_the_quaternion_has_no_component_along_the_primary_direction():
    for target in TARGETS:
        for side in ("L", "R"):
            r = eye_rotation(CENTRES[side], target, side, KAPPA_OFF)
            assert abs(r.quaternion[3]) < 1e-12 and r.torsion_deg == 0.0


def test_listing_law_for_the_visual_axis_with_kappa_on():
    # q = Q K: K the primary position (visual axis along +Z); Q, primary -> target, has Q_z = 0
    for side in ("L", "R"):
        v = visual_axis_local(side, 5.0)
        half = math.acos(v[2]) / 2  # K turns v onto +Z about the eye's vertical axis
        k = np.array([math.cos(half), 0.0, (1 if side == "L" else -1) * math.sin(half), 0.0])
        assert np.allclose(rotation_matrix(k) @ v, [0, 0, 1], atol=1e-12)
        k_inverse = k * [1, -1, -1, -1]
        for target in TARGETS:
            r = eye_rotation(CENTRES[side], target, side)
            q_from_primary = quat_multiply(r.quaternion, k_inverse)
            assert abs(q_from_primary[3]) < 1e-12, target
            assert r.torsion_deg == pytest.approx(0.0, abs=1e-9)


def test_fick_gimbal_gives_torsion_at_oblique_gaze_and_still_hits_the_target():
    rules = GazeRules(kappa_deg=0.0, listing=False)
    target = target_from_angles(25.0, 25.0, 800.0, CENTRES)
    r = eye_rotation(CENTRES["L"], target, "L", rules)
    assert abs(r.torsion_deg) > 1.0
    optical = rotation_matrix(r.quaternion) @ [0.0, 0.0, 1.0]
    assert miss_distance(CENTRES["L"], optical, target) < 1e-6
    # along a cardinal direction Fick and Listing agree
    ahead = target_from_angles(20.0, 0.0, 800.0, CENTRES)
    assert np.allclose(eye_rotation(CENTRES["L"], ahead, "L", rules).quaternion,
                       eye_rotation(CENTRES["L"], ahead, "L", KAPPA_OFF).quaternion, atol=1e-12)


def test_quaternions_are_unit_with_w_positive():
    for target in TARGETS[:10]:
        for r in gaze(CENTRES, target).rotations.values():
            assert np.linalg.norm(r.quaternion) == pytest.approx(1.0, abs=1e-12) and r.quaternion[0] > 0


# ---------------------------------------------------------------- angles and limits

def test_target_from_angles_and_angles_of():
    t = target_from_angles(30.0, 10.0, 1000.0)
    assert np.allclose(t, [1000 * math.cos(math.radians(10)) * math.sin(math.radians(30)),
                           1000 * math.sin(math.radians(10)),
                           1000 * math.cos(math.radians(10)) * math.cos(math.radians(30))])
    az, el = angles_of(t / 1000.0)
    assert (az, el) == (pytest.approx(30.0), pytest.approx(10.0))
    assert np.allclose(target_from_angles(0, 0, 1000.0, CENTRES), [0.0, 32.0, 988.0])
    # a far target at +20 deg azimuth: both eyes' visual axes at ~+20 deg (toward the subject's left)
    g = gaze(CENTRES, target_from_angles(20.0, -5.0, 1e7, CENTRES))
    for r in g.rotations.values():
        assert (r.azimuth_deg, r.elevation_deg) == (pytest.approx(20.0, abs=1e-3), pytest.approx(-5.0, abs=1e-3))


@pytest.mark.parametrize("az, el, message, clamped_to", [
    (60.0, 0.0, r"eye L: gaze azimuth \+60\.\d deg beyond the horizontal limit \+-45 deg; clamped to the limit",
     (45.0, None)),
    (0.0, 50.0, r"eye L: gaze elevation \+50\.\d deg beyond the upward limit \+35 deg; clamped to the limit",
     (None, 35.0)),
    (0.0, -60.0, r"eye L: gaze elevation -60\.\d deg beyond the downward limit -50 deg; clamped to the limit",
     (None, -50.0)),
])
def test_beyond_the_physiological_limits_gaze_is_clamped_with_a_warning(az, el, message, clamped_to):
    target = target_from_angles(az, el, 1e6, CENTRES["L"])
    with pytest.warns(GazeWarning, match=message):
        r = eye_rotation(CENTRES["L"], target, "L")
    assert r.clamped
    if clamped_to[0] is not None:
        assert r.azimuth_deg == pytest.approx(clamped_to[0])
    if clamped_to[1] is not None:
        assert r.elevation_deg == pytest.approx(clamped_to[1])
    assert r.torsion_deg == pytest.approx(0.0, abs=1e-9)


def test_a_target_built_at_the_limit_is_not_clamped(recwarn):
    for az, el in ((45.0, 0.0), (-45.0, 35.0), (45.0, -50.0)):
        r = eye_rotation(CENTRES["L"], CENTRES["L"] + 1e5 * np.array(target_from_angles(az, el, 1.0)), "L")
        assert not r.clamped and (r.azimuth_deg, r.elevation_deg) == (pytest.approx(az), pytest.approx(el))
    assert not [w for w in recwarn if issubclass(w.category, GazeWarning)]


def test_to_head_places_eye_points_through_the_rig_transform():
    target = target_from_angles(15.0, -10.0, 700.0, CENTRES)
    r = eye_rotation(CENTRES["L"], target, "L", KAPPA_OFF)
    pupil = to_head([0.0, 0.0, 11.385], CENTRES["L"], r.quaternion)
    assert np.allclose(pupil, CENTRES["L"] + 11.385 * (target - CENTRES["L"]) / np.linalg.norm(target - CENTRES["L"]))


def test_custom_limits_are_named_in_the_warning():
    with pytest.warns(GazeWarning, match=r"beyond the horizontal limit \+-30 deg"):
        eye_rotation(CENTRES["R"], target_from_angles(-40.0, 0.0, 1e5, CENTRES["R"]), "R",
                     GazeRules(horizontal_limit_deg=30.0))


def test_a_target_behind_the_eyes_or_inside_the_head_is_refused():
    with pytest.raises(GazeError, match=r"gaze target \(0\.0, 32\.0, -100\.0\) mm is behind the eyes or inside the "
                                        r"head: -88\.0 mm in front of eye L's rotation centre \(min_depth_mm 20\)"):
        gaze(CENTRES, [0.0, 32.0, -100.0])
    with pytest.raises(GazeError, match=r"is behind the eyes or inside the head: 2\.0 mm in front"):
        gaze(CENTRES, [0.0, 32.0, -10.0])
    with pytest.raises(GazeError, match=r"gaze target \(0\.0, 32\.0, 20\.0\) mm is 44\.9 mm from eye L's rotation "
                                        r"centre \(min_distance_mm 50\)"):
        eye_rotation(CENTRES["L"], [0.0, 32.0, 20.0], "L")
    assert issubclass(GazeError, InputError)


def test_with_clamp_a_refused_target_is_moved_with_a_warning():
    rules = GazeRules(clamp=True)
    with pytest.warns(GazeWarning) as record:
        g = gaze(CENTRES, [0.0, 32.0, -100.0], rules)
    first = str(record[0].message)
    assert "-88.0 mm in front of eye L's rotation centre (min_depth_mm 20); clamped to z = 8.0 mm" in first
    assert "37.3 mm from eye L's rotation centre (min_distance_mm 50); clamped to" in str(record[1].message)
    assert g.target[2] >= 8.0 - 1e-9
    for side in ("L", "R"):
        assert np.linalg.norm(g.target - CENTRES[side]) >= 50.0 - 1e-9
    with pytest.warns(GazeWarning, match=r"is 44\.9 mm from eye L's rotation centre \(min_distance_mm 50\); clamped"):
        r = eye_rotation(CENTRES["L"], [0.0, 32.0, 20.0], "L", rules)
    assert np.linalg.norm(r.target - CENTRES["L"]) == pytest.approx(50.0)


@pytest.mark.parametrize("call, message", [
    (lambda: gaze({"L": (1, 2, 3)}, (0, 0, 500)), r"eye centres must be a mapping with keys 'L' and 'R'"),
    (lambda: gaze({"L": (-30, 0, 0), "R": (30, 0, 0)}, (0, 0, 500)),
     r"eye L's centre x -30 mm must be greater than eye R's 30 mm \(\+X is the subject's left\)"),
    (lambda: gaze(CENTRES, (0, 0)), r"gaze target \(0, 0\) is not three finite numbers"),
    (lambda: gaze(CENTRES, (0, float("nan"), 500)), r"gaze target \(0, nan, 500\) is not three finite numbers"),
    (lambda: eye_rotation((0, 0, 0), (0, 0, 500), "left"), r"eye side 'left' must be 'L'"),
    (lambda: GazeRules(kappa_deg=20), r"kappa 20 deg / vertical 0 deg must be within 0-15"),
    (lambda: GazeRules(lid_down_token="AU64_L"), r"lid_down_token = 'AU64_L' must name an AU without a side"),
    (lambda: GazeRules(lid_up_token="AU99"), r"gaze rule lid_up_token: unknown FACS action unit 99"),
    (lambda: GazeRules(up_limit_deg=0), r"gaze rule up_limit_deg = 0 must be between 0 and 90 deg"),
    (lambda: GazeRules(clamp="yes"), r"gaze rule clamp = 'yes' must be true or false"),
    (lambda: GazeRules(lid_up_gain=float("inf")), r"gaze rule lid_up_gain = inf is not a finite number"),
    (lambda: target_from_angles(10, 95, 100), r"elevation within \+-90 deg"),
    (lambda: target_from_angles(10, 5, -1), r"gaze distance -1 mm must be a finite number > 0"),
])
def test_bad_gaze_input(call, message):
    with pytest.raises(GazeError, match=message):
        call()


# ---------------------------------------------------------------- lids

def test_lid_weights_follow_vertical_gaze():
    w = lid_weights(-18.5, 10.0)
    assert w == {"AU05_L": 0.0, "AU05_R": pytest.approx(0.8 * 10 / 17.0), "AU64_L": pytest.approx(18.5 / 37.0),
                 "AU64_R": 0.0}
    assert lid_weights(-50.0, 35.0) == {"AU05_L": 0.0, "AU05_R": 1.0, "AU64_L": 1.0, "AU64_R": 0.0}  # clipped
    rules = GazeRules(lid_down_gain=0.5, lid_down_token="AU45", lid_up_token="AU05", lid_down_full_deg=46.0)
    w = lid_weights(-20.0, -20.0, rules)
    assert list(w) == ["AU05_L", "AU05_R", "AU45_L", "AU45_R"] and w["AU45_R"] == pytest.approx(0.5 * 20 / 46)
    arr = lid_weights(np.array([-10.0, 0.0, 10.0]), np.zeros(3))
    assert np.allclose(arr["AU64_L"], [10 / 37, 0, 0]) and np.allclose(arr["AU05_L"], [0, 0, 0.8 * 10 / 17.0])


def test_gaze_gives_lid_weights_from_each_eyes_elevation():
    g = gaze(CENTRES, target_from_angles(0.0, -30.0, 600.0, CENTRES))
    assert g.lid_weights["AU64_L"] == pytest.approx(-g.rotations["L"].elevation_deg / 37.0)
    assert g.lid_weights["AU05_L"] == 0.0 and 0.7 < g.lid_weights["AU64_R"] < 0.9


def test_combine_lids_blink_on_top():
    lids = {"AU63_L": 0.0, "AU63_R": 0.0, "AU64_L": 0.6, "AU64_R": 0.6}
    closed = combine_lids(lids, {"AU45": 1.0, "AU12": 0.5})
    assert closed == {"AU45": 1.0, "AU12": 0.5, "AU63_L": 0.0, "AU63_R": 0.0, "AU64_L": 0.0, "AU64_R": 0.0}
    half = combine_lids(lids, {"AU45_L": 0.5})
    assert half["AU64_L"] == pytest.approx(0.3) and half["AU64_R"] == pytest.approx(0.6) and half["AU45_L"] == 0.5
    assert combine_lids(lids, {"AU64_L": 0.7})["AU64_L"] == 1.0  # same token: added, clipped
    # lids that follow gaze through AU45 itself: the blink adds to them (bilateral split into sides), clipped
    rules = GazeRules(lid_down_token="AU45", lid_up_token="AU05")
    out = combine_lids(lid_weights(-20.0, -20.0, rules), {"AU45": 0.8}, )
    assert "AU45" not in out and out["AU45_L"] == 1.0 and out["AU45_R"] == 1.0
    blink = np.array([0.0, 0.5, 1.0])
    curve = combine_lids({"AU64_L": np.full(3, 0.4)}, {"AU45": blink})
    assert np.allclose(curve["AU64_L"], [0.4, 0.2, 0.0]) and np.array_equal(curve["AU45"], blink)


# ---------------------------------------------------------------- saccades

def test_main_sequence_formulas():
    assert saccade_duration_ms(10.0) == pytest.approx(2.2 * 10 + 21)
    assert saccade_peak_velocity(10.0) == pytest.approx(700 * (1 - math.exp(-10 / 14)))
    assert np.allclose(saccade_duration_ms(np.array([0.0, 20.0])), [21.0, 65.0])


@pytest.mark.parametrize("amplitude", [0.5, 2.0, 5.0, 10.0, 20.0, 40.0, 80.0])
def test_sampled_saccade_matches_the_main_sequence(amplitude):
    duration = saccade_duration_ms(amplitude) / 1000
    dt = 1e-6
    t = np.arange(-0.002, duration + 0.002, dt)
    position = saccade_position(t, amplitude)
    velocity = np.diff(position) / dt
    assert velocity.max() == pytest.approx(saccade_peak_velocity(amplitude), rel=2e-3)
    moving = t[1:][velocity > 1e-3 * velocity.max()]
    assert moving[-1] - moving[0] == pytest.approx(duration, rel=0.02)
    assert (position[t <= 0] == 0.0).all() and np.allclose(position[t >= duration], amplitude, rtol=0, atol=1e-12)
    assert position[t <= duration - 1e-4].max() < amplitude
    assert (velocity >= -1e-9).all()
    assert velocity[0] == 0.0 and velocity[-1] == 0.0  # smooth start and end (raised-cosine ramps)
    peak_at = t[1:][velocity.argmax()]
    assert peak_at < duration / 2 + 2 * dt  # acceleration no longer than deceleration (positive skew)


def test_a_main_sequence_the_profile_cannot_make_is_refused():
    with pytest.raises(GazeError, match=r"peak velocity x duration / amplitude = 0\.800 at 1 deg; the saccade profile "
                                        r"can make 1-2"):
        saccade_position([0.0], 1.0, MainSequence(vmax_deg_s=500.0))
    with pytest.raises(GazeError, match=r"main sequence vmax_deg_s = -1 must be > 0"):
        MainSequence(vmax_deg_s=-1)


# ---------------------------------------------------------------- fixation sequences

FAR = 1e7  # mm: both eyes see a far target under the same angles


def test_fixation_sequence_frames_holds_and_saccade_profile():
    fix = [(0.0, target_from_angles(0.0, 0.0, FAR, CENTRES)),
           (0.5, target_from_angles(20.0, 0.0, FAR, CENTRES)),
           (1.0, target_from_angles(20.0, -15.0, 600.0, CENTRES))]
    s = fixation_sequence(fix, "30000/1001", None, CENTRES, duration=2.0)
    fps = Fraction(30000, 1001)
    assert s.fps == fps and len(s.times) == 60 and np.array_equal(s.times, np.arange(60) * 1001 / 30000)
    # holds equal the one-frame solution exactly
    for k in np.flatnonzero(~s.saccade):
        g = gaze(CENTRES, fix[s.fixation[k]][1])
        for side in ("L", "R"):
            assert np.allclose(s.quaternions[side][k], g.rotations[side].quaternion, atol=1e-12), k
    # during the horizontal saccade the azimuth follows the main-sequence profile
    inside = (s.times > 0.5) & (s.times < 0.5 + saccade_duration_ms(20.0) / 1000)
    assert s.saccade[inside].all() and inside.sum() == 2
    expected = saccade_position(s.times[inside] - 0.5, 20.0)
    assert np.allclose(s.azimuth_deg["L"][inside], expected, atol=1e-3)
    # Listing's law in every frame; lids from each frame's elevation; targets per frame
    k_inverse = {"L": np.array([math.cos(math.radians(2.5)), 0, -math.sin(math.radians(2.5)), 0]),
                 "R": np.array([math.cos(math.radians(2.5)), 0, math.sin(math.radians(2.5)), 0])}
    for side in ("L", "R"):
        assert np.abs(quat_multiply(s.quaternions[side], k_inverse[side])[:, 3]).max() < 1e-12
    lids = lid_weights(s.elevation_deg["L"], s.elevation_deg["R"])
    assert s.tokens == tuple(lids) and np.allclose(s.lid_weights, np.column_stack(list(lids.values())))
    assert np.array_equal(s.targets[-1], fix[2][1]) and s.fixation[0] == 0 and s.fixation[-1] == 2
    assert s.vergence_deg[-1] > s.vergence_deg[0]  # the near target converges the eyes
    samples = s.lid_samples()
    assert isinstance(samples, Samples) and samples.tokens == s.tokens


def test_gaze_lids_combine_with_an_expression_timeline():
    from pipeline.model.facs import Envelope, Timeline

    fix = [(0.0, target_from_angles(0.0, -30.0, 800.0, CENTRES))]
    s = fixation_sequence(fix, 30, None, CENTRES, duration=1.0)
    blink = Timeline.from_expression("AU45 + AU12:0.5", Envelope(0.2, 0.3, 0.35, 0.5)).sample(30, 1.5, ["AU45", "AU12"])
    both = s.with_expression(blink)
    assert both.tokens == ("AU05_L", "AU05_R", "AU12", "AU45", "AU64_L", "AU64_R")
    assert len(both.weights) == len(blink.weights) == 46  # the gaze holds its last frame
    col = {t: both.weights[:, i] for i, t in enumerate(both.tokens)}
    gaze_lid = s.lid_weights[0, s.tokens.index("AU64_L")]
    assert gaze_lid > 0.6
    blink45 = blink.weights[:, blink.tokens.index("AU45")]
    assert np.allclose(col["AU64_L"], gaze_lid * (1 - blink45)) and np.array_equal(col["AU45"], blink45)
    assert col["AU64_L"][blink45 == 1.0].max() == 0.0  # closed exactly by the blink
    with pytest.raises(GazeError, match=r"the expression is sampled at 25 fps, the gaze at 30 fps"):
        s.with_expression(Samples(Fraction(25), ("AU45",), np.zeros((3, 1))))


def test_fixation_sequence_default_duration_ends_after_the_last_saccade():
    fix = [(0.0, (0.0, 32.0, 1000.0)), (0.25, target_from_angles(-10.0, 5.0, 1000.0, CENTRES))]
    s = fixation_sequence(fix, 60, GazeRules(), CENTRES)
    end = 0.25 + saccade_duration_ms(max(10.0, 1.0)) / 1000
    assert s.times[-1] >= end - 0.02 and not s.saccade[-1]
    assert s.times[-1] == pytest.approx(math.ceil(s.times[-1] * 60) / 60)


def test_ten_seconds_at_60_hz():
    rng = np.random.default_rng(2)
    fix = [(0.5 * i, target_from_angles(*rng.uniform(-20, 20, 2), rng.uniform(300, 2000), CENTRES)) for i in range(20)]
    s = fixation_sequence(fix, 60, None, CENTRES, duration=10)
    assert len(s.times) == 601 and s.quaternions["L"].shape == (601, 4) and s.lid_weights.shape == (601, 4)
    assert np.allclose(np.linalg.norm(s.quaternions["R"], axis=1), 1.0)


@pytest.mark.parametrize("fixations, message", [
    ([], r"the fixation sequence is empty"),
    ([(0.0, (0, 0, 500)), (0.0, (0, 0, 600))], r"fixation 1 at 0 s does not come after fixation 0 at 0 s"),
    ([(-1.0, (0, 0, 500))], r"fixation 0 time -1.0 must be a finite number of seconds >= 0"),
    ([(0.0, (0, 0))], r"fixation 0 target \(0, 0\) is not three finite numbers"),
    ([(0.0, (0, 32, 1000)), (0.1, (500, 32, 1000)), (0.12, (0, 32, 1000))],
     r"fixation 2 at 0.12 s starts before the saccade to fixation 1 ends \(0\.1\d+ s: 2\d\.\d deg takes \d+\.\d ms\)"),
    ([(0.0, (0, 32, -500))], r"behind the eyes or inside the head"),
])
def test_bad_fixation_sequences(fixations, message):
    with pytest.raises(GazeError, match=message):
        fixation_sequence(fixations, 30, None, CENTRES)


def test_fixation_sequence_needs_centres_and_a_frame_rate():
    with pytest.raises(GazeError, match=r"needs the eye rotation centres"):
        fixation_sequence([(0.0, (0, 0, 500))], 30)
    with pytest.raises(GazeError, match=r"frame rate 'fast' is not a number"):
        fixation_sequence([(0.0, (0, 32, 500))], "fast", None, CENTRES)


def test_fixation_sequence_clamps_and_warns_once_per_fixation():
    fix = [(0.0, (0.0, 32.0, 1000.0)), (0.5, target_from_angles(70.0, 0.0, 1e5, CENTRES))]
    with pytest.warns(GazeWarning, match=r"beyond the horizontal limit \+-45 deg") as record:
        s = fixation_sequence(fix, 30, None, CENTRES)
    assert len(record) == 2  # one per eye
    assert s.azimuth_deg["L"].max() == pytest.approx(45.0)
