"""model.usdc: round trip, validation, and the UsdSkel blend-shape setup (pipeline.usd.model_layer)."""

from __future__ import annotations

import numpy as np
import pytest

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.errors import InputError
from pipeline.geometry.layout import GridLayout
from pipeline.model.pca import TrainingSet, fit_morphable_model
from pipeline.usd import model_layer
from pipeline.usd.model_layer import read_model_layer, write_model_layer
from pipeline.usd.plugin import MODEL_API, RESAMPLE_API
from pipeline.usd.validate import validation_errors
from pxr import Usd, UsdGeom, UsdSkel, Vt
from tests.synthetic_faces import synthetic_training_faces

SMALL = GridLayout(2, 3, 6, 5)


@pytest.fixture(scope="module")
def model():
    points, colors, subjects, sex, age = synthetic_training_faces(SMALL, 4, 4, seed=1)
    training = TrainingSet(points, colors, SMALL, subjects, sex, age, lattice_names=("a",),
                           lattice_points=[[1.0, 2.0, 3.0]])
    return fit_morphable_model(training, variance=0.98)


@pytest.fixture(scope="module")
def written(model, tmp_path_factory):
    return write_model_layer(tmp_path_factory.mktemp("model") / "model.usdc", model)


def test_layer_validates_with_zero_errors(written):
    assert validation_errors(written) == []


def test_round_trip(model, written):
    back = read_model_layer(written)
    assert back.layout == model.layout
    assert back.subjects == model.subjects and back.sex == model.sex
    np.testing.assert_allclose(back.age_years, model.age_years)
    assert back.variance_kept == pytest.approx(0.98)
    assert back.lattice_names == ("a",)
    np.testing.assert_allclose(back.lattice_points, [[1, 2, 3]])
    for a, b in ((back.shape, model.shape), (back.texture, model.texture)):
        assert a.n_components == b.n_components
        np.testing.assert_allclose(a.mean, b.mean, atol=1e-4)
        np.testing.assert_allclose(a.eigenvalues, b.eigenvalues, rtol=1e-6)
        np.testing.assert_allclose(a.total_variance, b.total_variance, rtol=1e-5)
        np.testing.assert_allclose(a.scaled_components, b.scaled_components, atol=1e-5)
        np.testing.assert_allclose(a.coefficients, b.coefficients, atol=1e-5)
        np.testing.assert_allclose(a.components @ a.components.T, np.eye(a.n_components), atol=1e-5)


def test_prims_schemas_and_metadata(model, written):
    stage = Usd.Stage.Open(str(written))
    assert stage.GetDefaultPrim().GetPath() == model_layer.MODEL
    assert stage.GetDefaultPrim().IsA(UsdSkel.Root)
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.001 and UsdGeom.GetStageUpAxis(stage) == "Y"
    face = stage.GetPrimAtPath(model_layer.FACE)
    assert face.IsA(UsdGeom.Mesh) and face.HasAPI(MODEL_API) and face.HasAPI(RESAMPLE_API)
    assert face.GetAttribute("faceStim:model:sampleCount").Get() == 8
    assert list(face.GetAttribute("faceStim:model:subjectSex").Get()) == list(model.sex)
    np.testing.assert_allclose(face.GetAttribute("faceStim:model:shapeExplainedVariance").Get(),
                               model.shape.explained_variance_ratio, rtol=1e-6)
    k = model.texture.n_components
    primvars = UsdGeom.PrimvarsAPI(face)
    for j in range(k):
        pv = primvars.GetPrimvar(f"faceStim:texturePC{j + 1:03d}")
        assert pv.GetInterpolation() == UsdGeom.Tokens.vertex
        assert pv.GetTypeName() == "color3f[]"
        np.testing.assert_allclose(np.asarray(pv.Get()).reshape(-1), model.texture.scaled_components[j], atol=1e-6)
    assert not primvars.GetPrimvar(f"faceStim:texturePC{k + 1:03d}")
    np.testing.assert_allclose(np.asarray(UsdGeom.Mesh(face).GetDisplayColorAttr().Get()).reshape(-1),
                               model.texture.mean, atol=1e-6)


def test_blend_shape_prims_are_named_as_their_tokens(tmp_path):
    # Blender (5.0.1) names shape keys after skel:blendShapes; the prims must carry the same names
    points, colors, subjects, sex, age = synthetic_training_faces(SMALL, 3, 3, seed=7)
    small = fit_morphable_model(TrainingSet(points, colors, SMALL, subjects, sex, age), variance=0.98)
    stage = Usd.Stage.Open(str(write_model_layer(tmp_path / "model.usdc", small)))
    binding = UsdSkel.BindingAPI(stage.GetPrimAtPath(model_layer.FACE))
    tokens = [str(t) for t in binding.GetBlendShapesAttr().Get()]
    targets = binding.GetBlendShapeTargetsRel().GetTargets()
    assert len(tokens) == len(targets) == small.shape.n_components >= 2
    for i, (token, target) in enumerate(zip(tokens, targets)):
        assert token == model_layer.shape_token(i) == f"shapePC{i + 1:03d}"
        assert target == model_layer.FACE.AppendChild(token)
        assert stage.GetPrimAtPath(target).IsA(UsdSkel.BlendShape)
    shapes = [p.GetName() for p in stage.GetPrimAtPath(model_layer.FACE).GetChildren() if p.IsA(UsdSkel.BlendShape)]
    assert shapes == tokens


def test_blend_shapes_are_sigma_times_components_and_bound(model, written):
    stage = Usd.Stage.Open(str(written))
    face = stage.GetPrimAtPath(model_layer.FACE)
    binding = UsdSkel.BindingAPI(face)
    k = model.shape.n_components
    tokens = [f"shapePC{j + 1:03d}" for j in range(k)]
    assert list(binding.GetBlendShapesAttr().Get()) == tokens
    targets = binding.GetBlendShapeTargetsRel().GetTargets()
    assert [t.name for t in targets] == tokens
    for j, target in enumerate(targets):
        offsets = np.asarray(UsdSkel.BlendShape(stage.GetPrimAtPath(target)).GetOffsetsAttr().Get())
        np.testing.assert_allclose(offsets.reshape(-1), model.shape.sigmas[j] * model.shape.components[j], atol=1e-5)
    assert binding.GetSkeletonRel().GetTargets() == [model_layer.SKELETON]
    anim = UsdSkel.Animation(stage.GetPrimAtPath(model_layer.ANIMATION))
    assert list(anim.GetBlendShapesAttr().Get()) == tokens
    assert list(anim.GetBlendShapeWeightsAttr().Get()) == [0.0] * k

    # UsdSkel's own resolution: the binding has one skinning target with blend shapes
    root = UsdSkel.Root(stage.GetDefaultPrim())
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.PrimDefaultPredicate)
    (skel_binding,) = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    assert skel_binding.GetSkeleton().GetPath() == model_layer.SKELETON
    (query,) = skel_binding.GetSkinningTargets()
    assert query.GetPrim().GetPath() == model_layer.FACE and query.HasBlendShapes()
    skel_query = cache.GetSkelQuery(skel_binding.GetSkeleton())
    assert list(skel_query.GetAnimQuery().GetBlendShapeOrder()) == tokens

    # weight 1 on PC1 deforms the mean into mean + sigma_1 U_1 (UsdSkel's blend-shape maths)
    shapes = UsdSkel.BlendShapeQuery(binding)
    weights = Vt.FloatArray([1.0] + [0.0] * (k - 1))
    sub_weights, shape_ids, sub_ids = shapes.ComputeSubShapeWeights(weights)
    points = UsdGeom.Mesh(face).GetPointsAttr().Get()
    assert shapes.ComputeDeformedPoints(sub_weights, shape_ids, sub_ids, shapes.ComputeBlendShapePointIndices(),
                                        shapes.ComputeSubShapePointOffsets(), points)
    expected = model.shape.mean + model.shape.sigmas[0] * model.shape.components[0]
    np.testing.assert_allclose(np.asarray(points).reshape(-1), expected, atol=1e-4)


def test_a_composed_weight_override_poses_the_face(model, written, tmp_path):
    """A stronger layer overriding blendShapeWeights is the USD way to pose the model (SD units)."""
    stage = Usd.Stage.CreateInMemory()
    stage.GetRootLayer().subLayerPaths.append(str(written))
    k = model.shape.n_components
    weights = [0.0] * k
    weights[1] = -2.0
    UsdSkel.Animation(stage.GetPrimAtPath(model_layer.ANIMATION)).GetBlendShapeWeightsAttr().Set(Vt.FloatArray(weights))
    root = UsdSkel.Root(stage.GetPrimAtPath(model_layer.MODEL))
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.PrimDefaultPredicate)
    (skel_binding,) = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    anim_weights = cache.GetSkelQuery(skel_binding.GetSkeleton()).GetAnimQuery().ComputeBlendShapeWeights()
    (query,) = skel_binding.GetSkinningTargets()
    mapped = query.GetBlendShapeMapper().Remap(anim_weights)
    shapes = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(query.GetPrim()))
    sub_weights, shape_ids, sub_ids = shapes.ComputeSubShapeWeights(mapped)
    points = UsdGeom.Mesh(query.GetPrim()).GetPointsAttr().Get()
    shapes.ComputeDeformedPoints(sub_weights, shape_ids, sub_ids, shapes.ComputeBlendShapePointIndices(),
                                 shapes.ComputeSubShapePointOffsets(), points)
    np.testing.assert_allclose(np.asarray(points).reshape(-1), model.shape.component_face(1, -2.0), atol=1e-4)


def test_rejects_a_layer_that_is_not_a_model(tmp_path):
    from pipeline.usd.layers import new_stage, save_stage, set_default_prim

    path = tmp_path / "other.usda"
    stage = new_stage(path)
    set_default_prim(stage, UsdGeom.Xform.Define(stage, "/Model").GetPrim())
    save_stage(stage, path)
    with pytest.raises(InputError, match=r"other.usda: no /Model/Face mesh with FaceStimMorphableModelAPI "
                                         r"\(not a morphable model layer\)"):
        read_model_layer(path)
    with pytest.raises(InputError, match="missing.usdc: no such USD file"):
        read_model_layer(tmp_path / "missing.usdc")


def test_write_is_atomic_and_deterministic(model, tmp_path):
    a = write_model_layer(tmp_path / "a" / "model.usdc", model)
    b = write_model_layer(tmp_path / "b" / "model.usdc", model)
    assert a.read_bytes() == b.read_bytes()
    assert sorted(p.name for p in a.parent.iterdir()) == ["model.usdc"]


def _sized_model(scale: str, mask: str = "eyes"):
    points, colors, subjects, sex, age = synthetic_training_faces(SMALL, 3, 3, seed=2)
    factors = np.array([1.2, 0.9, 1.1, 0.8, 1.0, 1.3])
    names = ("eye:eye_outer_r", "eye:eye_inner_r", "eye:eye_inner_l", "eye:eye_outer_l")
    lattice = np.array([[-45.0, 22, 0], [-19.0, 22, 0], [19.0, 22, 0], [45.0, 22, 0]])
    training = TrainingSet(points * factors[:, None, None], colors, SMALL, subjects, sex, age, names,
                           lattice * factors.mean(), normalize_scale=factors,
                           size_known=[True, True, False, True, True, True] if scale == "procrustes" else None)
    return fit_morphable_model(training, variance=None, scale=scale, mask=mask)


@pytest.mark.parametrize("scale", ["metric", "paper", "procrustes"])
def test_scale_centroid_sizes_and_texture_mask_are_recorded(scale, tmp_path):
    model = _sized_model(scale)
    path = write_model_layer(tmp_path / "model.usdc", model)
    assert validation_errors(path) == []
    stage = Usd.Stage.Open(str(path))
    face = stage.GetPrimAtPath(model_layer.FACE)
    assert face.GetAttribute("faceStim:model:scale").Get() == scale
    assert face.GetAttribute("faceStim:model:textureMask").Get() == "eyes"
    assert face.GetAttribute("faceStim:model:scale").IsAuthored()
    excluded = np.asarray(face.GetAttribute("faceStim:model:textureExcludedPoints").Get())
    np.testing.assert_array_equal(excluded, model.texture_excluded_points)
    assert 0 < excluded.size < 0.2 * SMALL.n_points
    sizes = np.asarray(face.GetAttribute("faceStim:model:subjectCentroidSize").Get())
    assert sizes.shape == ((0,) if scale == "paper" else (6,))
    if scale == "procrustes":
        assert sizes[2] == -1.0                                  # unknown units: no true size
    back = read_model_layer(path)
    assert back.scale == scale and back.texture_mask == "eyes"
    np.testing.assert_allclose(back.subject_centroid_size, model.subject_centroid_size, rtol=1e-6)
    np.testing.assert_array_equal(back.texture_excluded, model.texture_excluded)


def test_a_layer_without_the_new_properties_reads_as_paper_and_unmasked(tmp_path):
    """Layers written before issue 7 carry neither property: the schema fallbacks describe them."""
    model = _sized_model("metric")
    path = tmp_path / "model.usda"
    stage = model_layer.build_model_stage(model, path)
    face = stage.GetPrimAtPath(model_layer.FACE)
    for name in ("scale", "subjectCentroidSize", "textureMask", "textureExcludedPoints"):
        assert face.GetAttribute(f"faceStim:model:{name}").IsAuthored()
        face.RemoveProperty(f"faceStim:model:{name}")
    stage.GetRootLayer().Export(str(path))
    assert "faceStim:model:scale" not in path.read_text()
    back = read_model_layer(path)
    assert (back.scale, back.texture_mask) == ("paper", "none")
    assert back.subject_centroid_size.shape == (0,) and back.texture_excluded_points.shape == (0,)


def test_rejects_a_bad_scale_token(tmp_path):
    path = tmp_path / "model.usda"
    stage = model_layer.build_model_stage(_sized_model("metric"), path)
    stage.GetPrimAtPath(model_layer.FACE).GetAttribute("faceStim:model:scale").Set("imperial")
    stage.GetRootLayer().Export(str(path))
    with pytest.raises(InputError, match=r"model.usda: faceStim:model:scale 'imperial' / faceStim:model:textureMask "
                                         r"'eyes' is not one of metric, paper, procrustes / eyes, filled, none"):
        read_model_layer(path)
