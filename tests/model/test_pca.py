"""PCA maths (pipeline.model.pca) on data with known answers, and the pca stage's input checks;
sizing the shapes (metric, paper, procrustes) and the texture mask (issue 7)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from pxr import Sdf

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.errors import InputError
from pipeline.geometry.layout import GridLayout, ResampledFace
from pipeline.model import synthesis
from pipeline.model.pca import (EYE_REGION_HALF_HEIGHT, EYE_REGION_HALF_LENGTH, TrainingSet, centroid_size,
                                choose_components, compactness, components_for, eye_region_mask, fit_morphable_model,
                                fit_pca, generalized_procrustes, gram_decomposition, impute_masked,
                                leave_one_out_residuals, leave_one_out_rms, rotation_onto, sized_shapes)
from pipeline.project import Project
from pipeline.provenance import file_sha256
from pipeline.records import Subject
from pipeline.stages import pca as pca_stage
from pipeline.usd.layers import read_layer_data
from pipeline.usd.model_layer import read_model_layer, write_model_layer
from pipeline.usd.normalize_layer import read_normalization
from pipeline.usd.resample_layer import write_face_layer
from tests.synthetic_faces import synthetic_training_faces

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


# ----------------------------------------------------------------------------- sizing: metric, paper, procrustes

GRID = GridLayout(5, 6, 6, 5)            # a 30 x 30 global grid, 900 points
EYES = ("eye:eye_outer_r", "eye:eye_inner_r", "eye:eye_inner_l", "eye:eye_outer_l", "nose")
#: eye corners on synthetic_training_faces (eye sockets at x = +-32 mm, y = 22 mm)
EYE_LATTICE = np.array([[-45.0, 22, 0], [-19.0, 22, 0], [19.0, 22, 0], [45.0, 22, 0], [0.0, -5, 20]])
FACTORS = np.array([1.31, 0.82, 1.07, 0.93, 1.18, 0.88])     # known normalisation scales


def _random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_rotation_onto_recovers_a_known_rotation():
    rng = np.random.default_rng(10)
    source = rng.normal(size=(50, 3))
    source -= source.mean(0)
    rotation = _random_rotation(rng)
    found = rotation_onto(source, source @ rotation)
    np.testing.assert_allclose(found, rotation, atol=1e-12)
    assert np.linalg.det(rotation_onto(source, source * [1, 1, -1])) == pytest.approx(1.0)   # never a reflection


def test_centroid_size_definition():
    square = np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0], [2, 2, 0]]) + 5.0
    assert centroid_size(square) == pytest.approx(np.sqrt(4 * 2.0))
    np.testing.assert_allclose(centroid_size(np.stack([square, 3 * square])), [np.sqrt(8), 3 * np.sqrt(8)])


def test_generalized_procrustes_removes_known_similarities():
    """Copies of one shape under known random similarities align exactly, keep the sizes and the
    inputs' orientation, and sit at unit centroid size."""
    rng = np.random.default_rng(11)
    base = rng.normal(size=(200, 3)) * [40.0, 50.0, 20.0]
    sizes = rng.uniform(0.7, 1.4, 6)
    shapes = np.stack([s * base @ _random_rotation(rng) + rng.normal(0, 30, 3) for s in sizes])
    gpa = generalized_procrustes(shapes)
    np.testing.assert_allclose(centroid_size(gpa.aligned), 1.0, rtol=1e-12)
    np.testing.assert_allclose(gpa.sizes, sizes * centroid_size(base), rtol=1e-12)
    np.testing.assert_allclose(gpa.aligned, np.broadcast_to(gpa.mean, gpa.aligned.shape), atol=1e-10)
    assert gpa.iterations <= 5
    for m in range(len(shapes)):
        np.testing.assert_allclose(gpa.apply(m, shapes[m]), gpa.aligned[m], atol=1e-12)
    # shapes already near the frame (as normalised faces are) keep its orientation
    def small(angle):
        c, s_ = np.cos(angle), np.sin(angle)
        return np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])

    near = np.stack([base @ small(a) + rng.normal(0, 0.5, base.shape) for a in np.radians([-3, 2, 4, -1])])
    unit_base = (base - base.mean(0)) / centroid_size(base)
    np.testing.assert_allclose(rotation_onto(generalized_procrustes(near).mean, unit_base), np.eye(3), atol=0.01)
    again = generalized_procrustes(shapes.copy())
    assert again.aligned.tobytes() == gpa.aligned.tobytes()         # deterministic
    with pytest.raises(ValueError, match="shape 1 has zero centroid size"):
        generalized_procrustes(np.stack([base, np.zeros_like(base) + 3.0]))
    with pytest.raises(ValueError, match=r"did not converge in 1 iterations \(the mean shape still moved"):
        generalized_procrustes(shapes + rng.normal(0, 5, shapes.shape), tolerance=1e-30, max_iterations=1)


def _true_faces(layout: GridLayout = GRID, m: int = 6):
    """(true-size points (m, n, 3) mm, colors, subjects, sex, age, filled (m, n)) of synthetic faces."""
    points, colors, subjects, sex, age = synthetic_training_faces(layout, m // 2, m - m // 2, seed=3)
    filled = np.random.default_rng(12).random((m, layout.n_points)) < 0.03
    return points, colors, subjects, sex, age, filled


def _write_normalization(project: Project, subject_id: str, scale: float, units: str | None = "mm",
                         method: str = "paper") -> None:
    """A small fake normalize.usda (FaceStimNormalizeAPI values only) and, unless units is None,
    a scan.usdc carrying just faceStim:scan:declaredUnits."""
    folder = project.resample_layer(subject_id).parent
    (folder / "normalize.usda").write_text(f"""#usda 1.0
(
    subLayers = [@./scan.usdc@]
)

over "Subject"
{{
    uniform token faceStim:normalize:method = "{method}"
    uniform double faceStim:normalize:scale = {scale!r}
    uniform double faceStim:normalize:mouthWidthBefore = {49.32 / scale!r}
}}
""")
    if units is not None:
        layer = Sdf.Layer.CreateAnonymous(".usda")
        layer.ImportFromString(f'#usda 1.0\ndef "Subject"\n{{\n    def Points "Scan"\n    {{\n        uniform token '
                               f'faceStim:scan:declaredUnits = "{units}"\n    }}\n}}\n')
        layer.Export(str(folder / "scan.usdc"))


def _scaled_project(tmp_path, factors=FACTORS, units=None) -> tuple[Project, np.ndarray, np.ndarray]:
    """Synthetic faces resampled at known normalisation scales: resample.usdc points = true x factor
    (about the origin), with fake normalisation layers recording the factors. Returns (project,
    true points (M, n, 3), colors)."""
    true, colors, subjects, sex, age, filled = _true_faces(m=len(factors))
    project = Project(tmp_path / "p")
    for i, subject_id in enumerate(subjects):
        face = ResampledFace(true[i] * factors[i], colors[i].astype(np.float32), filled[i], GRID, subject_id,
                             list(EYES), EYE_LATTICE * factors[i], Subject(sex=sex[i], age_years=float(age[i])))
        write_face_layer(project.resample_layer(subject_id), face)
        _write_normalization(project, subject_id, float(factors[i]), (units or {}).get(subject_id, "mm"))
    return project, true, np.asarray(colors, np.float32).astype(np.float64)


def test_metric_model_recovers_the_true_sizes(tmp_path):
    project, true, _ = _scaled_project(tmp_path)
    report = pca_stage.run(project, pca_stage.Config(components=99))
    assert report.details["model.usdc"]["scale"] == "metric"
    model = read_model_layer(project.model_layer)
    assert model.scale == "metric"
    mean = model.shape.mean.reshape(-1, 3)
    assert centroid_size(mean) == pytest.approx(centroid_size(true.mean(0)), rel=1e-6)
    np.testing.assert_allclose(mean, true.mean(0), atol=1e-4)                  # float32 storage
    np.testing.assert_allclose(model.subject_centroid_size, centroid_size(true), rtol=1e-6)
    np.testing.assert_allclose(model.lattice_points, EYE_LATTICE, atol=1e-4)  # lattices sized alike
    # the training faces reconstruct at their true size
    recon = model.shape.reconstruct(model.shape.coefficients).reshape(true.shape)
    np.testing.assert_allclose(recon, true, atol=1e-3)
    # provenance: every normalize.usda read is an input, so a changed scale reruns the model
    inputs = read_layer_data(project.model_layer)["faceStim"]["inputs"]
    ids = project.subject_ids("resample.usdc")
    assert sorted(inputs) == sorted([f"{s}/resample.usdc" for s in ids] + [f"{s}/normalize.usda" for s in ids])
    assert inputs["s002/normalize.usda"] == file_sha256(project.normalize_layer("s002"))
    assert pca_stage.run(project, pca_stage.Config(components=99)).written == []
    _write_normalization(project, "s002", 0.9)
    assert pca_stage.run(project, pca_stage.Config(components=99)).written == ["model.usdc"]


def test_paper_model_is_todays_model_bit_for_bit(tmp_path):
    project, _, _ = _scaled_project(tmp_path)
    pca_stage.run(project, pca_stage.Config(scale="paper", texture_mask="none", variance=0.98))
    ids = project.subject_ids("resample.usdc")
    training = pca_stage.load_faces([project.resample_layer(s) for s in ids])
    m = len(ids)
    shape = fit_pca(training.points.reshape(m, -1), 0.98)             # the paper's model: no sizing, no mask
    texture = fit_pca(training.colors.reshape(m, -1), 0.98)
    model = pca_stage.build_model(project, pca_stage.Config(scale="paper", texture_mask="none"))
    for got, expected in ((model.shape, shape), (model.texture, texture)):
        for name in ("mean", "components", "eigenvalues", "coefficients"):
            assert getattr(got, name).tobytes() == getattr(expected, name).tobytes(), name
    assert model.lattice_points.tobytes() == training.lattice_points.tobytes()
    assert model.scale == "paper" and model.subject_centroid_size.shape == (0,)
    # paper reads no normalisation layer: only the resampled faces are inputs
    inputs = read_layer_data(project.model_layer)["faceStim"]["inputs"]
    assert sorted(inputs) == [f"{s}/resample.usdc" for s in ids]
    assert read_model_layer(project.model_layer).scale == "paper"


def test_procrustes_model_has_unit_size_and_records_the_sizes(tmp_path):
    project, true, _ = _scaled_project(tmp_path)
    pca_stage.run(project, pca_stage.Config(scale="procrustes", components=99))
    model = read_model_layer(project.model_layer)
    assert model.scale == "procrustes"
    np.testing.assert_allclose(model.subject_centroid_size, centroid_size(true), rtol=1e-6)
    recon = model.shape.reconstruct(model.shape.coefficients).reshape(true.shape)
    np.testing.assert_allclose(centroid_size(recon), 1.0, atol=1e-5)            # every training shape
    assert 0.99 < centroid_size(model.shape.mean.reshape(-1, 3)) < 1.0      # the average of unit shapes
    # size is removed: the same faces at other scales give the same shape model
    ids = project.subject_ids("resample.usdc")
    training = pca_stage.load_training(project, ids, "procrustes")
    sized = sized_shapes(training, "procrustes")
    np.testing.assert_allclose(centroid_size(sized.points), 1.0, rtol=1e-12)
    other = sized_shapes(replace(training, points=training.points * 1.7, face_lattice_points=None,
                                 lattice_points=training.lattice_points), "procrustes")
    np.testing.assert_allclose(other.points, sized.points, atol=1e-12)
    np.testing.assert_allclose(other.centroid_sizes, 1.7 * sized.centroid_sizes, rtol=1e-12)


def test_unknown_units_cannot_be_metric(tmp_path):
    project, _, _ = _scaled_project(tmp_path, units={"s003": "unknown"})
    scan = project.scan_layer("s003")
    with pytest.raises(InputError) as info:
        pca_stage.run(project)
    assert str(info.value) == (f"{scan}: subject s003: scan units are unknown (faceStim:scan:declaredUnits), so its "
                               "true size is unknown and the model cannot be metric; use --scale paper (or --scale "
                               "procrustes)")
    assert not project.model_layer.exists()
    assert pca_stage.run(project, pca_stage.Config(scale="paper")).written == ["model.usdc"]
    pca_stage.run(project, pca_stage.Config(scale="procrustes"))
    sizes = read_model_layer(project.model_layer).subject_centroid_size
    assert sizes[2] == -1.0 and (np.delete(sizes, 2) > 0).all()
    # the library refuses it too, naming the subject
    training = pca_stage.load_training(project, project.subject_ids("resample.usdc"), "procrustes")
    with pytest.raises(ValueError, match=r"subject 's003' has scan units unknown, so its true size is unknown and "
                                         r"the model cannot be metric \(use --scale paper\)"):
        fit_morphable_model(training)


def test_rigid_normalisation_is_metric_already_and_faces_without_a_normalize_layer_keep_their_size(tmp_path):
    true, colors, subjects, sex, _, filled = _true_faces(m=4)
    project = Project(tmp_path)
    for i, subject_id in enumerate(subjects):
        write_face_layer(project.resample_layer(subject_id),
                         ResampledFace(true[i], colors[i].astype(np.float32), filled[i], GRID, subject_id, [],
                                       np.zeros((0, 3)), Subject(sex=sex[i])))
    _write_normalization(project, "s001", 1.0, units=None, method="rigid")     # no scan.usdc needed
    record = read_normalization(project.normalize_layer("s001"))
    assert (record.scale, record.method, record.metric) == (1.0, "rigid", True)
    model = pca_stage.build_model(project, pca_stage.Config(components=99))
    np.testing.assert_allclose(model.shape.mean.reshape(-1, 3), true.mean(0), atol=1e-4)   # float32 layers
    inputs = pca_stage.normalize_inputs(project, subjects, "metric")
    assert list(inputs) == ["s001/normalize.usda"]


def test_normalization_record_messages(tmp_path):
    project = Project(tmp_path)
    folder = project.resample_layer("s001").parent
    folder.mkdir(parents=True)
    path = folder / "normalize.usda"
    path.write_text('#usda 1.0\nover "Subject"\n{\n    uniform double faceStim:normalize:scale = -2\n}\n')
    with pytest.raises(InputError, match=r"normalize.usda: faceStim:normalize:scale is -2.0, not a finite number > 0"):
        read_normalization(path)
    path.write_text('#usda 1.0\nover "Subject"\n{\n}\n')
    with pytest.raises(InputError, match=r"normalize.usda: no faceStim:normalize:scale on /Subject"):
        read_normalization(path)
    _write_normalization(project, "s001", 1.2, units=None)
    with pytest.raises(InputError, match=r"s001/scan.usdc: cannot read the scan layer normalize.usda sublayers"):
        read_normalization(path)


def test_scale_and_texture_mask_options_and_cli():
    assert pca_stage.Config().scale == "metric" and pca_stage.Config().texture_mask == "eyes"
    with pytest.raises(ValueError, match="scale 'true' is not one of metric, paper, procrustes"):
        pca_stage.Config(scale="true")
    with pytest.raises(ValueError, match="texture mask 'pupils' is not one of eyes, filled, none"):
        pca_stage.Config(texture_mask="pupils")
    from pipeline.cli import build_parser
    from pipeline.config import config_from_args

    parser = build_parser()
    helps = {name: sub.format_help() for name, sub in parser._subparsers._group_actions[0].choices.items()}
    for command in ("pca", "build", "demo"):
        assert "--scale {metric,paper,procrustes}" in helps[command], command
        assert "--texture-mask {eyes,filled,none}" in helps[command], command
    args = parser.parse_args(["pca", "--project", "p", "--scale", "procrustes", "--texture-mask", "none"])
    assert config_from_args(pca_stage.Config, args) == pca_stage.Config(scale="procrustes", texture_mask="none")


def test_attribute_regression_may_use_centroid_size_as_a_covariate():
    true, colors, subjects, sex, age, _ = _true_faces(m=8)
    factors = np.linspace(0.85, 1.2, 8)
    training = TrainingSet(true * factors[:, None, None], colors, GRID, subjects, sex, age,
                           normalize_scale=factors)
    model = fit_morphable_model(training, variance=None)
    values = synthesis.attribute_values(model)
    np.testing.assert_allclose(values["size"], centroid_size(true))
    regression = synthesis.fit_attributes(model, ("sex", "age", "size"))
    assert regression.attributes == ("sex", "age", "size")
    assert synthesis.fit_attributes(model).attributes == ("sex", "age")          # the default is unchanged
    paper = fit_morphable_model(training, variance=None, scale="paper")
    assert "size" not in synthesis.attribute_values(paper)


# ----------------------------------------------------------------------------- texture without the eyes


def test_eye_region_rule():
    names = EYES[:4]
    lattice = EYE_LATTICE[:4]
    half = 13.0                                          # half the corner distance (45 - 19) / 2
    centre = np.array([-32.0, 22.0, 0.0])
    probes = np.array([centre, centre + [EYE_REGION_HALF_LENGTH * half * 0.99, 0, 0],
                       centre + [EYE_REGION_HALF_LENGTH * half * 1.01, 0, 0],
                       centre + [0, EYE_REGION_HALF_HEIGHT * half * 0.99, 5],
                       centre + [0, -EYE_REGION_HALF_HEIGHT * half * 1.01, 0],
                       -centre * [1, -1, 1] + [0, 0, 9],    # the left eye's centre, any depth
                       [0.0, 22.0, 0.0]])                  # the nose bridge
    np.testing.assert_array_equal(eye_region_mask(probes, names, lattice), [1, 1, 0, 1, 0, 1, 0])
    # a uniform scale of points and lattice gives the same region; missing corners give none
    np.testing.assert_array_equal(eye_region_mask(1.3 * probes, names, 1.3 * lattice),
                                  eye_region_mask(probes, names, lattice))
    assert not eye_region_mask(probes, ("a", "b", "c", "d"), lattice).any()
    # M faces: the union of their regions
    shifted = lattice + [0, 6.0, 0]
    union = eye_region_mask(np.stack([probes, probes]), names, np.stack([lattice, shifted]))
    np.testing.assert_array_equal(union, eye_region_mask(probes, names, lattice) | eye_region_mask(probes, names,
                                                                                                 shifted))


def test_impute_masked_uses_the_unmasked_faces_mean():
    values = np.arange(4 * 3 * 2, dtype=float).reshape(4, 3, 2)
    mask = np.array([[1, 0, 1], [0, 0, 1], [0, 0, 1], [0, 1, 1]], bool)
    out = impute_masked(values, mask)
    np.testing.assert_allclose(out[0, 0], values[1:, 0].mean(0))
    np.testing.assert_allclose(out[3, 1], values[:3, 1].mean(0))
    np.testing.assert_allclose(out[:, 2], np.broadcast_to(values[:, 2].mean(0), (4, 2)))   # masked everywhere
    np.testing.assert_array_equal(out[~mask], values[~mask])


def _eye_training(m: int = 8) -> TrainingSet:
    true, colors, subjects, sex, age, filled = _true_faces(m=m)
    eyes = eye_region_mask(true, EYES, np.broadcast_to(EYE_LATTICE, (m, *EYE_LATTICE.shape)))
    colors = colors.copy()
    rng = np.random.default_rng(13)
    colors[:, eyes] = rng.random((m, int(eyes.sum()), 3))          # wild eyeball colours
    colors[filled] = rng.random((int(filled.sum()), 3))            # and filled holes
    return TrainingSet(true, colors, GRID, subjects, sex, age, EYES, EYE_LATTICE, filled)


def test_texture_components_leave_out_the_eyes_and_filled_points():
    training = _eye_training()
    model = fit_morphable_model(training, variance=None)
    eyes = model.texture_excluded
    assert model.texture_mask == "eyes" and eyes.sum() == len(model.texture_excluded_points)
    assert 0.01 < eyes.mean() < 0.06                                # a few % of the points
    for k, component in enumerate(model.texture.components):
        energy = (component.reshape(-1, 3) ** 2).sum(axis=1)
        assert energy[eyes].sum() / energy.sum() <= 1e-6, k
    # the training faces' unmasked texels reconstruct exactly with all components
    recon = model.texture.reconstruct(model.texture.coefficients).reshape(training.colors.shape)
    keep = ~(training.filled | eyes[None])
    assert np.abs(recon[keep] - training.colors[keep]).max() <= 1e-9
    # what is masked does not matter: other eye and filled colours give the same texture model, bit for bit
    other = training.colors.copy()
    other[~keep] = 0.5
    again = fit_morphable_model(TrainingSet(training.points, other, GRID, training.subjects, training.sex,
                                            training.age_years, EYES, EYE_LATTICE, training.filled), variance=None)
    assert again.texture.components.tobytes() == model.texture.components.tobytes()
    # without the mask the eyes dominate; "filled" leaves them in
    none = fit_morphable_model(training, variance=None, mask="none")
    energy = (none.texture.components[0].reshape(-1, 3) ** 2).sum(axis=1)
    assert energy[eyes].sum() / energy.sum() > 0.1
    filled_only = fit_morphable_model(training, variance=None, mask="filled")
    assert filled_only.texture_excluded_points.size == 0 and filled_only.texture_mask == "filled"


def test_projection_of_a_new_face_ignores_its_masked_texels():
    training = _eye_training()
    model = fit_morphable_model(training, variance=None, scale="paper")
    face = 3
    points, colors = training.points[face], training.colors[face]
    exact = synthesis.project(model, points, colors, filled=training.filled[face])
    np.testing.assert_allclose(exact.coefficients.texture, model.texture.coefficients[face], atol=1e-9)
    assert exact.texture_rms < 1e-9
    changed = colors.copy()
    changed[model.texture_excluded | training.filled[face]] = 0.0
    again = synthesis.project(model, points, changed, filled=training.filled[face])
    np.testing.assert_allclose(again.coefficients.texture, exact.coefficients.texture, atol=1e-12)
    assert again.texture_rms < 1e-9


def test_projection_puts_a_resampled_face_in_the_models_frame():
    true, colors, subjects, sex, age, _ = _true_faces(m=6)
    training = TrainingSet(true * FACTORS[:, None, None], colors, GRID, subjects, sex, age, normalize_scale=FACTORS)
    for scale in ("metric", "procrustes"):
        model = fit_morphable_model(training, variance=None, scale=scale)
        result = synthesis.project(model, true[2] * FACTORS[2], colors[2], scale=float(FACTORS[2]))
        np.testing.assert_allclose(result.coefficients.shape, model.shape.coefficients[2], atol=1e-6)
        assert result.shape_rms_mm < 1e-6, scale


@pytest.mark.parametrize("scale", ["metric", "procrustes"])
def test_sized_and_masked_models_are_deterministic(tmp_path, scale):
    project, _, _ = _scaled_project(tmp_path)
    a = pca_stage.build_model(project, pca_stage.Config(scale=scale))
    b = pca_stage.build_model(project, pca_stage.Config(scale=scale))
    assert write_model_layer(tmp_path / "a.usdc", a).read_bytes() == write_model_layer(tmp_path / "b.usdc",
                                                                                        b).read_bytes()


def test_a_corrupt_normalize_layer_is_named(tmp_path):
    project, _, _ = _scaled_project(tmp_path)
    project.normalize_layer("s004").write_text("#usda 1.0\nover \"Subject\" {\n  uniform double faceStim:normal")
    with pytest.raises(InputError, match=r"s004/normalize.usda: cannot read the normalisation layer"):
        pca_stage.run(project)
