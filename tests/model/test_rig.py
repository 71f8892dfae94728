"""The rig head's maths (pipeline.model.rig): evaluation, weight and animation checks, normals."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.model.facs import Envelope, IntensityScale, Timeline
from pipeline.model.rig import (RigError, RigHead, animation_weights, check_rig_head, evaluate_rig,
                                intensity_scale_of, intensity_values, sparse_shapes, weight_vector)
from pipeline.geometry.mesh import vertex_normals
from tests.synthetic_faces import toy_expression_model


@pytest.fixture(scope="module")
def toy():
    return toy_expression_model()


@pytest.fixture(scope="module")
def head(toy):
    return RigHead.from_expression_model(toy)


def test_evaluate_is_neutral_plus_weighted_offsets(head, toy):
    weights = {"AU12_L": 0.5, "AU26": 1.0, "AU45": 0.25}
    expected = toy.vertices.astype(np.float64) + sum(w * toy.aus[t].astype(np.float64) for t, w in weights.items())
    np.testing.assert_allclose(evaluate_rig(head, weights), expected, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(evaluate_rig(head, weights), toy.evaluate(weights))
    vector = [weights.get(t, 0.0) for t in head.tokens]
    np.testing.assert_array_equal(evaluate_rig(head, vector), evaluate_rig(head, weights))
    np.testing.assert_array_equal(evaluate_rig(head, {}), toy.vertices.astype(np.float64))
    # the toy's known answer: AU12_L lifts the left mouth corner 4 mm, moves it 2 mm out
    corner = toy.landmark_ids["mouth_corner_l"]
    np.testing.assert_allclose(evaluate_rig(head, {"au12_l": 1.0})[corner] - toy.vertices[corner], [2, 4, 0])


def test_from_expression_model_keeps_topology_and_source(head, toy):
    assert head.tokens == tuple(toy.aus) and head.n_vertices == toy.n_vertices
    assert head.source_model == "toy: tests.synthetic_faces.toy_expression_model"
    assert head.intensity_scale == IntensityScale() and head.shape_coefficients.dtype == np.float32
    moved = RigHead.from_expression_model(toy, vertices=toy.vertices.astype(np.float64) + 1.0)
    assert moved.vertices.dtype == np.float32 and np.array_equal(moved.faces, toy.faces)


@pytest.mark.parametrize("weights, message", [
    ({"AU99": 1.0}, "weights: 'AU99': 99 is not a FACS action unit number"),
    ({"AU14": 1.0}, r"weights: AU14 is not among the rig's 5 AUs \(AU12, AU12_L, AU12_R, AU26, AU45\)"),
    ({"AU12_L": 1.0, "au12_l": 0.5}, "weights: 'AU12_L' and 'au12_l' are both AU12_L"),
    ({"AU26": float("nan")}, "weights: the weight of AU26 is nan"),
    ([1.0, 0.0], r"weights: 2 weights for the rig's 5 AUs"),
])
def test_bad_weights_are_named(head, weights, message):
    with pytest.raises(RigError, match=message):
        weight_vector(head, weights)


def test_animation_from_timeline_and_samples(head):
    timeline = Timeline.from_expression("12D+26B", Envelope(0.0, 0.2, 0.4, 0.6))
    samples = timeline.sample(30, 0.6, head.tokens)
    animation = animation_weights(head, timeline.usd_time_samples(30, 0.6, head.tokens))
    assert list(animation) == [float(k) for k in range(19)]
    np.testing.assert_array_equal(np.stack(list(animation.values())), samples.weights.astype(np.float32))
    # Samples on other columns (the timeline's own channels) land on the rig's tokens
    own = timeline.sample(30, 0.6)
    assert own.tokens == ("AU12", "AU26")
    mapped = animation_weights(head, own)
    np.testing.assert_array_equal(np.stack(list(mapped.values())), samples.weights.astype(np.float32))


@pytest.mark.parametrize("animation, message", [
    ({0: {"AU12_L": 1.3}}, r"animation at time code 0: AU12_L weight 1.3 is outside \[0, 1\]"),
    ({5: {"AU26": -0.1}}, r"animation at time code 5: AU26 weight -0.1 is outside \[0, 1\]"),
    ({2.5: {"AU14": 0.5}}, "animation at time code 2.5: AU14 is not among the rig's 5 AUs"),
    ({0: {"AU3": 0.5}}, "animation at time code 0: 'AU3': 3 is not a FACS action unit number"),
    ({float("inf"): {}}, "animation time code inf is not finite"),
    ({}, "animation has no time samples"),
])
def test_bad_animations_are_named(head, animation, message):
    with pytest.raises(RigError, match=message):
        animation_weights(head, animation)


def test_check_names_what_is_wrong(toy):
    def bad(**change):
        fields = dict(vertices=toy.vertices, faces=toy.faces, aus=toy.aus, uv=toy.uv, uv_faces=toy.uv_faces)
        fields.update(change)
        with pytest.raises(RigError) as info:
            check_rig_head(RigHead(**fields))
        return info.value.problem

    n = toy.n_vertices
    assert bad(aus={"AU12_L": np.zeros((n - 1, 3))}) == \
        f"blend shape 'AU12_L' has {n - 1} offsets for the {n} points of the head"
    assert bad(aus={"AU99": np.zeros((n, 3))}).startswith("blend shape 'AU99': 99 is not a FACS action unit number")
    assert bad(aus={"au12_l": np.zeros((n, 3))}) == "blend shape 'au12_l' is not a canonical AU token (write 'AU12_L')"
    assert bad(aus={}) == "the head has no AU blend shapes (a rig needs at least one)"
    assert bad(faces=toy.faces + n).startswith(f"head faces hold vertex {n}")
    assert bad(uv=None) == "uv and uv_faces come together (give both or neither)"


def test_intensity_scale_round_trip():
    scale = IntensityScale(a=0.1, b=0.2, c=0.4, d=0.7, e=0.9, unscored=0.8)
    assert intensity_scale_of(intensity_values(scale)) == scale
    with pytest.raises(RigError, match="intensity scale has 2 values"):
        intensity_scale_of([0.1, 0.2])
    with pytest.raises(RigError, match="intensity scale: intensity letters must not decrease"):
        intensity_scale_of([0.5, 0.2, 0.5, 0.75, 1, 1])


def test_sparse_shapes_normals_match_recomputed_normals(toy, head):
    sparse = sparse_shapes(head)
    np.testing.assert_allclose(sparse.normals, vertex_normals(toy.vertices, toy.faces), atol=1e-6)
    for token in head.tokens:
        ids, offsets, normal_offsets = sparse.shapes[token]
        moved = np.flatnonzero(np.any(toy.aus[token] != 0, axis=1))
        assert set(moved) <= set(ids) and len(ids) < toy.n_vertices  # moved vertices and their ring only
        full = np.zeros((toy.n_vertices, 3))
        full[ids] = offsets
        np.testing.assert_array_equal(full, toy.aus[token])
        posed = vertex_normals(evaluate_rig(head, {token: 1.0}), toy.faces)
        deformed = sparse.normals.astype(np.float64)
        deformed[ids] += normal_offsets
        np.testing.assert_allclose(deformed, posed, atol=1e-6)


def test_deformation_gradients_recover_an_affine_map_and_transfer_offsets_through_it():
    from pipeline.model.rig import deformation_gradients, transfer_offsets

    model = toy_expression_model()
    source = model.vertices.astype(np.float64)
    rotation = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))[0]
    rotation *= np.sign(np.linalg.det(rotation))
    for linear in (2.0 * rotation, np.diag([0.8, 1.0, 1.0])):
        target = source @ linear.T + [5.0, -2.0, 1.0]
        gradients = deformation_gradients(source, target, model.faces)
        used = np.unique(model.faces)
        if np.allclose(linear @ linear.T, (linear @ linear.T)[0, 0] * np.eye(3)):   # conformal: exact
            np.testing.assert_allclose(gradients[used], np.broadcast_to(linear, (len(used), 3, 3)), atol=1e-6)
        else:                                  # a stretch: exact within the surface, near it off it
            np.testing.assert_allclose(np.einsum("nab,b->na", gradients[used], [1, 0, 0]) @ [1, 0, 0], 0.8, atol=0.05)
        moved = transfer_offsets(model.aus, gradients)
        token = next(iter(model.aus))
        assert moved[token].dtype == np.float32 and moved[token].shape == model.aus[token].shape
    np.testing.assert_allclose(transfer_offsets(model.aus, deformation_gradients(source, source, model.faces))[token],
                               model.aus[token], atol=1e-5)


def test_deformation_gradients_are_shared_by_tissue_near_in_space_but_far_along_the_mesh():
    """Two sheets 3 mm apart with no edge between them (the lip skin and the mouth lining behind
    it, joined only far away at the lip margin): one is stretched by 1.2 in x, the other not. Along
    the mesh each keeps its own map; averaged in space (GRADIENT_SIGMA_MM) the two take nearly the
    same map, so an AU moving both carries them alike and cannot push one through the other."""
    from pipeline.geometry.layout import GridLayout
    from pipeline.model.rig import deformation_gradients

    layout = GridLayout(1, 1, 21, 21)
    r, c = np.divmod(np.arange(layout.n_points), 21)
    sheet = np.c_[c * 2.0, r * 2.0, np.zeros(layout.n_points)]            # 40 x 40 mm, 2 mm spacing
    source = np.vstack([sheet, sheet - [0.0, 0.0, 3.0]])
    faces = np.vstack([layout.faces, layout.faces + layout.n_points])
    target = source.copy()
    target[: layout.n_points, 0] *= 1.2
    middle = np.array([10 * 21 + 10, layout.n_points + 10 * 21 + 10])
    apart = deformation_gradients(source, target, faces, sigma_mm=0.0)[middle]
    np.testing.assert_allclose(apart[0][0, 0], 1.2, atol=1e-6)
    np.testing.assert_allclose(apart[1][0, 0], 1.0, atol=1e-6)
    shared = deformation_gradients(source, target, faces)[middle]
    assert abs(shared[0][0, 0] - shared[1][0, 0]) < 0.02
    np.testing.assert_allclose(shared[:, 0, 0], 1.1, atol=0.02)


def _sheet(n: int = 21, spacing: float = 2.0):
    """(points (n*n, 3) mm, triangles) of a flat square sheet in the x-y plane."""
    from pipeline.geometry.layout import GridLayout

    layout = GridLayout(1, 1, n, n)
    r, c = np.divmod(np.arange(layout.n_points), n)
    return np.c_[c * spacing, r * spacing, np.zeros(layout.n_points)], layout.faces


def test_transfer_by_triangles_gives_the_offsets_back_on_the_same_shape():
    from pipeline.model.rig import transfer_by_triangles

    model = toy_expression_model()
    source = model.vertices.astype(np.float64)
    offsets = {k: v.astype(np.float64) for k, v in model.aus.items()}
    out = transfer_by_triangles(source, source, model.faces, offsets, offsets)
    for token, d in offsets.items():
        assert out[token].dtype == np.float32
        np.testing.assert_allclose(out[token], d, atol=1e-4)


def test_transfer_by_triangles_turns_the_identitys_own_shape_where_the_generic_patch_rotates():
    """The generic sheet swings 40 deg about the x axis (the jaw opening in small); the identity's
    sheet carries a 6 mm bump. Mapped per vertex (deformation_gradients + transfer_offsets) the
    bump's triangles come out sheared (edges off by 28 % of their length, p95); carried by the
    triangles each edge turns with the generic's, within 0.04 % with a weak prior (p95 21 % with
    the default weight, whose prior is the mapped result), and a vertex on no triangle keeps its
    prior."""
    from pipeline.model.rig import deformation_gradients, transfer_by_triangles, transfer_offsets

    flat, faces = _sheet()
    source = np.vstack([flat, [[100.0, 0.0, 0.0]]])                     # + one vertex on no triangle
    angle = np.radians(40.0)
    turn = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    offsets = {"AU26": source @ turn.T - source}
    target = source.copy()
    centre = np.array([20.0, 20.0])
    target[:-1, 2] = 6.0 * np.exp(-((flat[:, :2] - centre) ** 2).sum(axis=1) / (2 * 6.0 ** 2))
    mapped = transfer_offsets(offsets, deformation_gradients(source, target, faces))
    out = transfer_by_triangles(source, target, faces, offsets, mapped, weight=1e-4)["AU26"].astype(np.float64)

    def edge_error(posed):
        edges = lambda p: np.concatenate([p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]]])
        wanted = edges(target) @ turn.T
        return np.linalg.norm(edges(posed) - wanted, axis=1) / np.linalg.norm(wanted, axis=1)

    assert np.percentile(edge_error(target + mapped["AU26"]), 95) > 0.2
    assert edge_error(target + out).max() < 0.005
    np.testing.assert_allclose(out[-1], mapped["AU26"][-1], atol=1e-5)


def test_a_pose_that_pierces_itself_is_untangled_and_a_clean_one_kept():
    """untangled_poses on two parallel sheets 0.5 mm apart (the lips' contact line): an AU whose
    transfer pushes a lower-sheet vertex through the upper sheet, while the generic's own pose only
    lifts it 0.2 mm, comes back clean; an AU whose pose does not pierce keeps its offsets exactly."""
    from pipeline.geometry.mesh import self_intersections
    from pipeline.model.rig import untangled_poses
    from tests.geometry.test_self_intersections import grid_sheet

    sheet, f = grid_sheet(9)
    neutral = np.vstack([sheet, sheet + [0.37, 0.21, 0.5]])
    faces = np.vstack([f, f + 81])
    lift = np.zeros_like(neutral)
    lift[40] = [0.0, 0.0, 0.2]
    through, kept = lift * 7.5, lift * 1.5                    # 1.5 mm: through the upper sheet; 0.3 mm: not
    out, report = untangled_poses(neutral, neutral, faces, np.arange(len(faces)), {"AU25": lift, "AU26": lift},
                                  {"AU25": through, "AU26": kept}, np.ones(len(neutral), bool), rings=2)
    assert set(report) == {"AU25"} and report["AU25"][0] > 0 and report["AU25"][1] == 0
    assert len(self_intersections(neutral + out["AU25"], faces, np.arange(len(faces)))) == 0
    assert abs(out["AU25"][40, 2] - 0.2) < 0.1                # back near the generic's own lift
    np.testing.assert_array_equal(out["AU26"], kept.astype(np.float32))
