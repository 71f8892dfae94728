"""A virtual full-coverage scanner: the closed-mesh scans a photogrammetry or multi-view rig delivers.

Where :mod:`pipeline.cohort.rangefinder` sees a head from one sensor, this scanner sees it from a
ring of views around its front half and delivers a remeshed triangle surface of the skin those
views see -- the kind of mesh a photogrammetry reconstruction exports -- in a random rigid pose:

1. the scannable triangles (``skin``: no eyeballs, no mouth interior) are split until no edge is
   longer than ``spacing_mm`` (``trimesh.remesh.subdivide_to_size``), every vertex is slid in its
   tangent plane by N(0, (``slide`` x spacing)^2) per tangent axis (at most 0.3 x the lowest
   altitude of its triangles, so none folds over) and put back on the true surface
   (its closest point): a vertex set of its own, not the template's, with the true colour there
   (``mesh.colors_at``: texture or vertex colours);
2. a vertex is seen when some view of the ring sees it: the view direction within
   ``grazing_deg`` of its normal and nothing of the whole mesh (eyeballs, lips, nose included)
   in the way; views at ``distance_mm`` from the head centre (bounding box of the skin), yaw in
   ``yaws_deg`` x pitch in ``pitches_deg`` (yaw 0, pitch 0: straight in front, +Z). Only the
   triangles whose three corners are seen are kept (and not of zero area);
3. Gaussian noise of ``noise_mm`` along each vertex normal (reconstruction noise);
4. a rigid pose ``p = R (p_mesh - c)`` (R as :func:`pipeline.cohort.rangefinder.pose_matrix`,
   yaw, pitch, roll each uniform in +-``pose_deg``; c the skin's bounding-box centre);
5. landmarks as an annotator clicks them: the true position, posed, jittered in the tangent plane
   by ``landmark_jitter_mm`` per axis, then moved to the closest point of the delivered mesh
   (exact: :meth:`pipeline.geometry.raycast.RayCaster.closest_points`).

Randomness: ``np.random.default_rng(seed)``, drawn in this fixed order: 3 pose angles, 3
standard normals per landmark (sorted names) for the jitter, 3 per remeshed vertex for the
slide, then one per remeshed vertex for the noise. The same inputs and seed give identical arrays.
Millimetres throughout; the mesh frame as the range finder's (Y up, face toward +Z).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pipeline.cohort.rangefinder import pose_matrix
from pipeline.errors import InputError, LandmarkError
from pipeline.geometry.mesh import ScanData, TexturedMesh, vertex_normals
from pipeline.geometry.raycast import RayCaster
from pipeline.geometry.registration import Surface
from pipeline.tolerances import LANDMARK_SURFACE_LIMIT_MM

DEVICE_NAME = "facestim virtual multi-view scanner (photogrammetry-like closed mesh)"
#: yaw of the ring's views, deg: the front half of the head, ear to ear
RING_YAWS_DEG = tuple(float(a) for a in np.arange(-90.0, 90.1, 22.5))
#: pitch of the ring's views, deg (below, level, above)
RING_PITCHES_DEG = (-30.0, 0.0, 30.0)


@dataclass(frozen=True, eq=False)
class MeshScan:
    """One full-coverage scan (scanner frame, mm) and its hidden truth.

    points (n, 3) float64 noisy vertices; faces (m, 3) int64; colors (n, 3) float32 linear RGB;
    truth_face (n,) int64 template triangle and truth_bary (n, 3) float64 of each vertex's
    noise-free position; pose (4, 4) mesh -> scanner; pose_angles_deg (3,) yaw, pitch, roll;
    landmarks / landmarks_true name -> (3,) clicked (jittered, on the scan) / exact, scanner frame.
    """

    points: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    truth_face: np.ndarray
    truth_bary: np.ndarray
    pose: np.ndarray
    pose_angles_deg: np.ndarray
    landmarks: dict[str, np.ndarray]
    landmarks_true: dict[str, np.ndarray]
    seed: int
    device: str = DEVICE_NAME

    def to_scan_data(self, source: str | os.PathLike = "") -> ScanData:
        """The scan as :class:`~pipeline.geometry.mesh.ScanData` (a mesh with colours; no truth)."""
        return ScanData(points=self.points, colors=self.colors, has_color=True, source=Path(source),
                        faces=self.faces, units="mm", declared_units="mm", device=self.device)


def ring_views(yaws_deg=RING_YAWS_DEG, pitches_deg=RING_PITCHES_DEG) -> np.ndarray:
    """(k, 3) unit directions from the head toward each view (yaw toward +X, pitch toward +Y)."""
    y, p = np.meshgrid(np.radians(yaws_deg), np.radians(pitches_deg), indexing="ij")
    d = np.stack([np.sin(y) * np.cos(p), np.sin(p), np.cos(y) * np.cos(p)], axis=-1)
    return d.reshape(-1, 3)


def seen_from(points: np.ndarray, normals: np.ndarray, caster: RayCaster, cameras: np.ndarray,
              grazing_deg: float = 75.0) -> np.ndarray:
    """(n,) bool: points some camera (k, 3 positions) sees within ``grazing_deg`` of their unit
    normal with nothing of ``caster``'s mesh in between."""
    seen = np.zeros(len(points), bool)
    limit = math.cos(math.radians(grazing_deg))
    for camera in cameras:
        todo = np.flatnonzero(~seen)
        ray = camera - points[todo]
        length = np.linalg.norm(ray, axis=1)
        ray /= length[:, None]
        facing = np.einsum("ij,ij->i", ray, normals[todo]) >= limit
        todo, ray, length = todo[facing], ray[facing], length[facing]
        if not len(todo):
            continue
        origin = points[todo] + 0.02 * ray   # off the surface it starts on
        face, dist, _ = caster.first_hits(origin, ray)
        seen[todo[(face < 0) | (dist >= length - 0.02)]] = True
    return seen


def scan_all_round(mesh: TexturedMesh, landmarks: dict[str, np.ndarray], seed: int, skin: np.ndarray | None = None,
                   *, spacing_mm: float = 1.5, slide: float = 0.15, noise_mm: float = 0.25, pose_deg: float = 20.0,
                   landmark_jitter_mm: float = 0.5, distance_mm: float = 600.0, grazing_deg: float = 75.0,
                   yaws_deg=RING_YAWS_DEG, pitches_deg=RING_PITCHES_DEG) -> MeshScan:
    """Scan ``mesh`` (mm, face toward +Z) all round its front half; see the module docstring.

    landmarks : name -> (3,) mm, mesh frame, each within LANDMARK_SURFACE_LIMIT_MM of the mesh;
    skin : (m,) bool over ``mesh.faces``, the triangles the scanner can deliver (default all).
    Raises InputError for a bad seed or no triangle seen, LandmarkError for an off-surface landmark.
    """
    import trimesh

    if not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
        raise InputError(f"seed is {seed!r}; it must be an integer in [0, 2**63)")
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    skin = np.ones(len(faces), bool) if skin is None else np.asarray(skin, bool)
    if skin.shape != (len(faces),) or not skin.any():
        raise InputError(f"skin must be a non-empty (m,) bool mask over the mesh's {len(faces)} triangles")
    rng = np.random.default_rng(int(seed))
    angles = rng.uniform(-pose_deg, pose_deg, size=3)
    names = sorted(landmarks)
    jitter = rng.standard_normal((len(names), 3))

    truth = Surface(vertices, faces[skin])
    used = np.unique(faces[skin])
    centre = (vertices[used].min(axis=0) + vertices[used].max(axis=0)) / 2.0
    # 1. remesh: split to spacing, slide each vertex in its tangent plane, back onto the true skin
    v, f = trimesh.remesh.subdivide_to_size(vertices[used], np.searchsorted(used, faces[skin]), spacing_mm)
    n0 = vertex_normals(v, f)
    slide_step = rng.standard_normal(v.shape) * slide * spacing_mm
    slide_step -= np.einsum("ij,ij->i", slide_step, n0)[:, None] * n0
    # no triangle folds over: each vertex moves at most 0.3 x the lowest altitude of its triangles
    q = v[f]
    edge = np.linalg.norm(q - np.roll(q, 1, axis=1), axis=2).max(axis=1)
    altitude = np.linalg.norm(np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]), axis=1) / np.maximum(edge, 1e-12)
    cap = np.full(len(v), np.inf)
    np.minimum.at(cap, f.ravel(), np.repeat(altitude, 3))
    length = np.linalg.norm(slide_step, axis=1)
    slide_step *= np.minimum(1.0, 0.3 * cap / np.maximum(length, 1e-12))[:, None]
    foot = truth.closest(v + slide_step)
    row = np.flatnonzero(skin)[foot.triangle]
    p, colors = foot.point, mesh.colors_at(row, foot.bary)
    normals = vertex_normals(p, f)
    # 2. what the ring of views sees (the whole mesh occludes)
    caster = RayCaster(vertices, faces)
    cameras = centre + distance_mm * ring_views(yaws_deg, pitches_deg)
    keep_face = seen_from(p, normals, caster, cameras, grazing_deg)[f].all(axis=1)
    if not keep_face.any():
        raise InputError(f"multi-view scan of {mesh.name or 'mesh'}: no triangle is seen by any view")
    # 3. reconstruction noise along the normal (drawn for every remeshed vertex: fixed order)
    noisy = p + rng.standard_normal(len(p))[:, None] * noise_mm * normals
    corner = p[f]   # slid points can meet on a crease of the true surface: no zero-area triangles
    keep_face &= np.linalg.norm(np.cross(corner[:, 1] - corner[:, 0], corner[:, 2] - corner[:, 0]), axis=1) > 1e-6
    f = f[keep_face]
    kept = np.unique(f)
    f = np.searchsorted(kept, f)
    # 4. the pose
    pose = pose_matrix(angles, centre, 0.0)
    rot, trans = pose[:3, :3], pose[:3, 3]
    points = noisy[kept] @ rot.T + trans
    # 5. landmarks: true, posed, jittered in the tangent plane, clicked on the delivered mesh
    landmarks_true, landmarks_out = {}, {}
    if names:
        true = np.array([np.asarray(landmarks[k], np.float64) for k in names])
        at = Surface(vertices, faces).closest(true)
        far = np.flatnonzero(~(at.distance <= LANDMARK_SURFACE_LIMIT_MM))
        if len(far):
            raise LandmarkError(f"landmark {names[far[0]]!r} is {at.distance[far[0]]:.1f} mm from the surface of "
                                f"{mesh.name or 'mesh'} (limit {LANDMARK_SURFACE_LIMIT_MM:g} mm)")
        nrm = at.normal @ rot.T
        offset = jitter - np.einsum("ij,ij->i", jitter, nrm)[:, None] * nrm
        true_s = true @ rot.T + trans
        wanted = true_s + landmark_jitter_mm * offset
        # the exact closest point of the delivered mesh, among the triangles near the wanted points
        tree = cKDTree(points)
        nearest, _ = tree.query(wanted)
        near = np.zeros(len(points), bool)
        for hits in tree.query_ball_point(wanted, nearest + 3.0):
            near[hits] = True
        clicked, _, _ = RayCaster(points, f[near[f].any(axis=1)]).closest_points(wanted)
        for i, name in enumerate(names):
            landmarks_true[name] = true_s[i].copy()
            landmarks_out[name] = clicked[i].copy()
    return MeshScan(points=points, faces=f, colors=np.ascontiguousarray(colors[kept], np.float32),
                    truth_face=row[kept], truth_bary=foot.bary[kept], pose=pose, pose_angles_deg=angles,
                    landmarks=landmarks_out, landmarks_true=landmarks_true, seed=int(seed))
