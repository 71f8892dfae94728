"""Shared helpers for validation tests and benchmarks: virtual scans through the pure pipeline
(scan -> normalise -> resample), the correspondence measure of resampled faces against the range
finder's ground truth, and the two validation sets (default-cohort subjects; ICT-FaceKit
identities from :mod:`pipeline.assets.ict`, the kit in ``../shared/data/ict-facekit-light``).

Correspondence measure. Every scan point carries its truth: the template triangle and
barycentrics it was sampled from. A resampled point hits a scan triangle whose three corners each
have a truth location; evaluating those on a *common reference geometry* (the cohort's mean head,
all subjects sharing the hm08 template topology; ICT's neutral head, all identities sharing ICT's
topology) and interpolating with the hit's barycentrics gives the resampled point's anatomical
place on the reference. Per resampled index, each subject's error is the distance (mm, on the
reference) from its place to the mean place over the subjects. Filled points and points whose
scan triangle touches an eyeball triangle (the eye openings) are excluded; an index is dropped
entirely when any subject sees an eyeball there, so the lid margins do not count either.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.assets.ict import KIT_FILE, identity, load_face_kit
from pipeline.cohort.config import RangeFinderConfig
from pipeline.cohort.rangefinder import RangeScan, scan_mesh
from pipeline.geometry.lattice import LatticeRules
from pipeline.geometry.layout import DEFAULT_LAYOUT, GridLayout
from pipeline.geometry.mesh import ScanData, TexturedMesh
from pipeline.geometry.normalize import normalization
from pipeline.geometry.resample import ReferenceFace, Resampling, mean_reference, resample_scan

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
ICT_DIR = SHARED_DATA / "ict-facekit-light"
ICT_PATH = ICT_DIR / KIT_FILE


def normalised_scan(scan: RangeScan) -> tuple[ScanData, dict[str, np.ndarray]]:
    """A range-finder scan in the normalised frame (paper method) with its annotated landmarks,
    as the scan and normalize stages would produce it."""
    n = normalization(scan.landmarks)
    data = scan.to_scan_data()
    data.points = n.apply(scan.points)
    return data, {k: n.apply(v) for k, v in scan.landmarks.items()}


@dataclass
class ScannedFace:
    """One subject through scan -> normalise (-> resample), with what validation needs."""

    subject_id: str
    scan: ScanData                 # normalised frame
    landmarks: dict[str, np.ndarray]  # annotated, normalised frame
    truth_face: np.ndarray         # (points,) template triangle of each scan point
    truth_bary: np.ndarray         # (points, 3)
    resampling: Resampling | None = None
    true_landmarks: dict[str, np.ndarray] | None = None  # exact (unjittered), normalised frame


def scan_subject(mesh: TexturedMesh, landmarks: dict[str, np.ndarray], seed: int, subject_id: str,
                 finder: RangeFinderConfig = RangeFinderConfig()) -> ScannedFace:
    """Scan a head with the virtual range finder and normalise it (pure path)."""
    scan = scan_mesh(mesh, landmarks, finder, seed)
    data, lm = normalised_scan(scan)
    return ScannedFace(subject_id, data, lm, scan.truth_face, scan.truth_bary,
                       true_landmarks=true_normalised_landmarks(scan))


def true_normalised_landmarks(scan: RangeScan) -> dict[str, np.ndarray]:
    """The exact landmark positions (``scan.landmarks_true``, no annotation jitter) carried into
    the normalised frame of the annotated ones (the frame the resampling works in)."""
    n = normalization(scan.landmarks)
    return {k: n.apply(v) for k, v in scan.landmarks_true.items()}


def resample_all(faces: list[ScannedFace], group_reference: bool = True, layout: GridLayout = DEFAULT_LAYOUT,
                 rules: LatticeRules = LatticeRules(), max_filled_fraction: float = 0.05, **kw) -> ReferenceFace | None:
    """Resample every face in place, warping from the group's mean landmarks (as the resample
    stage does with ``Config(group_warp=True)``, its default) or, with ``group_reference=False``,
    each on its own lattice (``group_warp=False``). Returns the reference."""
    reference = mean_reference([f.landmarks for f in faces]) if group_reference else None
    for f in faces:
        f.resampling = resample_scan(f.scan, f.landmarks, layout, max_filled_fraction, f.subject_id, rules,
                                     reference, **kw)
    return reference


def reference_locations(face: ScannedFace, ref_vertices: np.ndarray, ref_faces: np.ndarray,
                        eye_face: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Anatomical place of every resampled point on the reference geometry.

    Returns (locations (n, 3) mm, NaN where filled; valid (n,) bool: hit and clear of the eyes;
    in_eye (n,) bool: the hit scan triangle touches an eyeball triangle).
    """
    res = face.resampling
    n = res.layout.n_points
    loc = np.full((n, 3), np.nan)
    hit = res.hit_triangle >= 0
    corners = res.triangles[res.hit_triangle[hit]]            # (h, 3) scan point ids
    tf = face.truth_face[corners]                              # (h, 3) template triangles
    tb = face.truth_bary[corners]                              # (h, 3, 3)
    corner_pos = np.einsum("hck,hckd->hcd", tb, ref_vertices[ref_faces[tf]])
    loc[hit] = np.einsum("hc,hcd->hd", res.hit_bary[hit], corner_pos)
    in_eye = np.zeros(n, bool)
    in_eye[hit] = eye_face[tf].any(axis=1)
    return loc, hit & ~in_eye, in_eye


def correspondence_errors(locations: np.ndarray, valid: np.ndarray, in_eye: np.ndarray,
                          min_subjects: int = 2) -> np.ndarray:
    """Per (subject, index) distance (mm) to the index's mean place, over usable pairs.

    locations : (s, n, 3); valid, in_eye : (s, n) bool. Indices where any subject is in an eye
    opening, or with fewer than ``min_subjects`` valid subjects, are dropped.
    Returns (s, n) float64 with NaN for excluded pairs.
    """
    use = valid & ~in_eye.any(axis=0)[None, :]
    count = use.sum(axis=0)
    use &= (count >= min_subjects)[None, :]
    loc = np.where(use[..., None], locations, 0.0)
    mean = loc.sum(axis=0) / np.maximum(count, 1)[:, None]
    err = np.linalg.norm(locations - mean[None], axis=2)
    return np.where(use, err, np.nan)


def summarize(errors: np.ndarray) -> dict[str, float]:
    e = errors[np.isfinite(errors)]
    return {"mean": float(e.mean()), "p95": float(np.percentile(e, 95)), "pairs": int(e.size),
            "indices": int(np.isfinite(errors).any(axis=0).sum())}


def cohort_subjects(makehuman, count: int = 20, seed: int = 0, texture_size: int = 256,
                    finder: RangeFinderConfig = RangeFinderConfig()):
    """(scanned faces, reference vertices, reference faces, eye_face) for ``count`` default-cohort
    subjects (half women, half men), each scanned at its cohort scan seed. The reference geometry
    is the subjects' mean head (they share the hm08 template topology)."""
    from pipeline.cohort.config import CohortConfig
    from pipeline.cohort.hm08_head import PART_SKIN, head_template
    from pipeline.cohort.subjects import generate_subject
    from pipeline.cohort.writer import scan_seed

    config = CohortConfig(groups=(("female", count - count // 2), ("male", count // 2)),
                          texture_size=texture_size, seed=seed)
    faces, verts = [], []
    for i in range(count):
        s = generate_subject(makehuman, config, i)
        faces.append(scan_subject(s.mesh, s.landmarks, scan_seed(seed, i), s.subject_id, finder))
        verts.append(s.mesh.vertices)
    template = head_template(makehuman)
    return faces, np.mean(verts, axis=0), template.faces, template.part != PART_SKIN


def ict_subjects(count: int = 20, seed: int = 0, finder: RangeFinderConfig = RangeFinderConfig()):
    """(scanned faces, reference vertices (the neutral head), reference faces, eye_face) for
    ``count`` ICT identities with weights ~ N(0, 1) seeded by seed * 1000 + k, scanned with seed
    7000 + seed * 1000 + k; landmarks are the 68 iBUG points only."""
    kit = load_face_kit(ICT_DIR)
    faces = []
    for k in range(count):
        mesh, lm, _ = identity(kit, seed * 1000 + k, name=f"ict{k:03d}")
        faces.append(scan_subject(mesh, lm, 7000 + seed * 1000 + k, f"ict{k:03d}", finder))
    return faces, kit.neutral, kit.faces, kit.eye_face


def correspondence(faces, ref_vertices, ref_faces, eye_face) -> tuple[dict[str, float], np.ndarray]:
    """Summary (mean, p95 mm, pairs, indices) and the (s, n) error array of a set of faces."""
    locs, valid, eyes = zip(*(reference_locations(f, ref_vertices, ref_faces, eye_face) for f in faces))
    errors = correspondence_errors(np.stack(locs), np.stack(valid), np.stack(eyes))
    return summarize(errors), errors


# ----------------------------------------------------------------------------- clouds and meshes
# The same virtual scans as unorganised clouds (issue 7: "clouds as good as grids") and the
# scanned head itself as a mesh scan (a closed photogrammetry-like mesh with back faces).


def as_cloud(face: ScannedFace, seed: int = 0, normals: np.ndarray | None = None) -> ScannedFace:
    """``face``'s scan as an unorganised cloud: the points in a seeded random order
    (``np.random.default_rng(seed).permutation``), no sensor grid (``grid_index``/``grid_shape``
    dropped), optionally with per-point ``normals`` ((n, 3) in the scan's order and frame); the
    truth is permuted with the points. The resampling is not copied."""
    s = face.scan
    order = np.random.default_rng(seed).permutation(len(s.points))
    scan = ScanData(points=s.points[order], colors=s.colors[order], has_color=s.has_color, source=s.source,
                    units=s.units, declared_units=s.declared_units, device=s.device,
                    normals=None if normals is None else np.asarray(normals, np.float64)[order])
    return ScannedFace(face.subject_id, scan, face.landmarks, face.truth_face[order], face.truth_bary[order])


def grid_normals(scan: ScanData) -> np.ndarray:
    """The normals a range scanner would export with its points: area-weighted normals of the
    triangulated sensor grid, signed toward the sensor (+Z in the normalised frame, where the
    median normal then points; grid triangles share one winding). Returns (n, 3) float64 unit,
    NaN for points in no triangle."""
    from pipeline.geometry.surface import triangulate_grid

    p = np.asarray(scan.points, np.float64)
    tri = triangulate_grid(scan.grid_index, scan.grid_shape, p)
    q = p[tri]
    fn = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
    n = np.zeros_like(p)
    for k in range(3):
        np.add.at(n, tri[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 0, n / np.where(length > 0, length, 1.0), np.nan)
    if np.nanmedian(n[:, 2]) < 0:
        n = -n
    return n


def scan_subject_forms(mesh: TexturedMesh, landmarks: dict[str, np.ndarray], seed: int, subject_id: str,
                       finder: RangeFinderConfig = RangeFinderConfig()) -> tuple[ScannedFace, ScannedFace]:
    """(range-grid face, mesh face) of one head scanned as :func:`scan_subject` does. The mesh
    face is the head mesh itself (all its triangles, back of the head included) posed like the
    scan and normalised with the scan's annotated landmarks, with per-vertex colours; its truth
    gives every vertex as itself (the first template triangle using it, one-hot barycentrics)."""
    scan = scan_mesh(mesh, landmarks, finder, seed)
    data, lm = normalised_scan(scan)
    grid = ScannedFace(subject_id, data, lm, scan.truth_face, scan.truth_bary,
                       true_landmarks=true_normalised_landmarks(scan))
    n = normalization(scan.landmarks)
    verts = n.apply(np.asarray(mesh.vertices, np.float64) @ scan.pose[:3, :3].T + scan.pose[:3, 3])
    faces = np.asarray(mesh.faces, np.int64)
    first = np.zeros(len(verts), np.int64)
    corner = np.zeros(len(verts), np.int64)
    used, at = np.unique(faces.ravel(), return_index=True)  # first occurrence: lowest face index
    first[used], corner[used] = at // 3, at % 3
    bary = np.zeros((len(verts), 3))
    bary[np.arange(len(verts)), corner] = 1.0
    mesh_scan = ScanData(points=verts, colors=np.asarray(mesh.vertex_colors, np.float32), has_color=True,
                         source=Path(f"{subject_id}.obj"), faces=faces)
    return grid, ScannedFace(subject_id, mesh_scan, lm, first, bary, true_landmarks=grid.true_landmarks)


def ict_subject_forms(count: int = 12, seed: int = 0, finder: RangeFinderConfig = RangeFinderConfig()):
    """(range-grid faces, mesh faces, reference vertices, reference faces, eye_face) for the ICT
    identities of :func:`ict_subjects` (same weights, scan seeds and landmarks)."""
    kit = load_face_kit(ICT_DIR)
    grids, meshes = [], []
    for k in range(count):
        mesh, lm, _ = identity(kit, seed * 1000 + k, name=f"ict{k:03d}")
        g, m = scan_subject_forms(mesh, lm, 7000 + seed * 1000 + k, f"ict{k:03d}", finder)
        grids.append(g)
        meshes.append(m)
    return grids, meshes, kit.neutral, kit.faces, kit.eye_face


def refine_all(faces: list[ScannedFace], reference: ReferenceFace | None, rules=None,
               max_filled_fraction: float = 0.05, lattice_rules: LatticeRules = LatticeRules()) -> list:
    """Dense refinement of a resampled group, in place, as the resample stage does by default:
    feature images of every face's first resampling, groupwise registration, and a second
    resampling at the refined positions. Returns the displacement fields."""
    from pipeline.geometry.refine import RefineRules, feature_images, register_group

    rules = rules or RefineRules()
    feats = [feature_images(f.resampling.points, f.resampling.colors, f.resampling.filled, rules, f.resampling.layout)
             for f in faces]
    fields = register_group([a for a, _ in feats], [b for _, b in feats], rules, faces[0].resampling.layout.grid_cols)
    for f, d in zip(faces, fields):
        f.resampling = resample_scan(f.scan, f.landmarks, f.resampling.layout, max_filled_fraction, f.subject_id,
                                     lattice_rules, reference, displacement=d)
    return fields


def cohort_subject_forms(makehuman, count: int = 12, seed: int = 0, texture_size: int = 256,
                         finder: RangeFinderConfig = RangeFinderConfig()):
    """(range-grid faces, mesh faces, reference vertices, reference faces, eye_face) for the
    default-cohort subjects of :func:`cohort_subjects` (same subjects, scan seeds and landmarks)."""
    from pipeline.cohort.config import CohortConfig
    from pipeline.cohort.hm08_head import PART_SKIN, head_template
    from pipeline.cohort.subjects import generate_subject
    from pipeline.cohort.writer import scan_seed

    config = CohortConfig(groups=(("female", count - count // 2), ("male", count // 2)),
                          texture_size=texture_size, seed=seed)
    grids, meshes, verts = [], [], []
    for i in range(count):
        s = generate_subject(makehuman, config, i)
        g, m = scan_subject_forms(s.mesh, s.landmarks, scan_seed(seed, i), s.subject_id, finder)
        grids.append(g)
        meshes.append(m)
        verts.append(s.mesh.vertices)
    template = head_template(makehuman)
    return grids, meshes, np.mean(verts, axis=0), template.faces, template.part != PART_SKIN


# ----------------------------------------------------------------------------- the face outline
# How far the resampled region reaches toward the face contour (issue 7 item 4).

#: Contour landmarks the outline measure uses where a face carries them: the iBUG jaw line (ibug:8
#: is stored as ``chin``) and the canonical contour points.
CONTOUR_LANDMARKS: tuple[str, ...] = (*(f"ibug:{k}" for k in range(17) if k != 8), "chin", "contour_eye_r",
                                      "contour_eye_l", "contour_mouth_r", "contour_mouth_l")


def region_outline(lattice_xy: np.ndarray) -> np.ndarray:
    """The outer ring of a (rows, cols, 2) lattice (mm, normalised frame) as a closed polygon,
    (2 (rows + cols) - 4, 2) float64, clockwise from the top row's first point: the outline of the
    sampled region (patch edges are straight lines between lattice points)."""
    lat = np.asarray(lattice_xy, np.float64)
    return np.concatenate([lat[0], lat[1:, -1], lat[-1, -2::-1], lat[-2:0:-1, 0]])


def signed_distance(polygon: np.ndarray, point: np.ndarray) -> float:
    """Distance (mm) from ``point`` (2,) to the closed ``polygon`` (k, 2): positive outside it,
    negative inside."""
    a = np.asarray(polygon, np.float64)
    b = np.roll(a, -1, axis=0)
    p = np.asarray(point, np.float64)[:2]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(axis=1) / (ab**2).sum(axis=1), 0.0, 1.0)
    d = float(np.linalg.norm(a + t[:, None] * ab - p, axis=1).min())
    crosses = ((a[:, 1] > p[1]) != (b[:, 1] > p[1])) & \
        (p[0] < a[:, 0] + (p[1] - a[:, 1]) * ab[:, 0] / np.where(ab[:, 1] == 0, 1.0, ab[:, 1]))
    return -d if int(crosses.sum()) % 2 else d


def contour_distances(lattice_xy: np.ndarray, landmarks: dict[str, np.ndarray]) -> dict[str, float]:
    """Per contour landmark (:data:`CONTOUR_LANDMARKS`) that ``landmarks`` carries, its signed x-y
    distance (mm, normalised frame) from the sampled region's outline (:func:`region_outline`):
    positive where the region stops short of the landmark, negative where it reaches beyond."""
    ring = region_outline(lattice_xy)
    return {n: signed_distance(ring, landmarks[n]) for n in CONTOUR_LANDMARKS if n in landmarks}


def mirrored_depth_errors(resampling: Resampling, mesh_face: ScannedFace) -> np.ndarray:
    """|z error| (mm) of each mirrored sample of ``resampling`` against the true surface: the
    first hit along -Z of the head mesh itself (``mesh_face.scan``, normalised frame, from
    :func:`scan_subject_forms`) at the sample's x-y. Returns (k,) float64 over the mirrored
    samples whose ray hits the mesh."""
    from pipeline.geometry.raycast import RayCaster

    q = resampling.points[resampling.mirrored]
    if len(q) == 0:
        return np.zeros(0)
    verts = np.asarray(mesh_face.scan.points, np.float64)
    z0 = float(verts[:, 2].max()) + 10.0
    face, dist, _ = RayCaster(verts, mesh_face.scan.faces).first_hits(
        np.column_stack([q[:, :2], np.full(len(q), z0)]), np.tile([0.0, 0.0, -1.0], (len(q), 1)))
    hit = face >= 0
    return np.abs(q[hit, 2] - (z0 - dist[hit]))


def side_columns(layout: GridLayout = DEFAULT_LAYOUT) -> np.ndarray:
    """(n_points,) bool: the points of the two outer patch columns (the region toward the face
    outline, seen at grazing angles); the rest are the inner four columns."""
    return np.isin(layout.patch_of % layout.patch_cols, [0, layout.patch_cols - 1])
