"""Synthesis from the morphable model: averages, caricatures, attribute directions, random faces,
projection (pipeline.model.synthesis) and the face stage that writes them (pipeline.stages.face)."""

from __future__ import annotations

import numpy as np
import pytest

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.errors import InputError
from pipeline.geometry.layout import GridLayout, ResampledFace
from pipeline.model import synthesis
from pipeline.model.pca import TrainingSet, fit_morphable_model
from pipeline.model.synthesis import Coefficients
from pipeline.project import Project
from pipeline.stages import face as face_stage
from pipeline.stages import pca as pca_stage
from pipeline.usd.resample_layer import read_face_layer, write_face_layer
from tests.synthetic_faces import synthetic_training_faces, write_synthetic_subjects

SMALL = GridLayout(2, 3, 6, 5)


@pytest.fixture(scope="module")
def data():
    return synthetic_training_faces(SMALL, 5, 5, seed=2)


@pytest.fixture(scope="module")
def full_model(data):
    points, colors, subjects, sex, age = data
    return fit_morphable_model(TrainingSet(points, colors, SMALL, subjects, sex, age), variance=None)


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """A project with 10 stand-in subjects (5 women, 5 men) and a model keeping every component."""
    root = tmp_path_factory.mktemp("project")
    write_synthetic_subjects(root, SMALL, 5, 5, seed=2)
    pca_stage.run(Project(root), pca_stage.Config(components=99))
    return root


# ----------------------------------------------------------------------------- pure maths


def test_average_of_a_subset_is_the_arithmetic_mean(data, full_model):
    points, colors = data[0], data[1]
    rows = synthesis.select_subjects(full_model, sex="male")
    assert list(rows) == [5, 6, 7, 8, 9]
    p, c = synthesis.synthesize(full_model, synthesis.average(full_model, rows))
    np.testing.assert_allclose(p, points[rows].mean(0), atol=1e-9)
    np.testing.assert_allclose(c, colors[rows].mean(0), atol=1e-9)
    rows = synthesis.select_subjects(full_model, subjects=["s002", "s007", "s004"])
    assert list(rows) == [1, 6, 3]
    p, c = synthesis.synthesize(full_model, synthesis.average(full_model, rows))
    np.testing.assert_allclose(p, points[[1, 6, 3]].mean(0), atol=1e-9)
    np.testing.assert_allclose(c, colors[[1, 6, 3]].mean(0), atol=1e-9)
    p, _ = synthesis.synthesize(full_model, synthesis.average(full_model, np.arange(10)))
    np.testing.assert_allclose(p, points.mean(0), atol=1e-9)


def test_selection_messages(full_model):
    with pytest.raises(ValueError, match="subject 's099' is not in the model"):
        synthesis.select_subjects(full_model, subjects=["s099"])
    with pytest.raises(ValueError, match="sex must be one of female, male, got 'other'"):
        synthesis.select_subjects(full_model, sex="other")
    with pytest.raises(ValueError, match="no training subject of sex male selected"):
        synthesis.select_subjects(full_model, sex="male", subjects=["s001", "s002"])


def test_caricature_identity_reference_and_scaling(full_model):
    face = synthesis.training_coefficients(full_model, 3)
    for group in synthesis.GROUPS:
        reference = synthesis.group_mean(full_model, group)
        same = synthesis.caricature(face, reference, 1.0)
        np.testing.assert_allclose(same.shape, face.shape, atol=1e-12)
        np.testing.assert_allclose(same.texture, face.texture, atol=1e-12)
        ref = synthesis.caricature(face, reference, 0.0)
        np.testing.assert_allclose(ref.shape, reference.shape, atol=1e-12)
        np.testing.assert_allclose(ref.texture, reference.texture, atol=1e-12)
    # in data space: 1.5 x the deviation from the female mean
    women = synthesis.group_mean(full_model, "female")
    p_face, _ = synthesis.synthesize(full_model, face)
    p_ref, _ = synthesis.synthesize(full_model, women)
    p_car, _ = synthesis.synthesize(full_model, synthesis.caricature(face, women, 1.5))
    np.testing.assert_allclose(p_car, p_ref + 1.5 * (p_face - p_ref), atol=1e-9)


def test_regression_recovers_a_planted_sex_and_age_effect():
    rng = np.random.default_rng(7)
    m, n = 40, SMALL.n_points
    sex = np.array(["female", "male"] * (m // 2))
    male = (sex == "male").astype(float)
    age = rng.uniform(20, 60, m)
    base = rng.normal(0, 20, (n, 3))
    sex_effect = rng.normal(0, 3.0, (n, 3))          # mm, female -> male
    age_effect = rng.normal(0, 0.1, (n, 3))          # mm per year
    identity = rng.normal(size=(m, 6)) @ rng.normal(0, 1.0, (6, n * 3))
    points = (base + male[:, None, None] * sex_effect + (age - 40)[:, None, None] * age_effect
              + identity.reshape(m, n, 3) + rng.normal(0, 0.01, (m, n, 3)))
    colors = rng.random((m, n, 3))
    model = fit_morphable_model(TrainingSet(points, colors, SMALL, tuple(f"s{i}" for i in range(m)), tuple(sex), age),
                                variance=None)
    regression = synthesis.fit_attributes(model)
    assert regression.attributes == ("sex", "age") and len(regression.rows) == m
    mean_points, _ = model.mean_face()
    for attribute, planted, amount in (("sex", sex_effect, 1.0), ("age", age_effect, 10.0)):
        moved = synthesis.move_along(synthesis.zeros(model), regression, attribute, amount)
        delta = synthesis.synthesize(model, moved)[0] - mean_points
        # exactly the data-space least-squares slope (all components kept) ...
        design = np.column_stack([np.ones(m), male, age])
        slope = np.linalg.lstsq(design, points.reshape(m, -1), rcond=None)[0][1 if attribute == "sex" else 2]
        np.testing.assert_allclose(delta.reshape(-1), amount * slope, atol=1e-8)
        # ... which recovers the planted effect up to the identity variation
        error = np.linalg.norm(delta - amount * planted) / np.linalg.norm(amount * planted)
        assert error < 0.35, (attribute, error)
        assert np.corrcoef(delta.ravel(), planted.ravel())[0, 1] > 0.9


def test_regression_drops_constant_and_unknown_attributes(full_model):
    regression = synthesis.fit_attributes(full_model)
    assert regression.attributes == ("sex", "age")
    young = fit_morphable_model(TrainingSet(np.random.default_rng(1).normal(size=(6, SMALL.n_points, 3)),
                                            np.random.default_rng(2).random((6, SMALL.n_points, 3)), SMALL,
                                            tuple("abcdef"), ("female",) * 6, [20, 21, 22, 23, -1, 25]),
                                variance=None)
    regression = synthesis.fit_attributes(young)
    assert regression.attributes == ("age",) and list(regression.rows) == [0, 1, 2, 3, 5]
    with pytest.raises(ValueError, match="no sex direction: sex does not vary"):
        regression.direction("sex")
    unknown = fit_morphable_model(TrainingSet(np.random.default_rng(1).normal(size=(4, SMALL.n_points, 3)),
                                              np.random.default_rng(2).random((4, SMALL.n_points, 3)), SMALL,
                                              tuple("abcd")))
    with pytest.raises(ValueError, match="no attribute direction can be learnt"):
        synthesis.fit_attributes(unknown)


def test_random_faces_have_the_radius_and_are_deterministic(full_model):
    a = synthesis.random_coefficients(full_model, 3.0, seed=11)
    b = synthesis.random_coefficients(full_model, 3.0, seed=11)
    c = synthesis.random_coefficients(full_model, 3.0, seed=12)
    assert a.radius == pytest.approx((3.0, 3.0))
    assert a.shape.tobytes() == b.shape.tobytes() and a.texture.tobytes() == b.texture.tobytes()
    assert not np.allclose(a.shape, c.shape)
    # Mahalanobis distance of the synthesised face, measured in data space
    points, colors = synthesis.synthesize(full_model, a)
    d2 = (((points.reshape(-1) - full_model.shape.mean) @ full_model.shape.components.T) ** 2
          / full_model.shape.eigenvalues).sum()
    assert np.sqrt(d2) == pytest.approx(3.0)
    with pytest.raises(ValueError, match="radius must be a finite number >= 0"):
        synthesis.random_coefficients(full_model, -1.0, 0)


def test_projection_of_training_and_held_out_faces(data):
    points, colors, subjects, sex, age = data
    model = fit_morphable_model(TrainingSet(points[1:], colors[1:], SMALL, subjects[1:], sex[1:], age[1:]),
                                variance=None)
    train = synthesis.project(model, points[4], colors[4])
    assert train.shape_rms_mm < 1e-6 and train.texture_rms < 1e-6
    np.testing.assert_allclose(train.coefficients.shape, model.shape.coefficients[3], atol=1e-8)
    held = synthesis.project(model, points[0], colors[0])
    assert held.shape_rms_mm > 0.01 and held.texture_rms > 1e-4
    residual = points[0] - synthesis.synthesize(model, held.coefficients)[0]
    assert held.shape_rms_mm == pytest.approx(np.sqrt((residual**2).sum(1).mean()))


def test_coefficient_checks(full_model):
    k = full_model.shape.n_components
    padded = synthesis.check(full_model, Coefficients([0.5], []))
    assert padded.shape.shape == (k,) and padded.shape[0] == 0.5 and not padded.shape[1:].any()
    with pytest.raises(ValueError, match=f"{k + 1} shape coefficients given but the model has {k} shape components"):
        synthesis.check(full_model, Coefficients(np.zeros(k + 1), []))


# ----------------------------------------------------------------------------- the face stage


def test_stage_average_writes_the_mean_face(project):
    result = face_stage.average(project, "women", sex="female")
    assert result.path == project / "faces" / "women" / "face.usdc"
    face = read_face_layer(result.path)
    training = [read_face_layer(project / "subjects" / f"s{i:03d}" / "resample.usdc") for i in range(1, 6)]
    np.testing.assert_allclose(face.points, np.mean([f.points for f in training], 0), atol=1e-4)
    np.testing.assert_allclose(face.colors, np.mean([f.colors for f in training], 0), atol=1e-5)
    assert face.layout == SMALL and not face.filled.any() and face.lattice_names == []
    assert face.subject.sex == "female"
    assert face.subject.generator.startswith("facestim ") and "average of 5 female subjects" in \
        face.subject.generator
    assert face.subject.age_years == pytest.approx(np.mean([f.subject.age_years for f in training]), abs=1e-4)
    ids = face_stage.average(project, "pair", subjects=["s002", "s009"])
    assert "average of 2 subjects (s002, s009)" in ids.description
    assert read_face_layer(ids.path).subject.sex == "unknown"


def test_stage_caricature_random_coefficients_attribute(project):
    car = face_stage.caricature(project, "car", 1.5, "s003", "male")
    assert car.description == "caricature x1.5 of s003 relative to the mean of the male subjects"
    same = face_stage.caricature(project, "same", 1.0, "s003")
    original = read_face_layer(project / "subjects" / "s003" / "resample.usdc")
    np.testing.assert_allclose(read_face_layer(same.path).points, original.points, atol=1e-4)

    r1 = face_stage.random_face(project, "r1", 2.0, 5)
    r2 = face_stage.random_face(project, "r2", 2.0, 5)
    assert r1.coefficients.radius == pytest.approx((2.0, 2.0))
    assert read_face_layer(r1.path).subject.seed == 5
    np.testing.assert_array_equal(read_face_layer(r1.path).points, read_face_layer(r2.path).points)

    parts = face_stage.parse_coefficients("shape=0.5,-1.2; texture=1")
    assert parts == {"shape": [0.5, -1.2], "texture": [1.0]}
    coeff = face_stage.from_coefficients(project, "c", **parts)
    assert coeff.coefficients.shape[:2].tolist() == [0.5, -1.2]

    older = face_stage.attribute(project, "older", *face_stage.parse_attribute("age=+10"), "s001")
    subject = read_face_layer(older.path).subject
    assert subject.age_years == pytest.approx(read_face_layer(
        project / "subjects" / "s001" / "resample.usdc").subject.age_years + 10, abs=1e-4)
    assert "s001 moved +10 years along the age direction" in older.description
    male = face_stage.attribute(project, "male", *face_stage.parse_attribute("sex=1"), "s001")
    assert read_face_layer(male.path).subject.sex == "male" and "moved +1 along the sex" in male.description
    still = face_stage.attribute(project, "still", *face_stage.parse_attribute("sex=male"), "s008")
    np.testing.assert_allclose(still.coefficients.shape, face_stage.load_model(project).shape.coefficients[7],
                               atol=1e-12)


def test_stage_projects_a_scan(project, tmp_path):
    training = face_stage.project_scan(project, "proj", project / "subjects" / "s004" / "resample.usdc")
    assert training.shape_rms_mm < 1e-3 and training.texture_rms < 1e-4
    other = read_face_layer(project / "subjects" / "s004" / "resample.usdc")
    bumped = ResampledFace(other.points + np.random.default_rng(0).normal(0, 0.5, other.points.shape), other.colors,
                           other.filled, other.layout, "new", [], np.zeros((0, 3)), None)
    new = write_face_layer(tmp_path / "new" / "resample.usdc", bumped)
    held = face_stage.project_scan(project, "proj-new", new)
    assert held.shape_rms_mm > 0.1
    assert f"projection of {new} into the model" in read_face_layer(held.path).subject.generator
    car = face_stage.caricature(project, "car-new", 1.2, new)
    assert car.description.startswith(f"caricature x1.2 of {new}")


def test_stage_messages(project, tmp_path):
    with pytest.raises(InputError, match=r"model.usdc: no morphable model \(run `facestim pca` first\)"):
        face_stage.average(tmp_path, "x")
    with pytest.raises(InputError, match="face name '../x' must start with a letter or digit"):
        face_stage.average(project, "../x")
    with pytest.raises(InputError, match=r"model.usdc: 's077' is neither a training subject \(s001, s002"):
        face_stage.caricature(project, "x", 1.5, "s077")
    with pytest.raises(InputError, match="a caricature needs the face to exaggerate"):
        face_stage.caricature(project, "x", 1.5, None)
    with pytest.raises(InputError, match="model.usdc: 11 shape coefficients given but the model has 9"):
        face_stage.from_coefficients(project, "x", shape=[0.0] * 11)
    with pytest.raises(InputError, match=r"--coefficients: 'colour=1' is not shape=c1,c2,\.\.\."):
        face_stage.parse_coefficients("shape=1;colour=1")
    with pytest.raises(InputError, match="--coefficients: 'a,b' is not a comma-separated list of numbers"):
        face_stage.parse_coefficients("shape=a,b")
    with pytest.raises(InputError, match=r"--attribute: 'height=3' is not age=VALUE or sex=VALUE"):
        face_stage.parse_attribute("height=3")
    assert face_stage.parse_attribute("age=35") == ("age", 35.0, False)
    assert face_stage.parse_attribute("age=-5") == ("age", -5.0, True)
    assert not (project / "faces" / "x").exists()


# ----------------------------------------------------------------------------- the CLI


def test_cli_pca_face_figures(tmp_path, capsys):
    from pipeline.cli import main

    write_synthetic_subjects(tmp_path, SMALL, 3, 3, seed=4)
    assert main(["-q", "pca", "--project", str(tmp_path), "--components", "3"]) == 0
    assert face_stage.load_model(tmp_path).shape.n_components == 3
    assert main(["-q", "face", "--project", str(tmp_path), "--name", "men", "--average", "--sex", "male"]) == 0
    assert (tmp_path / "faces" / "men" / "face.usdc").is_file()
    scan = tmp_path / "subjects" / "s002" / "resample.usdc"
    assert main(["-q", "face", "--project", str(tmp_path), "--name", "p", "--project-scan", str(scan)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{scan}: reconstruction error ") and "mm RMS (shape)" in out
    assert main(["-q", "face", "--project", str(tmp_path), "--name", "x", "--random", "--radius", "2",
                 "--of", "s001"]) == 2
    # the Config check, prefixed by the CLI with the options it belongs to
    assert capsys.readouterr().err == "facestim: error: face options: --of does not apply to --random\n"
    assert main(["-q", "face", "--project", str(tmp_path), "--name", "x", "--attribute", "age=30",
                 "--from", "s001"]) == 0
    assert main(["-q", "figures", "--project", str(tmp_path), "--out", str(tmp_path / "fig"), "--size", "48"]) == 0
    assert (tmp_path / "fig" / "scree.png").is_file()
    assert main(["-q", "pca", "--project", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "0 resampled face(s) (resample.usdc) found" in err
