"""Eye placement and eye openings (pipeline.model.eye_socket, issue 9 items 2-3) on the CC0 generic
head: the helper sockets, the helpers' removal, placement and size limits, and the geometric
no-intersection check over the supported gaze range with and without the lid AUs."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from pipeline.model import eye_socket as es
from pipeline.model.eye import EyeAnatomy, eye_meshes
from pipeline.model.gaze import DEFAULT_RULES, combine_lids, gaze
from pipeline.model.rig import RigError, RigHead, evaluate_rig, remove_vertices

#: Random gaze poses between the grid poses the fit used may come a little closer than the fit's
#: clearance (0.2 mm); they must still clear the eyeball by this much, mm.
RANDOM_POSE_CLEARANCE_MM = 0.1


@pytest.fixture(scope="module")
def generic(anny):
    from pipeline.assets.expression import load_expression_model

    return load_expression_model(None)


@pytest.fixture(scope="module")
def reference_radius(generic):
    s = es.socket_spheres(generic.vertices, generic.regions["eyes"])
    return 0.5 * (s["L"].radius + s["R"].radius)


@pytest.fixture(scope="module")
def fitted(generic, reference_radius):
    head = RigHead.from_expression_model(generic)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bare, eyes = es.fit_rig_eyes(head, generic.regions["eyes"], generic.landmark_ids, reference_radius,
                                     step_deg=22.5)
    return head, bare, eyes


def test_helper_sockets_are_spheres_left_at_plus_x(generic):
    s = es.socket_spheres(generic.vertices, generic.regions["eyes"])
    assert s["L"].centre[0] > 0 > s["R"].centre[0]
    assert s["L"].radius == pytest.approx(14.95, abs=0.01)
    assert s["L"].residual_mm < 0.01
    np.testing.assert_allclose(s["L"].centre * [-1, 1, 1], s["R"].centre, atol=1e-3)


def test_fit_sphere_recovers_a_known_sphere():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    points = np.array([1.0, -2.0, 3.0]) + 11.5 * d / np.linalg.norm(d, axis=1, keepdims=True)
    s = es.fit_sphere(points)
    np.testing.assert_allclose(s.centre, [1.0, -2.0, 3.0], atol=1e-9)
    assert s.radius == pytest.approx(11.5, abs=1e-9)


def test_removing_the_helpers_keeps_every_offset_on_its_vertex(generic, fitted):
    head, bare, _ = fitted
    mask = generic.regions["eyes"]
    plain, new_id = remove_vertices(head, mask)
    assert plain.n_vertices == head.n_vertices - int(mask.sum()) == 4286
    assert len(plain.faces) == len(head.faces) - int(mask[head.faces].any(axis=1).sum())
    assert (new_id[mask] == -1).all() and (new_id[~mask] == np.arange(plain.n_vertices)).all()
    weights = {"AU12": 0.7, "AU45": 0.4, "AU63_L": 0.3}
    np.testing.assert_allclose(evaluate_rig(plain, weights), evaluate_rig(head, weights)[~mask], atol=1e-5)
    # UVs: the same coordinates on every kept corner
    keep = ~mask[head.faces].any(axis=1)
    np.testing.assert_array_equal(plain.uv[plain.uv_faces], head.uv[head.uv_faces[keep]])
    assert bare.n_vertices == plain.n_vertices


def test_remove_vertices_names_a_bad_mask(generic):
    head = RigHead.from_expression_model(generic)
    with pytest.raises(RigError, match=r"the vertex mask has shape \(3,\) for the head's 4430 vertices"):
        remove_vertices(head, np.zeros(3, bool))
    with pytest.raises(RigError, match="removing these vertices leaves no triangle"):
        remove_vertices(head, np.ones(head.n_vertices, bool))


def test_generic_eyes_sit_in_the_helper_sockets(generic, reference_radius, fitted):
    _, _, eyes = fitted
    s = es.socket_spheres(generic.vertices, generic.regions["eyes"])
    for side in "LR":
        np.testing.assert_allclose(eyes.centres[side], s[side].centre, atol=1e-6)
        assert eyes.scale_applied[side] == pytest.approx(1.0, abs=1e-3)
    # interpupillary distance of the generic head: 2 x 30.78 mm
    assert eyes.interpupillary_mm == pytest.approx(61.55, abs=0.01)
    # the corneal apex 13.5 mm in front of the rotation centre, 1.45 mm behind the helper's front
    assert eyes.anatomy["L"].apex_to_rotation_centre_mm == pytest.approx(13.5)


def test_eye_size_follows_the_socket_within_anthropometric_limits(generic, reference_radius):
    landmarks = {k: generic.vertices[i].astype(np.float64) for k, i in generic.landmark_ids.items()}
    for factor, applied in ((1.05, 1.05), (0.6, 10.45 / 11.7), (1.4, 12.97 / 11.7)):
        v = generic.vertices.astype(np.float64) * factor
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            p = es.place_eyes(v, generic.regions["eyes"], {k: x * factor for k, x in landmarks.items()}, EyeAnatomy(),
                              reference_radius)
        assert p.scale_requested["L"] == pytest.approx(factor, abs=1e-4)
        assert p.scale_applied["L"] == pytest.approx(applied, abs=1e-4)
        assert bool(caught) == (factor != 1.05)
        assert p.interpupillary_mm == pytest.approx(61.55 * factor, abs=0.02)


def test_placement_names_what_is_missing(generic, reference_radius):
    landmarks = {k: generic.vertices[i] for k, i in generic.landmark_ids.items() if k != "eye_inner_l"}
    with pytest.raises(es.EyePlacementError, match="the head has no 'eye_inner_l' landmark"):
        es.place_eyes(generic.vertices, generic.regions["eyes"], landmarks, EyeAnatomy(), reference_radius)
    mask = generic.regions["eyes"] & (generic.vertices[:, 0] > 0)
    with pytest.raises(es.EyePlacementError, match="the eye region has 0 vertices on the R side"):
        es.place_eyes(generic.vertices, mask, landmarks, EyeAnatomy(), reference_radius)


def test_profile_bounds_the_eye_meshes_from_outside():
    meshes = eye_meshes(EyeAnatomy())
    p = es.EyeProfile.from_meshes(meshes)
    assert p.apex_mm == pytest.approx(13.5, abs=1e-4)
    assert (np.diff(p.radius) <= 0).all()
    for part in ("sclera", "cornea"):
        v = meshes[part].vertices.astype(np.float64)
        gap = es.eye_clearance(v, np.zeros(3), p)
        assert gap.max() <= 1e-5
    # a point 1 mm outside the apex clears by 1 mm; rotated 90 deg the cornea is elsewhere
    q90 = np.array([np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0])
    assert es.eye_clearance(np.array([[0.0, 0.0, 14.5]]), np.zeros(3), p)[0] == pytest.approx(1.0, abs=1e-4)
    assert es.eye_clearance(np.array([[0.0, 0.0, 13.0]]), np.zeros(3), p, q90)[0] > 0.5


def _random_poses(eyes, tokens, weight_sets, n: int, seed: int, rules=DEFAULT_RULES) -> es.Poses:
    """Random binocular gaze over the supported range (targets 200 mm - 5 m away, so vergence
    varies) with every weight set, lids following gaze, blinks on top."""
    rng = np.random.default_rng(seed)
    h, up, down = DEFAULT_RULES.limits
    cyc = 0.5 * (eyes.centres["L"] + eyes.centres["R"])
    rotations = {"L": [], "R": []}
    weights = []
    have = set(tokens)
    for _ in range(n):
        az, el = np.radians(rng.uniform(-h + 3, h - 3)), np.radians(rng.uniform(-down + 3, up - 3))
        d = rng.uniform(200.0, 5000.0)
        target = cyc + d * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            g = gaze(eyes.centres, target, rules)
        lids = {t: w for t, w in g.lid_weights.items() if t in have}
        for w in weight_sets:
            weights.append({t: x for t, x in combine_lids(lids, w).items() if t in have})
            for s in "LR":
                rotations[s].append(g.rotations[s].quaternion)
    return es.Poses.build({s: np.array(q) for s, q in rotations.items()}, weights)


def test_the_gap_search_skips_only_points_that_cannot_come_short(fitted):
    """conform_lids and correct_offsets evaluate only the points that can come nearer than the
    clearance to an eyeball in some pose (and, after their first round, only the points that
    moved): every gap below that limit is the full evaluation's, and the posed points are the
    blend-shape sum."""
    _, bare, eyes = fitted
    profiles = {s: es.EyeProfile.from_meshes(eye_meshes(eyes.anatomy[s])) for s in "LR"}
    poses = _random_poses(eyes, bare.tokens, [{}, {"AU45": 1.0}, {"AU05": 1.0}, {"AU45_L": 0.5}], 70, seed=3)
    ids = es.near_eye_vertices(bare.vertices, eyes.centres)

    def gaps(**kw):
        out = {}
        for sl, side, gap, posed in es._gaps(bare.vertices, bare.aus, eyes.centres, profiles, poses, ids, **kw):
            out.setdefault(side, []).append(gap)
        return {side: np.concatenate(g) for side, g in out.items()}, posed

    full, posed = gaps()
    limit = 1.0
    pruned, _ = gaps(below=limit)
    only = np.random.default_rng(0).random(len(ids)) < 0.5
    some, _ = gaps(below=limit, only=only)
    for side in "LR":
        near = full[side] < limit
        assert 0 < near.sum() and np.isinf(pruned[side]).sum() > 0.3 * pruned[side].size   # it skips most points
        assert np.array_equal(pruned[side][near], full[side][near])
        skipped = pruned[side][~near]
        assert (np.isinf(skipped) | (skipped == full[side][~near])).all()
        assert np.array_equal(some[side][:, only], pruned[side][:, only]) and np.isinf(some[side][:, ~only]).all()
    rows, points = np.array([5, 100, 250]), np.array([0, 7, len(ids) - 1])
    expected = bare.vertices[ids[points]] + sum(poses.weights[rows, j, None] * bare.aus[t][ids[points]]
                                                for j, t in enumerate(poses.tokens))
    assert np.allclose(posed(rows, points), expected, atol=1e-9)


def test_the_checked_poses_do_not_depend_on_the_processes_string_hashing():
    """gaze_poses drops duplicate weight sets in first-seen order, so the poses -- and with them
    the rig's eye fit -- are the same in every process (a set's order, which follows
    PYTHONHASHSEED, made the same face's rig differ between runs by up to 0.19 mm in its blink
    offsets)."""
    code = ("import hashlib, numpy as np; from pipeline.model.eye_socket import gaze_poses; "
            "p = gaze_poses({'L': np.array([31.0, 0.0, 0.0]), 'R': np.array([-31.0, 0.0, 0.0])}, "
            "('AU05', 'AU05_L', 'AU05_R', 'AU07', 'AU43', 'AU45', 'AU45_L', 'AU45_R', 'AU64_L', 'AU64_R')); "
            "print(len(p), p.tokens, hashlib.sha256(p.weights.tobytes()).hexdigest())")
    runs = {subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONHASHSEED": str(seed)},
                           capture_output=True, text=True, check=True).stdout for seed in (1, 2, 3)}
    assert len(runs) == 1, runs


def test_no_lid_touches_an_eyeball_anywhere_in_the_gaze_range(fitted):
    """Issue 9 item 3: every lid/skin vertex and edge midpoint near the eyes lies outside the
    sclera and cornea, for random gaze in the supported range (the cornea sweeping under the lids),
    with and without AU5, AU7 and AU45 (this model has no AU43) at several weights."""
    _, bare, eyes = fitted
    assert eyes.min_clearance_mm >= es.DEFAULT_CLEARANCE_MM - 1e-6
    profiles = {s: es.EyeProfile.from_meshes(eye_meshes(eyes.anatomy[s])) for s in "LR"}
    sets = [{}, {"AU05": 1.0}, {"AU07": 1.0}, {"AU45": 0.3}, {"AU45": 0.6}, {"AU45": 1.0}, {"AU05": 0.5, "AU07": 0.5},
            {"AU07": 1.0, "AU45": 1.0}, {"AU45_L": 1.0, "AU45_R": 0.5}, {"AU05_R": 1.0}]
    poses = _random_poses(eyes, bare.tokens, sets, 40, seed=1)
    gap, per_vertex = es.min_clearance(bare.vertices, bare.aus, eyes.centres, profiles, poses, faces=bare.faces)
    assert gap >= RANDOM_POSE_CLEARANCE_MM, f"a lid comes within {gap:.3f} mm of an eyeball"
    assert len(per_vertex) > 300   # the check did look at the lids and sockets


def test_corrected_offsets_keep_bilateral_shapes_the_sum_of_their_sides(generic, fitted):
    head, bare, eyes = fitted
    assert {"AU45", "AU45_L", "AU45_R"} <= set(eyes.corrected_aus)
    assert eyes.max_offset_change_mm > 0.5
    for au in ("AU05", "AU07", "AU45"):
        np.testing.assert_allclose(bare.aus[au], bare.aus[f"{au}_L"] + bare.aus[f"{au}_R"], atol=1e-5)
    # AUs away from the eyes are untouched
    plain, _ = remove_vertices(head, generic.regions["eyes"])
    np.testing.assert_array_equal(bare.aus["AU12"], plain.aus["AU12"])


def test_unconformed_lids_would_intersect(generic, fitted):
    head, bare, eyes = fitted
    plain, _ = remove_vertices(head, generic.regions["eyes"])
    profiles = {s: es.EyeProfile.from_meshes(eye_meshes(eyes.anatomy[s])) for s in "LR"}
    poses = _random_poses(eyes, plain.tokens, [{}, {"AU45": 1.0}], 10, seed=2)
    gap, _ = es.min_clearance(plain.vertices, plain.aus, eyes.centres, profiles, poses)
    assert gap < -0.5
    pushed = np.linalg.norm(bare.vertices.astype(np.float64) - plain.vertices, axis=1)
    assert pushed.max() == pytest.approx(eyes.max_lid_push_mm, abs=1e-3)
    assert 0.5 < eyes.max_lid_push_mm < 3.0
    # only vertices near the eyes moved
    far = np.linalg.norm(plain.vertices[:, None] - np.stack(list(eyes.centres.values()))[None], axis=2).min(1) > 20
    assert pushed[far].max() == 0


def test_facshuman_lids_with_au43_clear_the_eyeballs(shared_data, anny, reference_radius):
    """With FACSHuman's targets (which have AU43 and AU45, AU5, AU7) on the same hm08 head."""
    from pipeline.assets.expression import load_expression_model

    folder = shared_data / "facshuman" / "targets"
    if not folder.is_dir():
        pytest.skip("no FACSHuman targets")
    model = load_expression_model(folder)
    assert "AU43" in model.aus
    head = RigHead.from_expression_model(model)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rules = DEFAULT_RULES.__class__(lid_down_token="AU45", lid_up_token="AU05", lid_down_full_deg=46.0,
                                        lid_up_full_deg=17.0)
        bare, eyes = es.fit_rig_eyes(head, model.regions["eyes"], model.landmark_ids, reference_radius,
                                     rules=rules, step_deg=22.5)
    profiles = {s: es.EyeProfile.from_meshes(eye_meshes(eyes.anatomy[s])) for s in "LR"}
    poses = _random_poses(eyes, bare.tokens, [{}, {"AU43": 1.0}, {"AU43": 0.5}, {"AU45": 1.0}, {"AU05": 1.0},
                                              {"AU07": 1.0}], 12, seed=3, rules=rules)
    gap, _ = es.min_clearance(bare.vertices, bare.aus, eyes.centres, profiles, poses, faces=bare.faces)
    assert gap >= RANDOM_POSE_CLEARANCE_MM


def _pupil_covered(bare, eyes, elevation_deg: float, rules=DEFAULT_RULES) -> dict[str, float]:
    """Share of each eye's pupil disc (the real pupil, 4 mm, sampled on a polar grid) hidden by the
    head (the upper lid) from a camera 0.5 m in front at eye height, the eyes looking up at
    ``elevation_deg`` (1 m away) and the lids following gaze by ``rules`` on the neutral head."""
    from pipeline.geometry.raycast import first_hits
    from pipeline.model.gaze import target_from_angles

    target = target_from_angles(0.0, elevation_deg, 1000.0, origin=eyes.centres)
    g = gaze(eyes.centres, target, rules)
    vertices = bare.vertices.astype(np.float64)
    for token, w in g.lid_weights.items():
        if token in bare.aus:
            vertices = vertices + w * bare.aus[token]
    camera = np.array([0.0, 0.5 * (eyes.centres["L"][1] + eyes.centres["R"][1]), 500.0])
    out = {}
    for side in "LR":
        a = eyes.anatomy[side]
        r, t = np.meshgrid(np.sqrt(np.linspace(0.01, 1.0, 12)) * a.pupil_diameter_mm / 2,
                           np.linspace(0.0, 2 * np.pi, 36, endpoint=False))
        disc = np.c_[(r * np.cos(t)).ravel(), (r * np.sin(t)).ravel(), np.full(r.size, a.limbus_z + a.iris_cone_mm)]
        points = eyes.centres[side] + es.rotate(np.asarray(g.rotations[side].quaternion)[None], disc)[0]
        hit, _, _ = first_hits(vertices, bare.faces, points, camera - points)
        out[side] = float((hit >= 0).mean())
    return out


def test_the_upper_lid_follows_upward_gaze_off_the_pupil(fitted):
    """Issue 9 item 5 on the generic head at neutral: with the default coupling (AU05 follows
    upward gaze, GazeRules docstring) the upper lid leaves >= 90 % of the pupil uncovered at 15 deg
    up (measured 5 %, and 8 % at 20 deg, covered); the old AU63 coupling covered 47 %, none 70 %."""
    from dataclasses import replace

    _, bare, eyes = fitted
    assert max(_pupil_covered(bare, eyes, 0.0).values()) == 0.0
    assert max(_pupil_covered(bare, eyes, 15.0).values()) <= 0.10
    assert max(_pupil_covered(bare, eyes, 20.0).values()) <= 0.15
    uncoupled = _pupil_covered(bare, eyes, 15.0, replace(DEFAULT_RULES, lid_up_gain=0.0))
    assert min(uncoupled.values()) > 0.5                      # the coupling is what clears it
