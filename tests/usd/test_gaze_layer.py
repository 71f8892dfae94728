"""The rig's eyes and gaze in USD (pipeline.usd.gaze_layer, issue 9 items 4-8): layout and
validation, the visual axis through the target in stage space (UsdGeom.XformCache on the written
file, a posed head included), vergence, camera and fixation-sequence targets, lids on the
AU timeline with blinks on top, the CLI, and one message test per bad input."""

from __future__ import annotations

import shutil
import warnings

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.model import eye_socket as es
from pipeline.model.gaze import GazeError, GazeRules
from pipeline.model.rig import RigHead
from pipeline.usd import gaze_layer as gl
from pipeline.usd import rig_layer as rl
from pipeline.usd.plugin import EYE_API, EYES_API, GAZE_API
from pipeline.usd.validate import validation_errors
from tests.usd.test_rig_layer import procedural_png

#: The visual axis must pass this close to the target (issue 9 validity), mm.
AXIS_TOLERANCE_MM = 0.1
#: Vergence against 2 atan(IPD / 2d) for targets straight ahead, degrees.
VERGENCE_TOLERANCE_DEG = 0.05

BLINK = {0: {}, 3: {"AU45": 0.5}, 5: {"AU45": 1.0}, 7: {"AU45": 0.5}, 10: {}}


@pytest.fixture(scope="module")
def rig_with_eyes(anny):
    from pipeline.assets.expression import load_expression_model

    generic = load_expression_model(None)
    mask = generic.regions["eyes"]
    s = es.socket_spheres(generic.vertices, mask)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return es.fit_rig_eyes(RigHead.from_expression_model(generic), mask, generic.landmark_ids,
                               0.5 * (s["L"].radius + s["R"].radius), step_deg=22.5)


@pytest.fixture(scope="module")
def rig_master(rig_with_eyes, tmp_path_factory):
    head, eyes = rig_with_eyes
    return rl.write_rig_layer(tmp_path_factory.mktemp("rig") / "rig.usdc", head, procedural_png(), BLINK, fps=30,
                              eyes=eyes)


@pytest.fixture()
def rig_file(rig_master, tmp_path):
    """A private copy of the written rig (layer + textures) per test."""
    shutil.copytree(rig_master.parent, tmp_path / "rig")
    return tmp_path / "rig" / rig_master.name


def _miss(pose, target) -> float:
    """Distance (mm) of ``target`` from the eye's visual axis (a ray from the centre)."""
    d = np.asarray(target, np.float64) - pose.centre
    return float(np.linalg.norm(np.cross(d, pose.visual_axis)))


def test_layout_materials_and_validation(rig_master, rig_with_eyes):
    head, eyes = rig_with_eyes
    assert validation_errors(rig_master) == []
    stage = Usd.Stage.Open(str(rig_master))
    group = stage.GetPrimAtPath("/Rig/Eyes")
    assert group.IsA(UsdGeom.Xform) and group.HasAPI(EYES_API)
    assert not UsdGeom.Xformable(group).GetOrderedXformOps()
    assert group.GetAttribute(gl.IPD).Get() == pytest.approx(eyes.interpupillary_mm)
    assert group.GetAttribute(gl.MIN_CLEARANCE).Get() >= es.DEFAULT_CLEARANCE_MM - 1e-6
    head_mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Rig/Head"))
    assert len(head_mesh.GetPointsAttr().Get()) == head.n_vertices == 4286   # no eyeball helpers
    for side in "LR":
        eye = stage.GetPrimAtPath(f"/Rig/Eyes/Eye_{side}")
        assert eye.HasAPI(EYE_API) and eye.HasAPI(GAZE_API)
        assert eye.GetAttribute("faceStim:eye:side").Get() == side
        ops = UsdGeom.Xformable(eye).GetOrderedXformOps()
        assert [op.GetOpType() for op in ops] == [UsdGeom.XformOp.TypeTranslate, UsdGeom.XformOp.TypeOrient]
        np.testing.assert_allclose(ops[0].Get(), eyes.centres[side], atol=1e-6)
        assert ops[1].GetAttr().GetTimeSamples() == [0.0]
        for part in ("Sclera", "Iris", "Pupil", "Cornea"):
            assert stage.GetPrimAtPath(f"/Rig/Eyes/Eye_{side}/{part}").IsA(UsdGeom.Mesh)
        cornea, _ = UsdShade.MaterialBindingAPI(stage.GetPrimAtPath(f"/Rig/Eyes/Eye_{side}/Cornea")).ComputeBoundMaterial()
        assert cornea.GetPath() == Sdf.Path("/Rig/Looks/Cornea")
        surface = UsdShade.Shader(cornea.GetPrim().GetChild("PreviewSurface"))
        assert surface.GetInput("opacity").Get() == 0.0
        assert surface.GetInput("ior").Get() == pytest.approx(1.376)
        assert surface.GetInput("roughness").Get() <= 0.02
        assert surface.GetInput("useSpecularWorkflow").Get() == 0
        iris, _ = UsdShade.MaterialBindingAPI(stage.GetPrimAtPath(f"/Rig/Eyes/Eye_{side}/Iris")).ComputeBoundMaterial()
        assert iris.GetPath() == Sdf.Path(f"/Rig/Looks/Iris_{side}")
        texture = UsdShade.Shader(iris.GetPrim().GetChild("Texture")).GetInput("file").Get()
        assert texture.resolvedPath and texture.resolvedPath.endswith(f"rig_iris_{side}.png")
        assert gl.iris_texture_path(rig_master, side).read_bytes().startswith(b"\x89PNG")
    sclera, _ = UsdShade.MaterialBindingAPI(stage.GetPrimAtPath("/Rig/Eyes/Eye_L/Sclera")).ComputeBoundMaterial()
    assert sclera.GetPath() == Sdf.Path("/Rig/Looks/Sclera")


def test_written_rig_looks_straight_ahead_at_1_m(rig_master):
    poses = gl.read_gaze(rig_master, 0)
    cyclopean = 0.5 * (poses["L"].centre + poses["R"].centre)
    target = cyclopean + [0.0, 0.0, 1000.0]
    for pose in poses.values():
        np.testing.assert_allclose(pose.target, target, atol=1e-3)
        assert _miss(pose, target) < AXIS_TOLERANCE_MM
        assert pose.torsion_deg == pytest.approx(0.0, abs=1e-9)
        assert pose.elevation_deg == pytest.approx(0.0, abs=1e-9)
    ipd = np.linalg.norm(poses["L"].centre - poses["R"].centre)
    stage = Usd.Stage.Open(str(rig_master))
    vergence = stage.GetPrimAtPath("/Rig/Eyes").GetAttribute(gl.VERGENCE).Get(0)
    assert vergence == pytest.approx(np.degrees(2 * np.arctan(ipd / 2000.0)), abs=VERGENCE_TOLERANCE_DEG)


def test_fifty_random_targets_hit_in_stage_space_on_a_posed_head(rig_master):
    """The rig referenced under a turned, moved head: head-space targets are converted, and the
    visual axes from UsdGeom.XformCache pass within 0.1 mm of the stage-space point."""
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, 0.001)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    face = UsdGeom.Xform.Define(stage, "/World/Face")
    face.AddTranslateOp().Set(Gf.Vec3d(120.0, -40.0, 300.0))
    face.AddRotateXYZOp().Set(Gf.Vec3f(8.0, -25.0, 4.0))
    face.GetPrim().GetReferences().AddReference(str(rig_master))
    rng = np.random.default_rng(7)
    head = np.array(UsdGeom.XformCache(0).GetLocalToWorldTransform(stage.GetPrimAtPath("/World/Face/Eyes")))
    worst, n = 0.0, 0
    while n < 50:
        near = n < 25
        d = rng.uniform(200, 1000) if near else rng.uniform(2000, 20000)
        az, el = np.radians(rng.uniform(-40, 40)), np.radians(rng.uniform(-45, 30))
        p_head = np.array([0.0, 35.0, -9.3]) + d * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = gl.author_gaze(stage, target=p_head, space="head", times=[0])
        if result.clamped.any():
            continue
        expected = np.append(p_head, 1.0) @ head[:, :3]
        np.testing.assert_allclose(result.targets[0], expected, atol=1e-6)
        for pose in gl.read_gaze(stage, 0).values():
            worst = max(worst, _miss(pose, expected))
        n += 1
    assert worst < AXIS_TOLERANCE_MM


def test_stage_space_target_and_vergence_in_depth(rig_file):
    poses = gl.read_gaze(rig_file, 0)
    cyclopean = 0.5 * (poses["L"].centre + poses["R"].centre)
    ipd = np.linalg.norm(poses["L"].centre - poses["R"].centre)
    for d in (200.0, 400.0, 1000.0, 5000.0):
        result = gl.author_gaze(rig_file, target=cyclopean + [0, 0, d], space="stage", save=False)
        assert result.vergence_deg[0] == pytest.approx(np.degrees(2 * np.arctan(ipd / (2 * d))),
                                                       abs=VERGENCE_TOLERANCE_DEG)
    result = gl.author_gaze(rig_file, angles=(20.0, -15.0, 500.0))
    assert result.path == rig_file
    target = gl.read_gaze(rig_file, 0)["L"].target
    for pose in gl.read_gaze(rig_file, 0).values():
        assert _miss(pose, target) < AXIS_TOLERANCE_MM
    assert validation_errors(rig_file) == []


def test_camera_target(rig_master):
    stage = Usd.Stage.CreateInMemory()
    stage.GetRootLayer().subLayerPaths.append(str(rig_master))
    camera = UsdGeom.Camera.Define(stage, "/Camera")
    camera.AddTranslateOp().Set(Gf.Vec3d(150.0, 80.0, 700.0))
    gl.author_gaze(stage, camera=True, times=[0])
    for pose in gl.read_gaze(stage, 0).values():
        assert _miss(pose, [150.0, 80.0, 700.0]) < AXIS_TOLERANCE_MM
    gl.author_gaze(stage, camera="/Camera", times=[0])
    with pytest.raises(InputError, match="no camera prim /Nowhere in the stage"):
        gl.author_gaze(stage, camera="/Nowhere", times=[0])


def test_sequence_lids_and_blinks_share_one_timeline(rig_file):
    """Fixations with saccades, lids following a downward gaze, the blink on top; authored twice,
    the lids are not added twice."""
    poses = gl.read_gaze(rig_file, 0)
    cyc = 0.5 * (poses["L"].centre + poses["R"].centre)
    down = cyc + 800.0 * np.array([0.0, -np.sin(np.radians(30)), np.cos(np.radians(30))])
    fixations = [(0.0, cyc + [0, 0, 1000]), (0.4, down)]
    first = gl.author_gaze(rig_file, fixations=fixations, fps=30, times=[0])
    again = gl.author_gaze(rig_file, fixations=fixations, fps=30, times=[0])
    np.testing.assert_array_equal(first.times, again.times)
    stage = Usd.Stage.Open(str(rig_file))
    anim = UsdSkel.Animation(stage.GetPrimAtPath("/Rig/Skeleton/Animation"))
    tokens = [str(t) for t in anim.GetBlendShapesAttr().Get()]
    attr = anim.GetBlendShapeWeightsAttr()
    times = attr.GetTimeSamples()
    assert set(BLINK) <= set(times) and set(first.times) <= set(times)
    orient = stage.GetPrimAtPath("/Rig/Eyes/Eye_L").GetAttribute("xformOp:orient")
    assert orient.GetTimeSamples() == list(first.times)
    w = {t: dict(zip(tokens, attr.Get(t))) for t in times}
    # looking 30 deg down after the blink: the lids follow (AU64 on each side); the blink is intact
    end = max(first.times)
    assert end > 10
    assert w[end]["AU64_L"] == pytest.approx(30.0 / 37.0, abs=0.02) and w[end]["AU05_L"] == 0.0
    assert w[3.0]["AU45"] == pytest.approx(0.5) and w[5.0]["AU45"] == pytest.approx(1.0)
    assert w[0.0]["AU64_L"] == 0.0
    lids = stage.GetPrimAtPath("/Rig/Eyes").GetAttribute(gl.LID_WEIGHTS)
    assert lids.GetTimeSamples() == times
    # held down gaze: the lid weight halves under half a blink and is gone under a full one
    gl.author_gaze(rig_file, angles=(0.0, -30.0, 800.0), times=[0])
    stage = Usd.Stage.Open(str(rig_file))
    attr = UsdSkel.Animation(stage.GetPrimAtPath("/Rig/Skeleton/Animation")).GetBlendShapeWeightsAttr()
    w = {t: dict(zip(tokens, attr.Get(t))) for t in attr.GetTimeSamples()}
    full = w[0.0]["AU64_L"]
    assert full == pytest.approx(30.0 / 37.0, abs=0.02)
    assert w[3.0]["AU64_L"] == pytest.approx(0.5 * full, abs=1e-5)
    assert w[5.0]["AU64_L"] == pytest.approx(0.0, abs=1e-6) and w[5.0]["AU45"] == pytest.approx(1.0)
    # straight ahead again: lids back to the blink alone
    gl.author_gaze(rig_file, angles=(0.0, 0.0, 1000.0), times=[0])
    stage = Usd.Stage.Open(str(rig_file))
    attr = UsdSkel.Animation(stage.GetPrimAtPath("/Rig/Skeleton/Animation")).GetBlendShapeWeightsAttr()
    for t, weights in BLINK.items():
        row = dict(zip(tokens, attr.Get(t)))
        assert row["AU45"] == pytest.approx(weights.get("AU45", 0.0))
        assert row["AU64_L"] == pytest.approx(0.0, abs=1e-6) and row["AU05_L"] == pytest.approx(0.0, abs=1e-6)


def test_bad_requests_name_the_problem_and_write_nothing(rig_file, tmp_path):
    before = rig_file.read_bytes()
    with pytest.raises(GazeError, match=r"rig.usdc: gaze target \(0.0, 0.0, -100.0\) mm is behind the eyes or "
                                        r"inside the head"):
        gl.author_gaze(rig_file, target=(0.0, 0.0, -100.0))
    with pytest.raises(InputError, match="give exactly one of target, angles, camera, fixations "
                                         r"\(got target, angles\)"):
        gl.author_gaze(rig_file, target=(0, 0, 500), angles=(0, 0))
    with pytest.raises(InputError, match="no camera in the stage to look at"):
        gl.author_gaze(rig_file, camera=True)
    with pytest.raises(InputError, match="a fixation sequence needs fps"):
        gl.author_gaze(rig_file, fixations=[(0.0, (0, 0, 500))])
    assert rig_file.read_bytes() == before
    plain = rl.write_rig_layer(tmp_path / "plain.usda", RigHead(
        vertices=np.eye(3), faces=np.array([[0, 1, 2]]), aus={"AU01": np.zeros((3, 3))}), procedural_png())
    with pytest.raises(InputError, match=r"plain.usda: 0 sets of eyes \(FaceStimEyesAPI\) under / \(a rig without "
                                         r"eyes: rewrite it with `facestim rig`\)"):
        gl.author_gaze(plain, angles=(0, 0))
    with pytest.raises(InputError, match="no such rig or stage file"):
        gl.author_gaze(tmp_path / "missing.usdc", angles=(0, 0))


def test_clamped_angles_warn_and_are_recorded(rig_file, caplog):
    result = gl.author_gaze(rig_file, angles=(60.0, 0.0, 1000.0), rules=GazeRules(), save=False)
    assert result.clamped.all()
    assert "beyond the horizontal limit +-45 deg" in caplog.text


# --------------------------------------------------------------------------- the CLI


def test_cli_gaze_target_angles_and_sequence(rig_file, tmp_path, capsys):
    assert main(["gaze", str(rig_file), "--angles", "10,-5,800"]) == 0
    assert "vergence" in capsys.readouterr().out
    assert main(["gaze", str(rig_file), "--target", "0,30,600", "--time", "2"]) == 0
    toml = tmp_path / "seq.toml"
    toml.write_text('fps = 60\n[[fixation]]\ntime = 0.0\ntarget = [0, 35, 1000]\n'
                    '[[fixation]]\ntime = 0.4\nangles = [15, -10, 600]\n', encoding="utf-8")
    assert main(["gaze", str(rig_file), "--sequence", str(toml)]) == 0
    out = capsys.readouterr().out
    assert "time codes 0-" in out
    stage = Usd.Stage.Open(str(rig_file))
    samples = stage.GetPrimAtPath("/Rig/Eyes/Eye_R").GetAttribute("xformOp:orient").GetTimeSamples()
    assert len(samples) > 20 and samples[1] - samples[0] == pytest.approx(0.5)   # 60 fps on a 30 fps stage
    csv = tmp_path / "seq.csv"
    csv.write_text("# fixations\ntime,azimuth,elevation,distance\n0,0,0,1000\n0.5,-20,10,700\n", encoding="utf-8")
    assert main(["gaze", str(rig_file), "--sequence", str(csv), "--fps", "30"]) == 0
    assert validation_errors(rig_file) == []


@pytest.mark.parametrize("args, message", [
    (["--target", "0,0"], "--target '0,0' must be three numbers x,y,z (mm)"),
    (["--angles", "a,b"], "--angles 'a,b' must be az,el or az,el,distance (degrees, mm)"),
    (["--target", "0,0,-50"], "gaze target (0.0, 0.0, -50.0) mm is behind the eyes or inside the head"),
    (["--camera"], "no camera in the stage to look at"),
    (["--camera-prim", "/Cam"], "no camera prim /Cam in the stage"),
])
def test_cli_bad_input_exits_2_with_one_line(rig_file, args, message, capsys):
    before = rig_file.read_bytes()
    assert main(["gaze", str(rig_file), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert rig_file.read_bytes() == before


@pytest.mark.parametrize("text, suffix, message", [
    ("[[fixation]]\ntime = 0\n", ".toml", "fixation 0: needs a time and exactly one of target, angles"),
    ("fps = 30\nspeed = 2\n", ".toml", "unknown key 'speed'"),
    ("[[fixation]]\ntime = -1\ntarget = [0, 0, 500]\n", ".toml", "fixation 0: time -1 must be a number of seconds"),
    ("time,x,y\n0,0,0\n", ".csv", "header 'time,x,y' must be time,x,y,z or time,azimuth,elevation,distance"),
    ("time,x,y,z\n0,0,zero,500\n", ".csv", "fixation 0 (row 2): '0,0,zero,500' is not four numbers"),
    ("[[fixation]]\ntime = 0.5\ntarget = [0, 35, 900]\n[[fixation]]\ntime = 0.2\ntarget = [0, 35, 500]\n", ".toml",
     "fixation 1 at 0.2 s does not come after fixation 0 at 0.5 s"),
])
def test_cli_bad_sequence_files(rig_file, tmp_path, text, suffix, message, capsys):
    path = tmp_path / f"seq{suffix}"
    path.write_text(text, encoding="utf-8")
    before = rig_file.read_bytes()
    assert main(["gaze", str(rig_file), "--sequence", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert rig_file.read_bytes() == before


def test_gaze_variants_in_a_stimulus_stage(rig_master):
    """What the design layer does: gaze variants authored in variant edit contexts of a stage that
    references the rig; each selection composes its own orientations and lids; UsdSkel still
    skins the head."""
    stage = Usd.Stage.CreateInMemory()
    face = stage.DefinePrim("/Stimulus/Face")
    face.GetReferences().AddReference(str(rig_master))
    variants = face.GetVariantSets().AddVariantSet("gaze")
    asked = {"ahead": (0.0, 0.0, 1000.0), "down": (0.0, -25.0, 600.0), "left": (30.0, 0.0, 800.0)}
    for name, angles in asked.items():
        variants.AddVariant(name)
        variants.SetVariantSelection(name)
        with variants.GetVariantEditContext():
            gl.author_gaze(stage, angles=angles, times=[0])
    anim = UsdSkel.Animation(stage.GetPrimAtPath("/Stimulus/Face/Skeleton/Animation"))
    tokens = [str(t) for t in anim.GetBlendShapesAttr().Get()]
    for name, (az, el, _) in asked.items():
        variants.SetVariantSelection(name)
        poses = gl.read_gaze(stage, 0)
        for pose in poses.values():
            assert _miss(pose, pose.target) < AXIS_TOLERANCE_MM
            assert pose.elevation_deg == pytest.approx(el, abs=0.1)
        weights = dict(zip(tokens, anim.GetBlendShapeWeightsAttr().Get(0)))
        assert (weights["AU64_L"] > 0.5) == (name == "down")
    root = UsdSkel.Root(stage.GetPrimAtPath("/Stimulus/Face"))
    cache = UsdSkel.Cache()
    assert cache.Populate(root, Usd.TraverseInstanceProxies())
    targets = [str(t.GetPrim().GetPath()) for b in cache.ComputeSkelBindings(root, Usd.TraverseInstanceProxies())
               for t in b.GetSkinningTargets()]
    assert targets == ["/Stimulus/Face/Head"]


def test_cli_clamp_moves_a_target_behind_the_eyes_with_a_warning(rig_file, caplog):
    assert main(["gaze", str(rig_file), "--target", "0,35,-100", "--clamp"]) == 0
    assert "behind the eyes or inside the head" in caplog.text and "clamped to z" in caplog.text
    caplog.clear()
    assert main(["gaze", str(rig_file), "--angles", "70,0"]) == 0
    assert "beyond the horizontal limit +-45 deg; clamped to the limit" in caplog.text
    assert Usd.Stage.Open(str(rig_file)).GetPrimAtPath("/Rig/Eyes/Eye_L").GetAttribute(gl.CLAMPED).Get(0)
