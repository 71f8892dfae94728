"""Reverse-correlation studies of a project (pipeline.render.revcorr, ``facestim revcorr``): a tiny
synthetic model and a generic rig, 2-4 tiny renders each, the CI face and heat map, the CLI, and
bad input as one line with exit code 2."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.geometry.layout import GridLayout
from pipeline.model import revcorr as rc
from pipeline.project import Project
from pipeline.render import revcorr as study
from pipeline.stages import pca as pca_stage
from tests.stimulus_rigs import make_rigs
from tests.synthetic_faces import write_synthetic_subjects


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    root = tmp_path_factory.mktemp("revcorr")
    write_synthetic_subjects(root, GridLayout(5, 6, 8, 6), 4, 4, seed=3)
    pca_stage.run(Project(root))
    make_rigs(root)
    return root


def test_shape_pairs_render_and_analyse(project):
    s = study.make_study(project, "shape", "average", 400, seed=1, pairs=True, n_components=4)
    assert s.labels.tolist() == ["shape_pc1", "shape_pc2", "shape_pc3", "shape_pc4"]
    report = study.write_study(project, "shape_pairs", s, size=32, limit=2)
    assert report.images == 4 and report.seconds_per_image > 0
    images = sorted(p.name for p in (report.folder / "images").iterdir())
    assert images == ["trial0001_minus.png", "trial0001_plus.png", "trial0002_minus.png", "trial0002_plus.png"]
    plus = np.asarray(Image.open(report.folder / "images" / "trial0001_plus.png"))
    minus = np.asarray(Image.open(report.folder / "images" / "trial0001_minus.png"))
    assert plus.shape == (32, 32, 3) and not np.array_equal(plus, minus)
    # the rendered face is the synthesised one: the source's vector is base + noise of that trial
    source = study.face_source(project, s)
    np.testing.assert_array_equal(study.render_vector(source, s.vectors(0)[0], source.view(32)), plus)
    assert rc.read_stimulus_table(report.folder).noise.tobytes() == s.noise.tobytes()

    template = np.array([1.0, -0.5, 0.0, 0.0])
    answers = rc.simulate_observer(s, template, 0.5, seed=2)
    responses = report.folder / "responses.csv"
    responses.write_text(rc.responses_csv(s, answers))
    result = study.analyse(project, "shape_pairs", responses, size=48)
    assert rc.correlation(result.ci.ci, template) > 0.9
    assert sorted(p.name for p in result.files) == ["ci.csv", "ci.npz", "ci_face.png", "ci_heatmap.png"]
    heat = Image.open(result.folder / "ci_heatmap.png")
    assert heat.size[1] == study.MIN_BAR + 28 and heat.size[0] > 48        # face + colour bar
    assert result.heat_limit > 0 and np.isclose(np.linalg.norm(result.scale * result.ci.ci), 2.0)  # 2 sigma
    lines = (result.folder / "ci.csv").read_text().splitlines()
    assert lines[0] == "label,ci,z" and lines[1].startswith("shape_pc1,")

    with pytest.raises(InputError, match="study 'shape_pairs' exists"):
        study.write_study(project, "shape_pairs", s, size=32, render=False)


def test_texture_heat_map_is_the_luminance_change(project):
    s = study.make_study(project, "texture", "average", 10, n_components=2)
    source = study.face_source(project, s)
    vector = np.array([1.0, 0.0])
    values, label = study.heat_values(source, vector)
    _, c0 = source.mesh(s.base)
    _, c1 = source.mesh(vector)
    np.testing.assert_allclose(values, (c1 - c0) @ [0.2126, 0.7152, 0.0722])
    assert label == "luminance change (linear Y)"
    colours = study.diverging(np.array([-1.0, 0.0, 1.0]), 1.0)
    assert colours[0, 2] > colours[0, 0] and np.allclose(colours[1], colours[1, 0]) and colours[2, 0] > colours[2, 2]


def test_au_study_on_a_rig(project):
    s = study.make_study(project, "au", "face_a", 20, seed=0, pairs=True, aus=["AU12", "AU01"], expression="12B")
    assert s.labels.tolist() == ["AU12", "AU01"] and s.base.tolist() == [0.3, 0.0]
    report = study.write_study(project, "au_pairs", s, size=32, limit=1)
    assert report.images == 2
    source = study.face_source(project, s)
    values, _ = study.heat_values(source, np.array([1.0, 0.0]))
    assert np.abs(values).max() > 0                                          # AU12 moves the mouth
    # the design lists every stimulus as an expression of the rig, with the exact weights
    from pipeline.render.design import load_design

    design = load_design(report.folder / "design.toml")
    assert design.name == "revcorr_au_pairs" and len(design.rows()) == 40
    level = dict(design.expressions["trial0007_minus"].weights)
    assert [level.get(t, 0.0) for t in ("AU12", "AU01")] == s.vectors(1)[6].tolist()
    with pytest.raises(InputError, match=r"an AU study needs a rig as its base: no faces/nobody/rig.usdc \(run"):
        study.make_study(project, "au", "nobody", 5)


def test_au_stimuli_render_through_the_design_path(project):
    """Two stimuli of an AU study through stimulus.usda and Mitsuba (32^2, 4 spp)."""
    from pipeline.render import batch
    from pipeline.render.design import parse_design

    s = study.make_study(project, "au", "face_a", 3, seed=4, pairs=True, aus=["AU12"], expression="12C")
    text = study.au_design(s, "au_tiny", size=32, spp=4, trials=[2])
    report = batch.render_design(parse_design(text, project / "au_tiny.toml"), project)
    assert len(report.rendered) == 2
    files = sorted(p.name for p in (project / "renders" / "revcorr_au_tiny").glob("*.png") if "contact" not in p.name)
    assert files == ["face_a_trial0002_minus_none_upright_frontal_studio.png",
                     "face_a_trial0002_plus_none_upright_frontal_studio.png"]
    plus, minus = (np.asarray(Image.open(project / "renders" / "revcorr_au_tiny" / f)) for f in files[::-1])
    assert not np.array_equal(plus, minus)


def run(capsys, *argv):
    code = main(["-q", "revcorr", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_stimuli_simulate_analyse_and_bad_responses(project, capsys, tmp_path):
    code, out, err = run(capsys, "stimuli", "--project", str(project), "--space", "shape", "--trials", "300",
                         "--seed", "2", "--out", "cli", "--pairs", "--components", "3", "--size", "32", "--limit", "1")
    assert code == 0, err
    assert "300 trials (pairs) in shape space, 3 dimensions, sigma 1, seed 2; 2 images" in out
    responses = tmp_path / "answers.csv"
    code, out, err = run(capsys, "simulate", "--project", str(project), "--stimuli", "cli",
                         "--template", "shape_pc2=1", "--out", str(responses))
    assert code == 0, err
    code, out, err = run(capsys, "analyse", "--project", str(project), "--stimuli", "cli",
                         "--responses", str(responses), "--size", "32")
    assert code == 0, err
    assert "strongest: shape_pc2 +" in out
    lines = responses.read_text().splitlines()
    lines[5] = "301,trial0301_plus.png"
    responses.write_text("\n".join(lines) + "\n")
    code, out, err = run(capsys, "analyse", "--project", str(project), "--stimuli", "cli",
                         "--responses", str(responses))
    assert code == 2
    assert err == f"facestim: error: {responses}: line 6: trial 301 is not in the stimuli (trials 1-300)\n"
    code, _, err = run(capsys, "simulate", "--project", str(project), "--stimuli", "cli",
                       "--template", "shape_pc9=1", "--out", str(responses))
    assert code == 2 and "--template: 'shape_pc9=1' is not LABEL=WEIGHT" in err
