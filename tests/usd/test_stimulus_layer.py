"""stimulus.usda (pipeline.usd.stimulus_layer): validation, and plain pxr composition of every
variant selection gives the expected blendShapeWeights, camera transform, head pose and lights --
what another USD tool opening the file sees."""

from __future__ import annotations

import numpy as np
import pytest

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.geometry.viewpoint import look_at, orbit_position
from pipeline.model.facs import resolve
from pipeline.render.design import Row, parse_design
from pipeline.usd import stimulus_layer as sl
from pipeline.usd.validate import validation_errors
from pxr import Usd, UsdGeom, UsdLux, UsdRender, UsdSkel
from tests.stimulus_rigs import IDENTITIES, make_rigs

DESIGN = '''
name = "st"
identities = ["face_a", "face_b"]
[expressions]
neutral = "neutral"
smile = "6C+12E"
left_smile = "12L"
[poses]
upright = {}
turned = {yaw = 20}
[views]
frontal = {}
left30 = {azimuth = 30, distance = 900}
[lighting.studio]
key = {type = "RectLight", position = [-300, 300, 600], size = [200, 100], intensity = 20}
[lighting.dim]
fill = {type = "SphereLight", position = [300, 0, 600], radius = 40, intensity = 3}
sky = {type = "DomeLight", intensity = 0.2}
[render]
resolution = [48, 32]
spp = 8
seed = 7
'''


@pytest.fixture(scope="module")
def project(anny, tmp_path_factory):
    return make_rigs(tmp_path_factory.mktemp("stimulus"))


@pytest.fixture(scope="module")
def written(project):
    design = parse_design(DESIGN, project.root / "st.toml")
    rigs = sl.inspect_rigs({i: project.rig_layer(i) for i in design.identities}, design.path)
    path = sl.write_stimulus_layer(project.stimulus_layer("st"), design, rigs)
    return design, rigs, path


def _open(path, **selection):
    stage = Usd.Stage.Open(str(path))
    sets = stage.GetPrimAtPath("/Stimulus").GetVariantSets()
    for name, value in selection.items():
        sets.SetSelection(name, value)
    return stage


def test_layer_validates_and_references_the_rigs_relatively(written, project):
    design, rigs, path = written
    assert path == project.root / "stimuli" / "st" / "stimulus.usda"
    assert validation_errors(path) == []
    text = path.read_text()
    assert "@../../faces/face_a/rig.usdc@" in text and "@../../faces/face_b/rig.usdc@" in text
    stage = Usd.Stage.Open(str(path))
    assert stage.GetDefaultPrim().GetPath() == sl.ROOT
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.001
    sets = stage.GetPrimAtPath("/Stimulus").GetVariantSets()
    assert set(sets.GetNames()) == set(sl.VARIANT_SETS)
    assert sets.GetVariantSet("expression").GetVariantNames() == ["left_smile", "neutral", "smile"]
    assert not rigs.eyes


@pytest.mark.parametrize("expression", ["neutral", "smile", "left_smile"])
@pytest.mark.parametrize("identity", IDENTITIES)
def test_expression_variant_gives_the_weights_on_the_rig(written, identity, expression):
    design, rigs, path = written
    stage = _open(path, identity=identity, expression=expression)
    anim = UsdSkel.Animation(stage.GetPrimAtPath(sl.ANIMATION))
    tokens = [str(t) for t in anim.GetBlendShapesAttr().Get()]
    expected = resolve(dict(design.expressions[expression].weights), tokens)
    for time in (Usd.TimeCode(0), Usd.TimeCode(5), Usd.TimeCode.Default()):
        weights = dict(zip(tokens, np.asarray(anim.GetBlendShapeWeightsAttr().Get(time), float)))
        assert {t: w for t, w in weights.items() if w} == pytest.approx(expected)
    if expression == "left_smile":
        assert expected == {"AU12_L": 1.0}  # the rig's sided token, not its bilateral one


def test_identity_variant_brings_that_rigs_head(written, project):
    design, rigs, path = written
    for identity in IDENTITIES:
        stage = _open(path, identity=identity)
        head = UsdGeom.Mesh(stage.GetPrimAtPath(sl.HEAD))
        rig = Usd.Stage.Open(str(project.rig_layer(identity)))
        expected = np.asarray(UsdGeom.Mesh(rig.GetPrimAtPath("/Rig/Head")).GetPointsAttr().Get())
        assert np.array_equal(np.asarray(head.GetPointsAttr().Get()), expected)
        assert stage.GetPrimAtPath(sl.FACE).IsA(UsdSkel.Root)  # the rig's SkelRoot type comes through


def test_view_variant_orbits_the_head_centre(written):
    design, rigs, path = written
    centre = rigs.centre
    for view, az, distance in (("frontal", 0, 700), ("left30", 30, 900)):
        stage = _open(path, view=view)
        camera = UsdGeom.Camera(stage.GetPrimAtPath(sl.CAMERA))
        m = np.array(camera.ComputeLocalToWorldTransform(Usd.TimeCode(0)))
        assert m == pytest.approx(look_at(orbit_position(centre, az, 0, distance), centre), abs=1e-9)
        position = m[3, :3]
        assert np.linalg.norm(position - centre) == pytest.approx(distance)
        forward = -m[2, :3]  # USD cameras look down -Z
        assert forward == pytest.approx((centre - position) / distance, abs=1e-9)
    assert position[0] > centre[0]  # left30: azimuth + goes to the subject's left (+X)
    gf = camera.GetCamera(Usd.TimeCode(0))
    assert gf.focalLength == pytest.approx(50) and gf.verticalAperture == pytest.approx(20)
    assert gf.horizontalAperture == pytest.approx(30)  # 48 x 32 pixels
    assert tuple(camera.GetClippingRangeAttr().Get()) == (10, 10000)


def test_pose_variant_turns_the_head_about_the_centre(written):
    design, rigs, path = written
    stage = _open(path, pose="turned")
    m = np.array(UsdGeom.Xformable(stage.GetPrimAtPath(sl.FACE)).ComputeLocalToWorldTransform(0))
    centre = rigs.centre
    assert np.append(centre, 1) @ m == pytest.approx(np.append(centre, 1))
    nose = np.array([0.0, 0.0, 1.0, 0.0]) @ m
    assert nose[:3] == pytest.approx([np.sin(np.radians(20)), 0, np.cos(np.radians(20))])  # toward +X


def test_lighting_variant_defines_its_lights_and_render_settings(written):
    design, rigs, path = written
    stage = _open(path, lighting="studio")
    key = UsdLux.RectLight(stage.GetPrimAtPath(sl.LIGHTS.AppendChild("key")))
    assert key and key.GetWidthAttr().Get() == 200 and key.GetIntensityAttr().Get() == 20
    m = np.array(UsdGeom.Xformable(key.GetPrim()).ComputeLocalToWorldTransform(0))
    assert m[3, :3] == pytest.approx([-300, 300, 600])
    assert -m[2, :3] == pytest.approx((rigs.centre - m[3, :3]) / np.linalg.norm(rigs.centre - m[3, :3]))
    assert not stage.GetPrimAtPath(sl.LIGHTS.AppendChild("sky"))
    stage = _open(path, lighting="dim")
    assert UsdLux.DomeLight(stage.GetPrimAtPath(sl.LIGHTS.AppendChild("sky")))
    assert not stage.GetPrimAtPath(sl.LIGHTS.AppendChild("key"))
    settings = UsdRender.Settings(stage.GetPrimAtPath(sl.SETTINGS))
    assert tuple(settings.GetResolutionAttr().Get()) == (48, 32)
    assert sl.render_settings(stage) == {"width": 48, "height": 32, "camera": "/Stimulus/Camera", "spp": 8,
                                         "seed": 7, "quality": "preview"}


def test_select_uses_the_session_layer(written):
    design, rigs, path = written
    before = path.read_bytes()
    stage = Usd.Stage.Open(str(path))
    sl.select(stage, Row("face_b", "smile", "none", "turned", "left30", "dim"))
    sets = stage.GetPrimAtPath("/Stimulus").GetVariantSets()
    assert sets.GetVariantSet("identity").GetVariantSelection() == "face_b"
    assert not stage.GetRootLayer().dirty and path.read_bytes() == before


def test_gaze_factor_on_rigs_without_eyes(written, project):
    design = parse_design(DESIGN + '[gaze]\nleft15 = {azimuth = 15}\n', project.root / "g.toml")
    _, rigs, _ = written
    with pytest.raises(sl.StimulusError, match=r"g.toml: the design has a gaze factor \(left15\) but this rig has "
                                               r"no eyes"):
        sl.build_stimulus_stage(design, rigs, project.stimulus_layer("g"))


def test_au_the_rigs_lack_and_unknown_identity(written, project):
    _, rigs, _ = written
    design = parse_design(DESIGN.replace('smile = "6C+12E"', 'smile = "anger"'), project.root / "a.toml")
    with pytest.raises(sl.StimulusError, match=r"a.toml: expressions.smile: AU23 \(lip tightener\) is not among "
                                               r"the model's \d+ AU blend shapes"):
        sl.build_stimulus_stage(design, rigs, project.stimulus_layer("a"))
    with pytest.raises(sl.StimulusError, match=r"unknown identity 'face_z': no .*faces/face_z/rig.usdc"):
        sl.inspect_rigs({"face_z": project.rig_layer("face_z")}, project.root / "a.toml")


@pytest.fixture(scope="module")
def eyed(anny, tmp_path_factory):
    from tests.stimulus_rigs import add_eyes

    project = make_rigs(tmp_path_factory.mktemp("eyes"))
    add_eyes(project.rig_layer("face_a"))
    add_eyes(project.rig_layer("face_b"), offset=3.0)
    design = parse_design(DESIGN + '[gaze]\nstraight = {}\nleft15 = {azimuth = 15}\npoint = {target = [100, 0, 400]}\n',
                          project.root / "g.toml")
    rigs = sl.inspect_rigs({i: project.rig_layer(i) for i in design.identities}, design.path)
    return design, rigs, sl.write_stimulus_layer(project.stimulus_layer("g"), design, rigs)


@pytest.mark.parametrize("gaze", ["straight", "left15", "point"])
@pytest.mark.parametrize("identity", IDENTITIES)
def test_gaze_variant_aims_each_eye_of_that_identity(eyed, identity, gaze):
    from pipeline.model.gaze import gaze as aim_eyes
    from pipeline.model.gaze import target_from_angles

    design, rigs, path = eyed
    assert validation_errors(path) == []
    stage = _open(path, identity=identity, gaze=gaze)
    assert "gaze" in stage.GetPrimAtPath("/Stimulus").GetVariantSets().GetNames()
    centres = rigs.eye_centres[identity]
    level = design.gaze[gaze]
    target = np.array(level.target) if level.target else target_from_angles(level.azimuth, 0, 700, origin=centres)
    expected = aim_eyes(centres, target)
    for side in "LR":
        eye = stage.GetPrimAtPath(sl.EYES.AppendChild(f"Eye_{side}"))
        for time in (Usd.TimeCode(0), Usd.TimeCode(3)):
            q = eye.GetAttribute("xformOp:orient").Get(time)
            got = np.array([q.GetReal(), *q.GetImaginary()])
            assert got == pytest.approx(expected.rotations[side].quaternion, abs=1e-6)
        m = np.array(UsdGeom.Xformable(eye).ComputeLocalToWorldTransform(Usd.TimeCode(0)))
        assert m[3, :3] == pytest.approx(centres[side])  # the rig's rotation centre is kept
    if gaze == "left15":
        assert expected.rotations["L"].azimuth_deg > 10  # toward the subject's left


def test_lids_follow_vertical_gaze_on_top_of_each_expression(eyed, tmp_path):
    from pipeline.model.gaze import combine_lids, target_from_angles
    from pipeline.model.gaze import gaze as aim_eyes
    from tests.stimulus_rigs import add_eyes

    _, rigs, _ = eyed
    project = make_rigs(tmp_path)
    add_eyes(project.rig_layer("face_a"))
    add_eyes(project.rig_layer("face_b"), offset=3.0)
    design = parse_design(DESIGN.replace('left_smile = "12L"', 'blink = "45:0.5"')
                          + '[gaze]\nahead = {}\ndown = {elevation = -20}\n', tmp_path / "lids.toml")
    rigs = sl.inspect_rigs({i: project.rig_layer(i) for i in design.identities}, design.path)
    path = sl.write_stimulus_layer(project.stimulus_layer("lids"), design, rigs)
    assert validation_errors(path) == []
    lids = aim_eyes(rigs.eye_centres["face_a"], target_from_angles(0, -20, 700, rigs.eye_centres["face_a"])).lid_weights
    assert lids["AU64_L"] > 0.1  # looking down lowers the lids
    for expression in ("smile", "blink"):
        stage = _open(path, identity="face_a", gaze="down", expression=expression)
        anim = UsdSkel.Animation(stage.GetPrimAtPath(sl.ANIMATION))
        tokens = [str(t) for t in anim.GetBlendShapesAttr().Get()]
        got = {t: w for t, w in zip(tokens, np.asarray(anim.GetBlendShapeWeightsAttr().Get(0), float)) if w}
        expected = combine_lids({k: v for k, v in lids.items() if k in tokens},
                                resolve(dict(design.expressions[expression].weights), tokens))
        assert got == pytest.approx({t: w for t, w in expected.items() if w}, abs=1e-6)
        ahead = _open(path, identity="face_a", gaze="ahead", expression=expression)
        anim = UsdSkel.Animation(ahead.GetPrimAtPath(sl.ANIMATION))
        plain_weights = {t: w for t, w in zip(tokens, np.asarray(anim.GetBlendShapeWeightsAttr().Get(0), float)) if w}
        assert plain_weights == pytest.approx(resolve(dict(design.expressions[expression].weights), tokens))


GAZE_DESIGN = '''
name = "gz"
identities = ["face_a", "face_b"]
[expressions]
neutral = "neutral"
smile = "6C+12E"
[gaze]
left15 = {azimuth = 15}
me = {target = "camera"}
point = {target = [40, 60, 650]}
[poses]
upright = {}
turned = {yaw = 20, pitch = -5}
[views]
frontal = {}
left30 = {azimuth = 30}
[render]
resolution = [32, 32]
spp = 4
'''

#: The visual axis must pass this close to the target (issue 9 validity), mm.
AXIS_TOLERANCE_MM = 0.1


@pytest.fixture(scope="module")
def gaze_written(anny, tmp_path_factory):
    from tests.stimulus_rigs import add_eyes

    project = make_rigs(tmp_path_factory.mktemp("stimulus_gaze"))
    for identity, offset in zip(IDENTITIES, (0.0, 1.5)):
        add_eyes(project.rig_layer(identity), offset)
    design = parse_design(GAZE_DESIGN, project.root / "gz.toml")
    rigs = sl.inspect_rigs({i: project.rig_layer(i) for i in design.identities}, design.path)
    return design, rigs, sl.write_stimulus_layer(project.stimulus_layer("gz"), design, rigs)


def _visual_axes(stage):
    """side -> (centre (3,), unit visual axis (3,)) in stage space, from UsdGeom.XformCache."""
    from pipeline.model.gaze import visual_axis

    cache = UsdGeom.XformCache(Usd.TimeCode(0))
    out = {}
    for side in "LR":
        m = np.array(cache.GetLocalToWorldTransform(stage.GetPrimAtPath(sl.EYES.AppendChild(f"Eye_{side}"))))
        axis = visual_axis(side) @ m[:3, :3]
        out[side] = (m[3, :3], axis / np.linalg.norm(axis))
    return out


def _miss(centre, axis, point) -> float:
    d = np.asarray(point, np.float64) - centre
    assert d @ axis > 0  # in front of the eye, not behind it
    return float(np.linalg.norm(np.cross(d, axis)))


def _recorded_target(stage, side):
    from pipeline.usd.gaze_layer import TARGET

    return np.array(stage.GetPrimAtPath(sl.EYES.AppendChild(f"Eye_{side}")).GetAttribute(TARGET).Get())


@pytest.mark.parametrize("pose", ["upright", "turned"])
@pytest.mark.parametrize("view", ["frontal", "left30"])
@pytest.mark.parametrize("identity", IDENTITIES)
def test_gaze_at_the_camera_hits_each_views_camera(gaze_written, identity, view, pose):
    design, rigs, path = gaze_written
    stage = _open(path, identity=identity, gaze="me", view=view, pose=pose, expression="smile")
    camera = np.array(UsdGeom.Camera(stage.GetPrimAtPath(sl.CAMERA)).ComputeLocalToWorldTransform(0))[3, :3]
    anim = UsdSkel.Animation(stage.GetPrimAtPath(sl.ANIMATION))
    weights = dict(zip(anim.GetBlendShapesAttr().Get(), anim.GetBlendShapeWeightsAttr().Get(Usd.TimeCode(0))))
    assert weights["AU12"] == pytest.approx(1.0)  # the expression nested below the view still composes
    for side, (centre, axis) in _visual_axes(stage).items():
        assert _miss(centre, axis, camera) < AXIS_TOLERANCE_MM
        assert _recorded_target(stage, side) == pytest.approx(camera, abs=1e-3)


@pytest.mark.parametrize("pose", ["upright", "turned"])
def test_gaze_target_point_stays_in_the_world_when_the_head_turns(gaze_written, pose):
    design, rigs, path = gaze_written
    stage = _open(path, identity="face_b", gaze="point", view="left30", pose=pose)
    for side, (centre, axis) in _visual_axes(stage).items():
        assert _miss(centre, axis, [40, 60, 650]) < AXIS_TOLERANCE_MM
        assert _recorded_target(stage, side) == pytest.approx([40, 60, 650], abs=1e-3)


def test_gaze_angles_turn_with_the_head_and_record_the_stage_target(gaze_written):
    from pipeline.geometry.viewpoint import head_rotation

    design, rigs, path = gaze_written
    axes = {pose: _visual_axes(_open(path, identity="face_a", gaze="left15", pose=pose))
            for pose in ("upright", "turned")}
    turn = head_rotation(20, -5, 0)
    for side in "LR":
        assert axes["turned"][side][1] == pytest.approx(turn @ axes["upright"][side][1], abs=1e-6)
    # (_open authors the selection in the shared root layer: read each stage before the next opens)
    upright = _recorded_target(_open(path, identity="face_a", gaze="left15", pose="upright"), "L")
    turned = _open(path, identity="face_a", gaze="left15", pose="turned")
    centre = rigs.centre
    assert _recorded_target(turned, "L") == pytest.approx(turn @ (upright - centre) + centre, abs=1e-2)
    for side, (c, axis) in axes["turned"].items():
        assert _miss(c, axis, _recorded_target(turned, side)) < AXIS_TOLERANCE_MM


def test_gaze_layer_validates_and_nests_only_what_depends_on_pose_and_view(gaze_written):
    design, rigs, path = gaze_written
    assert validation_errors(path) == []
    stage = Usd.Stage.Open(str(path))
    layer = stage.GetRootLayer()
    site = sl.ROOT.AppendVariantSelection("identity", "face_a")
    names = {g: sorted(layer.GetPrimAtPath(site.AppendVariantSelection("gaze", g)).variantSetNameList.prependedItems)
             for g in design.gaze}
    assert names == {"left15": ["expression", "pose"], "me": ["pose"], "point": ["pose"]}
    me_turned = site.AppendVariantSelection("gaze", "me").AppendVariantSelection("pose", "turned")
    assert list(layer.GetPrimAtPath(me_turned).variantSetNameList.prependedItems) == ["view"]
