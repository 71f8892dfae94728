"""Photoreal skin for Mitsuba 3: subsurface scattering with a skin boundary and a homogeneous
interior medium under ``volpath`` (Mitsuba 3 has no subsurface BSDF).

Measured data: Jensen, Marschner, Levoy & Hanrahan (2001), "A Practical Model for Subsurface
Light Transport", SIGGRAPH, Table 1 (fitted to measured skin): reduced scattering and absorption
coefficients in mm^-1 (R, G, B):

    skin1: sigma_s' = (0.74, 0.88, 1.01), sigma_a = (0.032, 0.17, 0.48)
    skin2: sigma_s' = (1.09, 1.59, 1.79), sigma_a = (0.013, 0.070, 0.145)

The boundary index is 1.4 (epidermis, Tuchin 2015; Jensen used 1.3). The medium uses the
reduced coefficients with an isotropic phase function (similarity theory: sigma_s' = sigma_s
(1 - g)), the same diffusion-regime transport as g ~ 0.8 with fewer, longer steps. Units: the
coefficients are per mm; Mitsuba's ``scale`` is set to mm per stage unit, so a stage in mm
(metersPerUnit 0.001) uses them as they are.

One extinction for all channels: Mitsuba's volpath samples free-flight distances in one colour
channel and weights the others by the ratio of their transmittances, which with an RGB
``sigma_t`` (skin1: 0.77 vs 1.49 mm^-1) grows exponentially along the long random walks and
shows as coloured fireflies. So ``sigma_t`` is grey -- the mean of the measured ``sigma_s' +
sigma_a`` over R, G, B (skin1: 1.10 mm^-1, a mean free path of 0.9 mm) -- and the colour lies in
the albedo alone. A slab's diffuse reflectance depends on the albedo only, so the measured
colour is kept; the diffusion lengths ``1 / sqrt(3 sigma_a sigma_t)`` come out within a factor
of 1.5 of the measured ones (skin1: R 2.6 vs 3.7 mm, G 1.3 vs 1.4, B 0.9 vs 0.7).

Two boundaries (``boundary``):

* ``dielectric`` (issue 10's model): a rough dielectric (Beckmann alpha 0.35, n 1.4). Physically
  the better model, but volpath cannot sample lights from inside the medium through it (shadow
  rays stop at a non-null surface), so light reaches the walks only when an exiting path happens
  to hit an emitter: very noisy (relative RMSE over the face against a 1024 spp reference 1.4 at
  64 spp, 0.77 at 256; a 96 px face, a 400 mm RectLight key at ~700 mm and a dome fill).
* ``index_matched`` (the default of RenderOptions): a ``blendbsdf`` of a rough mirror (share
  F0 = ((n - 1)/(n + 1))**2, the dielectric's face-on reflectance, angle independent) and a null
  interface, so light sampling works from inside the medium; no refraction. Relative RMSE 0.14 at
  64 spp in the same scene (~10x lower than the dielectric), the same per-sample cost, at the
  price of the boundary's refraction and the Fresnel rise at grazing angles.

Both reproduce the texture's colour: the mean over that face is (0.577, 0.376, 0.266)
(dielectric) and (0.602, 0.395, 0.278) (index-matched) against (0.589, 0.381, 0.267) for the
preview's principled skin; a uniform slab renders to its albedo within 1.5 % (test).

Texture modulation (the albedo map): the albedo per channel ``alpha'`` is chosen so that the
medium's diffuse reflectance equals the texture's bright end (the 99th percentile per channel),
and the boundary then filters each texel by ``t = sqrt(albedo / R(alpha'))`` (<= 1; light
crosses the boundary twice) -- a thin absorbing pigment layer (the epidermis' melanin) over a
scattering dermis: ``specular_transmittance`` of the rough dielectric, or a texture-weighted
blend of null and black for the index-matched boundary. ``R(alpha')`` is not the dipole's
(Jensen 2001's formula is off by up to ~20 % here and ignores volpath's depth cap) but
:data:`SLAB_REFLECTANCE`, measured with this very integrator, depth and boundary:
scripts/calibrate_skin.py renders a 100 mm slab under a uniform dome of radiance 1, seen
face-on, for each albedo (the reflectance of the slab minus that of a black one is the medium's
share). The filter is an approximation (it acts at the entry and the exit point, ~1 mm apart),
good enough to keep the texture's detail while light bleeds through the skin. Without a texture
the measured albedo is used as it is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: volpath depth for skin (scattering events per path; Russian roulette from depth 16).
PHOTOREAL_MAX_DEPTH = 256
#: Boundary roughness (Beckmann alpha) of skin: Weyrich et al. 2006 measured Torrance-Sparrow m
#: of 0.3-0.45 over the face.
SKIN_ROUGHNESS_ALPHA = 0.35
#: Boundary index of refraction of skin (epidermis, Tuchin 2015: ~1.4).
SKIN_IOR = 1.4
#: The texture percentile the medium's diffuse reflectance is matched to.
TEXTURE_PERCENTILE = 99.0
#: Skin boundary models (module docstring): the rough dielectric of issue 10, and the
#: index-matched boundary that lets volpath sample lights from inside the medium.
BOUNDARIES = ("dielectric", "index_matched")
#: Albedos of the slab calibration and the slab's face-on reflectance for each (radiance under a
#: uniform dome of 1; scripts/calibrate_skin.py, 1024 spp, volpath max_depth 256, llvm_ad_rgb;
#: the first entry, albedo 0, is the boundary's own reflection). Sampling error ~0.003 below
#: albedo 0.99, up to ~0.014 at 0.999.
SLAB_ALBEDOS = (0.0, 0.3, 0.5, 0.7, 0.8, 0.85, 0.9, 0.93, 0.95, 0.97, 0.98, 0.99, 0.995, 0.998, 0.999)
SLAB_REFLECTANCE = {
    "dielectric": (0.0282, 0.0531, 0.081, 0.1313, 0.1776, 0.2132, 0.267, 0.3161, 0.3638, 0.4343, 0.4878, 0.5703,
                   0.6331, 0.6812, 0.7001),
    "index_matched": (0.0278, 0.0822, 0.1371, 0.2255, 0.2978, 0.3491, 0.4199, 0.4799, 0.5335, 0.6079, 0.6597,
                      0.7321, 0.7814, 0.8177, 0.8315),
}


@dataclass(frozen=True)
class SkinMedium:
    """Reduced scattering and absorption coefficients, mm^-1 (R, G, B), and their source."""

    sigma_s_prime: tuple[float, float, float]
    sigma_a: tuple[float, float, float]
    source: str

    @property
    def sigma_t(self) -> np.ndarray:
        return np.asarray(self.sigma_s_prime) + np.asarray(self.sigma_a)

    @property
    def albedo(self) -> np.ndarray:
        return np.asarray(self.sigma_s_prime) / self.sigma_t


SKIN_MEDIA = {
    "jensen_skin1": SkinMedium((0.74, 0.88, 1.01), (0.032, 0.17, 0.48), "Jensen et al. 2001, Table 1, skin1"),
    "jensen_skin2": SkinMedium((1.09, 1.59, 1.79), (0.013, 0.070, 0.145), "Jensen et al. 2001, Table 1, skin2"),
}


def slab_reflectance(alpha, boundary: str = "dielectric") -> np.ndarray:
    """The medium's share of a thick slab's face-on reflectance for albedo ``alpha`` (any shape),
    interpolated in :data:`SLAB_REFLECTANCE` (monotonic)."""
    table = np.asarray(SLAB_REFLECTANCE[boundary])
    return np.interp(np.asarray(alpha, np.float64), SLAB_ALBEDOS, table - table[0])


def albedo_for_reflectance(reflectance, boundary: str = "dielectric") -> np.ndarray:
    """The albedo alpha' whose slab reflectance share is ``reflectance`` (clipped to the table)."""
    table = np.asarray(SLAB_REFLECTANCE[boundary])
    return np.interp(np.asarray(reflectance, np.float64), table - table[0], SLAB_ALBEDOS)


def skin_parameters(texture: np.ndarray | None, medium: str = "jensen_skin1", boundary: str = "dielectric"):
    """(sigma_t (3,) mm^-1 (grey), alpha' (3,), transmittance (h, w, 3) float32 or None) for a
    texture (module docstring)."""
    m = SKIN_MEDIA[medium]
    sigma_t = np.full(3, float(m.sigma_t.mean()))
    if texture is None or texture.size <= 3:
        return sigma_t, m.albedo, None
    tex = np.asarray(texture, np.float64)
    bright = np.percentile(tex.reshape(-1, 3), TEXTURE_PERCENTILE, axis=0)
    alpha = albedo_for_reflectance(bright, boundary)
    reflectance = slab_reflectance(alpha, boundary)
    transmittance = np.sqrt(np.clip(tex / reflectance, 0.0, 1.0)).astype(np.float32)
    return sigma_t, alpha, transmittance


def _bitmap(mi, data: np.ndarray) -> dict:
    return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(data, np.float32)), "raw": True,
            "filter_type": "bilinear", "wrap_mode": "clamp"}


def photoreal_skin(mi, texture: np.ndarray | None, medium: str, mm_per_unit: float,
                   boundary: str = "dielectric"):
    """(bsdf, medium) Mitsuba objects for photoreal skin (module docstring). ``boundary``:
    'dielectric' (rough dielectric, the transmittance texture on it) or 'index_matched'."""
    if boundary not in BOUNDARIES:
        raise ValueError(f"skin boundary must be one of {', '.join(BOUNDARIES)}, got {boundary!r}")
    texture = texture if texture is not None and texture.size > 3 else None
    sigma_t, alpha, transmittance = skin_parameters(texture, medium, boundary)
    if boundary == "dielectric":
        bsdf = {"type": "roughdielectric", "distribution": "beckmann", "alpha": SKIN_ROUGHNESS_ALPHA,
                "int_ior": SKIN_IOR, "ext_ior": 1.0}
        if transmittance is not None:
            bsdf["specular_transmittance"] = _bitmap(mi, transmittance)
    else:
        pigment = {"type": "null"} if transmittance is None else {
            "type": "blendbsdf", "weight": _bitmap(mi, 1.0 - transmittance),
            "bsdf_0": {"type": "null"}, "bsdf_1": {"type": "diffuse", "reflectance": 0.0}}
        bsdf = {"type": "blendbsdf", "weight": ((SKIN_IOR - 1.0) / (SKIN_IOR + 1.0)) ** 2, "bsdf_0": pigment,
                "bsdf_1": {"type": "roughconductor", "material": "none", "distribution": "beckmann",
                           "alpha": SKIN_ROUGHNESS_ALPHA}}
    peak = float(sigma_t.max())    # Mitsuba's RGB inputs are reflectance-bounded: pass sigma_t / peak, scale by peak
    volume = {"type": "homogeneous", "sigma_t": {"type": "rgb", "value": (sigma_t / peak).tolist()},
              "albedo": {"type": "rgb", "value": alpha.tolist()}, "scale": peak * float(mm_per_unit),
              "phase": {"type": "isotropic"}}
    return mi.load_dict(bsdf), mi.load_dict(volume)
