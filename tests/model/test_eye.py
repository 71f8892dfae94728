"""The eye model (pipeline.model.eye): anatomy, mesh consistency, iris textures, pupil size."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from PIL import Image

from pipeline.errors import InputError
from pipeline.model.eye import (EYE_PARTS, FACSHUMAN_IRIS_CROP, IRIS_COLOURS, EyeAnatomy, EyeError, EyeWarning, IrisImageError,
                                entrance_pupil, eye_meshes, load_iris_image, procedural_iris,
                                pupil_from_luminance)

A = EyeAnatomy()


@pytest.fixture(scope="module")
def meshes():
    return eye_meshes(A)


def as64(mesh):
    return mesh.vertices.astype(np.float64)


def boundary_edges(faces: np.ndarray, vertices: np.ndarray) -> list[tuple[int, int]]:
    """Edges used by one triangle only, after welding vertices with identical coordinates."""
    _, weld = np.unique(vertices, axis=0, return_inverse=True)
    f = weld.ravel()[faces]
    edges = Counter(tuple(sorted(e)) for e in np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).tolist())
    return [e for e, n in edges.items() if n == 1]


# ---------------------------------------------------------------- anatomy

def test_profile_of_the_default_eye_written_out():
    zc = 13.5 - 7.8
    zl = zc + math.sqrt(7.8 ** 2 - 5.85 ** 2)
    zs = zl - math.sqrt(12.0 ** 2 - 5.85 ** 2)
    assert A.cornea_centre_z == pytest.approx(zc)
    assert A.limbus_z == pytest.approx(zl) and zl == pytest.approx(10.8592, abs=1e-4)
    assert A.sclera_centre_z == pytest.approx(zs) and zs == pytest.approx(0.3817, abs=1e-4)
    assert A.corneal_sag == pytest.approx(13.5 - zl)
    assert A.axial_length == pytest.approx(13.5 - (zs - 12.0))


def test_entrance_pupil_single_surface_refraction_written_out():
    n, r, d = 1.376, 7.8, A.corneal_sag  # pupil plane = limbus plane, 2.641 mm behind the apex
    image = 1 / ((n - 1) / r - n / d)  # n/d + 1/s' = (n - 1)/R
    ep = entrance_pupil(A)
    assert image == pytest.approx(-2.1148, abs=1e-4)
    assert ep.z == pytest.approx(13.5 + image) and ep.magnification == pytest.approx(n * -image / d)
    assert ep.magnification == pytest.approx(1.102, abs=1e-3) and ep.diameter == pytest.approx(4.0 * ep.magnification)
    assert A.limbus_z < ep.z < 13.5  # virtual, in front of the real pupil


def test_scaled_scales_lengths_not_the_pupil_index_or_kappa():
    s = A.scaled(1.05)
    assert s.sclera_diameter_mm == pytest.approx(25.2) and s.iris_diameter_mm == pytest.approx(12.285)
    assert s.apex_to_rotation_centre_mm == pytest.approx(14.175) and s.cornea_radius_mm == pytest.approx(8.19)
    assert (s.pupil_diameter_mm, s.cornea_ior, s.kappa_deg) == (A.pupil_diameter_mm, A.cornea_ior, A.kappa_deg)


def test_scaled_clamps_to_the_anthropometric_limits_with_a_warning():
    with pytest.warns(EyeWarning) as record:
        big = A.scaled(1.3)
    assert [str(w.message) for w in record] == [
        "eye scale 1.3 would make the sclera diameter 31.20 mm, above the anthropometric limit 27 mm; clamped to 1.125",
        "eye scale 1.125 would make the iris diameter 13.16 mm, above the anthropometric limit 12.97 mm; "
        "clamped to 1.109"]
    assert big.sclera_diameter_mm <= 27.0 + 1e-9 and big.iris_diameter_mm == pytest.approx(12.97)
    with pytest.warns(EyeWarning) as record:
        small = A.scaled(0.5)
    assert "below the anthropometric limit 21 mm" in str(record[0].message)
    assert "iris diameter 10.24 mm, below the anthropometric limit 10.45 mm" in str(record[1].message)
    assert small.sclera_diameter_mm >= 21.0 - 1e-9 and small.iris_diameter_mm >= 10.45 - 1e-9
    with pytest.raises(EyeError, match=r"eye scale factor 0 must be a finite number > 0"):
        A.scaled(0)


@pytest.mark.parametrize("kwargs, message", [
    ({"pupil_diameter_mm": 9.0}, r"pupil diameter 9 mm is outside 2-8 mm"),
    ({"pupil_diameter_mm": float("nan")}, r"eye anatomy pupil_diameter_mm = nan is not a finite number"),
    ({"iris_diameter_mm": 16.0}, r"iris radius 8 mm must be smaller than the cornea radius 7.8 mm"),
    ({"cornea_ior": 1.0}, r"cornea_ior 1 must be > 1"),
    ({"sclera_diameter_mm": -1.0}, r"sclera_diameter_mm = -1 must be > 0"),
    ({"apex_to_rotation_centre_mm": 8.0},
     r"apex_to_rotation_centre_mm 8 puts the rotation centre \+5.12 mm from the eyeball's centre \(limit 3.0 mm\)"),
])
def test_bad_anatomy_is_refused_with_the_value(kwargs, message):
    with pytest.raises(EyeError, match=message):
        EyeAnatomy(**kwargs)
    assert issubclass(EyeError, InputError)


# ---------------------------------------------------------------- meshes

def test_parts_types_and_shapes(meshes):
    assert tuple(meshes) == EYE_PARTS
    for name, m in meshes.items():
        n = len(m.vertices)
        assert m.vertices.dtype == np.float32 and m.vertices.shape == (n, 3), name
        assert m.faces.dtype == np.int64 and m.faces.min() >= 0 and m.faces.max() < n, name
        assert m.normals.dtype == np.float32 and np.allclose(np.linalg.norm(m.normals, axis=1), 1, atol=1e-6), name
        assert m.uv is None or (m.uv.dtype == np.float32 and m.uv.shape == (n, 2)), name
    assert meshes["cornea"].uv is None and meshes["sclera"].uv is not None and meshes["iris"].uv is not None


def test_triangles_wind_the_way_their_normals_point(meshes):
    for name, m in meshes.items():
        p = as64(m)
        a, b, c = (p[m.faces[:, i]] for i in range(3))
        face_normal = np.cross(b - a, c - a)
        assert (np.linalg.norm(face_normal, axis=1) > 1e-9).all(), f"{name}: degenerate triangles"
        assert ((face_normal * m.normals[m.faces].mean(axis=1)).sum(axis=1) > 0).all(), name


def test_surfaces_lie_on_their_spheres_and_the_apex_is_13_5_mm_ahead(meshes):
    sclera, cornea = as64(meshes["sclera"]), as64(meshes["cornea"])
    assert np.allclose(np.linalg.norm(sclera - (0, 0, A.sclera_centre_z), axis=1), 12.0, atol=1e-5)
    cap = cornea[cornea[:, 2] > A.limbus_z + 1e-4]
    assert np.allclose(np.linalg.norm(cap - (0, 0, A.cornea_centre_z), axis=1), 7.8, atol=1e-5)
    assert cornea[:, 2].max() == pytest.approx(13.5, abs=1e-6)
    assert np.isclose(cornea[:, :2], 0).all(axis=1)[cornea[:, 2].argmax()]
    # smooth analytic normals: radial on the spheres
    assert np.allclose(meshes["sclera"].normals, (sclera - (0, 0, A.sclera_centre_z)) / 12.0, atol=1e-5)


def test_sclera_cornea_and_iris_meet_at_the_limbus_without_gaps(meshes):
    def ring(points):
        r = np.hypot(points[:, 0], points[:, 1])
        on = np.isclose(points[:, 2], A.limbus_z, atol=1e-5) & np.isclose(r, A.iris_radius, atol=1e-5)
        return {tuple(p) for p in points[on].tolist()}

    sclera, iris = meshes["sclera"], meshes["iris"]
    rim = ring(sclera.vertices)
    assert len(rim) == 64 and rim == ring(meshes["cornea"].vertices) == ring(iris.vertices)  # bit-identical
    # the sclera's only open boundary is the limbus ring; the iris's are the limbus and the pupil
    open_sclera = {v for e in boundary_edges(sclera.faces, sclera.vertices) for v in e}
    _, weld = np.unique(sclera.vertices, axis=0, return_inverse=True)
    welded = np.unique(sclera.vertices, axis=0)
    assert {tuple(welded[i].tolist()) for i in open_sclera} == rim
    iris_open = {v for e in boundary_edges(iris.faces, iris.vertices) for v in e}
    r = np.hypot(*np.unique(iris.vertices, axis=0)[sorted(iris_open)][:, :2].T)
    assert np.allclose(np.sort(np.unique(np.round(r, 4))), [A.pupil_radius, A.iris_radius], atol=1e-4)


def test_cornea_is_a_closed_outward_volume(meshes):
    cornea = meshes["cornea"]
    assert boundary_edges(cornea.faces, cornea.vertices) == []
    p = as64(cornea)
    a, b, c = (p[cornea.faces[:, i]] for i in range(3))
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    h = A.corneal_sag
    analytic = math.pi * h * h * (3 * 7.8 - h) / 3 + math.pi * A.iris_radius ** 2 * A.chamber_back_mm
    assert volume == pytest.approx(analytic, rel=0.01)


def test_iris_and_pupil_lie_inside_the_cornea_volume_and_the_volume_inside_the_sclera(meshes):
    back = A.limbus_z - A.chamber_back_mm
    for name in ("iris", "pupil"):
        p = as64(meshes[name])
        assert (np.hypot(p[:, 0], p[:, 1]) <= A.iris_radius + 1e-5).all() and (p[:, 2] > back).all(), name
        assert (p[:, 2] <= A.limbus_z + 1e-6).all(), name
    cornea = as64(meshes["cornea"])
    behind = cornea[cornea[:, 2] < A.limbus_z - 1e-6]
    assert (np.linalg.norm(behind - (0, 0, A.sclera_centre_z), axis=1) < 12.0).all()
    pupil = as64(meshes["pupil"])
    assert np.hypot(pupil[:, 0], pupil[:, 1]).max() > A.pupil_radius  # covers the pupil hole


def test_iris_uv_maps_the_texture_pupil_edge_to_the_mesh_pupil_edge(meshes):
    iris = meshes["iris"]
    p, uv = as64(iris), iris.uv.astype(np.float64)
    r = np.hypot(p[:, 0], p[:, 1])
    rho = 2 * np.hypot(uv[:, 0] - 0.5, uv[:, 1] - 0.5)
    expected = 0.35 + 0.65 * (r - A.pupil_radius) / (A.iris_radius - A.pupil_radius)
    assert np.allclose(rho, expected, atol=1e-6)
    # +X (the subject's left) to the image's right, +Y up
    right = p[:, 0].argmax()
    assert uv[right, 0] == pytest.approx(1.0, abs=1e-6) and uv[right, 1] == pytest.approx(0.5, abs=1e-6)


def test_sclera_uv_and_limbus_blend(meshes):
    sclera = meshes["sclera"]
    p, uv = as64(sclera), sclera.uv.astype(np.float64)
    theta = np.arctan2(np.hypot(p[:, 0], p[:, 1]), p[:, 2] - A.sclera_centre_z)
    assert np.allclose(uv[:, 1], 1 - theta / np.pi, atol=1e-5)
    assert uv[:, 0].min() == 0.0 and uv[:, 0].max() == 1.0
    arc = 12.0 * (theta - theta.min())
    assert np.allclose(sclera.limbus[arc < 1e-6], 0.0)
    assert np.allclose(sclera.limbus[arc > A.limbus_width_mm + 1e-3], 1.0)
    assert (np.diff(sclera.limbus[np.argsort(arc)]) >= -1e-6).all()


def test_iris_cone_moves_the_pupil_margin_forward():
    m = eye_meshes(EyeAnatomy(iris_cone_mm=0.4), segments=16)["iris"]
    p = as64(m)
    inner = np.isclose(np.hypot(p[:, 0], p[:, 1]), 2.0, atol=1e-5)
    assert np.allclose(p[inner, 2], A.limbus_z + 0.4, atol=1e-5)
    assert (m.normals[:, 2] > 0.9).all() and (m.normals[:, 2] < 1).all()


def test_meshes_are_deterministic():
    a, b = eye_meshes(A, segments=32), eye_meshes(A, segments=32)
    for name in EYE_PARTS:
        for field in ("vertices", "faces", "normals", "uv", "limbus"):
            x, y = getattr(a[name], field), getattr(b[name], field)
            assert (x is None and y is None) or x.tobytes() == y.tobytes(), (name, field)


def test_mesh_arguments_are_checked():
    with pytest.raises(EyeError, match=r"eye mesh segments 4 must be an integer >= 8"):
        eye_meshes(A, segments=4)
    with pytest.raises(EyeError, match=r"texture_pupil 1.2 must be between 0 and 1"):
        eye_meshes(A, texture_pupil=1.2)


# ---------------------------------------------------------------- iris textures

def test_procedural_iris_is_deterministic_for_a_seed():
    a, b = procedural_iris(128, "blue", seed=3), procedural_iris(128, "blue", seed=3)
    assert a.dtype == np.float32 and a.shape == (128, 128, 3)
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != procedural_iris(128, "blue", seed=4).tobytes()
    assert 0.0 <= a.min() and a.max() <= 1.0


@pytest.mark.parametrize("colour", sorted(IRIS_COLOURS))
def test_procedural_iris_layout(colour):
    im = procedural_iris(256, colour, seed=1).astype(np.float64)
    c = (np.arange(256) + 0.5) / 128 - 1
    rho = np.hypot(*np.meshgrid(c, c))
    lum = im @ [0.2126, 0.7152, 0.0722]
    assert lum[rho < 0.3].max() < 0.01  # the pupil is dark
    iris = lum[(rho > 0.45) & (rho < 0.75)].mean()
    assert iris > 5 * lum[rho < 0.3].mean()
    assert lum[(rho > 0.95) & (rho < 1.0)].mean() < iris  # the limbal ring darkens the rim


def test_procedural_iris_colour_is_followed():
    blue, brown = procedural_iris(64, "blue"), procedural_iris(64, "brown")
    ring = lambda im: im[20:44, 4:12].reshape(-1, 3).mean(axis=0)  # noqa: E731
    assert ring(blue)[2] > ring(blue)[0] and ring(brown)[0] > ring(brown)[2]
    rgb = procedural_iris(64, (0.1, 0.3, 0.1))
    assert ring(rgb)[1] > ring(rgb)[0]


@pytest.mark.parametrize("colour, message", [
    ("purple", r"unknown iris colour 'purple' \(known: brown, dark, blue, grey, green, hazel"),
    ((1.2, 0, 0), r"iris colour \(1.2, 0, 0\) is not a name"),
])
def test_procedural_iris_bad_colour(colour, message):
    with pytest.raises(EyeError, match=message):
        procedural_iris(32, colour)


def test_load_iris_image_decodes_srgb_and_drops_alpha(shared_data):
    path = shared_data / "facshuman" / "eyes" / "diffuse_brown.png"
    raw = np.asarray(Image.open(path))
    assert raw.shape == (1024, 1024, 4)  # FACSHuman's are RGBA eyeball atlases
    im = load_iris_image(path)
    assert im.dtype == np.float32 and im.shape == (1024, 1024, 3)
    c = raw[300, 700, :3] / 255.0
    expected = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)  # IEC 61966-2-1
    assert np.allclose(im[300, 700], expected, atol=1e-6)
    crop = load_iris_image(path, crop=FACSHUMAN_IRIS_CROP)
    assert crop.shape == (220, 220, 3) and np.array_equal(crop[0, 0], im[295 - 110, 725 - 110])
    lum = crop.astype(np.float64) @ [0.2126, 0.7152, 0.0722]
    assert lum[110, 110] < 0.01 and lum[110, 110 + 60] > 5 * lum[110, 110]  # the pupil at the centre, iris around


def test_load_iris_image_errors_name_the_file(tmp_path, shared_data):
    wide = tmp_path / "wide.png"
    Image.new("RGB", (40, 30), (100, 60, 20)).save(wide)
    with pytest.raises(IrisImageError, match=r"wide\.png: iris image is 40 x 30 pixels, not square"):
        load_iris_image(wide)
    grey = tmp_path / "grey.png"
    Image.new("L", (32, 32), 128).save(grey)
    with pytest.raises(IrisImageError, match=r"grey\.png: iris image is L, not RGB"):
        load_iris_image(grey)
    with pytest.raises(IrisImageError, match=r"missing\.png: iris image not found"):
        load_iris_image(tmp_path / "missing.png")
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png")
    with pytest.raises(IrisImageError, match=r"junk\.png: cannot read the iris image"):
        load_iris_image(junk)
    path = shared_data / "facshuman" / "eyes" / "diffuse_blue.png"
    with pytest.raises(IrisImageError, match=r"diffuse_blue\.png: iris crop centre \(1000, 300\) radius 112 px reaches "
                                             r"outside the 1024 x 1024 image"):
        load_iris_image(path, crop=(1000, 300, 112))
    rect = tmp_path / "rect.png"  # a non-square RGBA cut-out of a FACSHuman texture
    Image.open(path).crop((608, 188, 832, 300)).save(rect)
    with pytest.raises(IrisImageError, match=r"rect\.png: iris image is 224 x 112 pixels, not square"):
        load_iris_image(rect)


def test_palette_image_is_expanded(tmp_path):
    path = tmp_path / "palette.png"
    Image.new("RGB", (16, 16), (200, 100, 50)).convert("P").save(path)
    im = load_iris_image(path)
    assert im.shape == (16, 16, 3) and im[0, 0, 0] > im[0, 0, 2]


# ---------------------------------------------------------------- pupil

def test_pupil_from_luminance_known_answer():
    # written out: L = 100 cd/m^2, a 60 deg field (a = pi 30^2 deg^2), both eyes, the reference age
    flux = 100.0 * math.pi * 30.0 ** 2 * 1.0
    x = (flux / 846.0) ** 0.41
    expected = 7.75 - 5.75 * x / (x + 2.0)
    assert pupil_from_luminance(100.0) == pytest.approx(expected, abs=1e-12)
    assert expected == pytest.approx(2.8960, abs=1e-4)  # by hand: F/846 = 334.2, ^0.41 = 10.83


def test_pupil_from_luminance_age_eyes_and_arrays():
    d_sd = pupil_from_luminance(1.0, field_deg=20.0)
    old = pupil_from_luminance(1.0, field_deg=20.0, age=70.0)
    assert old == pytest.approx(d_sd + (70.0 - 28.58) * (0.02132 - 0.009562 * d_sd), abs=1e-12)
    assert old < d_sd
    assert pupil_from_luminance(1.0, field_deg=20.0, eyes=1) > d_sd  # one eye adapted: a larger pupil
    lum = np.array([0.001, 0.1, 10.0, 1000.0])
    d = pupil_from_luminance(lum)
    assert d.shape == (4,) and (np.diff(d) < 0).all() and 2.0 <= d.min() and d.max() <= 7.75


@pytest.mark.parametrize("kwargs, message", [
    ({"cd_m2": -1.0}, r"luminance -1.0 cd/m\^2 must be finite and >= 0"),
    ({"cd_m2": 1.0, "age": 10}, r"observer age 10 is outside 20-83 years"),
    ({"cd_m2": 1.0, "eyes": 3}, r"adapted eyes 3 must be 1 or 2"),
    ({"cd_m2": 1.0, "field_deg": 0}, r"adapting field diameter 0 deg must be in \(0, 180\]"),
])
def test_pupil_from_luminance_bad_input(kwargs, message):
    with pytest.raises(EyeError, match=message):
        pupil_from_luminance(**kwargs)
