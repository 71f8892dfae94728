"""Measure pipeline.render.skin.SLAB_REFLECTANCE: the face-on reflectance of a thick slab of skin
medium under a uniform dome of radiance 1, per albedo and boundary, with the very integrator,
depth and boundary the photoreal renders use. Prints the tuples to paste into skin.py.

    python scripts/calibrate_skin.py [--spp 1024]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def slab_reflectance(mi, albedo: float, boundary: str, spp: int, seed: int = 0) -> float:
    """Mean radiance of a 16 x 16 orthographic view (10 x 10 mm) of a 2000 x 2000 x 200 mm slab."""
    from pipeline.render import skin

    bsdf, _ = skin.photoreal_skin(mi, None, "jensen_skin1", 1.0, boundary)
    medium = mi.load_dict({"type": "homogeneous", "sigma_t": 1.0, "albedo": float(albedo),
                           "scale": float(skin.SKIN_MEDIA["jensen_skin1"].sigma_t.mean()),
                           "phase": {"type": "isotropic"}})
    T = mi.ScalarTransform4f
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": skin.PHOTOREAL_MAX_DEPTH, "rr_depth": 16},
        "sensor": {"type": "orthographic", "to_world": T().look_at([0, 0, 50], [0, 0, 0], [0, 1, 0]) @ T().scale([5, 5, 1]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}}},
        "slab": {"type": "cube", "to_world": T().translate([0, 0, -100]) @ T().scale([1000, 1000, 100]),
                 "bsdf": bsdf, "interior": medium},
        "dome": {"type": "constant", "radiance": 1.0}})
    import numpy as np

    return float(np.array(mi.render(scene, spp=spp, seed=seed))[..., 0].mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spp", type=int, default=1024)
    args = parser.parse_args()
    import mitsuba as mi

    from pipeline.render import skin
    from pipeline.render.bridge import choose_variant

    mi.set_variant(choose_variant())
    for boundary in skin.BOUNDARIES:
        values = [round(slab_reflectance(mi, a, boundary, args.spp), 4) for a in skin.SLAB_ALBEDOS]
        print(f'    "{boundary}": {tuple(values)},')


if __name__ == "__main__":
    main()
