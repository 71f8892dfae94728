"""pipeline.render.bridge: USD stage -> Mitsuba. Validity tests of issue 10 (camera projection
within 0.5 px, colour of a known emitter, bit-identical images for a seed), blend shapes against
UsdSkel, scene reuse, lights, materials (eyes: dielectric cornea), and one message per bad input.
Renders are tiny (16-64 px, few spp)."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, UsdSkel, Vt

from pipeline.errors import RenderError
from pipeline.model.rig import RigHead
from pipeline.render import bridge, colour
from pipeline.render.bridge import (
    RenderOptions,
    StageRenderer,
    camera_projection,
    render_stage,
)
from pipeline.usd import rig_layer as rl
from tests.render import scenes
from tests.synthetic_faces import toy_expression_model

#: Camera test limit (issue 10): the projected point and the rendered centroid agree to this (px).
PROJECTION_LIMIT_PX = 0.5


@pytest.fixture(scope="module", autouse=True)
def variant():
    import mitsuba as mi

    chosen = bridge.choose_variant()
    mi.set_variant(chosen)       # tests that build Mitsuba dicts directly need one set
    return chosen


def _png(rgb, size=16) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.broadcast_to(np.asarray(rgb, np.uint8), (size, size, 3)).copy(), "RGB").save(buffer, "PNG")
    return buffer.getvalue()


# --------------------------------------------------------------------------- camera


@pytest.mark.parametrize("width, height, aperture, offset, rotate", [
    (64, 48, (36.0, 24.0), (0.0, 0.0), (0.0, 0.0, 0.0)),       # image narrower than the aperture
    (48, 64, (24.0, 24.0), (1.5, -2.0), (-6.0, 9.0, 4.0)),     # taller image, shifted lens, turned camera
    (64, 32, (24.0, 24.0), (0.0, 0.0), (3.0, -4.0, 0.0)),      # wider image: the horizontal aperture grows
])
def test_a_known_point_renders_where_the_camera_model_projects_it(width, height, aperture, offset, rotate):
    stage = scenes.new_stage()
    scenes.add_camera(stage, translate=(20.0, -10.0, 400.0), rotate=rotate, focal=50.0, aperture=aperture,
                      offset=offset)
    target = np.array([[38.0, 12.0, 5.0]])
    glow = scenes.add_material(stage, "/Looks/Glow", diffuse=(0, 0, 0), emissive=(10.0, 10.0, 10.0))
    points, faces, _ = scenes.uv_sphere(1.2, 16, 32)
    scenes.add_mesh(stage, "/Marker", points, faces, material=glow, translate=tuple(target[0]))
    projected = camera_projection(stage, None, width, height)(target)[0]
    image = render_stage(stage, RenderOptions(width=width, height=height, spp=64))
    y = image @ np.array([0.2126, 0.7152, 0.0722])
    rows, cols = np.mgrid[0:height, 0:width] + 0.5
    centroid = np.array([(y * cols).sum(), (y * rows).sum()]) / y.sum()
    assert 4 < projected[0] < width - 4 and 4 < projected[1] < height - 4
    assert np.linalg.norm(centroid - projected) < PROJECTION_LIMIT_PX, (centroid, projected)


def test_camera_follows_usd_conventions():
    """Looking down -Z, +Y up, +X to the right; expandAperture fits the wider image."""
    stage = scenes.new_stage()
    scenes.add_camera(stage, translate=(0, 0, 100), focal=50, aperture=(36, 24))
    project = camera_projection(stage, "/Camera", 60, 40)
    (cx, cy), (rx, _), (_, uy) = project([[0, 0, 0], [10, 0, 0], [0, 10, 0]])
    assert (cx, cy) == pytest.approx((30, 20)) and rx > cx and uy < cy
    # 10 mm at 100 mm distance, focal 50 on a 36 mm aperture over 60 px: 10/100 * 50/18 * 30 px
    assert rx - cx == pytest.approx(10 / 100 * 50 / 18 * 30)
    model = bridge.camera_model(stage, None, 100, 100)            # square image: the vertical 24 mm is widened
    assert model.tan_half_x == pytest.approx(18 / 50) and model.tan_half_y == pytest.approx(18 / 50)
    assert np.isnan(project([[0, 0, 200]])).all()                 # behind the camera


# --------------------------------------------------------------------------- colour


def test_a_flat_emitter_renders_to_its_radiance_and_srgb_code(tmp_path):
    """A RectLight filling the view: L = intensity * 2**exposure * color; the PNG code value is
    round(255 * (1.055 L^(1/2.4) - 0.055)) (L > 0.0031308)."""
    stage = scenes.new_stage()
    scenes.add_camera(stage, translate=(0, 0, 300), focal=50, aperture=(36, 36))
    scenes.add_rect_light(stage, size=(1000, 1000), intensity=0.8, exposure=-1.0, colour=(0.25, 0.5, 1.0),
                          translate=(0, 0, 0), rotate=(0, 180, 0))   # faces +Z, toward the camera
    image = render_stage(stage, RenderOptions(width=16, height=16, spp=4))
    expected = 0.8 * 2 ** -1.0 * np.array([0.25, 0.5, 1.0])          # (0.1, 0.2, 0.4)
    assert np.allclose(image, expected, rtol=1e-6, atol=0)
    colour.write_png(tmp_path / "flat.png", image)
    code = np.asarray(Image.open(tmp_path / "flat.png"))
    srgb = np.round(255 * (1.055 * expected ** (1 / 2.4) - 0.055))   # (89, 124, 170)
    assert (code == srgb.astype(np.uint8)).all()
    assert tuple(srgb) == (89.0, 124.0, 170.0)


def test_normalize_divides_by_the_world_area_and_emissive_surfaces_emit():
    stage = scenes.new_stage()
    scenes.add_camera(stage, translate=(0, 0, 300), focal=50, aperture=(36, 36))
    light = scenes.add_rect_light(stage, size=(500, 400), intensity=2e5, normalize=True, translate=(0, 0, 0),
                                  rotate=(0, 180, 0))
    UsdGeom.XformCommonAPI(light).SetScale(Gf.Vec3f(2, 1, 1))
    image = render_stage(stage, RenderOptions(width=8, height=8, spp=2))
    assert np.allclose(image, 2e5 / (1000 * 400), rtol=1e-6)
    stage = scenes.new_stage()
    scenes.add_camera(stage, translate=(0, 0, 300), focal=50, aperture=(36, 36))
    glow = scenes.add_material(stage, "/Looks/Glow", diffuse=(0, 0, 0), emissive=(0.3, 0.6, 0.9))
    points, faces, _ = scenes.quad(1000, 1000)
    scenes.add_mesh(stage, "/Wall", points, faces, material=glow)
    assert np.allclose(render_stage(stage, RenderOptions(width=8, height=8, spp=2)), (0.3, 0.6, 0.9), rtol=1e-6)


def test_dome_light_constant_and_environment_map_orientation(tmp_path):
    """A latlong EXR (OpenEXR's convention: the left half of the image is the +X hemisphere) seen
    through a camera turned toward +X shows the left half's colour, times intensity * colour."""
    env = np.zeros((16, 32, 3), np.float32)
    env[:, :16] = (0.5, 0.0, 0.0)    # longitudes pi..0: +X side
    env[:, 16:] = (0.0, 0.5, 0.0)    # -X side
    colour.write_exr(tmp_path / "env.exr", env)
    stage = scenes.new_stage()
    scenes.add_camera(stage, translate=(0, 0, 0), rotate=(0, -90, 0), focal=50, aperture=(10, 10))  # looks to +X
    dome = UsdLux.DomeLight.Define(stage, "/Lights/Env")
    dome.CreateTextureFileAttr(Sdf.AssetPath(str(tmp_path / "env.exr")))
    dome.CreateIntensityAttr(2.0)
    dome.CreateColorAttr(Gf.Vec3f(1.0, 1.0, 0.5))
    image = render_stage(stage, RenderOptions(width=8, height=8, spp=4))
    assert np.allclose(image[2:6, 2:6], (1.0, 0.0, 0.0), atol=1e-5)
    stage = scenes.new_stage()
    scenes.add_camera(stage)
    UsdLux.DomeLight.Define(stage, "/Lights/Sky").CreateIntensityAttr(0.25)
    assert np.allclose(render_stage(stage, RenderOptions(width=8, height=8, spp=2)), 0.25, rtol=1e-6)
    stage = scenes.new_stage()
    scenes.add_camera(stage)
    UsdLux.DomeLight_1.Define(stage, "/Lights/Sky").CreateExposureAttr(-2.0)   # intensity 1 * 2**-2
    assert np.allclose(render_stage(stage, RenderOptions(width=8, height=8, spp=2)), 0.25, rtol=1e-6)


def test_distant_and_sphere_light_conversions():
    import mitsuba as mi

    stage = scenes.new_stage()
    sun = UsdLux.DistantLight.Define(stage, "/Sun")
    sun.CreateIntensityAttr(1000.0)
    sun.CreateAngleAttr(2.0)
    UsdGeom.XformCommonAPI(sun).SetRotate(Gf.Vec3f(-90, 0, 0))        # -Z turned to point down (-Y)
    bulb = UsdLux.SphereLight.Define(stage, "/Bulb")
    bulb.CreateRadiusAttr(5.0)
    bulb.CreateIntensityAttr(3.0)
    bulb.CreateNormalizeAttr(True)
    lights = bridge._light_dicts(mi, stage, Usd.TimeCode.Default(), UsdGeom.XformCache())
    sun_dict, bulb_dict = lights["light_0"], lights["light_1"]
    assert sun_dict["type"] == "directional"
    assert np.allclose(sun_dict["direction"], (0, -1, 0), atol=1e-9)
    solid_angle = 2 * math.pi * (1 - math.cos(math.radians(1.0)))
    assert np.allclose(sun_dict["irradiance"]["value"], 1000.0 * solid_angle)
    assert bulb_dict["type"] == "sphere" and bulb_dict["radius"] == pytest.approx(5.0)
    assert np.allclose(bulb_dict["emitter"]["radiance"]["value"], 3.0 / (4 * math.pi * 25))


# --------------------------------------------------------------------------- rigs


@pytest.fixture(scope="module")
def toy_rig(tmp_path_factory):
    rng = np.random.default_rng(0)
    texture = (rng.uniform(0.3, 0.9, (32, 32, 3)) * 255).astype(np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(texture, "RGB").save(buffer, "PNG")
    head = RigHead.from_expression_model(toy_expression_model())
    animation = {0: {}, 1: {"AU12_L": 0.5}, 2: {"AU12_L": 1.0, "AU26": 0.75}}
    return rl.write_rig_layer(tmp_path_factory.mktemp("toy") / "rig.usda", head, buffer.getvalue(), animation, fps=24)


def _rig_stage(rig_path) -> Usd.Stage:
    stage = scenes.new_stage()
    face = stage.DefinePrim("/Face")
    face.GetReferences().AddReference(str(rig_path))
    scenes.add_camera(stage, translate=(0, 0, 400), focal=50, aperture=(36, 36))
    scenes.add_rect_light(stage, size=(300, 300), intensity=4.0, translate=(-200, 150, 300), rotate=(-20, -30, 0))
    UsdLux.DomeLight.Define(stage, "/Lights/Fill").CreateIntensityAttr(0.3)
    return stage


def _usdskel_points(stage, head_path, time):
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(stage.GetPrimAtPath("/Face")), Usd.PrimDefaultPredicate)
    head = stage.GetPrimAtPath(head_path)
    skinning = cache.GetSkinningQuery(head)
    skel = cache.GetSkelQuery(UsdSkel.BindingAPI(head).GetInheritedSkeleton())
    weights = skinning.GetBlendShapeMapper().Remap(skel.GetAnimQuery().ComputeBlendShapeWeights(Usd.TimeCode(time)))
    query = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(head))
    points = UsdGeom.Mesh(head).GetPointsAttr().Get(time)
    assert query.ComputeDeformedPoints(*query.ComputeSubShapeWeights(weights), query.ComputeBlendShapePointIndices(),
                                       query.ComputeSubShapePointOffsets(), points)
    return np.array(points, np.float64)


def test_blend_shapes_match_usdskel_and_update_matches_a_fresh_build(toy_rig):
    stage = _rig_stage(toy_rig)
    options = RenderOptions(width=24, height=24, spp=4)
    renderer = StageRenderer(stage, options, Usd.TimeCode(0))
    (source,) = renderer.sources
    assert source.path == "/Face/Head" and source.shapes is not None and source.uv is not None
    for t in (0.0, 1.0, 2.0):
        ours = bridge.posed_points(stage, source, Usd.TimeCode(t), UsdGeom.XformCache(t))
        assert np.abs(ours - _usdskel_points(stage, "/Face/Head", t)).max() < 1e-4, t
    moved = bridge.posed_points(stage, source, Usd.TimeCode(2), UsdGeom.XformCache(2))
    assert np.abs(moved - bridge.posed_points(stage, source, Usd.TimeCode(0), UsdGeom.XformCache(0))).max() > 5
    scene = renderer.scene
    renderer.update(stage, Usd.TimeCode(2))
    assert renderer.scene is scene                                   # reused, not rebuilt
    updated = renderer.render()
    fresh = StageRenderer(stage, options, Usd.TimeCode(2)).render()
    assert np.allclose(updated, fresh, atol=1e-6)


def test_same_stage_options_and_seed_give_bit_identical_images(toy_rig):
    stage = _rig_stage(toy_rig)
    options = RenderOptions(width=32, height=32, spp=8, seed=5)
    first = StageRenderer(stage, options, Usd.TimeCode(1)).render()
    renderer = StageRenderer(stage, options, Usd.TimeCode(1))
    second = renderer.render()
    assert first.tobytes() == second.tobytes()
    assert renderer.render().tobytes() == first.tobytes()
    assert renderer.render(seed=6).tobytes() != first.tobytes()
    assert first.mean() > 0.01


def test_textured_default_rig_head_renders_lit_and_framed(anny, tmp_path):
    """The default generic model's head (face-varying UVs split at the seams) through write_rig_layer."""
    from pipeline.assets.expression import load_expression_model

    head = RigHead.from_expression_model(load_expression_model(None))
    rig = rl.write_rig_layer(tmp_path / "rig.usdc", head, _png((200, 150, 120)))
    stage = _rig_stage(rig)
    renderer = StageRenderer(stage, RenderOptions(width=32, height=32, spp=4))
    (source,) = renderer.sources
    assert len(source.split) > head.n_vertices                      # split at the UV seams
    image = renderer.render()
    centre, corner = image[12:20, 12:20].mean((0, 1)), image[:3, :3].mean((0, 1))
    assert centre[0] > centre[2] and abs(centre - corner).max() > 0.02   # a skin-coloured face in the middle


# --------------------------------------------------------------------------- eyes / materials


def _eye_stage(tmp_path) -> Usd.Stage:
    """The contracts' eye prims: /Rig/Eyes/Eye_L/{Sclera, Iris, Cornea}, a blue iris texture."""
    iris_png = tmp_path / "iris.png"
    iris_png.write_bytes(_png((40, 90, 220)))
    stage = scenes.new_stage()
    scenes.add_camera(stage, translate=(0, 0, 80), focal=50, aperture=(24, 24))
    UsdLux.DomeLight.Define(stage, "/Lights/Sky").CreateIntensityAttr(1.0)
    eye = UsdGeom.Xform.Define(stage, "/Rig/Eyes/Eye_L")
    eye.AddTranslateOp().Set(Gf.Vec3d(0, 0, 0))
    sclera = scenes.add_material(stage, "/Rig/Looks/Sclera", diffuse=(0.8, 0.8, 0.78), roughness=0.3)
    iris = scenes.add_material(stage, "/Rig/Looks/Iris_L", texture=iris_png)
    cornea = scenes.add_material(stage, "/Rig/Looks/Cornea", opacity=0.0, ior=1.376, roughness=0.0)
    points, faces, uv = scenes.uv_sphere(12.0, 16, 32)
    scenes.add_mesh(stage, "/Rig/Eyes/Eye_L/Sclera", points, faces, uv, material=sclera)
    disc, disc_faces, disc_uv = scenes.quad(11.0, 11.0, z=12.2)
    scenes.add_mesh(stage, "/Rig/Eyes/Eye_L/Iris", disc, disc_faces, disc_uv, material=iris)
    cap, cap_faces, _ = scenes.uv_sphere(7.8, 8, 16, centre=(0, 0, 7.0))
    scenes.add_mesh(stage, "/Rig/Eyes/Eye_L/Cornea", cap, cap_faces, material=cornea)
    return stage


def test_eye_prims_render_with_a_dielectric_cornea_and_a_textured_iris(tmp_path):
    renderer = StageRenderer(_eye_stage(tmp_path), RenderOptions(width=24, height=24, spp=16))
    by_path = {s.path: s for s in renderer.sources}
    assert by_path["/Rig/Eyes/Eye_L/Cornea"].material.is_dielectric
    assert by_path["/Rig/Eyes/Eye_L/Cornea"].material.ior == pytest.approx(1.376)
    kinds = {shape.id(): shape.bsdf().class_name() for shape in renderer.scene.shapes()}
    assert kinds[by_path["/Rig/Eyes/Eye_L/Cornea"].key] == "SmoothDielectric"
    assert isinstance(by_path["/Rig/Eyes/Eye_L/Iris"].material.diffuse, bridge.TextureRef)
    image = renderer.render()
    centre = image[10:14, 10:14].mean((0, 1))
    assert centre[2] > 1.5 * centre[0]                                # the blue iris seen through the cornea


def test_texture_srgb_decoding_and_raw(tmp_path):
    path = tmp_path / "t.png"
    path.write_bytes(_png((128, 64, 255), size=4))
    decoded = bridge.load_texture(str(path), "sRGB")
    assert np.allclose(decoded[0, 0], colour.srgb_decode(np.array([128, 64, 255]) / 255.0), atol=1e-7)
    assert np.allclose(bridge.load_texture(str(path), "raw")[0, 0], np.array([128, 64, 255]) / 255.0, atol=1e-7)
    deep = tmp_path / "t16.png"                       # 16-bit: the precision is kept
    linear = np.full((4, 4, 3), [0.2, 0.40001, 0.6], np.float32)
    deep.write_bytes(colour.encode_png(linear, bits=16))
    codes = np.round(colour.srgb_encode(linear[0, 0].astype(np.float64)) * 65535) / 65535
    assert np.allclose(bridge.load_texture(str(deep), "sRGB")[0, 0], colour.srgb_decode(codes), atol=1e-7)
    exr = colour.write_exr(tmp_path / "t.exr", linear * 3)
    assert np.allclose(bridge.load_texture(str(exr)), linear * 3)    # float files are linear


# --------------------------------------------------------------------------- variant and bad input


def test_choose_variant_prefers_a_jit_variant_and_names_bad_requests():
    assert bridge.choose_variant() in ("cuda_ad_rgb", "llvm_ad_rgb", "scalar_rgb")
    assert bridge.choose_variant("scalar_rgb") == "scalar_rgb"
    with pytest.raises(RenderError, match="Mitsuba variant 'llvm_ad_rgbx' is not built"):
        bridge.choose_variant("llvm_ad_rgbx")


@pytest.mark.parametrize("kwargs, message", [
    ({"spp": 0}, "render spp must be a positive integer, got 0"),
    ({"width": -4}, "render width must be a positive integer, got -4"),
    ({"quality": "best"}, "render quality must be one of preview, photoreal, got 'best'"),
    ({"skin": "skin9"}, "unknown skin medium 'skin9'"),
    ({"skin_boundary": "wax"}, "unknown skin boundary 'wax' \\(known: dielectric, index_matched\\)"),
    ({"sampler": "sobol"}, "render sampler must be one of independent, stratified, multijitter, orthogonal, "
                           "ldsampler, got 'sobol'"),
])
def test_bad_options(kwargs, message):
    with pytest.raises(RenderError, match=message):
        RenderOptions(**kwargs)


def test_unsupported_light_missing_environment_and_no_camera(tmp_path):
    stage = scenes.new_stage()
    scenes.add_camera(stage)
    UsdLux.CylinderLight.Define(stage, "/Lights/Tube")
    with pytest.raises(RenderError, match="light /Lights/Tube is a CylinderLight"):
        StageRenderer(stage, RenderOptions(width=8, height=8, spp=1))
    stage = scenes.new_stage()
    scenes.add_camera(stage)
    UsdLux.DomeLight.Define(stage, "/Lights/Env").CreateTextureFileAttr(Sdf.AssetPath(str(tmp_path / "nope.exr")))
    with pytest.raises(RenderError, match=r"DomeLight /Lights/Env: environment map .*nope.exr' does not resolve"):
        StageRenderer(stage, RenderOptions(width=8, height=8, spp=1))
    broken = tmp_path / "broken.exr"
    broken.write_bytes(b"not an exr")
    stage.GetPrimAtPath("/Lights/Env").GetAttribute("inputs:texture:file").Set(Sdf.AssetPath(str(broken)))
    with pytest.raises(RenderError, match="unreadable environment map"):
        StageRenderer(stage, RenderOptions(width=8, height=8, spp=1))
    with pytest.raises(RenderError, match="the stage has no UsdGeom.Camera"):
        StageRenderer(scenes.new_stage(), RenderOptions(width=8, height=8, spp=1))
    with pytest.raises(RenderError, match="camera /Nope is not a UsdGeom.Camera"):
        camera_projection(stage, "/Nope", 8, 8)


def test_update_reads_the_animation_of_the_stage_it_is_given(toy_rig):
    """A second stage (or a variant switch) that animates differently: update follows it."""
    options = RenderOptions(width=16, height=16, spp=1)
    renderer = StageRenderer(_rig_stage(toy_rig), options, Usd.TimeCode(1))
    other = _rig_stage(toy_rig)
    anim = UsdSkel.Animation(other.GetPrimAtPath("/Face/Skeleton/Animation"))
    tokens = list(anim.GetBlendShapesAttr().Get())
    weights = np.zeros(len(tokens), np.float32)
    weights[tokens.index("AU26")] = 1.0
    anim.GetBlendShapeWeightsAttr().Set(Vt.FloatArray.FromNumpy(weights), Usd.TimeCode(1))
    renderer.update(other, Usd.TimeCode(1))
    (source,) = renderer.sources
    ours = bridge.posed_points(other, source, Usd.TimeCode(1), UsdGeom.XformCache(1))
    assert np.abs(ours - _usdskel_points(other, "/Face/Head", 1)).max() < 1e-4
    positions = np.array(renderer.params[f"{source.key}.vertex_positions"]).reshape(-1, 3)
    assert np.allclose(positions, ours[source.split], atol=1e-4)


def test_skin_texture_filter_keeps_every_texel_albedo():
    from pipeline.render import skin

    alpha = np.array([0.5, 0.9, 0.99])
    for boundary in skin.BOUNDARIES:
        reflectance = skin.slab_reflectance(alpha, boundary)
        assert np.allclose(skin.albedo_for_reflectance(reflectance, boundary), alpha, atol=1e-9)
    texture = np.random.default_rng(0).uniform(0.1, 0.6, (16, 16, 3)).astype(np.float32)
    sigma_t, albedo, transmittance = skin.skin_parameters(texture)
    assert np.allclose(sigma_t, np.mean(np.array(skin.SKIN_MEDIA["jensen_skin1"].sigma_s_prime)
                                        + np.array(skin.SKIN_MEDIA["jensen_skin1"].sigma_a)))
    bright = np.percentile(texture.reshape(-1, 3), skin.TEXTURE_PERCENTILE, axis=0)
    assert np.allclose(skin.slab_reflectance(albedo), bright, rtol=1e-6)
    assert transmittance.max() <= 1.0
    # below the bright end every texel's t**2 R is its albedo (light crosses the boundary twice)
    inside = (texture <= bright).all(-1)
    assert np.allclose((transmittance ** 2 * skin.slab_reflectance(albedo))[inside], texture[inside], rtol=1e-5)


@pytest.mark.parametrize("boundary", ["dielectric", "index_matched"])
def test_a_photoreal_skin_slab_renders_to_its_texture_albedo(tmp_path, boundary):
    """Colour validity of the SSS skin: a thick slab whose albedo texture is uniform (linear a)
    renders, face-on under a dome of radiance 1, to a + the boundary's own reflection (the
    calibration's first entry), within 3 % (1.5 % measured; sampling of the walks at 512 spp)."""
    from pipeline.render import skin

    a = np.array([0.45, 0.3, 0.2])
    png = tmp_path / "albedo.png"
    png.write_bytes(colour.encode_png(np.broadcast_to(a, (4, 4, 3)).astype(np.float32), bits=16))
    stage = scenes.new_stage()
    scenes.add_camera(stage, translate=(0, 0, 400), focal=400, aperture=(10, 10))
    UsdLux.DomeLight.Define(stage, "/Sky").CreateIntensityAttr(1.0)
    material = scenes.add_material(stage, "/Looks/Skin", texture=png)
    corners = np.array([[x, y, z] for z in (-200, 0) for y in (-1000, 1000) for x in (-1000, 1000)], float)
    box = [[4, 5, 7], [4, 7, 6], [0, 2, 3], [0, 3, 1], [0, 1, 5], [0, 5, 4], [2, 6, 7], [2, 7, 3],
           [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5]]
    scenes.add_mesh(stage, "/Slab", corners, box, uv=np.full((8, 2), 0.5), material=material)
    image = render_stage(stage, RenderOptions(width=8, height=8, spp=512, quality="photoreal",
                                              skin_boundary=boundary))
    expected = a + skin.SLAB_REFLECTANCE[boundary][0]
    assert np.allclose(image.mean((0, 1)), expected, rtol=0.03), (image.mean((0, 1)), expected)


@pytest.mark.parametrize("boundary, bsdf", [("dielectric", "RoughDielectric"), ("index_matched", "BlendBSDF")])
def test_photoreal_skin_is_a_medium_under_volpath_and_deterministic(toy_rig, boundary, bsdf):
    stage = _rig_stage(toy_rig)
    options = RenderOptions(width=16, height=16, spp=4, quality="photoreal", skin_boundary=boundary)
    renderer = StageRenderer(stage, options, Usd.TimeCode(0))
    assert renderer.scene.integrator().class_name() == "VolumetricPathIntegrator"
    (shape,) = [s for s in renderer.scene.shapes() if s.id() == renderer.sources[0].key]
    assert shape.bsdf().class_name() == bsdf and shape.interior_medium() is not None
    image = renderer.render()
    assert np.isfinite(image).all() and image.mean() > 0.01
    assert StageRenderer(stage, options, Usd.TimeCode(0)).render().tobytes() == image.tobytes()


def test_labels_mark_skin_and_the_eye_parts_seen_through_the_cornea(tmp_path, toy_rig):
    renderer = StageRenderer(_eye_stage(tmp_path), RenderOptions(width=24, height=24, spp=1))
    labels = renderer.labels()
    assert labels["iris_L"][12, 12] and labels["cornea_L"][12, 12] and not labels["sclera_L"][12, 12]
    assert labels["sclera_L"].any() and labels["background"][0, 0]
    assert (labels["eye_L"] == ~labels["background"]).all()
    assert not (labels["iris_L"] & labels["sclera_L"]).any()
    face = StageRenderer(_rig_stage(toy_rig), RenderOptions(width=16, height=16, spp=1)).labels()
    assert face["skin"][8, 8] and (face["skin"] == face["/Face/Head"]).all() and face["background"][0, 0]


def test_options_from_render_settings_and_its_camera():
    from pxr import UsdRender

    stage = scenes.new_stage()
    scenes.add_camera(stage, "/Cameras/Wide", translate=(0, 0, 300))
    scenes.add_camera(stage, "/Cameras/Close", translate=(0, 0, 100))
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateResolutionAttr(Gf.Vec2i(40, 30))
    settings.CreateCameraRel().SetTargets([Sdf.Path("/Cameras/Close")])
    options = bridge.options_from_settings(stage, spp=3)
    assert (options.width, options.height, options.spp, options.camera) == (40, 30, 3, "/Cameras/Close")
    model = bridge.camera_model(stage, None, 40, 30)                 # the settings' camera by default
    assert model.camera_to_world[2, 3] == pytest.approx(100)


def test_implicit_spheres_render_as_meshes_with_their_material():
    stage = scenes.new_stage()
    scenes.add_camera(stage, translate=(0, 0, 300), focal=50, aperture=(36, 36))
    glow = scenes.add_material(stage, "/Looks/Glow", diffuse=(0, 0, 0), emissive=(0.5, 0.25, 0.125))
    ball = UsdGeom.Sphere.Define(stage, "/Ball")
    ball.CreateRadiusAttr(60.0)
    UsdShade.MaterialBindingAPI.Apply(ball.GetPrim()).Bind(glow)
    renderer = StageRenderer(stage, RenderOptions(width=16, height=16, spp=2))
    assert [s.path for s in renderer.sources] == ["/Ball"]
    image = renderer.render()
    assert np.allclose(image[8, 8], (0.5, 0.25, 0.125), rtol=1e-6) and (image[0, 0] == 0).all()
    labels = renderer.labels()
    # the disc's radius in pixels: 60 mm at 300 mm, tan = 60 / sqrt(300^2 - 60^2), over tan(fov/2) = 18/50
    radius_px = 60 / math.sqrt(300 ** 2 - 60 ** 2) / (18 / 50) * 8
    assert labels["/Ball"].sum() == pytest.approx(math.pi * radius_px ** 2, rel=0.15)


def test_meshes_without_a_material_use_their_display_colour():
    """Per-vertex displayColor (the model figures' per-vertex albedo) and a constant one."""
    stage = scenes.new_stage()
    scenes.add_camera(stage, translate=(0, 0, 300), focal=50, aperture=(36, 36))
    UsdLux.DomeLight.Define(stage, "/Sky").CreateIntensityAttr(1.0)
    points, faces, _ = scenes.quad(216, 216)                       # just fills the view
    mesh = scenes.add_mesh(stage, "/Wall", points, faces)
    colours = np.array([[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.8, 0.1], [0.8, 0.1, 0.1]], np.float32)
    mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(Vt.Vec3fArray.FromNumpy(colours))
    renderer = StageRenderer(stage, RenderOptions(width=16, height=16, spp=16))
    assert renderer.sources[0].material.diffuse == bridge.VERTEX_COLOUR
    image = renderer.render()
    left, right = image[6:10, 1:4].mean((0, 1)), image[6:10, 12:15].mean((0, 1))
    assert left[0] > 2 * left[1] and right[1] > 2 * right[0]       # red on the left (x < 0), green on the right
    mesh.GetDisplayColorPrimvar().SetInterpolation(UsdGeom.Tokens.constant)
    mesh.GetDisplayColorPrimvar().Set(Vt.Vec3fArray([Gf.Vec3f(0.1, 0.2, 0.7)]))
    assert bridge.material_spec(mesh.GetPrim(), Usd.TimeCode.Default(), "").diffuse == pytest.approx((0.1, 0.2, 0.7))


def test_update_refreshes_display_colours_and_alpha_is_the_coverage():
    """The figures' path: per-vertex displayColor changes through update (bit-identical to a fresh
    build), ``alpha`` gives premultiplied RGBA with the lights hidden from camera rays, and the
    sampler is the one asked for."""
    stage = scenes.new_stage()
    scenes.add_camera(stage, translate=(0, 0, 300), focal=50, aperture=(36, 36))
    UsdLux.DomeLight.Define(stage, "/Sky").CreateIntensityAttr(1.0)
    points, faces, _ = scenes.quad(108, 216)                       # the left half of the view... once moved
    mesh = scenes.add_mesh(stage, "/Wall", points - [54.0, 0.0, 0.0], faces)
    primvar = mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
    primvar.Set(Vt.Vec3fArray.FromNumpy(np.tile(np.float32([0.8, 0.1, 0.1]), (4, 1))))
    options = RenderOptions(width=16, height=16, spp=8, alpha=True, sampler="ldsampler")
    renderer = StageRenderer(stage, options)
    assert renderer.scene.sensors()[0].sampler().class_name() == "LowDiscrepancySampler"
    primvar.Set(Vt.Vec3fArray.FromNumpy(np.tile(np.float32([0.1, 0.1, 0.8]), (4, 1))))
    renderer.update(stage)
    image = renderer.render()
    assert image.shape == (16, 16, 4)
    np.testing.assert_array_equal(image, StageRenderer(stage, options).render())
    left, right = image[:, :8], image[:, 8:]
    assert (left[..., 3] == 1.0).all() and (right == 0.0).all()     # coverage; no dome seen behind
    assert left[..., 2].mean() > 4 * left[..., 0].mean()            # blue now


def test_texture_scale_and_bias_and_rigid_animation_through_update(tmp_path):
    """UsdUVTexture scale / bias apply after decoding; a time-sampled xform moves a mesh on update."""
    texture = tmp_path / "white.png"
    texture.write_bytes(_png((255, 255, 255), size=4))
    stage = scenes.new_stage()
    scenes.add_camera(stage, translate=(0, 0, 300), focal=50, aperture=(36, 36))
    glow = scenes.add_material(stage, "/Looks/Lit", texture=texture)
    shader = UsdShade.Shader(stage.GetPrimAtPath("/Looks/Lit/Texture"))
    shader.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(0.5, 0.25, 0.0, 1.0))
    shader.CreateInput("bias", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(0.0, 0.0, 0.125, 0.0))
    points, faces, uv = scenes.uv_sphere(20.0, 12, 24)
    ball = scenes.add_mesh(stage, "/Ball", points, faces, uv, material=glow)
    move = ball.AddTranslateOp(opSuffix="anim")
    move.Set(Gf.Vec3d(-40, 0, 0), Usd.TimeCode(0))
    move.Set(Gf.Vec3d(40, 0, 0), Usd.TimeCode(1))
    (source,) = StageRenderer(stage, RenderOptions(width=8, height=8, spp=1), Usd.TimeCode(0)).sources
    assert source.material.diffuse.scale == (0.5, 0.25, 0.0, 1.0)
    texture_dict = bridge._colour_texture(__import__("mitsuba"), source.material.diffuse)
    assert np.allclose(np.array(texture_dict["bitmap"])[0, 0], (0.5, 0.25, 0.125))
    renderer = StageRenderer(stage, RenderOptions(width=32, height=32, spp=1), Usd.TimeCode(0))
    cols = np.mgrid[0:32, 0:32][1] + 0.5
    before = cols[renderer.labels()["/Ball"]].mean()
    renderer.update(stage, Usd.TimeCode(1))
    after = cols[renderer.labels()["/Ball"]].mean()
    project = camera_projection(stage, None, 32, 32)
    expected = project([[-40, 0, 0], [40, 0, 0]])[:, 0]
    assert before == pytest.approx(expected[0], abs=0.5) and after == pytest.approx(expected[1], abs=0.5)


def test_same_seed_same_bytes_in_another_process(toy_rig, tmp_path):
    """Batch executors render in other processes, on machines with other core counts: the image
    must depend on neither (the other process renders on one thread)."""
    import subprocess
    import sys

    script = f"""
import sys; sys.path.insert(0, {str(Path(__file__).resolve().parents[2])!r})
import pipeline.usd, numpy as np, drjit as dr, mitsuba as mi
from tests.render.test_bridge import _rig_stage
from pipeline.render.bridge import StageRenderer, RenderOptions, choose_variant
from pxr import Usd
mi.set_variant(choose_variant())
dr.set_thread_count(1)
image = StageRenderer(_rig_stage({str(toy_rig)!r}), RenderOptions(width=24, height=24, spp=4, seed=9),
                      Usd.TimeCode(2)).render()
np.save({str(tmp_path / 'other.npy')!r}, image)
"""
    done = subprocess.run([sys.executable, "-c", script], check=False, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    here = StageRenderer(_rig_stage(toy_rig), RenderOptions(width=24, height=24, spp=4, seed=9),
                         Usd.TimeCode(2)).render()
    assert np.load(tmp_path / "other.npy").tobytes() == here.tobytes()


def test_preview_material_rules():
    """metallic / specular workflow / dielectric roughness -> the principled and dielectric inputs."""
    import mitsuba as mi

    spec = bridge.MaterialSpec("Iris_L", diffuse=(0.2, 0.3, 0.4), roughness=0.4, metallic=0.25, ior=1.4)
    principled = bridge.preview_bsdf(mi, spec)["bsdf"]
    assert principled["metallic"] == 0.25 and principled["specular"] == pytest.approx(((0.4 / 2.4) ** 2) / 0.08)
    workflow = bridge.preview_bsdf(mi, bridge.MaterialSpec("Sclera", specular_colour=(0.04, 0.04, 0.04)))["bsdf"]
    assert workflow["metallic"] == 0.0 and workflow["specular"] == pytest.approx(0.5)
    assert bridge.preview_bsdf(mi, bridge.MaterialSpec("Cornea", opacity=0.0, ior=1.376, roughness=0.0)) == \
        {"type": "dielectric", "int_ior": 1.376, "ext_ior": 1.0}
    rough = bridge.preview_bsdf(mi, bridge.MaterialSpec("Tear", opacity=0.5, ior=1.33, roughness=0.2))
    assert rough["type"] == "roughdielectric" and rough["alpha"] == pytest.approx(0.04)


def test_disk_point_and_colour_temperature_lights():
    import mitsuba as mi

    stage = scenes.new_stage()
    disk = UsdLux.DiskLight.Define(stage, "/Disk")
    disk.CreateRadiusAttr(10.0)
    disk.CreateIntensityAttr(4.0)
    disk.CreateNormalizeAttr(True)
    bulb = UsdLux.SphereLight.Define(stage, "/Point")
    bulb.CreateRadiusAttr(2.0)
    bulb.CreateTreatAsPointAttr(True)
    bulb.CreateIntensityAttr(8.0)
    warm = UsdLux.RectLight.Define(stage, "/Warm")
    warm.CreateEnableColorTemperatureAttr(True)
    warm.CreateColorTemperatureAttr(3000.0)
    lights = bridge._light_dicts(mi, stage, Usd.TimeCode.Default(), UsdGeom.XformCache())
    assert lights["light_0"]["type"] == "disk" and lights["light_0"]["flip_normals"]
    assert np.allclose(lights["light_0"]["emitter"]["radiance"]["value"], 4.0 / (math.pi * 100))
    assert lights["light_1"]["type"] == "point"
    assert np.allclose(lights["light_1"]["intensity"]["value"], 8.0 * math.pi * 4.0)   # L * pi r^2
    rgb = np.array(lights["light_2"]["emitter"]["radiance"]["value"])
    assert np.allclose(rgb, np.asarray(UsdLux.BlackbodyTemperatureAsRgb(3000.0))) and rgb[0] > rgb[2]


def test_lights_are_sampled_in_proportion_to_their_estimated_irradiance():
    """Emitter sampling weights (bridge._set_sampling_weights): a bright rect light facing the
    mesh gets 1, a dim dome its pi L share, a rect light facing away the floor (unbiasedness: the
    light tests above render to their analytic radiance with these weights)."""
    import mitsuba as mi

    stage = scenes.new_stage()
    scenes.add_mesh(stage, "/Quad", *scenes.quad(100.0, 100.0))                 # faces +Z, centre at the origin
    scenes.add_rect_light(stage, "/Lights/Key", size=(20.0, 20.0), intensity=100.0, translate=(0.0, 0.0, 400.0))
    scenes.add_rect_light(stage, "/Lights/Back", size=(20.0, 20.0), intensity=100.0, translate=(0.0, 0.0, 400.0),
                          rotate=(0.0, 180.0, 0.0))                              # emits along +Z: away from the quad
    UsdLux.DomeLight.Define(stage, "/Lights/Sky").CreateIntensityAttr(0.01)
    lights = bridge._light_dicts(mi, stage, Usd.TimeCode.Default(), UsdGeom.XformCache())
    key, back, sky = (lights[f"light_{i}"] for i in range(3))
    e_key = 100.0 * 400.0 / 400.0 ** 2                                           # L A cos / d^2
    assert key["emitter"]["sampling_weight"] == pytest.approx(1.0)
    assert sky["sampling_weight"] == pytest.approx(math.pi * 0.01 / e_key)
    assert back["emitter"]["sampling_weight"] == pytest.approx(bridge.MIN_SAMPLING_SHARE)


# --------------------------------------------------------------------------- retarget (another stage, same scene)


def _face_like_stage(tmp_path, name: str, seed: int, shift=(0.0, 0.0, 0.0), key_x=0.0, texture_size=8,
                     textured=True) -> Usd.Stage:
    """A textured ball (the same topology and UV layout for every ``name``; its points, texels and
    placement differ with ``seed`` / ``shift``), a key RectLight aimed from ``key_x``, a fill
    SphereLight and a dome -- the shape of two faces' stimulus stages."""
    rng = np.random.default_rng(seed)
    texture = tmp_path / f"{name}.png"
    Image.fromarray(rng.integers(0, 256, (texture_size, texture_size, 3)).astype(np.uint8), "RGB").save(texture)
    stage = scenes.new_stage()
    scenes.add_camera(stage, translate=(0, 0, 300), focal=50, aperture=(36, 36))
    look = scenes.add_material(stage, "/Looks/Skin", texture=texture if textured else None, diffuse=(0.6, 0.4, 0.3),
                               roughness=0.5)
    points, faces, uv = scenes.uv_sphere(30.0, 12, 24)
    points = points * (1.0 + 0.05 * rng.standard_normal(points.shape)) + np.asarray(shift)
    scenes.add_mesh(stage, "/Head", points, faces, uv, material=look)
    scenes.add_rect_light(stage, size=(120.0, 120.0), intensity=4.0, translate=(key_x, 40.0, 350.0),
                          rotate=(-6.0, math.degrees(math.atan2(key_x, 350.0)), 0.0))
    fill = UsdLux.SphereLight.Define(stage, "/Lights/Fill")
    fill.CreateRadiusAttr(25.0)
    fill.CreateIntensityAttr(2.0)
    UsdGeom.XformCommonAPI(fill).SetTranslate(Gf.Vec3d(-200.0 + key_x, 0.0, 300.0))
    UsdLux.DomeLight.Define(stage, "/Lights/Sky").CreateIntensityAttr(0.2)
    return stage


def test_retarget_shows_another_stage_exactly_as_a_new_scene_would(tmp_path):
    """The serve scene reuse: a stage of the same structure (other points, texels, light aim) is
    swapped into a built scene; its image is the new scene's, bit for bit, and switching back
    gives the first image again. Another structure (no texture; photoreal) is refused, and the
    scene is left as it was."""
    options = RenderOptions(width=24, height=24, spp=4, seed=3)
    a = _face_like_stage(tmp_path, "a", 1)
    b = _face_like_stage(tmp_path, "b", 2, shift=(4.0, -3.0, 2.0), key_x=60.0)
    renderer = StageRenderer(a, options)
    image_a = renderer.render()
    assert renderer.shows(a) and not renderer.shows(b)
    assert renderer.retarget(b)
    image_b = renderer.render()
    assert renderer.shows(b) and renderer.stage is b
    fresh_b = StageRenderer(b, options).render()
    assert image_b.tobytes() == fresh_b.tobytes()
    assert not np.array_equal(image_a, image_b)
    assert renderer.retarget(a) and renderer.render().tobytes() == image_a.tobytes()
    plain = _face_like_stage(tmp_path, "plain", 3, textured=False)
    bigger = _face_like_stage(tmp_path, "bigger", 4, texture_size=16)
    for other in (plain, bigger):
        assert not renderer.retarget(other) and renderer.stage is a
    assert renderer.render().tobytes() == image_a.tobytes()
    photoreal = StageRenderer(a, RenderOptions(width=8, height=8, spp=1, quality="photoreal"))
    assert not photoreal.retarget(b)


def test_integer_textures_decode_through_a_table_as_the_formula_does(tmp_path):
    """load_texture decodes 8- and 16-bit texels by table look-up: the same float32 values as
    IEC 61966-2-1 on value / max, texel by texel."""
    rng = np.random.default_rng(0)
    eight = rng.integers(0, 256, (5, 7, 3)).astype(np.uint8)
    Image.fromarray(eight, "RGB").save(tmp_path / "eight.png")
    sixteen = rng.integers(0, 65536, (5, 7)).astype(np.uint16)
    Image.fromarray(sixteen).save(tmp_path / "sixteen.png")
    for file, raw, top in (("eight.png", eight, 255.0), ("sixteen.png", sixteen, 65535.0)):
        expected = colour.srgb_decode(raw.astype(np.float64) / top).astype(np.float32)
        if expected.ndim == 2:
            expected = np.repeat(expected[..., None], 3, axis=2)
        got = bridge.load_texture(str(tmp_path / file), "sRGB")
        assert got.dtype == np.float32 and got.tobytes() == expected.tobytes()
        first = raw if raw.ndim == 2 else raw[..., 0]
        raw_values = bridge.load_texture(str(tmp_path / file), "raw")
        assert raw_values[..., 0].tobytes() == (first / top).astype(np.float32).tobytes()


def test_light_kinds_compare_transforms_and_environment_maps_by_value():
    """What retarget compares of two stages' lights: equal dome rotations and environment texels
    are equal (not the Python objects), another rotation is not."""
    import mitsuba as mi

    def dome(angle, value=0.5):
        return {"light_0": {"type": "envmap", "bitmap": mi.Bitmap(np.full((2, 4, 3), value, np.float32)),
                            "to_world": mi.ScalarTransform4f().rotate([0, 1, 0], angle)}}

    assert bridge._light_kinds(dome(10.0)) == bridge._light_kinds(dome(10.0))
    assert bridge._light_kinds(dome(10.0)) != bridge._light_kinds(dome(20.0))
    assert bridge._light_kinds(dome(10.0)) != bridge._light_kinds(dome(10.0, 0.25))
