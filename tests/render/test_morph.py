"""Morph videos (pipeline.render.morph): tiny renders (32 x 32, 2 spp) of two rigs written straight
from the generic model. The MP4 read back has exactly the requested frames and rate; the manifest
holds every frame's recipe; the scene is built once; bad morph files are one-line errors and
leave renders/ untouched."""

from __future__ import annotations

import csv
import json
import logging
import shutil
from fractions import Fraction

import numpy as np
import pytest

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.cli import main
from pipeline.model.morph import MorphError
from pipeline.model.rig import evaluate_rig
from pipeline.render import morph as rm
from tests.stimulus_rigs import add_eyes, make_rigs

SPEC = '''
name = "tiny"
frames = 5
fps = 24
outputs = ["mp4", "gif", "png"]
identity = [{t = 0, face = "face_a"}, {t = 1, face = "face_b"}]
expression = [{t = 0, spec = "neutral"}, {t = 1, spec = "1E+12E"}]
gaze = [{t = 0, azimuth = 0}, {t = 1, azimuth = 15}]
pose = [{t = 0}, {t = 1, yaw = 10}]
view = [{t = 0}, {t = 1, azimuth = 20}]
[timing]
brows = [0, 0.5]
[render]
resolution = [32, 32]
spp = 2
'''


@pytest.fixture(scope="module")
def rigs_root(anny, tmp_path_factory):
    project = make_rigs(tmp_path_factory.mktemp("rigs"))
    add_eyes(project.rig_layer("face_a"))
    add_eyes(project.rig_layer("face_b"), offset=2.0)
    return project.root


@pytest.fixture
def project(rigs_root, tmp_path):
    root = tmp_path / "project"
    shutil.copytree(rigs_root, root)
    return root


def _manifest(folder):
    with open(folder / rm.MANIFEST, newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def test_morph_writes_video_gif_frames_and_manifest(project, caplog):
    spec = rm.parse_morph(SPEC, project / "tiny.toml")
    with caplog.at_level(logging.INFO, logger="pipeline.render.bridge"):
        report = rm.render_morph(spec, project)
    assert not [r for r in caplog.records if "rebuilding" in r.getMessage()]   # one scene, updated per frame
    folder = project / "renders" / "tiny"
    info = rm.read_video_info(folder / "tiny.mp4")
    assert info == {"frames": 5, "fps": 24.0, "size": (32, 32)}
    from PIL import Image

    with Image.open(folder / "tiny.gif") as gif:
        assert gif.n_frames == 5
    rows = _manifest(folder)
    assert [int(r["frame"]) for r in rows] == list(range(5))
    assert [float(r["time_s"]) for r in rows] == pytest.approx([k / 24 for k in range(5)], abs=1e-6)
    mid = rows[2]
    assert json.loads(mid["shape"]) == {"face_a": 0.5, "face_b": 0.5} == json.loads(mid["texture"])
    assert json.loads(mid["expression"]) == {"AU01": 1.0, "AU12": 0.5}   # the brows are at apex by t = 0.5
    assert json.loads(mid["aus"])["AU12"] == 0.5 and "AU01" in json.loads(mid["aus"])
    assert float(mid["gaze_azimuth"]) == 7.5 and float(mid["yaw"]) == 5.0 and float(mid["view_azimuth"]) == 10.0
    frames = [np.asarray(Image.open(folder / r["file"])) for r in rows]
    assert all(f.shape == (32, 32, 3) for f in frames)
    assert not np.array_equal(frames[0], frames[-1])
    assert set(report.seconds) == {"rig", "load", "build", "compose", "evaluate", "render", "encode"}


def test_exact_ntsc_rate_is_kept(project):
    spec = rm.simple_morph("face_a", "face_b", frames=4, fps="30000/1001", name="ntsc", resolution=(32, 32), spp=1)
    assert spec.fps == Fraction(30000, 1001)
    rm.render_morph(spec, project)
    info = rm.read_video_info(project / "renders" / "ntsc" / "ntsc.mp4")
    assert info["frames"] == 4 and info["fps"] == pytest.approx(29.97, abs=0.005)


def test_rig_mix_is_the_affine_mix_of_the_posed_rigs(project):
    from pipeline.project import Project

    sources = list(rm.load_sources(Project(project), ["face_a", "face_b"]).values())
    weights = {"AU12": 0.7}
    mixed = rm.mixed_head(sources, np.array([0.5, 0.5]), weights)
    a, b = (evaluate_rig(s.head, weights) for s in sources)
    assert np.abs(mixed - 0.5 * (a + b)).max() < 1e-9
    anti = rm.mixed_head(sources, np.array([-1.0, 2.0]), weights)   # b's caricature away from a
    assert np.abs(anti - (2 * b - a)).max() < 1e-9


@pytest.mark.parametrize("edit, message", [
    (("{t = 1, face = \"face_b\"}]", "{t = 0.5, face = \"face_b\"}, {t = 0.2, face = \"face_a\"}]"),
     r"tiny.toml: identity: key 3 at t = 0.2 is before key 2 at t = 0.5 \(key frames must be in time order\)"),
    (("{t = 1, yaw = 10}", "{t = 1.5, yaw = 10}"), r"tiny.toml: pose: key 2 at t = 1.5 is outside \[0, 1\]"),
    (("brows = [0, 0.5]", "ears = [0, 0.5]"), r"tiny.toml: expression.timing: 'ears' is neither a face region"),
    (("resolution = [32, 32]", "resolution = [33, 32]"), r"tiny.toml: an H.264 MP4 needs an even width and height"),
    (("fps = 24", "fps = 0"), r"tiny.toml: fps: "),
    (("{t = 1, spec = \"1E+12E\"}", "{t = 1, spec = \"12Q\"}"), r"tiny.toml: expression: key 2: "),
    (("frames = 5", "frames = 5\nspin = 1"), r"tiny.toml: unknown key 'spin'"),
])
def test_bad_morph_files_are_one_line_errors(edit, message, tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(SPEC.replace(*edit), encoding="utf-8")
    with pytest.raises(MorphError, match=message) as info:
        rm.load_morph(path)
    assert "\n" not in str(info.value)


def test_unknown_face_camera_in_a_light_and_gaze_without_eyes_write_nothing(project):
    spec = rm.parse_morph(SPEC.replace('face = "face_b"', 'face = "nobody"'), project / "tiny.toml")
    with pytest.raises(MorphError, match="unknown face 'nobody': no .*faces/nobody/rig.usdc"):
        rm.render_morph(spec, project)
    lit = SPEC + '[lighting.bulb]\nglobe = {type = "SphereLight", position = [0, 0, 0], radius = 5000}\n'
    with pytest.raises(MorphError, match=r"tiny.toml: view at frame 0: the camera is inside the sphere light 'globe'"):
        rm.render_morph(rm.parse_morph(lit, project / "tiny.toml"), project)
    shutil.rmtree(project / "faces" / "face_b" / "rig.usdc", ignore_errors=True)
    make_rigs(project)   # rigs without eyes again
    with pytest.raises(MorphError, match="a gaze track needs rigs with eyes"):
        rm.render_morph(rm.parse_morph(SPEC, project / "tiny.toml"), project)
    assert not (project / "renders").exists() or not any((project / "renders").rglob("*"))


def test_cli_morph_and_bad_input_exit_code(project, capsys):
    code = main(["-q", "morph", "--project", str(project), "--from", "face_a", "--to", "face_b", "--frames", "3",
                 "--fps", "10", "--size", "32", "--spp", "1", "--out", "cli"])
    assert code == 0, capsys.readouterr().err
    assert rm.read_video_info(project / "renders" / "cli" / "cli.mp4")["frames"] == 3
    assert main(["-q", "morph", "--project", str(project), "--from", "face_a", "--to", "ghost"]) == 2
    assert "unknown face 'ghost'" in capsys.readouterr().err


def test_continuum_faces_are_equal_model_steps_apart(tmp_path):
    """Face stage only (no rigs): the written faces are the continuum's, equally spaced in model distance."""
    from pipeline.geometry.layout import GridLayout
    from pipeline.model import synthesis
    from pipeline.project import Project
    from pipeline.stages import face as face_stage
    from pipeline.stages import pca as pca_stage
    from tests.synthetic_faces import write_synthetic_subjects

    write_synthetic_subjects(tmp_path, GridLayout(2, 3, 6, 5), 4, 4, seed=3)
    pca_stage.run(Project(tmp_path), pca_stage.Config(components=99))
    model = face_stage.load_model(tmp_path)
    subject = model.subjects[2]
    steps = rm.continuum_faces(tmp_path, subject, [-1.0, 0.0, 1.0, 2.0], rig=False)
    assert [s.name for s in steps] == [f"{subject}_sm1", f"{subject}_s0", f"{subject}_s1", f"{subject}_s2"]
    d = synthesis.training_coefficients(model, 2).radius
    assert [s.distance for s in steps] == pytest.approx([np.hypot(*d) * abs(v) for v in (-1, 0, 1, 2)])
    assert (tmp_path / "faces" / f"{subject}_sm1" / "face.usdc").is_file()
    with pytest.raises(MorphError, match="unknown face 'ghost'"):
        rm.continuum_faces(tmp_path, "ghost", [0, 1], rig=False)


def test_shape_and_texture_morph_separately_and_strength_keys_are_affine():
    spec = rm.parse_morph(SPEC + '\n', "/m/tiny.toml")
    text = SPEC.replace('[timing]', 'texture = [{t = 0, face = "face_a"}]\n[timing]')
    separate = rm.recipes(rm.parse_morph(text, "/m/tiny.toml"))
    assert [r.shape.tolist() for r in separate][2] == [0.5, 0.5]
    assert all(r.texture.tolist() == [1.0, 0.0] for r in separate)
    assert spec.sources == ("face_a", "face_b")
    anti = rm.parse_morph(SPEC.replace('{t = 0, face = "face_a"}', '{t = 0, face = "face_b", strength = -1}'),
                          "/m/tiny.toml")
    assert anti.sources == ("face_b", "mean")
    first = rm.recipes(anti)[0]
    assert first.shape.tolist() == [-1.0, 2.0] and first.shape.sum() == 1.0
    assert rm.recipes(anti)[-1].shape.tolist() == [1.0, 0.0]


DESIGN = '''
name = "tiny"
identities = ["face_a", "face_b"]
[expressions]
neutral = "neutral"
smile = "6D+12E"
[render]
resolution = [32, 32]
spp = 2
[morphs.grow]
frames = 3
fps = 12
identity = [{t = 0, face = "face_a"}, {t = 1, face = "face_b"}]
expression = [{t = 0, spec = "neutral"}, {t = 1, spec = "smile"}]
'''


def test_design_morph_rows_render_with_the_design_and_skip_when_unchanged(project, capsys):
    from pipeline.render.design import parse_design

    design = parse_design(DESIGN, project / "tiny.toml")
    (spec,) = rm.design_morphs(design)
    assert spec.folder == "tiny/grow" and spec.design.render.width == 32
    assert spec.expression(1.0) == {"AU06": 0.75, "AU12": 1.0}      # the design's level "smile"
    (project / "tiny.toml").write_text(DESIGN, encoding="utf-8")
    assert main(["-q", "render", str(project / "tiny.toml"), "--project", str(project)]) == 0
    folder = project / "renders" / "tiny" / "grow"
    assert rm.read_video_info(folder / "grow.mp4")["frames"] == 3
    assert len({r["recipe_hash"] for r in _manifest(folder)}) == 1
    assert rm.render_morph(spec, project).skipped
    assert not rm.render_morph(spec, project, force=True).skipped


def test_bad_design_morph_names_the_design_and_the_morph():
    from pipeline.render.design import DesignError, parse_design

    with pytest.raises(DesignError, match=r"tiny.toml: morphs.grow: pose: key 2 at t = 2 is outside \[0, 1\]"):
        parse_design(DESIGN + "pose = [{t = 0}, {t = 2, yaw = 5}]\n", "/d/tiny.toml")
    with pytest.raises(DesignError, match=r"tiny.toml: morphs.grow: unknown key 'camera'"):
        parse_design(DESIGN + "camera = {distance = 500}\n", "/d/tiny.toml")


def test_identity_keys_by_model_coefficients():
    text = SPEC.replace('{t = 1, face = "face_b"}', '{t = 1, face = "mix1", coefficients = {shape = [0.5, -1]}}')
    spec = rm.parse_morph(text, "/m/tiny.toml")
    assert spec.sources == ("face_a", "mix1") and spec.coefficients == {"mix1": ((0.5, -1.0), ())}
    clash = text.replace('{t = 0, face = "face_a"}', '{t = 0, face = "mix1", coefficients = {shape = [1]}}')
    with pytest.raises(MorphError, match="identity: key 2 gives face 'mix1' other coefficients than an earlier key"):
        rm.parse_morph(clash, "/m/tiny.toml")
    with pytest.raises(MorphError, match=r"identity: key 2 coefficients.shape\[0\] 'x' is not a finite number"):
        rm.parse_morph(text.replace("[0.5, -1]", '["x"]'), "/m/tiny.toml")


def test_gif_durations_track_the_exact_rate():
    for fps in (Fraction(30), Fraction(30000, 1001), Fraction(24)):
        durations = rm._gif_durations(90, fps)
        assert all(d % 10 == 0 for d in durations)
        ends = np.cumsum(durations)
        assert np.abs(ends - 1000 * np.arange(1, 91) / float(fps)).max() <= 5.0 + 1e-9


def test_gaze_keys_by_target_point(project):
    text = SPEC.replace('gaze = [{t = 0, azimuth = 0}, {t = 1, azimuth = 15}]',
                        'gaze = [{t = 0, target = [0, 38, 700]}, {t = 1, target = [200, 38, 300]}]')
    spec = rm.parse_morph(text.replace('"gif", "png"', '"png"'), project / "tiny.toml")
    assert spec.gaze_by_target and rm.recipes(spec)[2].gaze == (100.0, 38.0, 500.0)
    rm.render_morph(spec, project)
    rows = _manifest(project / "renders" / "tiny")
    assert json.loads(rows[4]["gaze_target"]) == [200.0, 38.0, 300.0] and rows[4]["gaze_azimuth"] == ""
    with pytest.raises(MorphError, match=r"gaze: key 2 needs target = \[x, y, z\]"):
        rm.parse_morph(text.replace("{t = 1, target = [200, 38, 300]}", "{t = 1, azimuth = 5}"), "/m/tiny.toml")
