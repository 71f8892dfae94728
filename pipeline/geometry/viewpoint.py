"""Camera, light and head placement for stimuli (pure numpy).

Frame: the head frame of DESIGN.md (mm, +Y up, the face looks down +Z, +X toward the subject's
left). Angles in degrees. An **azimuth** turns from +Z toward +X (the subject's left), an
**elevation** from the horizontal toward +Y: ``direction(az, el) = (sin az cos el, sin el, cos az
cos el)``. Matrices are 4 x 4 float64 in USD's row-vector convention (``p_world = [p, 1] @ M``,
translation in the last row), so they can be authored as ``xformOp:transform`` directly.
"""

from __future__ import annotations

import numpy as np



def rotation_matrix(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """R = Ry(yaw) @ Rx(pitch) @ Rz(roll), right-handed, angles in degrees. Returns (3, 3) float64."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    cy, sy, cp, sp, cr, sr = np.cos(y), np.sin(y), np.cos(p), np.sin(p), np.cos(r), np.sin(r)
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    rz = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return ry @ rx @ rz


def direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """(3,) float64 unit vector at ``azimuth_deg`` / ``elevation_deg`` (module docstring)."""
    az, el = np.radians([azimuth_deg, elevation_deg])
    return np.array([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)])


def orbit_position(centre, azimuth_deg: float, elevation_deg: float, distance_mm: float) -> np.ndarray:
    """(3,) mm: the point ``distance_mm`` from ``centre`` (3,) along :func:`direction`."""
    return np.asarray(centre, np.float64) + float(distance_mm) * direction(azimuth_deg, elevation_deg)


def look_at(position, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """(4, 4) row-vector matrix placing a camera or light at ``position`` (3,) mm with its local
    -Z toward ``target`` (3,) mm and its +Y as close to ``up`` as possible (USD cameras look
    down -Z with +Y up; UsdLux RectLight and DistantLight emit along -Z). ValueError when the
    two points coincide."""
    position, target = np.asarray(position, np.float64), np.asarray(target, np.float64)
    back = position - target
    norm = np.linalg.norm(back)
    if norm == 0:
        raise ValueError("look_at: position and target coincide")
    z = back / norm
    x = np.cross(np.asarray(up, np.float64), z)
    if np.linalg.norm(x) < 1e-9:  # looking straight up or down: any horizontal x will do
        x = np.cross((0.0, 0.0, 1.0), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3], m[3, :3] = x, y, z, position
    return m


def aim(direction_of_travel, position=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(4, 4) row-vector matrix whose local -Z points along ``direction_of_travel`` (3,)
    (a DistantLight's light travels along its -Z)."""
    d = np.asarray(direction_of_travel, np.float64)
    return look_at(np.asarray(position, np.float64), np.asarray(position, np.float64) + d)


def head_rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """(3, 3) column-vector rotation of a head pose: yaw + turns the face toward the subject's
    left (+Z toward +X), pitch + raises it (+Z toward +Y), roll + tilts the top of the head toward
    the subject's left shoulder (+Y toward +X)."""
    return rotation_matrix(yaw_deg, -pitch_deg, -roll_deg)


def pose_about(centre, yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """(4, 4) row-vector matrix rotating by :func:`head_rotation` about ``centre`` (3,) mm."""
    r = head_rotation(yaw_deg, pitch_deg, roll_deg)
    c = np.asarray(centre, np.float64)
    m = np.eye(4)
    m[:3, :3] = r.T
    m[3, :3] = c - c @ r.T
    return m


#: A head vertex this far (mm) in front of the eyes' rotation centres (+Z) is face, not neck: the
#: lowest such vertex is the chin (the neck's front lies behind the chin's front).
CHIN_FRONT_MM = 8.0


def head_centre(points, eye_centres=None) -> np.ndarray:
    """(3,) float64 mm: the centre of the head's bounding box without the neck -- the framing
    centre, orbit and pose pivot of the stimulus stage.

    points : (n, 3) head-mesh vertices, mm, head frame; eye_centres : {'L': (3,), 'R': (3,)}
    rotation centres (mm) or None. The chin is the lowest vertex at least :data:`CHIN_FRONT_MM` in
    front of the eyes' cyclopean point; the box spans the vertices from the chin up (crown, ears,
    nose tip, back of the head), so its vertical centre lies midway between chin and crown, a
    little above the eyes, and a camera aimed at it frames the whole head with the neck below
    the frame's lower edge. x is the cyclopean point's (the face's midline). Without eyes (or
    without vertices in front of them), the bounding-box centre of every vertex."""
    points = np.asarray(points, np.float64)
    if eye_centres is None:
        return 0.5 * (points.min(axis=0) + points.max(axis=0))
    cyclopean = 0.5 * (np.asarray(eye_centres["L"], np.float64) + np.asarray(eye_centres["R"], np.float64))
    front = points[:, 2] > cyclopean[2] + CHIN_FRONT_MM
    if not front.any():
        return 0.5 * (points.min(axis=0) + points.max(axis=0))
    chin = points[front, 1].min()
    head = points[points[:, 1] >= chin]
    centre = 0.5 * (head.min(axis=0) + head.max(axis=0))
    centre[0] = cyclopean[0]
    return centre
