"""Photoreal skin for Mitsuba 3: subsurface scattering with a rough dielectric boundary and a
homogeneous interior medium under ``volpath`` (Mitsuba 3 has no subsurface BSDF).

Measured data: Jensen, Marschner, Levoy & Hanrahan (2001), "A Practical Model for Subsurface
Light Transport", SIGGRAPH, Table 1 (fitted to measured skin): reduced scattering and absorption
coefficients in mm^-1 (R, G, B):

    skin1: sigma_s' = (0.74, 0.88, 1.01), sigma_a = (0.032, 0.17, 0.48)
    skin2: sigma_s' = (1.09, 1.59, 1.79), sigma_a = (0.013, 0.070, 0.145)

with relative index eta = 1.3 (we use 1.4, the epidermis' index, Tuchin 2015, for the boundary
unless the material's ``ior`` differs from UsdPreviewSurface's fallback 1.5). The medium uses the
reduced coefficients with an isotropic phase function (similarity theory: sigma_s' = sigma_s
(1 - g)), which gives the same diffusion-regime transport as g ~ 0.8 with fewer, longer steps.
Units: the coefficients are per mm; Mitsuba's ``scale`` is set to mm per stage unit, so a stage
in mm (metersPerUnit 0.001) uses them as they are.

One extinction for all channels: Mitsuba's volpath samples free-flight distances in one colour
channel and weights the others by the ratio of their transmittances, which with an RGB
``sigma_t`` (skin1: 0.77 vs 1.49 mm^-1) grows exponentially along the long random walks and
shows as coloured fireflies. So ``sigma_t`` is grey -- the mean of the measured ``sigma_s' +
sigma_a`` over R, G, B (skin1: 1.10 mm^-1, a mean free path of 0.9 mm) -- and the colour lies in
the albedo alone. The diffuse reflectance ``R_d`` depends on the albedo only, so the measured
colour is kept; the diffusion lengths ``1 / sqrt(3 sigma_a sigma_t)`` come out within a factor
of 1.5 of the measured ones (skin1: R 2.6 vs 3.7 mm, G 1.3 vs 1.4, B 0.9 vs 0.7).

Texture modulation (the albedo map): the measured data fix the **mean free path** (above);
the single-scattering albedo ``alpha'`` per channel is
then chosen so that the medium's total diffuse reflectance ``R_d(alpha')`` (Jensen 2001, the
dipole's eq. for a semi-infinite slab: ``R_d = alpha'/2 (1 + exp(-4/3 A sqrt(3 (1 - alpha'))))
exp(-sqrt(3 (1 - alpha')))``, ``A = (1 + F_dr) / (1 - F_dr)``, ``F_dr`` the diffuse Fresnel
reflectance of the index) equals the texture's bright end (the 99th percentile per channel);
the boundary's ``specular_transmittance`` is then the texture ``t = sqrt(albedo / R_d)`` (<= 1; light
crosses the boundary twice), so every texel's diffuse reflectance is its albedo -- a thin
absorbing pigment layer (the epidermis' melanin) over a scattering dermis. This is an
approximation (the filter acts at the entry and the exit point, which differ by the mean free
path, ~1 mm in red), good enough to keep the texture's detail while the light bleeds through
the skin as measured. Without a texture the measured albedo is used as it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: volpath depth for skin (scattering events per path; Russian roulette from depth 16).
PHOTOREAL_MAX_DEPTH = 128
#: Boundary roughness (Beckmann alpha) of skin: Weyrich et al. 2006 measured Torrance-Sparrow m
#: of 0.3-0.45 over the face.
SKIN_ROUGHNESS_ALPHA = 0.35
#: Boundary index of refraction of skin (epidermis, Tuchin 2015: ~1.4).
SKIN_IOR = 1.4
#: The texture percentile the medium's diffuse reflectance is matched to.
TEXTURE_PERCENTILE = 99.0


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


def diffuse_fresnel(eta: float) -> float:
    """F_dr, the diffuse Fresnel reflectance (Egan & Hilgeman's fit, as in Jensen et al. 2001)."""
    return -1.440 / eta ** 2 + 0.710 / eta + 0.668 + 0.0636 * eta


def diffuse_reflectance(alpha_prime, eta: float) -> np.ndarray:
    """R_d of a semi-infinite medium of reduced albedo ``alpha_prime`` (dipole, module docstring)."""
    a = np.asarray(alpha_prime, np.float64)
    f = diffuse_fresnel(eta)
    big_a = (1 + f) / (1 - f)
    s = np.sqrt(3.0 * (1.0 - a))
    return a / 2.0 * (1.0 + np.exp(-4.0 / 3.0 * big_a * s)) * np.exp(-s)


def albedo_for_reflectance(rd, eta: float) -> np.ndarray:
    """The reduced albedo alpha' in [0, 1) whose R_d is ``rd`` (bisection; R_d rises with alpha')."""
    target = np.clip(np.asarray(rd, np.float64), 1e-6, 0.999)
    lo, hi = np.zeros_like(target), np.ones_like(target)
    for _ in range(60):
        mid = (lo + hi) / 2
        high = diffuse_reflectance(mid, eta) > target
        hi, lo = np.where(high, mid, hi), np.where(high, lo, mid)
    return (lo + hi) / 2


def skin_parameters(texture: np.ndarray | None, medium: str = "jensen_skin1", eta: float = SKIN_IOR):
    """(sigma_t (3,) mm^-1 (grey), alpha' (3,), transmittance (h, w, 3) float32 or None) for a
    texture (module docstring)."""
    m = SKIN_MEDIA[medium]
    sigma_t = np.full(3, float(m.sigma_t.mean()))
    if texture is None or texture.size <= 3:
        return sigma_t, m.albedo, None
    tex = np.asarray(texture, np.float64)
    bright = np.percentile(tex.reshape(-1, 3), TEXTURE_PERCENTILE, axis=0)
    alpha = albedo_for_reflectance(bright, eta)
    rd = diffuse_reflectance(alpha, eta)
    transmittance = np.sqrt(np.clip(tex / rd, 0.0, 1.0)).astype(np.float32)
    return sigma_t, alpha, transmittance


def photoreal_skin(mi, texture: np.ndarray | None, spec, medium: str, mm_per_unit: float):
    """(bsdf, medium) Mitsuba objects for photoreal skin (module docstring); ``spec`` is the
    bridge's MaterialSpec (its ior is used when it is not UsdPreviewSurface's fallback 1.5)."""
    eta = SKIN_IOR if math.isclose(spec.ior, 1.5) else float(spec.ior)
    sigma_t, alpha, transmittance = skin_parameters(texture if texture is not None and texture.size > 3 else None,
                                                    medium, eta)
    bsdf = {"type": "roughdielectric", "distribution": "beckmann", "alpha": SKIN_ROUGHNESS_ALPHA,
            "int_ior": eta, "ext_ior": 1.0}
    if transmittance is not None:
        bsdf["specular_transmittance"] = {"type": "bitmap", "bitmap": mi.Bitmap(transmittance), "raw": True,
                                          "filter_type": "bilinear", "wrap_mode": "clamp"}
    peak = float(sigma_t.max())    # Mitsuba's RGB inputs are reflectance-bounded: pass sigma_t / peak, scale by peak
    volume = {"type": "homogeneous", "sigma_t": {"type": "rgb", "value": (sigma_t / peak).tolist()},
              "albedo": {"type": "rgb", "value": alpha.tolist()}, "scale": peak * float(mm_per_unit),
              "phase": {"type": "isotropic"}}
    return mi.load_dict(bsdf), mi.load_dict(volume)
