"""The eyeball model (issue 9 item 1): anatomy, meshes, iris textures and pupil size, pure numpy.

Conventions (stated once, used by every public function here and by :mod:`pipeline.model.gaze`):

* **Eye-local frame**: millimetres, right-handed, **origin = the eye's centre of rotation**,
  **+Z = the optical axis** pointing out of the eye (the corneal apex is at ``z = +13.5``), +Y up,
  +X toward the subject's own left (the head frame's axes when the eye looks straight ahead with
  the optical axis along the head's +Z; rotations from :mod:`pipeline.model.gaze` turn this frame
  into the head frame). The same frame for both eyes (no mirroring).
* **Profile** (rotationally symmetric about +Z; the numbers are those of the default anatomy):

  - **cornea**: a sphere of radius ``R_c = 7.8`` centred at ``z_c = 13.5 - 7.8 = 5.7`` on the axis,
    cut at the **limbus**, the circle of radius ``r_L = 11.7 / 2 = 5.85`` (the iris radius) in the
    plane ``z_L = z_c + sqrt(R_c^2 - r_L^2) = 10.859``; its sagittal height is 2.641 mm;
  - **sclera**: a sphere of radius ``R_s = 24 / 2 = 12`` that passes through the same limbus
    circle, so its centre is ``z_s = z_L - sqrt(R_s^2 - r_L^2) = 0.381`` mm *in front of* the
    rotation centre (not at it: the 13.5 mm apex distance, the 24 mm sclera and the 7.8 mm cornea
    together put it there); the axial length, apex to the back of the sclera, is then
    ``13.5 - (z_s - 12) = 25.12`` mm;
  - **iris**: a flat annulus in the limbus plane ``z = z_L`` from the pupil radius to ``r_L``;
  - **pupil**: a dark disc 0.1 mm behind the iris, a little wider than the pupil hole.

  Cornea, sclera and iris meet at the limbus circle, whose vertices are computed by one
  expression for all three meshes, so they coincide bit for bit: no gap, no overlap.
* **Cornea as a closed dielectric** (:func:`eye_meshes`): the cornea mesh is a closed, outward-
  facing surface: the front cap, a short cylinder at ``r_L`` from the limbus plane back by
  ``chamber_back_mm`` (0.5 mm) and a flat back face there. A dielectric (IOR 1.376) needs a closed
  boundary to refract properly: a ray enters at the front cap and stays "inside" until it leaves
  through the same volume. The volume stands for cornea *and* aqueous humour (n 1.336, close
  enough to 1.376 to treat as one medium), so the iris and the pupil disc lie **inside** it, as in
  the real eye where they are immersed: a ray refracts once at the front surface and hits the
  iris or pupil without meeting a second interface. That gives the cornea's magnification of the
  iris and pupil (the entrance pupil) and no total internal reflection at a flat face in front of
  the iris (which a cap closed in the iris plane would show at oblique views). The back face, 0.5 mm
  behind the iris, is reached only through the pupil, which the dark pupil disc covers. An open
  shell (front cap only) or a thin meniscus (two caps in air) would refract wrongly.
  Vertices are duplicated at the two creases (cap/cylinder, cylinder/back) so each part keeps its
  own normals; duplicated vertices have identical coordinates, so the surface is closed.
* **Meshes** (:class:`EyeMesh`): vertices ``(n, 3) float32`` mm, triangles ``(m, 3) int64``
  counter-clockwise seen from outside (the side the normals point to), smooth analytic normals
  ``(n, 3) float32``, ``uv (n, 2) float32`` or None.
* **Texture coordinates**: sclera ``u = azimuth / 2 pi`` about +Z (from +X toward +Y; the column
  at ``u = 1`` repeats ``u = 0``), ``v = 1 - polar angle / pi`` (1 at the front pole, 0 at the back).
  Iris: an **iris texture** (:func:`procedural_iris`, :func:`load_iris_image`) is a square image of
  the iris seen from the front (the subject's left, +X, to the image's right; up, +Y, to the top;
  row 0 at v = 1), the limbus touching the image's edges and the pupil a disc of radius
  :data:`TEXTURE_PUPIL_FRACTION` of the iris radius at its centre. The iris mesh maps each radius
  ``r`` (pupil radius ``r_p`` ... ``r_L``) to the texture radius
  ``p_t + (1 - p_t)(r - r_p)/(r_L - r_p)`` (in iris radii), so the texture's pupil edge always sits
  at the mesh's pupil edge whatever the pupil size: the iris pattern stretches and compresses
  radially as a real iris does, and the texture's own dark pupil is never shown.
* **Limbus blend**: the limbus is a translucent grey band, not a sharp edge. The iris textures
  darken their outer :data:`LIMBAL_RING_FRACTION` (the limbal ring); the sclera mesh carries
  ``EyeMesh.limbus``, a per-vertex weight from 0 at the limbus to 1 one ``limbus_width_mm`` (arc
  length) onto the sclera (smoothstep), which a shader can use to blend the sclera colour into a
  limbal grey (the rig writes it as a primvar; renderers that ignore it get a sharp limbus).
* **Colours** are linear Rec.709 RGB float32 (sRGB images are decoded on reading).
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.geometry.mesh import srgb_to_linear


class EyeError(InputError):
    """Eye anatomy or eye-model arguments that cannot be used (one line naming the value)."""


class IrisImageError(EyeError):
    """An iris image that is unreadable, not square or not RGB (one line naming the file)."""


class EyeWarning(UserWarning):
    """An eye size was clamped to an anthropometric limit (the message names the limit)."""


def finite_fields(instance, error: type[Exception], what: str, skip: tuple[str, ...] = ()) -> None:
    """Check that every dataclass field of a frozen ``instance`` (except ``skip``) is a finite real
    number and store it as a float; ``error(f"{what} {name} = {value!r} is not a finite number")``."""
    for f in fields(instance):
        if f.name in skip:
            continue
        value = getattr(instance, f.name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise error(f"{what} {f.name} = {value!r} is not a finite number")
        object.__setattr__(instance, f.name, float(value))


# ============================================================================ anatomy

#: Adult eyeball diameter limits for :meth:`EyeAnatomy.scaled`, mm. Bekerman, Gottlieb & Vaiman
#: (2014), "Variations in eyeball diameters of the healthy adults", J. Ophthalmol. 2014:503645,
#: report axial, transverse and sagittal diameters of about 24 mm in emmetropic adults; eyes
#: below 21 mm or above 27 mm are the high hyperopia / high myopia extremes, outside the range a
#: face-driven size estimate should produce.
SCLERA_DIAMETER_LIMITS_MM = (21.0, 27.0)
#: Horizontal visible iris (white-to-white) diameter limits for :meth:`EyeAnatomy.scaled`, mm:
#: Ruefer, Schroeder & Erb (2005), "White-to-white corneal diameter: normal values in healthy
#: humans obtained with the Orbscan II topography system", Cornea 24(3):259-261: 11.71 +- 0.42 mm;
#: the limits are the mean +- 3 SD, rounded (10.45 ... 12.97).
IRIS_DIAMETER_LIMITS_MM = (10.45, 12.97)
#: Pupil diameters the model accepts, mm: the light-adapted range (about 2 mm in bright light to
#: 8 mm in the dark; Watson & Yellott 2012, their figure 1 and the formulas they review).
PUPIL_DIAMETER_LIMITS_MM = (2.0, 8.0)
#: Angle kappa (deg) between the visual and the optical axis, the visual axis nasal of the optical
#: axis: about 5 deg in adults (Le Grand & El Hage 1980, *Physiological Optics*, Springer; Atchison
#: & Smith 2000, *Optics of the Human Eye*, Butterworth-Heinemann, section on the angle alpha/kappa:
#: typically 4-8 deg). Shared with :class:`pipeline.model.gaze.GazeRules`.
KAPPA_DEG = 5.0
#: Pupil radius of the iris textures, in iris radii (:func:`procedural_iris`; user images are
#: assumed to share it): the default 4 mm pupil in the 11.7 mm iris is 0.342.
TEXTURE_PUPIL_FRACTION = 0.35
#: Width of the darkened limbal ring at the edge of the procedural iris texture, in iris radii:
#: the default limbus width (1 mm) over the iris radius (5.85 mm), rounded.
LIMBAL_RING_FRACTION = 0.17
#: The rotation centre may lie at most this share of the sclera radius from the sclera's centre
#: (3 mm for the default eye; the default anatomy puts it 0.38 mm behind): measured centres of
#: rotation lie near the eyeball's geometric centre (Fry & Hill 1962).
ROTATION_CENTRE_OFFSET_LIMIT = 0.25
#: Pupil disc: this far behind the iris plane (mm) and this much wider than the pupil (mm radius).
PUPIL_DISC_DEPTH_MM = 0.1
PUPIL_DISC_OVERLAP_MM = 0.5


@dataclass(frozen=True)
class EyeAnatomy:
    """One eye's dimensions (mm unless stated; frame and profile: module docstring).

    sclera_diameter_mm : 24.0, the eyeball's diameter (Bekerman et al. 2014: axial 23.5-24 mm,
        transverse ~24 mm in emmetropic adults).
    cornea_radius_mm : 7.8, anterior corneal radius of curvature (Le Grand's full theoretical eye,
        Le Grand & El Hage 1980: 7.8 mm; Gullstrand's exact schematic eye: 7.7 mm).
    cornea_ior : 1.376, corneal refractive index (Gullstrand's schematic eye; also Le Grand, Liou &
        Brennan 1997). The closed cornea volume stands for cornea and aqueous humour (1.336).
    iris_diameter_mm : 11.7, the limbus diameter = horizontal visible iris diameter (Ruefer et al.
        2005: 11.71 +- 0.42 mm).
    pupil_diameter_mm : 4.0, within 2-8 mm (:data:`PUPIL_DIAMETER_LIMITS_MM`; set it from the
        adapting luminance with :func:`pupil_from_luminance`).
    apex_to_rotation_centre_mm : 13.5, the centre of rotation behind the corneal apex (the classical
        figure of schematic eyes and gaze models, and the issue's; measured centres of rotation vary
        between eyes and with axial length: Fry & Hill 1962, "The center of rotation of the eye",
        Am. J. Optom. 39:581-595).
    kappa_deg : 5.0, angle between the visual and the optical axis, visual axis nasal
        (:data:`KAPPA_DEG`); the gaze code applies :attr:`pipeline.model.gaze.GazeRules.kappa_deg`.
    limbus_width_mm : 1.0, width of the limbal blend onto the sclera (the corneoscleral limbus is a
        transition zone about 1-2 mm wide; Van Buskirk 1989, "The anatomy of the limbus", Eye 3:101-108).
    chamber_back_mm : 0.5, depth of the closed cornea volume behind the iris plane (module
        docstring: it closes the dielectric behind the iris; apex to back face 3.14 mm, less than
        the ~3.6 mm from the corneal apex to the anterior lens surface in Le Grand's eye).
    iris_cone_mm : 0.0, how far the pupillary margin sits in front of the limbus plane (0: a flat
        iris; > 0: a shallow cone, as the iris resting on the lens bulges forward).
    """

    sclera_diameter_mm: float = 24.0
    cornea_radius_mm: float = 7.8
    cornea_ior: float = 1.376
    iris_diameter_mm: float = 11.7
    pupil_diameter_mm: float = 4.0
    apex_to_rotation_centre_mm: float = 13.5
    kappa_deg: float = KAPPA_DEG
    limbus_width_mm: float = 1.0
    chamber_back_mm: float = 0.5
    iris_cone_mm: float = 0.0

    def __post_init__(self):
        finite_fields(self, EyeError, "eye anatomy")
        positive = ("sclera_diameter_mm", "cornea_radius_mm", "iris_diameter_mm", "apex_to_rotation_centre_mm",
                    "limbus_width_mm", "chamber_back_mm")
        for name in positive:
            if getattr(self, name) <= 0:
                raise EyeError(f"eye anatomy {name} = {getattr(self, name):g} must be > 0")
        lo, hi = PUPIL_DIAMETER_LIMITS_MM
        if not lo <= self.pupil_diameter_mm <= hi:
            raise EyeError(f"pupil diameter {self.pupil_diameter_mm:g} mm is outside {lo:g}-{hi:g} mm")
        if self.pupil_diameter_mm >= self.iris_diameter_mm - 1.0:
            raise EyeError(f"pupil diameter {self.pupil_diameter_mm:g} mm leaves less than 0.5 mm of iris "
                           f"(iris diameter {self.iris_diameter_mm:g} mm)")
        if self.cornea_ior <= 1.0:
            raise EyeError(f"cornea_ior {self.cornea_ior:g} must be > 1")
        if not 0 <= self.kappa_deg <= 15:
            raise EyeError(f"kappa {self.kappa_deg:g} deg is outside 0-15 deg")
        if self.iris_radius >= self.cornea_radius_mm:
            raise EyeError(f"iris radius {self.iris_radius:g} mm must be smaller than the cornea radius "
                           f"{self.cornea_radius_mm:g} mm (the cornea is a cap over the iris)")
        if self.iris_radius >= self.sclera_radius:
            raise EyeError(f"iris radius {self.iris_radius:g} mm must be smaller than the sclera radius "
                           f"{self.sclera_radius:g} mm")
        if not 0 <= self.iris_cone_mm < self.corneal_sag:
            raise EyeError(f"iris_cone_mm {self.iris_cone_mm:g} must be >= 0 and below the corneal sag "
                           f"{self.corneal_sag:.3f} mm")
        back = self.limbus_z - self.chamber_back_mm - self.sclera_centre_z
        if self.sclera_radius ** 2 - back ** 2 <= self.iris_radius ** 2 or back <= -self.sclera_radius:
            raise EyeError(f"chamber_back_mm {self.chamber_back_mm:g} puts the cornea's back face outside the "
                           "sclera")
        if abs(self.sclera_centre_z) > ROTATION_CENTRE_OFFSET_LIMIT * self.sclera_radius:
            raise EyeError(f"apex_to_rotation_centre_mm {self.apex_to_rotation_centre_mm:g} puts the rotation centre "
                           f"{-self.sclera_centre_z:+.2f} mm from the eyeball's centre (limit "
                           f"{ROTATION_CENTRE_OFFSET_LIMIT * self.sclera_radius:.1f} mm)")

    # ---- derived profile (eye-local frame, mm; module docstring)
    @property
    def sclera_radius(self) -> float:
        return self.sclera_diameter_mm / 2

    @property
    def iris_radius(self) -> float:
        """Limbus radius = iris radius, mm."""
        return self.iris_diameter_mm / 2

    @property
    def pupil_radius(self) -> float:
        return self.pupil_diameter_mm / 2

    @property
    def cornea_centre_z(self) -> float:
        """z of the corneal sphere's centre: apex - cornea radius."""
        return self.apex_to_rotation_centre_mm - self.cornea_radius_mm

    @property
    def corneal_sag(self) -> float:
        """Sagittal height of the corneal cap over the limbus plane, mm."""
        return self.cornea_radius_mm - math.sqrt(self.cornea_radius_mm ** 2 - self.iris_radius ** 2)

    @property
    def limbus_z(self) -> float:
        """z of the limbus plane (= the iris plane)."""
        return self.apex_to_rotation_centre_mm - self.corneal_sag

    @property
    def sclera_centre_z(self) -> float:
        """z of the sclera sphere's centre (it passes through the limbus circle)."""
        return self.limbus_z - math.sqrt(self.sclera_radius ** 2 - self.iris_radius ** 2)

    @property
    def axial_length(self) -> float:
        """Corneal apex to the back of the sclera, mm."""
        return self.apex_to_rotation_centre_mm - (self.sclera_centre_z - self.sclera_radius)

    def scaled(self, factor: float) -> EyeAnatomy:
        """The anatomy with every length scaled by ``factor`` (sclera, cornea radius, iris, apex
        distance, limbus width, chamber depth, iris cone; not the pupil, which light sets, nor the
        index or kappa), the factor first clamped so that the sclera diameter stays within
        :data:`SCLERA_DIAMETER_LIMITS_MM` and the iris diameter within
        :data:`IRIS_DIAMETER_LIMITS_MM` (a warning names the limit when it clamps)."""
        if isinstance(factor, bool) or not isinstance(factor, (int, float)) or not math.isfinite(factor) or factor <= 0:
            raise EyeError(f"eye scale factor {factor!r} must be a finite number > 0")
        bounds = [(SCLERA_DIAMETER_LIMITS_MM, self.sclera_diameter_mm, "sclera diameter"),
                  (IRIS_DIAMETER_LIMITS_MM, self.iris_diameter_mm, "iris diameter")]
        f = float(factor)
        for (lo, hi), size, what in bounds:
            limit = lo if f * size < lo - 1e-12 else hi if f * size > hi + 1e-12 else None
            if limit is not None:
                warnings.warn(f"eye scale {f:.4g} would make the {what} {f * size:.2f} mm, "
                              f"{'below' if limit == lo else 'above'} the anthropometric limit {limit:g} mm; "
                              f"clamped to {limit / size:.4g}", EyeWarning, stacklevel=2)
                f = limit / size
        for (lo, hi), size, what in bounds:
            if not lo - 1e-9 <= f * size <= hi + 1e-9:
                raise EyeError(f"no eye scale keeps both the sclera and the iris within their anthropometric "
                               f"limits for this anatomy ({what} {f * size:.2f} mm)")
        lengths = ("sclera_diameter_mm", "cornea_radius_mm", "iris_diameter_mm", "apex_to_rotation_centre_mm",
                   "limbus_width_mm", "chamber_back_mm", "iris_cone_mm")
        return replace(self, **{name: getattr(self, name) * f for name in lengths})


@dataclass(frozen=True)
class EntrancePupil:
    """The pupil as seen from outside through the cornea (eye-local frame, mm): its centre on the
    optical axis at ``z``, its ``diameter``, and ``magnification`` = apparent / real diameter."""

    z: float
    diameter: float
    magnification: float


def entrance_pupil(anatomy: EyeAnatomy | None = None) -> EntrancePupil:
    """The image of the pupil formed by the cornea (paraxial, one refracting surface).

    The model's cornea and aqueous are one medium of index ``n = cornea_ior`` behind the front
    surface of radius ``R = cornea_radius_mm`` (module docstring), so the pupil (the iris's inner
    edge, ``d = apex - z_pupil`` behind the apex) is imaged by that surface alone. Light leaving the
    eye (toward +Z), with the surface's centre of curvature on the incoming side:
    ``n / d + 1 / s' = (n - 1) / R``; ``s' < 0`` is a virtual image ``|s'|`` behind the apex, of
    lateral magnification ``m = n |s'| / d``. Default eye: d = 2.641 mm -> 2.115 mm behind the apex
    (z = 11.385 mm), m = 1.102 (the real eye's entrance pupil: ~3.05 mm behind the apex, ~1.13x,
    Atchison & Smith 2000). This is what a camera on (or near) the optical axis sees as the pupil:
    the analytic pupil centre to compare with a render is this point, not the real pupil's."""
    a = EyeAnatomy() if anatomy is None else anatomy
    n, r = a.cornea_ior, a.cornea_radius_mm
    d = a.apex_to_rotation_centre_mm - (a.limbus_z + a.iris_cone_mm)
    image = 1.0 / ((n - 1.0) / r - n / d)  # < 0: virtual, behind the apex
    m = n * -image / d
    return EntrancePupil(a.apex_to_rotation_centre_mm + image, m * a.pupil_diameter_mm, m)


# ============================================================================ meshes

@dataclass(frozen=True, eq=False)
class EyeMesh:
    """A triangle mesh in the eye-local frame (module docstring).

    vertices : (n, 3) float32, mm; faces : (m, 3) int64, counter-clockwise seen from outside;
    uv : (n, 2) float32 or None; normals : (n, 3) float32 unit, smooth;
    limbus : (n,) float32 limbus blend weight (sclera only: 0 at the limbus, 1 from one limbus
    width onward) or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None
    normals: np.ndarray
    limbus: np.ndarray | None = None


def _ring(n: int) -> tuple[np.ndarray, np.ndarray]:
    """cos, sin of the n azimuths 2 pi j / n (one expression for every limbus ring)."""
    phi = 2.0 * np.pi * np.arange(n) / n
    return np.cos(phi), np.sin(phi)


def _limbus_ring(anatomy: EyeAnatomy, n: int) -> np.ndarray:
    """(n, 3) float64 points of the limbus circle, shared by sclera, cornea and iris."""
    c, s = _ring(n)
    return np.column_stack([anatomy.iris_radius * c, anatomy.iris_radius * s, np.full(n, anatomy.limbus_z)])


def _band_faces(rows: int, cols: int, start: int = 0, closed: bool = True) -> np.ndarray:
    """Triangles joining ``rows`` rings of ``cols`` vertices each (row-major from ``start``); ring k+1
    lies "after" ring k so that (k, j) -> (k, j+1) -> (k+1, j) is counter-clockwise from outside
    when the azimuth runs counter-clockwise about +Z and rows run from front to back."""
    k, j = np.meshgrid(np.arange(rows - 1), np.arange(cols if closed else cols - 1), indexing="ij")
    k, j = k.ravel(), j.ravel()
    jn = (j + 1) % cols if closed else j + 1
    a, b = start + k * cols + j, start + k * cols + jn
    c, d = start + (k + 1) * cols + j, start + (k + 1) * cols + jn
    return np.concatenate([np.column_stack([a, c, b]), np.column_stack([b, c, d])]).astype(np.int64)


def _fan_faces(centre: int, ring_start: int, n: int, outward_ccw: bool) -> np.ndarray:
    """Triangles from a centre vertex to a closed ring of n vertices."""
    j = np.arange(n)
    a, b = ring_start + j, ring_start + (j + 1) % n
    c = np.full(n, centre)
    return (np.column_stack([c, a, b]) if outward_ccw else np.column_stack([c, b, a])).astype(np.int64)


def _mesh(vertices, faces, uv, normals, limbus=None) -> EyeMesh:
    n = np.asarray(normals, np.float64)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    return EyeMesh(np.asarray(vertices, np.float32), np.asarray(faces, np.int64),
                   None if uv is None else np.asarray(uv, np.float32), n.astype(np.float32),
                   None if limbus is None else np.asarray(limbus, np.float32))


def _sclera(a: EyeAnatomy, segments: int) -> EyeMesh:
    rs, zs = a.sclera_radius, a.sclera_centre_z
    theta_l = math.atan2(a.iris_radius, a.limbus_z - zs)
    band = a.limbus_width_mm / rs  # the limbus blend, in polar angle
    rings = max(segments // 2, 4)
    theta = np.concatenate([theta_l + band * np.array([0.0, 0.25, 0.5, 0.75]),
                            np.linspace(min(theta_l + band, np.pi - 1e-3), np.pi, rings + 1)])
    cols = segments + 1  # the u = 1 seam column repeats column 0
    c, s = _ring(segments)
    c, s = np.append(c, c[0]), np.append(s, s[0])
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    normals = np.stack([st * c, st * s, np.broadcast_to(ct, (len(theta), cols))], axis=-1).reshape(-1, 3)
    normals[-cols:] = (0.0, 0.0, -1.0)  # the back pole
    vertices = normals * rs + (0.0, 0.0, zs)
    rim = _limbus_ring(a, segments)
    vertices[:cols] = np.vstack([rim, rim[:1]])
    vertices[-cols:] = (0.0, 0.0, zs - rs)
    u = np.append(np.arange(segments) / segments, 1.0)
    uv = np.column_stack([np.tile(u, len(theta)), np.repeat(1.0 - theta / np.pi, cols)])
    faces = _band_faces(len(theta), cols, closed=False)
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    # drop the degenerate triangles at the back pole (two corners on the pole row)
    pole = len(theta) - 1
    rows_of = faces // cols
    faces = faces[(rows_of == pole).sum(axis=1) < 2]
    x = np.clip((np.repeat(theta, cols) - theta_l) / band, 0.0, 1.0)
    limbus = x * x * (3 - 2 * x)
    return _mesh(vertices, faces, uv, normals, limbus)


def _cornea(a: EyeAnatomy, segments: int) -> EyeMesh:
    rc, zc, rl, zl = a.cornea_radius_mm, a.cornea_centre_z, a.iris_radius, a.limbus_z
    alpha = math.asin(rl / rc)
    rings = max(segments // 4, 4)
    c, s = _ring(segments)
    parts_v, parts_n, parts_f = [], [], []

    # front cap: apex, then rings at polar angles alpha k / rings (k = 1 ... rings, the last the limbus)
    t = alpha * np.arange(1, rings + 1) / rings
    st, ct = np.sin(t)[:, None], np.broadcast_to(np.cos(t)[:, None], (rings, segments))
    cap_n = np.stack([st * c, st * s, ct], axis=-1).reshape(-1, 3)
    cap_v = cap_n * rc + (0.0, 0.0, zc)
    cap_v[-segments:] = _limbus_ring(a, segments)
    parts_v += [np.array([[0.0, 0.0, a.apex_to_rotation_centre_mm]]), cap_v]
    parts_n += [np.array([[0.0, 0.0, 1.0]]), cap_n]
    parts_f += [_fan_faces(0, 1, segments, True), _band_faces(rings, segments, start=1)]
    base = 1 + rings * segments

    # cylinder wall at r_L from the limbus plane back to the back face (its own normals)
    zb = zl - a.chamber_back_mm
    top = _limbus_ring(a, segments)
    bottom = top.copy()
    bottom[:, 2] = zb
    wall_n = np.column_stack([c, s, np.zeros(segments)])
    parts_v += [top, bottom]
    parts_n += [wall_n, wall_n]
    parts_f += [_band_faces(2, segments, start=base)]
    base += 2 * segments

    # back face at zb, normal -Z: rings from r_L inward, then the centre
    back_rings = max(segments // 16, 2)
    radii = rl * (1 - np.arange(back_rings) / back_rings)
    back_v = np.stack([radii[:, None] * c, radii[:, None] * s, np.full((back_rings, segments), zb)], axis=-1)
    back_v = back_v.reshape(-1, 3)
    back_v[:segments] = bottom
    parts_v += [back_v, np.array([[0.0, 0.0, zb]])]
    parts_n += [np.tile((0.0, 0.0, -1.0), (back_rings * segments + 1, 1))]
    # rows run from the rim inward, facing -Z (the iris's rows run the same way, facing +Z: reversed)
    centre = base + back_rings * segments
    parts_f += [_band_faces(back_rings, segments, start=base),
                _fan_faces(centre, centre - segments, segments, False)]
    return _mesh(np.vstack(parts_v), np.vstack(parts_f), None, np.vstack(parts_n))


def _iris_uv(a: EyeAnatomy, r: np.ndarray, c: np.ndarray, s: np.ndarray, texture_pupil: float) -> np.ndarray:
    rho = texture_pupil + (1 - texture_pupil) * (r - a.pupil_radius) / (a.iris_radius - a.pupil_radius)
    return np.stack([0.5 + 0.5 * rho[:, None] * c, 0.5 + 0.5 * rho[:, None] * s], axis=-1).reshape(-1, 2)


def _iris(a: EyeAnatomy, segments: int, texture_pupil: float) -> EyeMesh:
    rings = max(segments // 8, 3)
    r = np.linspace(a.iris_radius, a.pupil_radius, rings + 1)  # outside (limbus) first, like the sclera
    z = a.limbus_z + a.iris_cone_mm * (a.iris_radius - r) / (a.iris_radius - a.pupil_radius)
    c, s = _ring(segments)
    vertices = np.stack([r[:, None] * c, r[:, None] * s, np.broadcast_to(z[:, None], (len(r), segments))],
                        axis=-1).reshape(-1, 3)
    vertices[:segments] = _limbus_ring(a, segments)
    slope = a.iris_cone_mm / (a.iris_radius - a.pupil_radius)  # dz/d(-r): the cone faces forward and inward
    normals = np.column_stack([slope * np.tile(c, len(r)), slope * np.tile(s, len(r)), np.ones(len(r) * segments)])
    # rows run from the limbus inward: seen from +Z the band's winding is reversed w.r.t. the sclera's
    faces = _band_faces(len(r), segments)[:, ::-1]
    return _mesh(vertices, faces, _iris_uv(a, r, c, s, texture_pupil), normals)


def _pupil(a: EyeAnatomy, segments: int) -> EyeMesh:
    radius = min(a.pupil_radius + PUPIL_DISC_OVERLAP_MM, (a.pupil_radius + a.iris_radius) / 2)
    z = a.limbus_z + a.iris_cone_mm - PUPIL_DISC_DEPTH_MM
    c, s = _ring(segments)
    vertices = np.vstack([np.column_stack([radius * c, radius * s, np.full(segments, z)]), [[0.0, 0.0, z]]])
    uv = np.vstack([np.column_stack([0.5 + 0.5 * c, 0.5 + 0.5 * s]), [[0.5, 0.5]]])
    faces = _fan_faces(segments, 0, segments, True)
    return _mesh(vertices, faces, uv, np.tile((0.0, 0.0, 1.0), (segments + 1, 1)))


#: The parts :func:`eye_meshes` returns, in this order.
EYE_PARTS = ("sclera", "cornea", "iris", "pupil")


def eye_meshes(anatomy: EyeAnatomy | None = None, segments: int = 64,
               texture_pupil: float = TEXTURE_PUPIL_FRACTION) -> dict[str, EyeMesh]:
    """The eye's meshes in the eye-local frame (module docstring): ``{'sclera', 'cornea', 'iris',
    'pupil'}`` -> :class:`EyeMesh`.

    segments : vertices around each ring (>= 8); rings across follow from it (sclera segments / 2
        plus four in the limbus band, cornea cap segments / 4, iris segments / 8).
    texture_pupil : the pupil radius of the iris texture in iris radii (the iris uv, module docstring).

    sclera: the sphere minus the corneal opening, open at the limbus, uv and ``limbus`` weights;
    cornea: closed (front cap, cylinder, back face), no uv; iris: an annulus (flat, or a cone when
    ``iris_cone_mm`` > 0) from the pupil to the limbus, facing +Z, uv for the iris texture; pupil: a
    disc facing +Z just behind the iris, uv over the disc.
    """
    anatomy = EyeAnatomy() if anatomy is None else anatomy
    if isinstance(segments, bool) or not isinstance(segments, int) or segments < 8:
        raise EyeError(f"eye mesh segments {segments!r} must be an integer >= 8")
    if not 0.0 < texture_pupil < 1.0:
        raise EyeError(f"texture_pupil {texture_pupil!r} must be between 0 and 1 (iris radii)")
    return {"sclera": _sclera(anatomy, segments), "cornea": _cornea(anatomy, segments),
            "iris": _iris(anatomy, segments, texture_pupil), "pupil": _pupil(anatomy, segments)}


# ============================================================================ iris textures

#: Named iris colours: the stroma's linear Rec.709 RGB (chosen by eye against iris photographs;
#: not measured) and a second colour for the zone around the collarette (hazel irises are
#: brown there and green outside).
IRIS_COLOURS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "brown": ((0.085, 0.036, 0.013), (0.15, 0.075, 0.028)),
    "dark": ((0.045, 0.020, 0.010), (0.08, 0.035, 0.015)),
    "blue": ((0.16, 0.25, 0.36), (0.30, 0.32, 0.30)),
    "grey": ((0.22, 0.24, 0.25), (0.30, 0.29, 0.26)),
    "green": ((0.10, 0.16, 0.06), (0.22, 0.17, 0.05)),
    "hazel": ((0.12, 0.13, 0.04), (0.24, 0.11, 0.03)),
}


def _iris_colours(colour) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(colour, str):
        try:
            base, collar = IRIS_COLOURS[colour.strip().lower()]
        except KeyError:
            raise EyeError(f"unknown iris colour {colour!r} (known: {', '.join(IRIS_COLOURS)}, "
                           "or linear r,g,b)") from None
        return np.array(base), np.array(collar)
    try:
        rgb = np.asarray(colour, np.float64)
    except (TypeError, ValueError):
        rgb = None
    if rgb is None or rgb.shape != (3,) or not np.isfinite(rgb).all() or (rgb < 0).any() or (rgb > 1).any():
        raise EyeError(f"iris colour {colour!r} is not a name ({', '.join(IRIS_COLOURS)}) or linear r,g,b in 0-1")
    return rgb, np.clip(rgb * 1.5 + 0.02, 0, 1)


def _periodic_noise(rng: np.random.Generator, samples: int, lo: int, hi: int, slope: float = 0.5) -> np.ndarray:
    """(samples,) float64 periodic noise over one turn, zero mean, unit peak: random phases on the
    harmonics lo ... hi with amplitudes f^-slope (an inverse FFT)."""
    spectrum = np.zeros(samples // 2 + 1, complex)
    f = np.arange(lo, min(hi, samples // 2) + 1)
    spectrum[f] = f ** -slope * np.exp(2j * np.pi * rng.uniform(size=len(f))) * rng.uniform(0.5, 1.0, len(f))
    out = np.fft.irfft(spectrum, samples)
    return out / np.abs(out).max()


def _lookup(table: np.ndarray, turns: np.ndarray) -> np.ndarray:
    """Periodic linear interpolation of ``table`` (one turn) at ``turns`` (any real, 1 = a turn)."""
    n = len(table)
    x = np.mod(turns, 1.0) * n
    i = np.floor(x).astype(np.int64)
    f = x - i
    return table[i % n] * (1 - f) + table[(i + 1) % n] * f


def procedural_iris(size: int = 512, colour="brown", seed: int = 0,
                    pupil_fraction: float = TEXTURE_PUPIL_FRACTION,
                    limbal_ring: float = LIMBAL_RING_FRACTION) -> np.ndarray:
    """A procedural iris texture (layout: module docstring): ``(size, size, 3) float32`` linear RGB.

    colour : a name of :data:`IRIS_COLOURS` or a linear ``(r, g, b)`` in 0-1 (the stroma colour).
    seed : the only source of randomness (same arguments -> the same bytes).
    pupil_fraction : the pupil radius in iris radii (black inside, a dark pupillary ruff at its rim).
    limbal_ring : width of the darkened outer ring, in iris radii (the limbus blend).

    Structure, with ``t`` running from 0 at the pupil to 1 at the limbus: the dark pupillary ruff;
    the pupillary zone inside the **collarette**, a zigzag ridge at t ~ 0.3 (its radius wanders with
    the azimuth), in the second colour; the ciliary zone outside it. **Radial fibres** (trabeculae):
    eight layers of periodic angular noise (harmonics 20-400 of the azimuth, f^-0.5 spectrum) each
    strongest in its own band of t (overlapping, so fibres fade in and out along the radius) and
    each bent by a slow azimuthal wobble, so the streaks are long, radial and slightly curved.
    Fuchs **crypts** (dark radially elongated spots) around the collarette, faint concentric
    contraction furrows in the outer ciliary zone, and the **limbal ring** darkening to the edge.
    Outside the disc the image repeats the limbal colour (no dark fringe under bilinear filtering).
    """
    if isinstance(size, bool) or not isinstance(size, int) or not 16 <= size <= 8192:
        raise EyeError(f"iris texture size {size!r} must be an integer in 16-8192")
    if not 0.05 <= pupil_fraction <= 0.8:
        raise EyeError(f"iris pupil_fraction {pupil_fraction!r} must be in 0.05-0.8")
    if not 0.0 <= limbal_ring <= 0.5:
        raise EyeError(f"iris limbal_ring {limbal_ring!r} must be in 0-0.5")
    base, collar = _iris_colours(colour)
    rng = np.random.default_rng(seed)
    centres = (np.arange(size) + 0.5) / size * 2 - 1
    x, y = np.meshgrid(centres, -centres)  # row 0 at the top (+Y)
    rho = np.hypot(x, y)
    turns = np.arctan2(y, x) / (2 * np.pi)
    p = pupil_fraction
    t = np.clip((rho - p) / (1 - p), 0.0, 1.0)  # 0 at the pupil, 1 at the limbus
    table = 2048

    # radial fibres: layers of angular noise, each in its own radial band, each slightly bent
    layers = 8
    fibres = np.zeros_like(rho)
    total = np.zeros_like(rho)
    for k in range(layers):
        noise = _periodic_noise(rng, table, 20, 400)
        wobble = rng.uniform(0.002, 0.008) * np.sin(2 * np.pi * (rng.uniform(0.5, 2.0) * t + rng.uniform()))
        weight = np.exp(-((t - k / (layers - 1)) * (layers - 1) / 1.2) ** 2)
        fibres += weight * _lookup(noise, turns + wobble)
        total += weight
    fibres /= total
    # collarette: a zigzag ridge
    collarette_t = 0.3 + 0.05 * _lookup(_periodic_noise(rng, table, 6, 24, slope=1.0), turns)
    ridge = np.exp(-((t - collarette_t) / 0.045) ** 2)
    inner = np.clip((collarette_t - t) / 0.03 + 0.5, 0.0, 1.0)  # 1 in the pupillary zone, soft edge
    shade = 1.0 + 0.45 * fibres
    shade *= 1.0 + 0.12 * inner + 0.25 * ridge
    furrows = np.clip((t - 0.55) / 0.1, 0, 1) * (0.5 + 0.5 * _lookup(_periodic_noise(rng, table, 3, 12), turns))
    shade *= 1.0 - 0.1 * furrows * np.cos(2 * np.pi * 7 * t) ** 8
    # Fuchs crypts around the collarette
    for _ in range(int(rng.integers(8, 16))):
        cp, ct = rng.uniform(), rng.uniform(0.25, 0.6)
        dphi = np.mod(turns - cp + 0.5, 1.0) - 0.5
        blob = np.exp(-((t - ct) / rng.uniform(0.04, 0.08)) ** 2 - (dphi / rng.uniform(0.006, 0.015)) ** 2)
        shade *= 1.0 - 0.6 * blob
    mix = np.clip(0.85 * inner + 0.6 * ridge, 0.0, 1.0)[..., None]
    if not (isinstance(colour, str) and colour.strip().lower() == "hazel"):
        mix = mix * 0.5  # hazel: the pupillary zone fully in the second colour
    image = (base * (1 - mix) + collar * mix) * np.clip(shade, 0.05, None)[..., None]
    # limbal ring (0 inside it, 1 at the limbus), a dark grey-brown
    if limbal_ring > 0:
        ring = np.clip((rho - (1 - limbal_ring)) / limbal_ring, 0.0, 1.0)
        ring = (ring * ring * (3 - 2 * ring))[..., None]
        image = image * (1 - 0.8 * ring) + (base * 0.3 + 0.008) * 0.8 * ring
    # pupillary ruff and pupil
    image *= (1 - 0.6 * np.exp(-((rho - p) / 0.02) ** 2))[..., None]
    pupil = np.clip((p - rho) / 0.01 + 0.5, 0.0, 1.0)[..., None]
    image = image * (1 - pupil) + 0.004 * pupil
    outside = rho > 1
    if outside.any():
        image[outside] = np.clip(image[(rho > 0.97) & (rho <= 1)].mean(axis=0), 0, 1)
    return np.clip(image, 0.0, 1.0).astype(np.float32)


#: The iris in FACSHuman's eyeball textures (``facshuman/eyes/diffuse_*.png``, 1024 x 1024 RGBA
#: atlases): crop ``(cx, cy, r)`` pixels for :func:`load_iris_image`, measured on the five images
#: (the pupil, luminance < 0.012, centred within 1-4 px of (725, 295); the luminance crosses 0.3,
#: from iris to sclera, 108-112 px out); their pupil is 0.33-0.37 iris radii, close to
#: :data:`TEXTURE_PUPIL_FRACTION`. Their limbus carries a painted shadow.
FACSHUMAN_IRIS_CROP = (725.0, 295.0, 110.0)


def load_iris_image(path: str | os.PathLike, crop: tuple[float, float, float] | None = None) -> np.ndarray:
    """An iris image file as ``(s, s, 3) float32`` linear RGB (sRGB decoded, IEC 61966-2-1).

    The image must be RGB (RGBA accepted: the alpha is dropped; palette images are expanded) and,
    after ``crop``, square; the iris layout of the module docstring is assumed (limbus at the edges,
    pupil at the centre). ``crop = (cx, cy, r)``, pixels (x right, y down from the top-left corner),
    first cuts the square ``[cx - r, cx + r) x [cy - r, cy + r)`` out of a larger picture (e.g. the
    iris of an eyeball texture such as FACSHuman's ``eyes/diffuse_*.png``, which are whole-eyeball
    atlases: :data:`FACSHUMAN_IRIS_CROP`). Raises :class:`IrisImageError` naming the file: missing or unreadable, not RGB (grey,
    CMYK, ...), not square, a crop outside the image.
    """
    path = Path(path)
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            image.load()
            mode = image.mode
            if mode == "P":
                image = image.convert("RGBA" if "transparency" in image.info else "RGB")
                mode = image.mode
            if mode not in ("RGB", "RGBA"):
                raise IrisImageError(f"iris image is {mode}, not RGB (give an RGB or RGBA image)", path)
            pixels = np.asarray(image)[..., :3]
    except FileNotFoundError:
        raise IrisImageError("iris image not found", path) from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise IrisImageError(f"cannot read the iris image ({exc})", path) from None
    if crop is not None:
        try:
            cx, cy, r = (float(v) for v in crop)
        except (TypeError, ValueError):
            raise IrisImageError(f"iris crop {crop!r} is not (cx, cy, r) in pixels", path) from None
        x0, y0, x1, y1 = (int(round(v)) for v in (cx - r, cy - r, cx + r, cy + r))
        h, w = pixels.shape[:2]
        if r <= 0 or x0 < 0 or y0 < 0 or x1 > w or y1 > h:
            raise IrisImageError(f"iris crop centre ({cx:g}, {cy:g}) radius {r:g} px reaches outside the "
                                 f"{w} x {h} image", path)
        pixels = pixels[y0:y1, x0:x1]
    h, w = pixels.shape[:2]
    if h != w:
        raise IrisImageError(f"iris image is {w} x {h} pixels, not square (crop it to the iris)", path)
    return srgb_to_linear(pixels.astype(np.float64) / 255.0).astype(np.float32)


# ============================================================================ pupil size

#: Watson & Yellott (2012) reference age (years) of the age term, and the age range it was fitted on.
PUPIL_REFERENCE_AGE = 28.58
PUPIL_AGE_RANGE = (20.0, 83.0)


def pupil_from_luminance(cd_m2, field_deg: float = 60.0, age: float = PUPIL_REFERENCE_AGE, eyes: int = 2):
    """Light-adapted pupil diameter (mm) from the unified formula of Watson & Yellott (2012), "A
    unified formula for light-adapted pupil size", J. Vis. 12(10):12.

    cd_m2 : adapting luminance L, cd/m^2 (scalar or array, >= 0); field_deg : the diameter of the
    (circular) adapting field, degrees of visual angle; age : the observer's age y in years
    (20-83, the range of the data the age term was fitted to); eyes : 1 or 2 adapted eyes.

    The formula:

    * field area ``a = pi (field_deg / 2)^2`` deg^2; monocular attenuation ``M(e)``: M(1) = 0.1,
      M(2) = 1; effective corneal flux density ``F = L a M(e)`` (cd m^-2 deg^2);
    * Stanley & Davies (1995): ``D_SD = 7.75 - 5.75 (F/846)^0.41 / ((F/846)^0.41 + 2)``;
    * age: ``D = D_SD + (y - y0)(0.02132 - 0.009562 D_SD)`` with ``y0 = 28.58``.

    Returns the formula's value, not clipped (about 2-8 mm; very bright light at ages below y0
    goes slightly under 2 mm): clip to :data:`PUPIL_DIAMETER_LIMITS_MM` before building an
    :class:`EyeAnatomy`. Same shape as ``cd_m2`` (a float for a scalar).
    """
    lum = np.asarray(cd_m2, np.float64)
    if not np.isfinite(lum).all() or (lum < 0).any():
        raise EyeError(f"luminance {cd_m2!r} cd/m^2 must be finite and >= 0")
    if not (isinstance(field_deg, (int, float)) and 0 < field_deg <= 180):
        raise EyeError(f"adapting field diameter {field_deg!r} deg must be in (0, 180]")
    lo, hi = PUPIL_AGE_RANGE
    if not (isinstance(age, (int, float)) and lo <= age <= hi):
        raise EyeError(f"observer age {age!r} is outside {lo:g}-{hi:g} years, the range of Watson & Yellott's age term")
    if eyes not in (1, 2):
        raise EyeError(f"adapted eyes {eyes!r} must be 1 or 2")
    area = math.pi * (field_deg / 2) ** 2
    flux = lum * area * (0.1 if eyes == 1 else 1.0)
    x = (flux / 846.0) ** 0.41
    d_sd = 7.75 - 5.75 * x / (x + 2.0)
    d = d_sd + (age - PUPIL_REFERENCE_AGE) * (0.02132 - 0.009562 * d_sd)
    return float(d) if d.ndim == 0 else d
