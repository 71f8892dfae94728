"""Facial regions on the layout and the blend (pipeline.model.regions): names, masks, soft weights,
exact standardised regions and a border without steps beyond the blend band."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.geometry.layout import GridLayout
from pipeline.model import regions as R
from tests.synthetic_faces import synthetic_training_faces

LAYOUT = GridLayout(5, 6, 12, 10)       # the named lattice needs 5 x 6 patches; 3,600 samples
VALID = ("eyes, brows, nose, mouth, chin, outline, cheeks, forehead, eye_r, eye_l, brow_r, brow_l, "
         "cheek_r, cheek_l")


@pytest.fixture(scope="module")
def faces():
    points, colors, *_ = synthetic_training_faces(LAYOUT, 3, 3, seed=4)
    return points, np.clip(colors, 0, 1)


@pytest.fixture(scope="module")
def region_set(faces):
    mean = faces[0].mean(axis=0)
    names, lattice = R.grid_lattice(mean, LAYOUT)
    return R.face_regions(mean, names, lattice, LAYOUT)


def _edges(layout):
    return R.mesh_edges(layout)


def test_region_names_expand_sides_and_keep_priority_order():
    assert R.parse_regions("mouth,eyes") == ("eye_r", "eye_l", "mouth")
    assert R.parse_regions(["cheek_l", "brows"]) == ("brow_r", "brow_l", "cheek_l")
    assert R.parse_regions(" nose ") == ("nose",)


@pytest.mark.parametrize("text, bad", [("eyes,nostril", "unknown region 'nostril'"), ("eyes,", "no region named in"),
                                       ("Eyes", "unknown region 'Eyes'")])
def test_a_bad_region_name_is_one_line_naming_the_valid_ones(text, bad):
    with pytest.raises(R.RegionError) as info:
        R.parse_regions(text)
    message = str(info.value)
    assert message.startswith(bad) and message.endswith(f"valid regions: {VALID}") and "\n" not in message


def test_hard_masks_are_disjoint_and_not_empty(region_set):
    stack = np.stack([region_set.hard[r] for r in R.PRIORITY])
    assert stack.sum(axis=0).max() == 1
    assert all(region_set.hard[r].sum() > 0 for r in R.PRIORITY), {r: int(region_set.hard[r].sum()) for r in R.PRIORITY}
    labels = region_set.label_image()
    assert np.array_equal(labels >= 0, stack.any(axis=0))
    # the sides mirror each other on the layout (the synthetic mean face is near symmetric)
    mirror = LAYOUT.mirror_index
    for s in ("eye", "brow", "cheek"):
        right, left = region_set.hard[f"{s}_r"], region_set.hard[f"{s}_l"]
        assert (right[mirror] & left).sum() >= 0.8 * left.sum(), s


def test_weights_are_one_inside_zero_beyond_the_band_and_their_slope_is_bounded(region_set):
    blend = 6.0
    names = R.parse_regions("eyes,mouth")
    w = R.region_weights(region_set, names, blend)
    hard = region_set.mask("eyes,mouth")
    d = np.min([region_set.distance(r) for r in names], axis=0)
    assert np.all(w[hard] == 1.0) and np.all(w[d >= blend] == 0.0)
    assert np.all((w > 0) & (w < 1) == ((d > 0) & (d < blend)))
    i, j = _edges(LAYOUT).T
    length = np.linalg.norm(region_set.points[i] - region_set.points[j], axis=1)
    assert np.all(np.abs(w[i] - w[j]) <= R.MAX_SLOPE * length / blend + 1e-12)
    # the hard cut (blend 0) is the mask itself
    assert np.array_equal(R.region_weights(region_set, names, 0.0) == 1.0, hard)
    with pytest.raises(R.RegionError, match=r"blend width -1 mm must be a finite number >= 0"):
        R.region_weights(region_set, names, -1)


def test_standardised_regions_are_identical_and_the_border_has_no_step_beyond_the_band(faces, region_set):
    points, colors = faces
    standard_p, standard_c = points[0], colors[0]
    blend = 6.0
    w = region_set.weights("eyes,mouth", blend)
    hard = w == 1.0
    outside = w == 0.0
    assert hard.sum() > 100 and outside.sum() > 100
    out = [(R.blend_faces(p, standard_p, w).astype(np.float32), R.blend_faces(c, standard_c, w).astype(np.float32))
           for p, c in zip(points[1:], colors[1:])]
    i, j = _edges(LAYOUT).T
    slope = np.abs(w[i] - w[j])
    for (p, c), own_p, own_c in zip(out, points[1:], colors[1:]):
        # identical to the standard (and so to each other) on the region: 0 mm, identical texture values
        assert np.array_equal(p[hard], standard_p[hard].astype(np.float32))
        assert np.array_equal(c[hard], standard_c[hard].astype(np.float32))
        assert np.array_equal(p[outside], own_p[outside].astype(np.float32))
        assert np.array_equal(c[outside], own_c[outside].astype(np.float32))
        # across every mesh edge the displacement from the face changes by at most the face
        # difference's own change plus the blend gradient times the face difference
        shift = p.astype(np.float64) - own_p
        D = standard_p - own_p
        step = np.linalg.norm(shift[i] - shift[j], axis=1)
        allowed = np.linalg.norm(D[i] - D[j], axis=1) + slope * np.maximum(np.linalg.norm(D[i], axis=1),
                                                                             np.linalg.norm(D[j], axis=1))
        assert np.all(step <= allowed + 1e-4), float((step - allowed).max())
        # and with the band's declared gradient: no step beyond (max face-difference change) +
        # 1.5 x edge / blend x |D|, while a hard cut steps by the whole difference at the border
        length = np.linalg.norm(region_set.points[i] - region_set.points[j], axis=1)
        bound = np.linalg.norm(D[i] - D[j], axis=1) + R.MAX_SLOPE * length / blend * np.maximum(
            np.linalg.norm(D[i], axis=1), np.linalg.norm(D[j], axis=1))
        assert np.all(step <= bound + 1e-4)
        cut = R.blend_faces(own_p, standard_p, R.region_weights(region_set, R.parse_regions("eyes,mouth"), 0.0)) - own_p
        cut_step = np.linalg.norm(cut[i] - cut[j], axis=1)
        assert (cut_step > bound + 1e-4).any()
        # a wider band gives a gentler border
        slopes = [R.border_slope(region_set, R.blend_faces(own_p, standard_p, region_set.weights("eyes,mouth", b)) - own_p,
                                 region_set.weights("eyes,mouth", b)) for b in (3.0, 6.0, 12.0)]
        assert slopes[0] > slopes[1] > slopes[2] > 0, slopes


def test_the_grid_lattice_needs_the_named_patch_layout():
    with pytest.raises(R.RegionError, match=r"a 2 x 3 patch layout has no named lattice \(regions need 5 x 6 patches\)"):
        R.grid_lattice(np.zeros((GridLayout(2, 3, 4, 4).n_points, 3)), GridLayout(2, 3, 4, 4))
    names = [n for n in R.grid_lattice(np.zeros((LAYOUT.n_points, 3)), LAYOUT)[0] if n != "eye:eye_outer_r"]
    with pytest.raises(R.RegionError, match=r"the model has no patch lattice point 'eye:eye_outer_r'"):
        R.face_regions(np.zeros((LAYOUT.n_points, 3)), names, np.zeros((len(names), 3)), LAYOUT)
