"""Batch rendering (pipeline.render.batch): tiny renders (32 x 32, 4 spp) of rigs written straight
from the generic model. Files, manifest (as PsychoPy reads it), contact sheet; re-runs render only
what changed; the same bytes from this process, a process pool and a Dask LocalCluster; bad input
leaves renders/ untouched."""

from __future__ import annotations

import csv
import keyword
import re
import shutil

import numpy as np
import pytest

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.errors import InputError
from pipeline.render import batch
from pipeline.render.design import parse_design
from tests.stimulus_rigs import make_rigs

DESIGN = '''
name = "tiny"
identities = ["face_a", "face_b"]
[expressions]
neutral = "neutral"
smile = "6D+12E"
[views]
frontal = {}
left30 = {azimuth = 30}
[render]
resolution = [32, 32]
spp = 4
seed = 11
formats = ["exr", "png8"]
'''


@pytest.fixture(scope="module")
def rigs_root(anny, tmp_path_factory):
    return make_rigs(tmp_path_factory.mktemp("rigs")).root


@pytest.fixture
def project(rigs_root, tmp_path):
    root = tmp_path / "project"
    shutil.copytree(rigs_root, root)
    return root


def _design(text=DESIGN, name="tiny.toml"):
    return parse_design(text, f"/designs/{name}")


def _manifest(folder):
    with open(folder / batch.MANIFEST, newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def test_batch_writes_images_manifest_and_contact_sheet(project):
    report = batch.render_design(_design(), project)
    folder = project / "renders" / "tiny"
    assert len(report.rendered) == 8 and report.skipped == []
    assert (project / "stimuli" / "tiny" / "stimulus.usda").is_file()
    rows = _manifest(folder)
    assert len(rows) == 8
    # PsychoPy's importConditions: a header row of valid, unique variable names, no index column
    header = list(rows[0])
    assert header == list(batch.MANIFEST_COLUMNS) and len(set(header)) == len(header)
    assert all(re.fullmatch(r"[A-Za-z_]\w*", h) and not keyword.iskeyword(h) for h in header)
    first = rows[0]
    assert first["file"] == "face_a_neutral_none_upright_frontal_studio.png"
    assert (folder / first["file"]).is_file() and (folder / first["exr"]).is_file()
    smile = next(r for r in rows if r["expression"] == "smile")
    assert smile["aus"] == "AU06=0.75 AU12=1" and smile["expression_spec"] == "6D+12E"
    assert {r["view"] for r in rows} == {"frontal", "left30"} and rows[1]["camera_azimuth_deg"] == "30.0"
    assert len({r["seed"] for r in rows}) == 8
    assert rows[0]["seed"] == str(batch.image_seed(11, "face_a/neutral/none/upright/frontal/studio"))
    from PIL import Image

    with Image.open(folder / batch.CONTACT_SHEET) as sheet:
        assert sheet.size[0] > 2 * 128 and sheet.size[1] > 4 * 128  # 2 expressions x 4 rows
    from pipeline.render.colour import read_exr

    image, header = read_exr(folder / first["exr"])
    assert image.shape == (32, 32, 3) and image.mean() > 0.01
    assert header["faceStimRecipe"]["recipe_hash"] == first["recipe_hash"]
    assert header["faceStimRecipe"]["seed"] == int(first["seed"])


def test_rerun_renders_nothing_and_a_changed_level_only_its_rows(project):
    batch.render_design(_design(), project)
    folder = project / "renders" / "tiny"
    stamps = {p.name: p.stat().st_mtime_ns for p in folder.glob("*.exr")}
    again = batch.render_design(_design(), project)
    assert again.rendered == [] and len(again.skipped) == 8
    assert {p.name: p.stat().st_mtime_ns for p in folder.glob("*.exr")} == stamps
    changed = batch.render_design(_design(DESIGN.replace('smile = "6D+12E"', 'smile = "12C"')), project)
    assert sorted(changed.rendered) == sorted(s for s in (p[:-4] for p in stamps) if "_smile_" in s)
    assert len(_manifest(folder)) == 8
    (folder / "face_b_neutral_none_upright_left30_studio.png").unlink()
    assert batch.render_design(_design(), project, force=False).rendered.count(
        "face_b_neutral_none_upright_left30_studio") == 1


def test_same_bytes_whichever_executor(project, tmp_path):
    pytest.importorskip("distributed")
    from distributed import LocalCluster

    design = _design(DESIGN.replace('identities = ["face_a", "face_b"]', 'identities = ["face_a"]'))
    folder = project / "renders" / "tiny"
    batch.render_design(design, project)
    local = {p.name: p.read_bytes() for p in folder.glob("*.exr")}
    batch.render_design(design, project, jobs=2, force=True)
    pool = {p.name: p.read_bytes() for p in folder.glob("*.exr")}
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        batch.render_design(design, project, scheduler=cluster, force=True)
        dask = {p.name: p.read_bytes() for p in folder.glob("*.exr")}
        batch.render_design(design, project, scheduler=cluster.scheduler_address, force=True)  # as --scheduler
        address = {p.name: p.read_bytes() for p in folder.glob("*.exr")}
    assert len(local) == 4 and local == pool == dask == address


def test_bad_input_writes_nothing_in_renders(project):
    for text, message in (
            (DESIGN.replace('"face_b"', '"face_z"'), r"unknown identity 'face_z'"),
            (DESIGN.replace('smile = "6D+12E"', 'smile = "anger"'), r"AU23 \(lip tightener\) is not among"),
            (DESIGN + '[gaze]\nleft15 = {azimuth = 15}\n', r"this rig has no eyes"),
            (DESIGN + '[lighting.bulb]\nglobe = {type = "SphereLight", position = [0, 0, 0], radius = 5000}\n',
             r"tiny.toml: views.frontal with lighting.bulb: the camera at \(.*\) mm is inside the sphere light "
             r"'globe' \(radius 5000 mm\), which renders black")):
        with pytest.raises(InputError, match=message):
            batch.render_design(_design(text), project)
        assert not (project / "renders").exists()
    with pytest.raises(InputError, match="jobs must be a positive integer"):
        batch.render_design(_design(), project, jobs=0)


def test_image_seed_is_a_function_of_the_design_seed_and_row_key():
    a = batch.image_seed(1, "x/y")
    assert a == batch.image_seed(1, "x/y") and 0 <= a < 2**32
    assert len({batch.image_seed(s, k) for s in (1, 2) for k in ("x/y", "x/z")}) == 4
    assert np.uint32(a) == a


def test_gaze_design_records_each_eyes_angles(project):
    from tests.stimulus_rigs import add_eyes

    for identity in ("face_a", "face_b"):
        add_eyes(project / "faces" / identity / "rig.usdc")
    text = DESIGN.replace('smile = "6D+12E"\n', '') + '[gaze]\nstraight = {azimuth = 0}\nleft15 = {azimuth = 15}\n'
    design = _design(text.replace('left30 = {azimuth = 30}\n', ''))
    report = batch.render_design(design, project)
    rows = _manifest(project / "renders" / "tiny")
    assert len(report.rendered) == len(rows) == 4
    left = next(r for r in rows if r["gaze"] == "left15")
    straight = next(r for r in rows if r["gaze"] == "straight")
    # both eyes converge on the target 700 mm from their midpoint, 15 deg to the subject's left
    left_eye, right_eye = float(left["eye_l_azimuth_deg"]), float(left["eye_r_azimuth_deg"])
    assert left_eye < 15 < right_eye and (left_eye + right_eye) / 2 == pytest.approx(15, abs=0.3)
    assert float(left["gaze_azimuth_deg"]) == 15 and float(left["gaze_distance_mm"]) == 700
    assert float(straight["vergence_deg"]) > 0 and len(straight["gaze_target"].split()) == 3


def test_equalised_pngs_match_the_target_luminance(project):
    from PIL import Image

    from pipeline.geometry.mesh import luminance, srgb_to_linear

    design = _design(DESIGN.replace("seed = 11", "seed = 11\nequalise = {mean = 0.2, rms = 0.05}"))
    batch.render_design(design, project)
    rows = _manifest(project / "renders" / "tiny")
    assert all(r["equalised"].startswith("mean 0.2") for r in rows)
    for row in rows[:2]:
        with Image.open(project / "renders" / "tiny" / row["file"]) as png:
            y = luminance(srgb_to_linear(np.asarray(png, np.float64) / 255))
        assert y.mean() == pytest.approx(0.2, rel=0.02)  # 8-bit rounding on top of the 0.5 % match


def test_cli_render_and_bad_design_exit_code(project, tmp_path, capsys):
    from pipeline.cli import main

    good = tmp_path / "tiny.toml"
    good.write_text(DESIGN)
    assert main(["-q", "render", str(good), "--project", str(project)]) == 0
    assert "tiny: 8 rendered, 0 up to date" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text(DESIGN.replace('name = "tiny"', 'name = "bad"').replace("spp = 4", "spp = 0"))
    assert main(["-q", "render", str(bad), "--project", str(project)]) == 2
    assert f"facestim: error: {bad}: render.spp must be > 0, got 0" in capsys.readouterr().err
    assert not (project / "renders" / "bad").exists()


def test_label_image_covers_what_the_render_shows(project):
    from PIL import Image

    from pipeline.render.colour import read_exr

    design = _design(DESIGN.replace("seed = 11", "seed = 11\nlabels = true").replace(
        'identities = ["face_a", "face_b"]', 'identities = ["face_a"]'))
    batch.render_design(design, project)
    folder = project / "renders" / "tiny"
    row = _manifest(folder)[0]
    assert row["labels"] == "face_a_neutral_none_upright_frontal_studio_labels.png"
    labels = np.asarray(Image.open(folder / row["labels"]))
    image = read_exr(folder / row["exr"])[0]
    assert labels.shape == (32, 32) and set(np.unique(labels)) == {batch.LABELS["background"], batch.LABELS["skin"]}
    background = np.isclose(image, 0.15, atol=1e-4).all(-1)  # the default dome seen directly
    skin = labels == batch.LABELS["skin"]
    assert 0.1 < skin.mean() < 0.9
    assert (background == ~skin).mean() > 0.95  # all but the anti-aliased silhouette pixels agree


def test_environment_map_lights_the_render(project, tmp_path):
    from pipeline.render.colour import read_exr, write_exr

    sky = np.zeros((8, 16, 3), np.float32)
    sky[..., 2] = 0.5  # a blue sky
    write_exr(tmp_path / "sky.exr", sky)
    text = DESIGN.replace('identities = ["face_a", "face_b"]', 'identities = ["face_a"]') + (
        '[lighting.sky]\ndome = {type = "DomeLight", texture = "sky.exr"}\n')
    design = parse_design(text, tmp_path / "sky.toml")
    batch.render_design(design, project)
    text = (project / "stimuli" / "tiny" / "stimulus.usda").read_text()
    assert "sky.exr@" in text and "inputs:texture:file" in text
    image = read_exr(project / "renders" / "tiny" / "face_a_neutral_none_upright_frontal_sky.exr")[0]
    assert image[0, 0] == pytest.approx([0, 0, 0.5], abs=1e-3)  # the background is the environment
    assert image[..., 0].max() == 0 and image[..., 2].mean() > 0.05


def test_gaze_at_the_camera_and_world_targets_under_a_posed_head_in_the_manifest(project):
    """Issue 10 gaps 1-2: target = "camera" follows each view's camera; the manifest's
    gaze_target is the stage-space point in every case (camera position; a fixed world point
    whatever the pose; an angle target turned with the head)."""
    from tests.stimulus_rigs import add_eyes

    add_eyes(project / "faces" / "face_a" / "rig.usdc")
    text = DESIGN.replace('identities = ["face_a", "face_b"]', 'identities = ["face_a"]').replace(
        'smile = "6D+12E"\n', '') + ('[gaze]\nme = {target = "camera"}\nleft15 = {azimuth = 15}\n'
                                      'point = {target = [0, 40, 650]}\n[poses]\nupright = {}\nturned = {yaw = 25}\n')
    report = batch.render_design(_design(text), project)
    rows = _manifest(project / "renders" / "tiny")
    assert len(report.rendered) == len(rows) == 12

    def vec(text):
        return np.array([float(v) for v in text.split()])

    for row in rows:
        kind = {"me": "camera", "left15": "angles", "point": "point"}[row["gaze"]]
        assert row["gaze_target_kind"] == kind
        if kind == "camera":
            assert vec(row["gaze_target"]) == pytest.approx(vec(row["camera_position"]), abs=2e-3)
        if kind == "point":
            assert vec(row["gaze_target"]) == pytest.approx([0, 40, 650], abs=2e-3)
    left = {r["pose"]: r for r in rows if r["gaze"] == "left15" and r["view"] == "frontal"}
    me = {r["view"]: r for r in rows if r["gaze"] == "me" and r["pose"] == "upright"}
    # angles are in the head: the same eye angles, the stage target turned by the yaw
    assert left["turned"]["eye_l_azimuth_deg"] == left["upright"]["eye_l_azimuth_deg"]
    assert vec(left["turned"]["gaze_target"])[0] > vec(left["upright"]["gaze_target"])[0] + 100
    # the camera orbits 30 deg to the subject's left about the head centre, behind the eyes: they
    # turn a little more than 30 deg (parallax)
    assert 30 < float(me["left30"]["eye_l_azimuth_deg"]) - float(me["frontal"]["eye_l_azimuth_deg"]) < 36


def test_manifest_bytes_are_the_same_for_a_rerun_and_a_forced_run(project):
    """Issue 10 gap 6: no timing in manifest.csv (timings.csv holds it)."""
    design = _design(DESIGN.replace('identities = ["face_a", "face_b"]', 'identities = ["face_a"]'))
    folder = project / "renders" / "tiny"
    batch.render_design(design, project)
    first = (folder / batch.MANIFEST).read_bytes()
    assert b"seconds" not in first
    batch.render_design(design, project)  # all up to date
    assert (folder / batch.MANIFEST).read_bytes() == first
    assert len(batch.render_design(design, project, force=True).rendered) == 4
    assert (folder / batch.MANIFEST).read_bytes() == first
    with open(folder / batch.TIMINGS, newline="", encoding="utf-8") as handle:
        timings = list(csv.DictReader(handle))
    assert len(timings) == 4 and all(float(t["render_seconds"]) > 0 for t in timings)


def test_stale_images_are_listed_and_pruned_into_stale(project, caplog):
    """Issue 10 gap 5: files the design no longer makes are kept and listed in a warning, or
    moved into stale/ with prune."""
    one = DESIGN.replace('identities = ["face_a", "face_b"]', 'identities = ["face_a"]')
    batch.render_design(_design(one), project)
    folder = project / "renders" / "tiny"
    smaller = _design(one.replace('smile = "6D+12E"\n', ''))
    gone = sorted(p.name for p in folder.iterdir() if "_smile_" in p.name)
    assert len(gone) == 4  # exr + png, two views
    with caplog.at_level("WARNING", logger="pipeline.render.batch"):
        report = batch.render_design(smaller, project)
    assert report.stale == gone and all((folder / name).is_file() for name in gone)
    assert f"4 file(s) in {folder} are not in the design" in caplog.text and gone[0] in caplog.text
    assert "--prune" in caplog.text and all("_smile_" not in r["file"] for r in _manifest(folder))
    report = batch.render_design(smaller, project, prune=True)
    assert report.stale == gone and not any((folder / name).exists() for name in gone)
    assert sorted(p.name for p in (folder / batch.STALE).iterdir()) == gone
    assert batch.render_design(smaller, project).stale == []  # stale/ itself is left alone


def test_equalise_over_the_face_region_hits_the_target_there(project):
    """Issue 10 gap 4: with region = "face" mean and RMS of luminance over each image's face
    mask (skin + eyes of its label image) match the target within 0.5 %; the background stays."""
    import zlib

    from PIL import Image

    from pipeline.geometry.mesh import luminance
    from pipeline.render.colour import read_exr, srgb_decode

    def png16(path):  # Pillow reads 16-bit RGB as 8 bit: one IDAT, filter 0 (write_png's layout)
        data = path.read_bytes()
        raw = np.frombuffer(zlib.decompress(data[data.index(b"IDAT") + 4:data.index(b"IEND") - 8]), np.uint8)
        raw = raw.reshape(32, 1 + 32 * 6)
        assert (raw[:, 0] == 0).all()
        return srgb_decode(raw[:, 1:].copy().view(">u2").reshape(32, 32, 3) / 65535)

    design = _design(DESIGN.replace('identities = ["face_a", "face_b"]', 'identities = ["face_a"]').replace(
        "seed = 11", 'seed = 11\nlabels = true\nequalise = {mean = 0.3, rms = 0.05, region = "face"}').replace(
        'formats = ["exr", "png8"]', 'formats = ["exr", "png16"]'))
    batch.render_design(design, project)
    folder = project / "renders" / "tiny"
    rows = _manifest(folder)
    assert len(rows) == 4 and all(r["equalised"].endswith(" face") for r in rows)
    for row in rows:
        linear = png16(folder / row["png16"])
        with Image.open(folder / row["labels"]) as png:
            face = batch.face_mask(np.asarray(png))
        assert 0.1 < face.mean() < 0.9
        y = luminance(linear)[face]
        assert y.mean() == pytest.approx(0.3, rel=0.005) and y.std() == pytest.approx(0.05, rel=0.005)
        rendered = np.clip(read_exr(folder / row["exr"])[0], 0, 1)
        assert np.abs(linear[~face] - rendered[~face]).max() < 1e-3  # the background as rendered
        assert np.abs(linear[face] - rendered[face]).max() > 0.01  # the face was changed
