"""pipeline.geometry.untangle: a sheet pushed through another is put back, known answers."""

import numpy as np

from pipeline.geometry.mesh import self_intersections
from pipeline.geometry.untangle import untangled
from tests.geometry.test_self_intersections import grid_sheet


def _two_sheets():
    """Two parallel 9 x 9 grids (1 mm spacing) 0.5 mm apart, like the lips' contact line."""
    lower, f = grid_sheet(9)
    upper, _ = grid_sheet(9, z=0.5)
    upper[:, :2] += [0.37, 0.21]            # off the lower grid, so no edge meets an edge exactly
    return np.vstack([lower, upper]), np.vstack([f, f + len(lower)])


AFFINE = np.array([[1.1, 0.05, 0.0], [-0.02, 0.9, 0.1], [0.0, 0.03, 1.2]])
SHIFT = np.array([3.0, -2.0, 1.0])


def test_a_vertex_pushed_through_the_other_sheet_takes_the_deformation_of_its_surroundings():
    reference, faces = _two_sheets()
    deformed = reference @ AFFINE.T + SHIFT
    centre = 4 * 9 + 4                       # the lower sheet's middle vertex
    deformed[centre] += [0.0, 0.0, 1.5]      # through the upper sheet, 0.5 mm above
    assert len(self_intersections(deformed, faces)) > 0
    result = untangled(reference, deformed, faces, np.arange(len(faces)), np.ones(len(reference), bool), rings=1)
    assert result.pairs_before > 0 and result.pairs_after == 0 and result.rounds == 1
    assert len(self_intersections(result.vertices, faces)) == 0
    # the patch is the vertex and its two rings on the lower sheet, and whatever it pierced above
    assert result.moved[centre] and result.moved.sum() < 40
    # the deformation around the patch is the affine map (up to the bump's pull on its least-squares
    # fit), so the patch goes back onto the affine image of the reference
    expected = reference @ AFFINE.T + SHIFT
    assert np.abs(result.vertices[centre] - expected[centre]).max() < 0.05
    # vertices outside the patch do not move at all
    np.testing.assert_array_equal(result.vertices[~result.moved], deformed[~result.moved])


def test_a_mesh_that_does_not_pierce_itself_comes_back_unchanged():
    reference, faces = _two_sheets()
    deformed = reference @ AFFINE.T + SHIFT
    deformed[40] += [0.0, 0.0, 0.2]          # a bump that stays below the upper sheet
    result = untangled(reference, deformed, faces, np.arange(len(faces)), np.ones(len(reference), bool))
    np.testing.assert_array_equal(result.vertices, deformed)
    assert (result.pairs_before, result.pairs_after, result.rounds, int(result.moved.sum())) == (0, 0, 0, 0)


def test_vertices_that_may_not_move_stay_and_only_the_triangles_asked_about_are_tested():
    reference, faces = _two_sheets()
    deformed = reference.copy()
    centre = 4 * 9 + 4
    deformed[centre] += [0.0, 0.0, 1.5]
    movable = np.ones(len(reference), bool)
    movable[centre] = False
    held = untangled(reference, deformed, faces, np.arange(len(faces)), movable, rings=1, max_rounds=2)
    np.testing.assert_array_equal(held.vertices[centre], deformed[centre])
    assert not held.moved[centre] and held.pairs_after > 0 and held.rounds == 2
    lower_only = np.arange(len(faces) // 2)   # the lower sheet alone does not pierce itself
    untouched = untangled(reference, deformed, faces, lower_only, np.ones(len(reference), bool))
    np.testing.assert_array_equal(untouched.vertices, deformed)


def test_a_small_piece_the_patch_would_cover_whole_is_left_as_it_is():
    """A lone triangle pushed through a sheet has no surroundings to take a deformation from: it
    stays (and so does what it pierces, which alone cannot undo it), without failing."""
    sheet, faces = grid_sheet(5)
    lone = np.array([[1.3, 1.2, -0.5], [2.4, 1.3, -0.5], [1.8, 2.2, 0.6]])   # its top edge pierces the sheet
    reference = np.vstack([sheet, lone - [0, 0, 2.0]])
    deformed = np.vstack([sheet, lone])
    faces = np.vstack([faces, [[25, 26, 27]]])
    result = untangled(reference, deformed, faces, np.arange(len(faces)), np.r_[np.zeros(25, bool), np.ones(3, bool)],
                       rings=1, max_rounds=2)
    assert result.pairs_before > 0
    np.testing.assert_array_equal(result.vertices, deformed)
    assert not result.moved.any()


def test_pairs_the_reference_has_too_are_left_alone():
    """A reference whose own sheets already cross (ICT-FaceKit's closed lips overlap in its neutral):
    its crossing, carried along by an affine map, is not counted or undone."""
    reference, faces = _two_sheets()
    reference[40] += [0.0, 0.0, 1.5]                  # the reference pierces itself here
    assert len(self_intersections(reference, faces)) > 0
    deformed = reference @ AFFINE.T + SHIFT
    result = untangled(reference, deformed, faces, np.arange(len(faces)), np.ones(len(reference), bool))
    assert (result.pairs_before, result.rounds) == (0, 0)
    np.testing.assert_array_equal(result.vertices, deformed)
