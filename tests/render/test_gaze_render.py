"""The gaze render test (issue 9 validity, issue 10 validity): the pupil centroid in a 256² render is
within 1 px of the analytically projected pupil centre for 5 gaze directions.

Which point: the *entrance pupil* -- the image of the pupil formed by the cornea
(:func:`pipeline.model.eye.entrance_pupil`, paraxial: 0.53 mm in front of the real pupil and 1.10x
larger for the default eye) -- on the eye's optical axis, taken into stage space by the eye prim's
authored transform (:func:`pipeline.usd.gaze_layer.read_gaze`) and projected by the bridge's camera
model (:class:`pipeline.render.bridge.CameraModel`). The render refracts through the dielectric
cornea, so its dark disc is the entrance pupil. The bridge's ``pupil_L`` / ``pupil_R`` labels trace
the camera ray *without* refracting, so their centroid is compared with the real pupil's centre
(the iris's inner margin on the optical axis) instead. The two points project 0.2 px apart straight
ahead (kappa turns the optical axis 5 deg) and 0.4-0.7 px apart for the eyes turned 15-25 deg; there
the render is nearer the entrance pupil (refraction is rendered, and the test can tell).

Measured (llvm_ad_rgb, 16 spp): rendered pupil - projected entrance pupil 0.07-0.33 px over the 10
eyes; label - projected real pupil <= 0.14 px; rendered - projected real pupil up to 0.83 px.

Set-up: the generic model's rig with fitted eyes (tests/usd/test_gaze_layer.py's fixture), upper
lids raised with AU05 = 1 (the generic head's palpebral fissure is narrow: at 10 deg up without it a
quarter of the pupil is under the upper lid, which would move the visible pupil's centroid, not the
pupil), a flat light-grey iris texture (so the pupil is the only dark disc under the cornea; the
procedural brown iris is as dark as the lid-shadowed iris at preview spp), a uniform dome light (no
corneal highlight over the pupil), a 150 mm lens from 0.5 m, preview quality, 16 spp. The gaze is
authored at time code 0 and rendered there (the rig's orient ops hold time samples only, so at
``Usd.TimeCode.Default()`` the eyes would look straight ahead whatever the gaze).
"""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image
from pxr import Usd, UsdLux
from scipy import ndimage

from pipeline.model.eye import entrance_pupil
from pipeline.render.bridge import RenderOptions, StageRenderer, choose_variant
from pipeline.usd import rig_layer as rl
from pipeline.usd.gaze_layer import author_gaze, iris_texture_path, read_gaze
from tests.render import scenes
from tests.usd.test_gaze_layer import rig_with_eyes  # noqa: F401  (the fixture: generic head + fitted eyes)
from tests.usd.test_rig_layer import procedural_png

#: Issue 9: the pupil centroid within this of the projected pupil centre, px.
CENTROID_LIMIT_PX = 1.0
SIZE = 256
SPP = 16
#: (azimuth, elevation) deg from the cyclopean point, at 1 m; +azimuth = toward the subject's left (+X).
DIRECTIONS = {"straight": (0.0, 0.0), "left20": (20.0, 0.0), "right20": (-20.0, 0.0), "up15": (0.0, 15.0),
              "down15": (0.0, -15.0)}
TIME = Usd.TimeCode(0)


def _dark_disc_centroid(luminance: np.ndarray, within: np.ndarray) -> tuple[np.ndarray, int]:
    """Centroid (x, y; pixel centres at i + 0.5) and area of the pupil: the pixels of ``within``
    darker than halfway between the darkest 2 % and the median, the largest connected piece with its
    holes (noise) filled, so dark noise near the lids does not join it."""
    values = luminance[within]
    threshold = 0.5 * (np.percentile(values, 2) + np.median(values))
    pieces, n = ndimage.label(within & (luminance < threshold))
    assert n > 0, "no dark pixels under the cornea"
    sizes = ndimage.sum(np.ones_like(luminance), pieces, range(1, n + 1))
    disc = ndimage.binary_fill_holes(pieces == 1 + int(np.argmax(sizes)))
    return _centroid(disc), int(disc.sum())


def _centroid(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean() + 0.5, ys.mean() + 0.5])


@pytest.fixture(scope="module")
def gaze_renders(rig_with_eyes, tmp_path_factory):  # noqa: F811  (the imported fixture)
    if choose_variant().startswith("scalar"):
        pytest.skip("the labels need a JIT Mitsuba variant (llvm_ad_rgb or cuda_ad_rgb)")
    head, eyes = rig_with_eyes
    rig = rl.write_rig_layer(tmp_path_factory.mktemp("gaze_rig") / "rig.usdc", head, procedural_png(),
                             {0: {"AU05": 1.0}}, eyes=eyes)
    for side in "LR":
        Image.new("RGB", (8, 8), (190, 190, 190)).save(iris_texture_path(rig, side))
    stage = scenes.new_stage()
    stage.DefinePrim("/Face").GetReferences().AddReference(str(rig))
    cyclopean = 0.5 * (eyes.centres["L"] + eyes.centres["R"])
    scenes.add_camera(stage, translate=(0.0, float(cyclopean[1]), 500.0), focal=150.0, aperture=(26.0, 26.0))
    UsdLux.DomeLight.Define(stage, "/Lights/Sky").CreateIntensityAttr(1.0)
    renderer, out = None, {}
    for name, (az, el) in DIRECTIONS.items():
        author_gaze(stage, angles=(az, el, 1000.0), times=[0])
        if renderer is None:
            renderer = StageRenderer(stage, RenderOptions(width=SIZE, height=SIZE, spp=SPP), TIME)
        else:
            renderer.update(stage, TIME)
        luminance = renderer.render() @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        labels = renderer.labels()
        poses = read_gaze(stage, 0)
        for side in "LR":
            anatomy = eyes.anatomy[side]
            local = np.array([[0.0, 0.0, entrance_pupil(anatomy).z, 1.0],
                              [0.0, 0.0, anatomy.limbus_z + anatomy.iris_cone_mm, 1.0]])
            entrance, real = renderer.camera.project((local @ poses[side].world)[:, :3])
            rendered, area = _dark_disc_centroid(luminance, labels[f"cornea_{side}"])
            out[name, side] = {"rendered": rendered, "area": area, "label": _centroid(labels[f"pupil_{side}"]),
                               "label_area": int(labels[f"pupil_{side}"].sum()), "entrance": entrance, "real": real}
    return out


def test_rendered_pupil_centroid_is_the_projected_entrance_pupil(gaze_renders):
    for (name, side), r in gaze_renders.items():
        miss = np.linalg.norm(r["rendered"] - r["entrance"])
        assert miss < CENTROID_LIMIT_PX, f"{name} {side}: rendered pupil {miss:.2f} px from the entrance pupil"


def test_pupil_label_centroid_is_the_projected_real_pupil_and_the_pupil_is_unoccluded(gaze_renders):
    straight = gaze_renders["straight", "L"]["label_area"]
    for (name, side), r in gaze_renders.items():
        az, el = np.radians(DIRECTIONS[name])
        # the whole pupil is seen (a lid over it would move the centroid): the label's area is the
        # straight-ahead disc foreshortened by the gaze angle, within 10 %
        assert r["label_area"] > 0.9 * straight * np.cos(az) * np.cos(el), f"{name} {side}: pupil partly hidden"
        miss = np.linalg.norm(r["label"] - r["real"])
        assert miss < CENTROID_LIMIT_PX, f"{name} {side}: pupil label {miss:.2f} px from the real pupil"


def test_the_render_shows_the_refracted_pupil(gaze_renders):
    """Where the entrance and the real pupil project apart (> 0.4 px: the eyes rotated 15-25 deg),
    the rendered pupil is nearer the entrance pupil."""
    apart = {k: r for k, r in gaze_renders.items() if np.linalg.norm(r["entrance"] - r["real"]) > 0.4}
    assert len(apart) >= 6
    for (name, side), r in apart.items():
        assert np.linalg.norm(r["rendered"] - r["entrance"]) < np.linalg.norm(r["rendered"] - r["real"]), (name, side)
