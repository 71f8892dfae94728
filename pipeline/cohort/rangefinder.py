"""A virtual structured-light range finder (in the manner of the paper's NEC Danae-R).

It scans a textured mesh into a range image: one ray per pixel of a pinhole sensor, one XYZ point
and one linear RGB colour per pixel where the surface is seen well enough, plus the hidden ground
truth (which template triangle and barycentric point each sample came from) for validation.

Frames (all millimetres, right-handed, Y up):

* mesh frame: the subject as given, face looking toward +Z;
* sensor frame: the sensor at the origin looking down -Z, x to the right, y up. Image row 0 is the
  top of the picture (+y), column 0 its left edge (-x); pixel (row, col) looks through its centre
  ``((col + 0.5 - W/2) / f, -(row + 0.5 - H/2) / f, -1)``, with f = (W/2) / tan(fov/2) pixels
  (square pixels; ``field_of_view_deg`` is horizontal).

The scanner places the subject by the rigid pose ``p_sensor = R (p_mesh - c) + (0, 0, -D)`` where
c is the centre of the mesh's bounding box (or a given centre), D = ``distance_mm`` and
``R = Ry(yaw) @ Rx(pitch) @ Rz(roll)`` (rotations about the mesh's own axes through c: roll about
the line of sight, then pitch about x, then yaw about the vertical). A positive yaw turns the face
(+Z) toward +x, the subject's own left. With all angles 0 the face looks straight at the sensor.

A pixel's sample is dropped when
1. its ray misses the mesh;
2. the angle between the reversed ray and the hit triangle's *geometric* normal (from the face
   winding) exceeds ``grazing_dropout_deg`` — back faces (angle > 90 deg) included: projector and
   camera of a structured-light scanner both see the surface at that angle, and the pattern smears;
3. the albedo luminance there (linear Rec.709 Y) is below ``dark_luminance``: too little light
   returns (dark hair, eyebrows, pupils);
4. it lies in one of ``holes`` random discs of ``hole_radius_px`` pixels, centred on pixels that
   survived 1-3 (specular highlights, occlusion by hair, the usual ragged holes of real scans).

Kept samples get Gaussian range noise along their ray: ``point = (t + N(0, noise_mm)) * dir``.

Randomness: ``np.random.default_rng(seed)`` is drawn in this fixed order: 3 pose angles
(yaw, pitch, roll), then 2 tangent-plane jitter values per landmark (landmarks taken in sorted name
order), then ``holes`` uniform numbers picking the hole centres, then one standard normal per kept
sample (raster order) for the range noise. The same inputs and seed give identical arrays.
"""

from __future__ import annotations

import io
import math
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pipeline.atomic import atomic_write
from pipeline.cohort.config import RangeFinderConfig, _is_int
from pipeline.errors import InputError, LandmarkError
from pipeline.geometry.mesh import ScanData, TexturedMesh, luminance
from pipeline.geometry.raycast import RayCaster
from pipeline.geometry.viewpoint import rotation_matrix
from pipeline.geometry.surface import triangulate_grid
from pipeline.tolerances import LANDMARK_SURFACE_LIMIT_MM

__all__ = [
    "RangeFinderConfig",
    "RangeScan",
    "ScanTruth",
    "DEVICE_NAME",
    "TRUTH_FORMAT_VERSION",
    "rotation_matrix",
    "pose_matrix",
    "pixel_directions",
    "scan_mesh",
    "save_truth",
    "load_truth",
]

DEVICE_NAME = "facestim virtual range finder (NEC Danae-R-like structured light)"
TRUTH_FORMAT_VERSION = 1

#: Extra radius around a landmark's nearest scan point within which its click is searched (mm).
_SNAP_MARGIN_MM = 3.0

#: Subject vertices must lie at least this far in front of the sensor (mm).
_NEAR_MM = 1.0


# RangeFinderConfig lives in pipeline.cohort.config (light to import: the CLI reads its defaults)


@dataclass(frozen=True, eq=False)
class RangeScan:
    """One virtual scan: the data a real range finder would give, plus hidden ground truth.

    points : (n, 3) float64, mm, sensor frame (noisy)
    colors : (n, 3) float32 linear Rec.709 RGB albedo in [0, 1]
    grid_index : (n, 2) int32 (row, col) of each sample on the sensor grid; raster order, unique
    grid_shape : (height, width)
    truth_face : (n,) int64 index into ``mesh.faces`` of the triangle each sample hit
    truth_bary : (n, 3) float64 barycentric coordinates of the noise-free hit on that triangle
    pose : (4, 4) float64 rigid transform, mesh frame -> sensor frame (mm)
    pose_angles_deg : (3,) float64 (yaw, pitch, roll) that built ``pose``
    landmarks : name -> (3,) float64, mm, sensor frame, as an annotator would click them (jittered)
    landmarks_true : name -> (3,) float64, mm, sensor frame, exact (true position moved by pose)
    hole_centers : (holes, 2) int32 (row, col) of the hole discs actually cut
    drop_counts : pixels examined and dropped per reason: 'rays', 'miss', 'grazing', 'dark', 'hole'
    """

    points: np.ndarray
    colors: np.ndarray
    grid_index: np.ndarray
    grid_shape: tuple[int, int]
    truth_face: np.ndarray
    truth_bary: np.ndarray
    pose: np.ndarray
    pose_angles_deg: np.ndarray
    landmarks: dict[str, np.ndarray]
    landmarks_true: dict[str, np.ndarray]
    hole_centers: np.ndarray
    config: RangeFinderConfig
    seed: int
    mesh_name: str = ""
    drop_counts: dict[str, int] = field(default_factory=dict)
    device: str = DEVICE_NAME

    def to_scan_data(self, source: str | os.PathLike = "") -> ScanData:
        """The scan as :class:`~pipeline.geometry.mesh.ScanData` (points, colours, grid; no truth)."""
        return ScanData(
            points=self.points,
            colors=self.colors,
            has_color=True,
            source=Path(source),
            grid_index=self.grid_index,
            grid_shape=self.grid_shape,
            units="mm",
            declared_units="mm",
            device=self.device,
        )


@dataclass(frozen=True, eq=False)
class ScanTruth:
    """The hidden ground truth of a scan, as read back by :func:`load_truth` (fields as RangeScan)."""

    truth_face: np.ndarray
    truth_bary: np.ndarray
    grid_index: np.ndarray
    grid_shape: tuple[int, int]
    pose: np.ndarray
    pose_angles_deg: np.ndarray
    landmarks_true: dict[str, np.ndarray]
    hole_centers: np.ndarray
    config: RangeFinderConfig
    seed: int
    mesh_name: str = ""
    template_vertices: np.ndarray | None = None
    template_faces: np.ndarray | None = None


# ----------------------------------------------------------------------------------- geometry


def pose_matrix(angles_deg, centre, distance_mm: float) -> np.ndarray:
    """Mesh -> sensor transform p' = R (p - centre) + (0, 0, -distance_mm).

    angles_deg : (3,) yaw, pitch, roll in degrees; centre : (3,) mm. Returns (4, 4) float64.
    """
    rot = rotation_matrix(*np.asarray(angles_deg, dtype=np.float64))
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = -rot @ np.asarray(centre, dtype=np.float64) + np.array([0.0, 0.0, -float(distance_mm)])
    return pose


def pixel_directions(config: RangeFinderConfig, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Unit ray directions through pixel centres, sensor frame.

    rows, cols : (p,) int pixel indices. Returns (p, 3) float64.
    """
    f = config.focal_px
    x = (np.asarray(cols, dtype=np.float64) + 0.5 - config.width / 2.0) / f
    y = -(np.asarray(rows, dtype=np.float64) + 0.5 - config.height / 2.0) / f
    d = np.stack([x, y, -np.ones_like(x)], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _tangent_basis(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents orthogonal to each unit normal. normals : (k, 3) -> ((k, 3), (k, 3))."""
    axis = np.eye(3)[np.argmin(np.abs(normals), axis=1)]
    t1 = np.cross(normals, axis)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    return t1, t2


# ------------------------------------------------------------------------------------- scan


def _check_mesh(mesh: TexturedMesh) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces)
    label = f"mesh {mesh.name!r}" if mesh.name else "mesh"
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError(f"{label}: vertices must be (n, 3) with n >= 1, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(f"{label}: faces must be (m, 3) with m >= 1, got shape {f.shape}")
    if not np.all(np.isfinite(v)):
        raise InputError(f"{label}: {int((~np.isfinite(v)).any(axis=1).sum())} vertices are not finite")
    return v, f.astype(np.int64)


def _check_landmarks(landmarks) -> tuple[list[str], np.ndarray]:
    if landmarks is None:
        return [], np.zeros((0, 3))
    names = list(landmarks)
    pos = np.zeros((len(names), 3))
    for i, name in enumerate(names):
        if not isinstance(name, str) or not name:
            raise LandmarkError(f"landmark name {name!r} is not a non-empty string")
        p = np.asarray(landmarks[name], dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise LandmarkError(f"landmark {name!r} must be 3 finite coordinates, got {p.tolist()!r}")
        pos[i] = p
    return names, pos


def scan_mesh(
    mesh: TexturedMesh,
    landmarks: dict[str, np.ndarray] | None = None,
    config: RangeFinderConfig | None = None,
    seed: int = 0,
    *,
    centre: np.ndarray | None = None,
    caster: RayCaster | None = None,
) -> RangeScan:
    """Scan a textured mesh with the virtual range finder.

    mesh : TexturedMesh in its own frame (mm, Y up, face toward +Z)
    landmarks : name -> (3,) float64, mm, mesh frame: the true (template) landmark positions; each
        must lie within LANDMARK_SURFACE_LIMIT_MM of the mesh surface. None = no landmarks.
    config : RangeFinderConfig (default settings when None)
    seed : int >= 0, seeds ``np.random.default_rng`` (pose, landmark jitter, holes, noise)
    centre : (3,) float64, mm, mesh frame: the point put at (0, 0, -distance_mm) and rotated
        about; default the centre of the bounding box of the vertices the faces use
    caster : a RayCaster built on ``mesh.vertices`` / ``mesh.faces`` to reuse (rays are cast in
        the mesh frame, so one caster serves every pose); built here when None

    Returns a RangeScan (sensor frame). Raises InputError for a bad mesh, seed or caster, the
    mesh reaching behind the sensor, or a scan with no sample at all; LandmarkError for a bad or
    off-surface landmark.
    """
    config = RangeFinderConfig() if config is None else config
    if not isinstance(config, RangeFinderConfig):
        raise InputError(f"config must be a RangeFinderConfig, got {type(config).__name__}")
    if not _is_int(seed) or not 0 <= seed < 2**63:
        raise InputError(f"seed is {seed!r}; it must be an integer in [0, 2**63)")
    seed = int(seed)
    vertices, faces = _check_mesh(mesh)
    label = f"mesh {mesh.name!r}" if mesh.name else "mesh"
    if caster is None:
        caster = RayCaster(vertices, faces)
    elif caster.vertices.shape != vertices.shape or not np.array_equal(caster.faces, faces):
        raise InputError(f"{label}: the given RayCaster was built on a different mesh")
    names, lm_mesh = _check_landmarks(landmarks)

    used = np.unique(faces)
    if centre is None:
        lo, hi = vertices[used].min(axis=0), vertices[used].max(axis=0)
        centre = (lo + hi) / 2.0
    centre = np.asarray(centre, dtype=np.float64)
    if centre.shape != (3,) or not np.all(np.isfinite(centre)):
        raise InputError(f"centre must be 3 finite coordinates, got {np.asarray(centre).tolist()!r}")

    rng = np.random.default_rng(seed)
    # 1. pose
    angles = rng.uniform(-config.pose_deg, config.pose_deg, size=3)
    pose = pose_matrix(angles, centre, config.distance_mm)
    rot, trans = pose[:3, :3], pose[:3, 3]

    # 2. landmarks: exact positions, then tangent-plane jitter (drawn in sorted name order)
    order = sorted(range(len(names)), key=lambda i: names[i])
    jitter_normal = np.zeros((len(names), 2))
    jitter_normal[order] = rng.standard_normal((len(names), 2))
    landmarks_out: dict[str, np.ndarray] = {}
    landmarks_true: dict[str, np.ndarray] = {}
    if names:
        _, lm_face, lm_dist = caster.closest_points(lm_mesh)
        for name, d in zip(names, lm_dist):
            if d > LANDMARK_SURFACE_LIMIT_MM:
                raise LandmarkError(
                    f"landmark {name!r} is {d:.1f} mm from the surface of {label} "
                    f"(limit {LANDMARK_SURFACE_LIMIT_MM:g} mm)"
                )
        normal = caster.face_normals[lm_face] @ rot.T
        t1, t2 = _tangent_basis(normal)
        true_s = lm_mesh @ rot.T + trans
        offset = config.landmark_jitter_mm * (jitter_normal[:, :1] * t1 + jitter_normal[:, 1:] * t2)
        for i, name in enumerate(names):
            landmarks_true[name] = true_s[i].copy()
            landmarks_out[name] = true_s[i] + offset[i]

    # 3. the rays: pixels inside the image bounding box of the projected vertices
    vs = vertices[used] @ rot.T + trans
    if vs[:, 2].max() > -_NEAR_MM:
        raise InputError(
            f"{label} reaches {vs[:, 2].max() + config.distance_mm:.1f} mm in front of its centre, "
            f"at or behind the sensor at distance_mm={config.distance_mm:g}"
        )
    f = config.focal_px
    u = f * vs[:, 0] / -vs[:, 2] + config.width / 2.0
    w = -f * vs[:, 1] / -vs[:, 2] + config.height / 2.0
    c0 = max(0, math.ceil(u.min() - 0.5))
    c1 = min(config.width - 1, math.floor(u.max() - 0.5))
    r0 = max(0, math.ceil(w.min() - 0.5))
    r1 = min(config.height - 1, math.floor(w.max() - 0.5))
    counts = {"rays": 0, "miss": 0, "grazing": 0, "dark": 0, "hole": 0}
    if c1 < c0 or r1 < r0:
        raise InputError(f"{label} is outside the sensor's field of view")
    rr, cc = np.mgrid[r0 : r1 + 1, c0 : c1 + 1]
    rows, cols = rr.ravel(), cc.ravel()
    dir_s = pixel_directions(config, rows, cols)
    dir_m = dir_s @ rot  # R^T d for each row
    origin_m = -(rot.T @ trans)
    face, dist, bary = caster.first_hits(origin_m, dir_m)
    counts["rays"] = len(rows)

    hit = np.flatnonzero(face >= 0)
    counts["miss"] = len(rows) - len(hit)
    cos_inc = -np.einsum("ij,ij->i", dir_m[hit], caster.face_normals[face[hit]])
    seen = cos_inc >= math.cos(math.radians(config.grazing_dropout_deg))
    counts["grazing"] = int((~seen).sum())
    hit = hit[seen]
    colors = mesh.colors_at(face[hit], bary[hit])
    bright = luminance(colors) >= config.dark_luminance
    counts["dark"] = int((~bright).sum())
    hit, colors = hit[bright], colors[bright]

    # 4. holes, centred on surviving pixels
    pick = rng.random(config.holes)
    hole_centers = np.zeros((0, 2), dtype=np.int32)
    if config.holes and len(hit):
        idx = np.minimum((pick * len(hit)).astype(np.int64), len(hit) - 1)
        hole_centers = np.stack([rows[hit[idx]], cols[hit[idx]]], axis=1).astype(np.int32)
        inside = np.zeros(len(hit), dtype=bool)
        hr, hc = rows[hit], cols[hit]
        rad2 = config.hole_radius_px**2
        for r_c, c_c in hole_centers:
            inside |= (hr - r_c) ** 2 + (hc - c_c) ** 2 <= rad2
        counts["hole"] = int(inside.sum())
        hit, colors = hit[~inside], colors[~inside]
    if len(hit) == 0:
        raise InputError(
            f"virtual scan of {label} kept no sample ({counts['rays']} rays: {counts['miss']} missed, "
            f"{counts['grazing']} grazing, {counts['dark']} dark, {counts['hole']} in holes)"
        )

    # 5. range noise along each kept ray
    noise = rng.standard_normal(len(hit)) * config.noise_mm
    points = dir_s[hit] * (dist[hit] + noise)[:, None]
    grid_index = np.stack([rows[hit], cols[hit]], axis=1).astype(np.int32)

    # 6. the annotator clicks on the scan (as MeshLab picking does): move each jittered landmark
    #    to the closest point of the triangulated range image
    if landmarks_out and config.landmarks_on_scan:
        wanted = np.stack([landmarks_out[n] for n in names])
        # the same triangulation the scan stage checks landmarks against, restricted to the
        # triangles near the landmarks: the nearest scan point's distance plus a margin bounds
        # where the closest surface point can be
        surface = triangulate_grid(grid_index, (config.height, config.width), points)
        tree = cKDTree(points)
        nearest, _ = tree.query(wanted)
        near = np.zeros(len(points), bool)
        for hits in tree.query_ball_point(wanted, nearest + _SNAP_MARGIN_MM):
            near[hits] = True
        surface = surface[near[surface].any(axis=1)]
        if len(surface):
            clicked, _, _ = RayCaster(points, surface).closest_points(wanted)
            landmarks_out = {n: clicked[i].copy() for i, n in enumerate(names)}

    return RangeScan(
        points=points,
        colors=np.ascontiguousarray(colors, dtype=np.float32),
        grid_index=grid_index,
        grid_shape=(config.height, config.width),
        truth_face=face[hit].copy(),
        truth_bary=bary[hit].copy(),
        pose=pose,
        pose_angles_deg=angles,
        landmarks=landmarks_out,
        landmarks_true=landmarks_true,
        hole_centers=hole_centers,
        config=config,
        seed=seed,
        mesh_name=mesh.name,
        drop_counts=counts,
    )


# ------------------------------------------------------------------------------ truth files

_TRUTH_KEYS = (
    "format_version", "truth_face", "truth_bary", "grid_index", "grid_shape", "pose",
    "pose_angles_deg", "landmark_names", "landmarks_true", "hole_centers", "config_json", "seed",
    "mesh_name",
)
#: Members that deflate barely shrinks (float64 barycentrics): stored, to save ~60 ms a file.
_STORED_KEYS = frozenset({"truth_bary"})


def _truth_arrays(scan: RangeScan) -> dict[str, np.ndarray]:
    names = list(scan.landmarks_true)
    return {
        "format_version": np.array(TRUTH_FORMAT_VERSION, dtype=np.int64),
        "truth_face": np.ascontiguousarray(scan.truth_face, dtype=np.int64),
        "truth_bary": np.ascontiguousarray(scan.truth_bary, dtype=np.float64),
        "grid_index": np.ascontiguousarray(scan.grid_index, dtype=np.int32),
        "grid_shape": np.array(scan.grid_shape, dtype=np.int64),
        "pose": np.ascontiguousarray(scan.pose, dtype=np.float64),
        "pose_angles_deg": np.ascontiguousarray(scan.pose_angles_deg, dtype=np.float64),
        "landmark_names": np.array(names, dtype=np.str_) if names else np.zeros(0, dtype="<U1"),
        "landmarks_true": (
            np.stack([scan.landmarks_true[n] for n in names]).astype(np.float64)
            if names
            else np.zeros((0, 3))
        ),
        "hole_centers": np.ascontiguousarray(scan.hole_centers, dtype=np.int32).reshape(-1, 2),
        "config_json": np.array(scan.config.to_json()),
        "seed": np.array(scan.seed, dtype=np.int64),
        "mesh_name": np.array(scan.mesh_name),
    }


def save_truth(path: str | os.PathLike, scan: RangeScan,
               template: TexturedMesh | None = None) -> Path:
    """Write the hidden ground truth of ``scan`` to ``path`` (conventionally ``<id>.truth.npz``).

    An ``np.load``-readable zip of .npy members in a fixed order with fixed timestamps, so the same
    scan always gives the same bytes (``np.savez`` stamps the current time). Members are deflated
    at level 1, except the barycentrics, which do not compress and are stored (~3 MB and ~20 ms
    for 120k samples). Written to a temporary file in the same folder, then moved into place
    (:func:`pipeline.atomic.atomic_write`). Returns the path written. ``template``, when given, is the scanned mesh
    (the ground-truth head): its ``template_vertices`` (mm, mesh frame) and ``template_faces``
    are stored too, so the file alone can map every sample to its place on the head.
    """
    path = Path(path)
    arrays = _truth_arrays(scan)
    keys = list(_TRUTH_KEYS)
    if template is not None:
        arrays["template_vertices"] = np.ascontiguousarray(template.vertices, dtype=np.float64)
        arrays["template_faces"] = np.ascontiguousarray(template.faces, dtype=np.int64)
        keys += ["template_vertices", "template_faces"]
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh, zipfile.ZipFile(fh, "w") as zf:
            for key in keys:
                buf = io.BytesIO()
                np.lib.format.write_array(buf, arrays[key], allow_pickle=False)
                info = zipfile.ZipInfo(key + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_STORED if key in _STORED_KEYS else zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                info.create_system = 3
                zf.writestr(info, buf.getvalue(), compresslevel=1)

    atomic_write(path, write)
    return path


def load_truth(path: str | os.PathLike) -> ScanTruth:
    """Read a file written by :func:`save_truth`. Raises InputError naming the path when it is not one."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in _TRUTH_KEYS if k not in data.files]
            if missing:
                raise InputError(f"not a facestim scan truth file: missing {missing}", path)
            a = {k: data[k] for k in _TRUTH_KEYS}
            template = (data["template_vertices"], data["template_faces"]) if "template_faces" in data.files \
                else (None, None)
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise InputError(f"cannot read scan truth file: {exc}", path) from None
    version = int(a["format_version"])
    if version != TRUTH_FORMAT_VERSION:
        raise InputError(
            f"scan truth format version {version} is not supported (expected {TRUTH_FORMAT_VERSION})", path
        )
    names = [str(n) for n in a["landmark_names"]]
    return ScanTruth(
        truth_face=a["truth_face"],
        truth_bary=a["truth_bary"],
        grid_index=a["grid_index"],
        grid_shape=(int(a["grid_shape"][0]), int(a["grid_shape"][1])),
        pose=a["pose"],
        pose_angles_deg=a["pose_angles_deg"],
        landmarks_true={n: a["landmarks_true"][i].copy() for i, n in enumerate(names)},
        hole_centers=a["hole_centers"],
        config=RangeFinderConfig.from_json(str(a["config_json"])),
        seed=int(a["seed"]),
        mesh_name=str(a["mesh_name"]),
        template_vertices=template[0],
        template_faces=template[1],
    )
