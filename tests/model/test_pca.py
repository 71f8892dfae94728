"""PCA maths (pipeline.model.pca) on data with known answers, and the pca stage's input checks."""

from __future__ import annotations

import numpy as np
import pytest

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.errors import InputError
from pipeline.geometry.layout import GridLayout, ResampledFace
from pipeline.model.pca import (TrainingSet, choose_components, compactness, components_for, fit_morphable_model,
                                fit_pca, gram_decomposition, leave_one_out_residuals, leave_one_out_rms)
from pipeline.project import Project
from pipeline.records import Subject
from pipeline.stages import pca as pca_stage
from pipeline.usd.resample_layer import write_face_layer

SMALL = GridLayout(2, 3, 6, 5)


def planted(m: int = 12, d: int = 300, sds=(10.0, 3.0, 1.0), seed: int = 0):
    """Data whose principal axes and variances are known exactly: mean + Z diag(sd) sqrt(m-1) A,
    with Z (m, k) orthonormal zero-mean columns and A (k, d) orthonormal rows."""
    rng = np.random.default_rng(seed)
    k = len(sds)
    axes = np.linalg.qr(rng.normal(size=(d, k)))[0].T
    z = rng.normal(size=(m, k))
    z -= z.mean(0)
    z = np.linalg.qr(z)[0]
    mean = rng.normal(100.0, 5.0, d)
    data = mean + (z * np.asarray(sds) * np.sqrt(m - 1)) @ axes
    return data, mean, axes, np.asarray(sds) ** 2


def test_recovers_known_axes_and_variances():
    data, mean, axes, variances = planted()
    model = fit_pca(data, variance=None)
    assert model.n_components == 3
    np.testing.assert_allclose(model.eigenvalues, variances, rtol=1e-10)
    np.testing.assert_allclose(model.total_variance, variances.sum(), rtol=1e-10)
    np.testing.assert_allclose(model.mean, mean, atol=1e-10)
    np.testing.assert_allclose(np.abs(np.sum(model.components * axes, axis=1)), 1.0, atol=1e-10)
    np.testing.assert_allclose(model.components @ model.components.T, np.eye(3), atol=1e-12)


def test_coefficients_are_in_sd_units_and_eq1_eq3():
    data, *_ = planted(m=20, d=90)
    model = fit_pca(data, variance=None)
    np.testing.assert_allclose(model.coefficients.var(axis=0, ddof=1), 1.0, rtol=1e-10)
    np.testing.assert_allclose(model.coefficients.mean(axis=0), 0.0, atol=1e-10)
    # eq. 1 / sigma for the training data gives the stored coefficients
    np.testing.assert_allclose(model.project(data), model.coefficients, atol=1e-10)
    f = (data - model.mean) @ model.components.T
    np.testing.assert_allclose(model.coefficients, f / model.sigmas, atol=1e-10)
    # eq. 3: mu + P_c sigma_k U_k is the face with coefficient P_c on component k
    c = np.zeros(3)
    c[1] = -2.0
    np.testing.assert_allclose(model.component_face(1, -2.0), model.reconstruct(c))
    np.testing.assert_allclose(model.component_face(1, -2.0), model.mean - 2 * model.sigmas[1] * model.components[1])


def test_sign_convention_farthest_training_face_is_positive_and_deterministic():
    data, *_ = planted(m=15, d=60, seed=3)
    a, b = fit_pca(data, variance=None), fit_pca(data.copy(), variance=None)
    far = np.argmax(np.abs(a.coefficients), axis=0)
    assert (a.coefficients[far, np.arange(a.n_components)] > 0).all()
    assert a.components.tobytes() == b.components.tobytes()


def test_gram_matches_svd():
    rng = np.random.default_rng(1)
    data = rng.normal(size=(12, 200)) * np.linspace(3, 0.1, 200)
    mean, components, eigenvalues, total, _ = gram_decomposition(data)
    centred = data - data.mean(0)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    rank = 11                                    # 12 centred vectors
    np.testing.assert_allclose(eigenvalues, s[:rank] ** 2 / 11, rtol=1e-9)
    np.testing.assert_allclose(total, (s**2).sum() / 11, rtol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(components * vt[:rank], axis=1)), 1.0, atol=1e-9)


def test_training_faces_reconstruct_exactly_from_all_components():
    rng = np.random.default_rng(2)
    points = 100 + rng.normal(0, 5, (10, SMALL.n_points, 3))
    model = fit_pca(points.reshape(10, -1), variance=None)
    assert model.n_components == 9
    error = np.abs(model.reconstruct(model.coefficients) - points.reshape(10, -1)).max()
    assert error <= 1e-5


def test_realistic_size_60_faces_of_90000_points_reconstruct_exactly():
    rng = np.random.default_rng(4)
    m, d = 60, 3 * GridLayout().n_points
    basis = rng.normal(size=(40, d))
    data = 80.0 + (rng.normal(size=(m, 40)) * np.geomspace(20, 0.2, 40)) @ basis / np.sqrt(d) * 30
    data += rng.normal(0, 0.05, (m, d))
    model = fit_pca(data, variance=None)
    assert model.n_components == 59
    assert np.abs(model.reconstruct(model.coefficients) - data).max() <= 1e-5


def test_variance_share_cut_off():
    eig = np.array([50.0, 30.0, 15.0, 5.0])
    assert choose_components(eig, 100.0, 0.5) == 1
    assert choose_components(eig, 100.0, 0.8) == 2
    assert choose_components(eig, 100.0, 0.95) == 3
    assert choose_components(eig, 100.0, 0.96) == 4
    assert choose_components(eig, 100.0, 1.0) == 4
    with pytest.raises(ValueError, match=r"variance share must be in \(0, 1\], got 1.5"):
        choose_components(eig, 100.0, 1.5)
    data, *_ = planted(sds=(np.sqrt(50), np.sqrt(30), np.sqrt(15), np.sqrt(5)))
    assert fit_pca(data, variance=0.8).n_components == 2
    assert fit_pca(data, variance=0.81).n_components == 3
    assert fit_pca(data, n_components=1).n_components == 1
    assert fit_pca(data, n_components=99).n_components == 4       # capped at the rank
    np.testing.assert_allclose(compactness(eig, 100.0), [0.5, 0.8, 0.95, 1.0])
    assert components_for(eig, 100.0, (0.9, 0.95, 0.99)) == {0.9: 3, 0.95: 3, 0.99: 4}
    assert components_for(eig[:2], 100.0, (0.9,)) == {0.9: None}


def test_truncated_model_keeps_total_variance_and_explained_share():
    data, *_ = planted(sds=(4.0, 2.0, 1.0))
    full = fit_pca(data, variance=None)
    one = full.truncated(1)
    assert one.total_variance == full.total_variance
    np.testing.assert_allclose(one.explained_variance_ratio, [16 / 21])
    np.testing.assert_allclose(one.residual_rms(data[0]), np.sqrt(np.mean((data[0] - one.reconstruct(
        one.project(data[0]))) ** 2)))


def test_leave_one_out_from_gram_matches_brute_force():
    rng = np.random.default_rng(5)
    data = rng.normal(size=(9, 150)) * np.linspace(4, 0.2, 150) + 10
    fast = leave_one_out_residuals(data)
    assert fast.shape == (9, 8)
    for i in (0, 4, 8):
        rest = np.delete(data, i, axis=0)
        model = fit_pca(rest, variance=None)
        for k in (0, 1, 3, 7):
            if k == 0:
                recon = model.mean
            else:
                recon = model.truncated(k).reconstruct(model.truncated(k).project(data[i]))
            np.testing.assert_allclose(fast[i, k], ((data[i] - recon) ** 2).sum(), rtol=1e-8)
    assert (np.diff(fast, axis=1) <= 1e-9).all()             # more components never hurt
    rms = leave_one_out_rms(data, per=3, max_components=2)
    np.testing.assert_allclose(rms, np.sqrt(fast[:, :3] * 3 / 150))


def test_bad_data_messages():
    with pytest.raises(ValueError, match="at least 2 training vectors, got 1"):
        fit_pca(np.zeros((1, 6)))
    with pytest.raises(ValueError, match="non-finite"):
        fit_pca(np.array([[0.0, np.nan], [1.0, 2.0]]))
    with pytest.raises(ValueError, match="identical"):
        fit_pca(np.ones((4, 6)))
    with pytest.raises(ValueError, match="leave-one-out needs at least 3"):
        leave_one_out_residuals(np.eye(2))
    model = fit_pca(planted()[0], variance=None)
    with pytest.raises(ValueError, match="4 coefficients given but the model has 3 components"):
        model.reconstruct(np.zeros(4))


def test_morphable_model_fits_shape_and_texture_independently():
    rng = np.random.default_rng(6)
    points = rng.normal(size=(6, SMALL.n_points, 3)) * 3
    colors = rng.random((6, SMALL.n_points, 3))
    training = TrainingSet(points, colors, SMALL, tuple(f"s{i}" for i in range(6)), ("female", "male") * 3,
                           np.arange(6) + 20.0)
    model = fit_morphable_model(training, n_components=2, texture_components=4)
    assert (model.shape.n_components, model.texture.n_components) == (2, 4)
    assert model.variance_kept == 0.0
    np.testing.assert_allclose(model.texture.mean, colors.reshape(6, -1).mean(0))
    alone = fit_pca(colors.reshape(6, -1), n_components=4)
    np.testing.assert_allclose(model.texture.components, alone.components)
    with pytest.raises(ValueError, match="sex must list 6"):
        TrainingSet(points, colors, SMALL, tuple("abcdef"), ("woman",) * 6)


# ----------------------------------------------------------------------------- the pca stage


def _face(subject_id: str, layout: GridLayout = SMALL, seed: int = 0, sex: str = "female") -> ResampledFace:
    rng = np.random.default_rng(seed)
    rc = layout.index_to_global.astype(float)
    base = np.stack([rc[:, 1] * 4.0, -rc[:, 0] * 4.0, np.zeros(layout.n_points)], 1)
    return ResampledFace(base + rng.normal(0, 1, (layout.n_points, 3)),
                         rng.random((layout.n_points, 3)).astype(np.float32), np.zeros(layout.n_points, bool),
                         layout, subject_id, ["a", "b"], np.array([[0.0, 0, 0], [seed, 1, 2]]),
                         Subject(sex=sex, age_years=20.0 + seed))


def _project(tmp_path, count: int = 4) -> Project:
    project = Project(tmp_path)
    for i in range(count):
        write_face_layer(project.resample_layer(f"s{i + 1:03d}"),
                         _face(f"s{i + 1:03d}", seed=i, sex="female" if i % 2 else "male"))
    return project


def test_stage_writes_model_from_project(tmp_path):
    project = _project(tmp_path, 5)
    report = pca_stage.run(project, pca_stage.Config(components=3))
    path = project.model_layer
    assert report.stage == "pca" and report.written == ["model.usdc"] and report.up_to_date == []
    assert path == tmp_path / "model.usdc" and path.is_file()
    assert report.details["model.usdc"]["shape_components"] == 3
    from pipeline.usd.model_layer import read_model_layer

    model = read_model_layer(path)
    assert model.subjects == ("s001", "s002", "s003", "s004", "s005")
    assert model.sex == ("male", "female", "male", "female", "male")
    np.testing.assert_allclose(model.age_years, [20, 21, 22, 23, 24])
    assert model.shape.n_components == 3 and model.variance_kept == 0.0
    assert model.lattice_names == ("a", "b")
    np.testing.assert_allclose(model.lattice_points, [[0, 0, 0], [2, 1, 2]])


def test_stage_needs_three_subjects(tmp_path):
    project = _project(tmp_path, 2)
    with pytest.raises(InputError, match=r"subjects: 2 resampled face\(s\) \(resample.usdc\) found, the model "
                                         r"needs at least 3 \(run `facestim resample` first\)"):
        pca_stage.run(project)


def test_stage_rejects_a_different_grid_size(tmp_path):
    project = _project(tmp_path, 3)
    bad = project.resample_layer("s004")
    write_face_layer(bad, _face("s004", GridLayout(2, 3, 6, 4), seed=9))
    with pytest.raises(InputError) as info:
        pca_stage.run(project)
    assert str(info.value) == (f"{bad}: layout 2 x 3 patches of 6 x 4 samples differs from 2 x 3 patches of 6 x 5 "
                               f"samples of {project.resample_layer('s001')} (every face of a "
                               "model shares one layout)")
    assert not project.model_layer.exists()


def test_stage_rejects_a_different_topology(tmp_path):
    from pxr import Usd, UsdGeom, Vt

    project = _project(tmp_path, 3)
    bad = project.resample_layer("s002")
    stage = Usd.Stage.Open(str(bad))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Subject/Face"))
    indices = np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)[:, [0, 2, 1]]   # flipped winding
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(indices.ravel().astype(np.int32)))
    stage.GetRootLayer().Save()
    with pytest.raises(InputError, match=r"s002/resample.usdc: mesh topology \(faceVertexIndices\) differs from "
                                         r"the shared layout's triangulation \(2 x 3 patches of 6 x 5 samples\)"):
        pca_stage.run(project)


def test_stage_rejects_nan(tmp_path):
    project = _project(tmp_path, 3)
    face = _face("s003", seed=5)
    face.points[7, 1] = np.nan
    face.points[9, 0] = np.inf
    write_face_layer(project.resample_layer("s003"), face)
    with pytest.raises(InputError, match=r"s003/resample.usdc: 2 vertices have non-finite points \(first: vertex 7\)"):
        pca_stage.run(project)


def test_stage_config_messages():
    with pytest.raises(ValueError, match=r"variance share must be in \(0, 1\], got 1.2"):
        pca_stage.Config(variance=1.2)
    with pytest.raises(ValueError, match="components count must be >= 1, got 0"):
        pca_stage.Config(components=0)
