"""Feature standardisation and swaps through the stage and the CLI (pipeline.stages.standardise):
identical regions across the written set, the rest untouched, bad input refused before writing."""

from __future__ import annotations

import numpy as np
import pytest

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.geometry.layout import GridLayout, ResampledFace
from pipeline.model import regions as R
from pipeline.project import Project
from pipeline.records import Subject
from pipeline.stages import face as face_stage
from pipeline.stages import pca as pca_stage
from pipeline.stages import standardise as S
from pipeline.usd.resample_layer import read_face_layer, write_face_layer
from tests.synthetic_faces import synthetic_training_faces

LAYOUT = GridLayout(5, 6, 8, 6)


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """10 stand-in subjects carrying their grid lattice, a model keeping every component, two faces."""
    root = tmp_path_factory.mktemp("project")
    project = Project(root)
    points, colors, subjects, sex, age = synthetic_training_faces(LAYOUT, 5, 5, seed=3)
    for i, sid in enumerate(subjects):
        names, lattice = R.grid_lattice(points[i], LAYOUT)
        face = ResampledFace(points[i], np.clip(colors[i], 0, 1).astype(np.float32), np.zeros(LAYOUT.n_points, bool),
                             LAYOUT, sid, list(names), lattice, Subject(sex=sex[i], age_years=float(age[i])))
        write_face_layer(project.resample_layer(sid), face)
    pca_stage.run(project, pca_stage.Config(components=99))
    face_stage.random_face(root, "a", 3.0, 1)
    face_stage.random_face(root, "b", 3.0, 2)
    return root


def _faces(root):
    return sorted(p.name for p in (root / "faces").iterdir())


def test_standardised_faces_share_the_regions_exactly_and_keep_the_rest(project):
    results = S.standardise(project, "a,b,s003", "average", "eyes,mouth", blend_mm=6.0, prefix="std_")
    assert [r.name for r in results] == ["std_a", "std_b", "std_s003"]
    model = face_stage.load_model(project)
    w = R.model_regions(model).weights("eyes,mouth", 6.0)
    hard, outside = w == 1.0, w == 0.0
    assert hard.sum() > 20 and outside.sum() > 20 and results[0].exact == hard.sum()
    mean_p, mean_c = model.mean_face()
    written = [read_face_layer(r.path) for r in results]
    own = [S.load_face(project, model, n) for n in ("a", "b", "s003")]
    for face, source in zip(written, own):
        assert np.array_equal(face.points[hard], mean_p[hard].astype(np.float32).astype(np.float64))
        assert np.array_equal(face.colors[hard], np.clip(mean_c[hard], 0, 1).astype(np.float32))
        assert np.allclose(face.points[outside], source.points[outside], atol=1e-5)
        assert np.array_equal(face.colors[outside], source.colors[outside].astype(np.float32))
    # identical across the set (0 mm, identical texture values)
    assert np.abs(written[0].points[hard] - written[1].points[hard]).max() == 0.0
    assert np.array_equal(written[1].colors[hard], written[2].colors[hard])
    assert "faces/a standardised: shape and texture of eye_r+eye_l+mouth from the mean of 10 subjects (blend 6 mm)" \
        in written[0].subject.generator
    assert all(r.shape_rms_mm > 0 for r in results)      # a region-local change is not in the model's span


def test_texture_only_keeps_the_shape_and_a_swap_takes_the_donor(project):
    (r,) = S.standardise(project, ["a"], "b", "nose", part="texture", prefix="tex_")
    model = face_stage.load_model(project)
    a, b = S.load_face(project, model, "a"), S.load_face(project, model, "b")
    out = read_face_layer(r.path)
    hard = R.model_regions(model).mask("nose")
    assert np.allclose(out.points, a.points, atol=1e-5)
    assert np.array_equal(out.colors[hard], b.colors[hard].astype(np.float32))
    swapped = S.swap(project, "b", "a", "eyes", "a_with_b_eyes", part="shape")
    out = read_face_layer(swapped.path)
    eyes = R.model_regions(model).mask("eyes")
    assert np.allclose(out.points[eyes], b.points[eyes], atol=1e-5)
    assert np.array_equal(out.colors, a.colors.astype(np.float32))


@pytest.mark.parametrize("argv, pattern", [
    (["standardise", "--faces", "a,b", "--regions", "eyes,nostril"],
     "unknown region 'nostril'; valid regions: eyes, brows, nose, mouth, chin, outline, cheeks, forehead, eye_r, "
     "eye_l, brow_r, brow_l, cheek_r, cheek_l"),
    (["standardise", "--faces", "a,nobody", "--regions", "eyes"], "no face 'nobody': not 'average'"),
    (["standardise", "--faces", "a", "--regions", "eyes", "--out-prefix", ""], "output name 'a' would overwrite"),
    (["swap", "--donor", "a", "--host", "b", "--regions", "lips", "--name", "x"], "unknown region 'lips'"),
    (["swap", "--faces", "a,b", "--regions", "eyes,lips", "--design", "d.toml"], "unknown region 'lips'"),
    (["swap", "--faces", "a", "--regions", "eyes"], "a swap set needs at least two faces, got a"),
    (["swap", "--donor", "a", "--regions", "eyes"], "swap needs --donor, --host and --name, or --faces"),
    (["standardise", "--faces", "a", "--regions", "eyes", "--blend", "-2"], "blend width -2.0 mm must be"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(project, argv, pattern, capsys):
    before = _faces(project)
    assert main(["-q", argv[0], "--project", str(project), *argv[1:]]) == 2
    err = capsys.readouterr().err
    assert err.startswith("facestim: error: ") and err.count("\n") == 1 and pattern in err, err
    assert _faces(project) == before
    assert not list((project / "faces").rglob(".*.tmp*"))


def test_a_swap_set_gives_every_face_the_regions_of_every_other_and_a_design(project, tmp_path, capsys):
    design = tmp_path / "swaps.toml"
    assert main(["-q", "swap", "--project", str(project), "--faces", "a,b,s002", "--regions", "eyes",
                 "--design", str(design)]) == 0
    names = ["a-eyes-of-b", "a-eyes-of-s002", "b-eyes-of-a", "b-eyes-of-s002", "s002-eyes-of-a", "s002-eyes-of-b"]
    assert set(names) <= set(_faces(project))
    model = face_stage.load_model(project)
    eyes = R.model_regions(model).mask("eyes")
    b = S.load_face(project, model, "b")
    for host in ("a", "s002"):
        out = read_face_layer(project / "faces" / f"{host}-eyes-of-b" / "face.usdc")
        assert np.allclose(out.points[eyes], b.points[eyes], atol=1e-5)
        assert np.array_equal(out.colors[eyes], b.colors[eyes].astype(np.float32))
    from pipeline.render.design import load_design
    loaded = load_design(design)
    assert list(loaded.identities) == ["a", "b", "s002", *names]
    assert "rig every face before rendering it" in capsys.readouterr().out


def test_the_cli_writes_the_set_and_lists_the_regions(project, capsys):
    assert main(["-q", "standardise", "--project", str(project), "--faces", "a,b", "--regions", "mouth", "--shape",
                 "--out-prefix", "cli_"]) == 0
    out = capsys.readouterr().out
    assert "cli_a/face.usdc: faces/a standardised: shape of mouth from the mean of 10 subjects (blend 8 mm)" in out
    assert {"cli_a", "cli_b"} <= set(_faces(project))
    assert main(["-q", "regions", "--project", str(project), "--figure", str(project / "regions.png")]) == 0
    out = capsys.readouterr().out
    assert "eye_r: " in out and (project / "regions.png").is_file()
    from pipeline.render.region_figure import faces_figure
    model = face_stage.load_model(project)
    faces = [[(f.points, f.colors) for f in (S.load_face(project, model, n) for n in row)]
             for row in (("a", "b"), ("cli_a", "cli_b"))]
    image = faces_figure(model, faces, ["own", "mouth"], ["a", "b"], "title", size=48)
    assert image.size == (90 + 2 * 48, 52 + 2 * 48)
    with pytest.raises(InputError, match="part 'eyes' is not one of shape, texture, both"):
        S.standardise(project, ["a"], "average", "eyes", part="eyes", prefix="p_")
