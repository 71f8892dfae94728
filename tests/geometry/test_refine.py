"""Dense refinement (pipeline.geometry.refine): known shifts recovered, positions stay fold-free,
and correspondence under 2 mm landmark error improves on real faces."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from pipeline.geometry.layout import DEFAULT_LAYOUT
from pipeline.geometry.refine import GridDisplacement, RefineRules, displaced_positions, register_group


def _texture(shape, seed=0):
    """A smooth random feature image (features a few cells wide, like creases and lid edges)."""
    noise = np.random.default_rng(seed).normal(size=shape)
    return ndimage.gaussian_filter(noise, 3.0) * 30.0


def test_known_translations_are_recovered_with_zero_mean():
    shape = (120, 100)
    base = _texture((shape[0] + 40, shape[1] + 40))
    shifts = np.array([[1.5, -2.0], [-1.0, 0.5], [0.0, 2.5], [-0.5, -1.0]])  # rows, cols (cells)
    R, C = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    faces = [ndimage.map_coordinates(base, [R + 20 + t[0], C + 20 + t[1]], order=3)[None] for t in shifts]
    weights = [np.ones(shape)] * len(faces)
    fields = register_group(faces, weights, RefineRules(control_spacing=20, outer_iterations=6, stiffness=0.0))
    expected = -(shifts - shifts.mean(axis=0))  # F_k(q + d_k) = base(q + t_k + d_k): d_k + t_k equal for all
    inner = (slice(15, -15), slice(15, -15))
    for d, e in zip(fields, expected):
        assert np.abs(d.rows[inner] - e[0]).max() < 0.15 and np.abs(d.cols[inner] - e[1]).max() < 0.15
    assert np.abs(np.mean([d.rows for d in fields], axis=0)).max() < 1e-9


def test_side_prior_carries_the_inner_shift_into_the_side_columns():
    """Faces shifted by known amounts, with data only in the inner columns (the side columns carry
    no data weight, as on real faces): the known answer is each shift less the group's mean, in
    the side columns too. With the side prior (no stiffness, weak membrane on the side nodes) the
    side columns follow the inner face; with the former prior (stiffness and membrane as inside)
    they fell back toward the landmark warp (zero)."""
    shape, side = (90, 150), 25
    base = _texture((shape[0] + 40, shape[1] + 40))
    shifts = np.array([[1.0, -2.5], [-1.5, 1.5], [0.5, 2.0], [0.0, -1.0]])  # rows, cols (cells)
    R, C = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    faces = [ndimage.map_coordinates(base, [R + 20 + t[0], C + 20 + t[1]], order=3)[None] for t in shifts]
    w = np.ones(shape)
    w[:, :side] = w[:, -side:] = 0.0
    expected = -(shifts - shifts.mean(axis=0))
    in_side = np.zeros(shape, bool)
    in_side[10:-10, :side] = in_side[10:-10, -side:] = True

    def side_error(rules):
        fields = register_group(faces, [w] * len(faces), rules, side)
        assert np.abs(np.mean([d.cols for d in fields], axis=0)).max() < 1e-9
        return max(max(np.abs(d.rows - e[0])[in_side].max(), np.abs(d.cols - e[1])[in_side].max())
                   for d, e in zip(fields, expected))

    new = side_error(RefineRules(control_spacing=10))
    former = side_error(RefineRules(control_spacing=10, side_stiffness=0.3, side_smoothness=1.0))
    assert new < 0.5 and former > 3 * new, (new, former)  # cells; the shifts reach 2.6 cells


def test_no_group_and_no_iterations_leave_faces_where_they_are():
    f = [_texture((60, 50))[None]]
    (d,) = register_group(f, [np.ones((60, 50))])
    assert d.rms_cells == 0.0
    two = register_group(f * 2, [np.ones((60, 50))] * 2, RefineRules(outer_iterations=0))
    assert all(x.rms_cells == 0.0 for x in two)


def _warped_grid():
    rows, cols = DEFAULT_LAYOUT.global_shape
    R, C = np.meshgrid(np.arange(rows) * 0.6, np.arange(cols) * 0.5, indexing="ij")
    xy = np.stack([C - 75.0, 90.0 - R], -1)  # x right, y down the rows
    sample = np.empty((DEFAULT_LAYOUT.n_points, 2))
    sample[DEFAULT_LAYOUT.global_to_index.ravel()] = xy.reshape(-1, 2)
    lr = np.arange(DEFAULT_LAYOUT.patch_rows + 1) * DEFAULT_LAYOUT.grid_rows - 0.5
    lc = np.arange(DEFAULT_LAYOUT.patch_cols + 1) * DEFAULT_LAYOUT.grid_cols - 0.5
    LR, LC = np.meshgrid(lr, lc, indexing="ij")
    lattice = np.stack([LC * 0.5 - 75.0, 90.0 - LR * 0.6], -1)
    return sample, lattice


def test_positions_follow_the_field_and_a_folding_field_is_halved():
    sample, lattice = _warped_grid()
    shape = DEFAULT_LAYOUT.global_shape
    zero = GridDisplacement(np.zeros(shape), np.zeros(shape))
    s0, l0, share = displaced_positions(sample, lattice, zero)
    assert share == 1.0 and np.allclose(s0, sample) and np.allclose(l0, lattice)
    shift = GridDisplacement(np.full(shape, 2.0), np.full(shape, -4.0))  # 2 rows down, 4 cols left
    s1, l1, share = displaced_positions(sample, lattice, shift)
    assert share == 1.0
    assert np.allclose(s1 - sample, [-2.0, -1.2]) and np.allclose(l1 - lattice, [-2.0, -1.2])  # linear beyond the border
    R = np.arange(shape[0])[:, None] * np.ones(shape[1])
    fold = GridDisplacement(-3.0 * np.sin(R / 2.0), np.zeros(shape))  # d(r)/dr reaches -1.5: folds at full size
    s2, _, share = displaced_positions(sample, lattice, fold)
    assert share <= 0.5
    grid = s2[DEFAULT_LAYOUT.global_to_index]
    assert np.all(np.diff(grid[..., 1], axis=0) < 0)  # y still decreases down every column


def test_refinement_improves_correspondence_under_2mm_landmark_error(makehuman):
    """Ten cohort subjects (seed 0) with 2 mm RMS landmark error: the dense refinement lowers the
    spread (mean and p95) and keeps the samples on the scan."""
    from pipeline.cohort.config import RangeFinderConfig
    from tests.validation_helpers import cohort_subjects, correspondence, refine_all, resample_all

    finder = RangeFinderConfig(landmark_jitter_mm=2.0 / math.sqrt(2.0))
    faces, ref_v, ref_f, eye = cohort_subjects(makehuman, 10, seed=0, finder=finder)
    reference = resample_all(faces)
    before, _ = correspondence(faces, ref_v, ref_f, eye)
    unrefined = [f.resampling.points.copy() for f in faces]
    fields = refine_all(faces, reference)
    after, _ = correspondence(faces, ref_v, ref_f, eye)
    assert after["mean"] < before["mean"] - 0.05 and after["p95"] < before["p95"], (before, after)
    assert all(f.resampling.refined_share == 1.0 for f in faces)
    moved = [np.sqrt(np.mean(np.sum((f.resampling.points[:, :2] - u[:, :2]) ** 2, axis=1))) for f, u in zip(faces, unrefined)]
    assert 0.1 < np.mean(moved) < 5.0, moved  # mm: refined, not thrown about
    assert all(d.rms_cells > 0 for d in fields)


@pytest.mark.parametrize("bad", [dict(fine_sigma=0.0), dict(coarse_sigma=1.0), dict(control_spacing=1),
                                 dict(stiffness=-1.0), dict(side_smoothness=0.0), dict(side_margin=-1)])
def test_bad_rules_are_refused(bad):
    with pytest.raises(ValueError, match="RefineRules"):
        RefineRules(**bad)
