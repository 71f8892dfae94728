"""Undoing a fitted mesh's local self-intersections by re-interpolating its deformation there
(numpy/scipy).

A head fitted to a face is a deformation of a reference head that does not pierce itself (the
generic model, or the sample face's fitted head). Where two sheets of skin lie a fraction of a
millimetre apart (the lips' contact line and mouth corners, the nostrils), a deformation that
varies sharply across them -- one sheet laid onto a scanned surface, the other following it
from behind -- can push one through the other. :func:`untangled` replaces the deformation of
the piercing triangles' vertices and a few rings around them by the harmonic interpolation of
the deformation around that patch, so the patch takes the reference's own shape, moved and
stretched like its surroundings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from pipeline.geometry.mesh import self_intersections
from pipeline.geometry.registration import affine, apply_affine, smooth_extension


@dataclass(frozen=True)
class Untangled:
    """The result of :func:`untangled`.

    vertices : (n, 3) float64, the mesh with its piercing patches re-interpolated; moved : (n,)
    bool, the vertices whose position was re-interpolated; pairs_before, pairs_after : piercing
    (edge-owner, triangle) pairs among the tested triangles, before and after, away from where
    the reference pierces itself; rounds : how many re-interpolations were made (0: nothing
    pierced, or nothing around the piercing could move).
    """

    vertices: np.ndarray
    moved: np.ndarray
    pairs_before: int
    pairs_after: int
    rounds: int


def _adjacency(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """(n, n) 0/1 vertex adjacency of a triangle mesh."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    a = sp.csr_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    a.data[:] = 1.0
    return a


def _vertices_of(faces: np.ndarray, pairs: np.ndarray, n: int) -> np.ndarray:
    """(n,) bool: the corners of the triangles named in ``pairs`` (p, 2)."""
    mask = np.zeros(n, bool)
    mask[faces[np.unique(pairs.ravel())].ravel()] = True
    return mask


def _grown(mask: np.ndarray, adjacency: sp.csr_matrix, rings: int) -> np.ndarray:
    """``mask`` (n,) bool grown by ``rings`` rings of mesh neighbours."""
    mask = mask.copy()
    for _ in range(rings):
        mask |= (adjacency @ mask.astype(np.float64)) > 0
    return mask


#: Rounds :func:`untangled` runs at most. Each round can cross new pairs where the grown patch's
#: edge falls between two sheets (the upper and lower lip); the patch grows a ring more each round,
#: so enough rounds take the whole region to the reference's shape. FACSHuman, seed 9, s001 at
#: AU25 (2 rings; 83 pairs): 19 / 48 / 51 / 21 / - / 5 pairs left after rounds 1-4 and 6, none
#: after 7 (744 vertices moved; 595 after 6). That was the only case, over 17 CC0 and 11
#: FACSHuman cohorts (neutral heads and the mouth-opening poses), that 6 rounds left unfinished;
#: a round is only run while pairs remain, so the cap changes nothing else. On seeds 17 and 18,
#: built afterwards, every pose finishes (CC0 and FACSHuman).
MAX_ROUNDS = 10


def untangled(reference: np.ndarray, vertices: np.ndarray, faces: np.ndarray, triangles: np.ndarray,
              movable: np.ndarray, rings: int = 2, max_rounds: int = MAX_ROUNDS) -> Untangled:
    """Undo the self-intersections among ``triangles`` of a deformed mesh (module docstring).

    reference : (n, 3) float64, the undeformed mesh (it should not pierce itself there);
    vertices : (n, 3) float64, the deformed one; faces : (m, 3) int; triangles : (t,) int ids of
    the triangles tested against each other (:func:`pipeline.geometry.mesh.self_intersections`);
    movable : (n,) bool, the vertices that may move (not a rigid part such as an eyeball). Pairs
    that pierce in the reference too (ICT-FaceKit's closed lips overlap in its own neutral) are
    not the deformation's doing: the triangles within ``rings`` rings of them are not tested.

    The deformation is the vertices minus the best affine map of the reference onto them (over
    the whole mesh). Each round, the vertices of every piercing triangle, grown by ``rings``
    rings of neighbours (one more ring each round) and limited to ``movable``, join the patch; the
    patch's deformation is then the harmonic interpolation (uniform graph Laplacian,
    :func:`pipeline.geometry.registration.smooth_extension`) of the deformation around it. Stops when nothing pierces or after ``max_rounds``
    rounds. A piece of the mesh that the patch would cover whole (nothing around it to
    interpolate from) is left as it is. A mesh that does not pierce itself comes back unchanged.
    """
    ref = np.asarray(reference, np.float64)
    out = np.asarray(vertices, np.float64).copy()
    f = np.asarray(faces, np.int64)
    n = len(out)
    moved = np.zeros(n, bool)
    tested = np.asarray(triangles, np.int64)
    hit = self_intersections(out, f, tested)
    if not len(hit):                                              # the common case: nothing to look at
        return Untangled(out, moved, 0, 0, 0)
    adjacency = _adjacency(f, n)
    known = self_intersections(ref, f, tested)
    if len(known):                                                # leave where the reference pierces itself
        inherent = _grown(_vertices_of(f, known, n), adjacency, rings)
        tested = tested[~inherent[f[tested]].any(axis=1)]
        hit = self_intersections(out, f, tested)
    first = pairs = len(hit)
    rounds = 0
    if not first:
        return Untangled(out, moved, 0, 0, 0)
    laplacian = (sp.diags(np.asarray(adjacency.sum(axis=1)).ravel()) - adjacency).tocsr()
    base = apply_affine(affine(ref, out), ref)
    deformation = out - base
    movable = np.asarray(movable, bool)
    _, component = connected_components(adjacency, directed=False)
    while pairs and rounds < max_rounds:
        moved |= _grown(_vertices_of(f, hit, n), adjacency, rings + rounds) & movable
        # a piece of the mesh the patch would cover whole has nothing to interpolate from: it stays
        moved &= np.isin(component, np.unique(component[~moved]))
        if not moved.any():
            break
        fixed = np.flatnonzero(~moved)
        out = base + smooth_extension(laplacian, fixed, deformation[fixed], free=moved)
        rounds += 1
        hit = self_intersections(out, f, tested)
        pairs = len(hit)
    return Untangled(out, moved, first, pairs, rounds)
