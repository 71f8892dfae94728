"""Design files (pipeline.render.design): the shipped demo design, factorial and listed rows,
defaults, and one message test per bad input."""

from __future__ import annotations

import pytest

from pipeline.render.design import (
    DEFAULT_LIGHTS,
    DEMO_DESIGN,
    NO_GAZE,
    DesignError,
    Row,
    load_design,
    parse_design,
)

MINIMAL = 'identities = ["face_a", "face_b"]\n'


def test_demo_design_is_84_images_of_the_issue():
    design = load_design(DEMO_DESIGN)
    rows = design.rows()
    assert design.name == "demo" and len(rows) == 84
    assert design.identities == ("average_female", "average_male")
    assert list(design.expressions) == ["neutral", "happiness", "sadness", "surprise", "fear", "anger", "disgust"]
    assert list(design.gaze) == ["straight", "left15", "right15"]
    assert design.gaze["left15"].azimuth == 15 and design.gaze["right15"].azimuth == -15
    assert [(v.name, v.azimuth) for v in design.views.values()] == [("frontal", 0), ("left30", 30)]
    assert dict(design.expressions["happiness"].weights) == {"AU06": 0.75, "AU12": 0.75}
    assert set(design.render.formats) == {"exr", "png8"}
    assert rows[0] == Row("average_female", "neutral", "straight", "upright", "frontal", "studio")
    assert len({r.stem for r in rows}) == 84


def test_factorial_order_defaults_and_keys():
    design = parse_design(MINIMAL + 'expressions = ["neutral", "happiness"]\n[views]\nfront = {}\nside = {azimuth = 30}\n')
    rows = design.rows()
    assert len(rows) == 2 * 2 * 2
    assert [r.identity for r in rows[:4]] == ["face_a"] * 4  # identity varies slowest
    assert [r.view for r in rows[:2]] == ["front", "side"]  # lighting, then view fastest
    assert not design.has_gaze and rows[0].gaze == NO_GAZE
    assert rows[0].key == "face_a/neutral/none/upright/front/studio"
    assert rows[0].stem == "face_a_neutral_none_upright_front_studio"
    assert design.lighting["studio"].lights == DEFAULT_LIGHTS
    assert (design.render.width, design.render.height, design.render.spp) == (256, 256, 16)


def test_listed_rows_and_one_level_factors():
    text = MINIMAL + '''crossing = "rows"
[expressions]
smile = "6C+12E"
frown = "sadness:0.5"
[[rows]]
identity = "face_b"
expression = "smile"
[[rows]]
identity = "face_a"
expression = "frown"
'''
    design = parse_design(text, name="listed")
    assert [(r.identity, r.expression, r.view) for r in design.rows()] == [("face_b", "smile", "frontal"),
                                                                           ("face_a", "frown", "frontal")]
    assert dict(design.expressions["smile"].weights) == {"AU06": 0.5, "AU12": 1.0}
    assert dict(design.expressions["frown"].weights) == {"AU01": 0.375, "AU04": 0.375, "AU15": 0.375}


def test_lights_and_environment_map(tmp_path):
    import numpy as np

    from pipeline.render.colour import write_exr

    write_exr(tmp_path / "sky.exr", np.ones((4, 8, 3), np.float32))
    (tmp_path / "d.toml").write_text(MINIMAL + '''[lighting.sky]
dome = {type = "DomeLight", texture = "sky.exr", intensity = 0.5}
sun = {type = "DistantLight", direction = [0, -1, -1], intensity = 2}
''')
    design = load_design(tmp_path / "d.toml")
    dome, sun = design.lighting["sky"].lights
    assert dome.texture == (tmp_path / "sky.exr").resolve() and dome.intensity == 0.5
    assert sun.type == "DistantLight" and sun.direction == (0.0, -1.0, -1.0)


@pytest.mark.parametrize("text, message", [
    (MINIMAL + 'expressions = ["AU99"]', r"expressions.AU99: unknown FACS action unit 99 in 'AU99'"),
    (MINIMAL + '[expressions]\nx = "joy"', r"expressions.x: 'joy' is neither an action unit nor a preset"),
    (MINIMAL + '[lighting.a]\nk = {type = "SpotLight", position = [0, 0, 1]}',
     r"lighting.a.k: unknown light type 'SpotLight' \(types: RectLight, SphereLight, DistantLight, DomeLight\)"),
    (MINIMAL + '[render]\nresolution = [0, 64]', r"render.resolution must be > 0, got 0"),
    (MINIMAL + '[render]\nspp = 0', r"render.spp must be > 0, got 0"),
    (MINIMAL + '[render]\nspp = -4', r"render.spp must be > 0, got -4"),
    (MINIMAL + '[render]\nformats = ["jpg"]', r"render.formats \['jpg'\]: give a non-empty list of exr, png8, png16"),
    ('identities = []', r"identities must be a non-empty list"),
    (MINIMAL + 'colour = 1', r"unknown key 'colour'"),
    (MINIMAL + '[views]\nfront = {azimut = 3}', r"views.front: unknown key 'azimut'"),
    (MINIMAL + '[gaze]\nnone = {}', r"gaze level name 'none' is reserved"),
    (MINIMAL + '[gaze]\nme = {target = "camra"}', r"gaze.me.target 'camra': give \[x, y, z\] \(mm, stage space\) or"),
    (MINIMAL + '[render]\nequalise = {mean = 0.2, rms = 0.1, region = "face"}',
     r"render.equalise.region = \"face\" measures the face in the label images: set render.labels = true"),
    (MINIMAL + '[render]\nequalise = {mean = 0.2, rms = 0.1, region = "skin"}',
     r"render.equalise.region 'skin' is not one of image, face"),
    (MINIMAL + '[gaze]\nme = {target = [1, 2]}', r"gaze.me.target must be a list of 3 numbers"),
    (MINIMAL + 'crossing = "rows"\n[[rows]]\nidentity = "face_c"', r"rows\[1\]: unknown identity 'face_c'"),
    (MINIMAL + '[render]\nequalise = {mean = 0.2, rms = 0.1}\nformats = ["png8"]', r"add \"exr\" to render.formats"),
])
def test_bad_design_names_the_file_and_the_entry(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(DesignError, match=message) as info:
        load_design(path)
    assert str(info.value).startswith(str(path))


@pytest.mark.parametrize("content, message", [
    (None, "environment map not found"),
    (b"not an exr at all", "environment map is not an OpenEXR file"),
    (b"\x76\x2f\x31\x01" + b"\0" * 40, "environment map is a damaged OpenEXR file"),
])
def test_unreadable_environment_map(tmp_path, content, message):
    if content is not None:
        (tmp_path / "sky.exr").write_bytes(content)
    (tmp_path / "d.toml").write_text(MINIMAL + '[lighting.a]\ndome = {type = "DomeLight", texture = "sky.exr"}\n')
    with pytest.raises(DesignError, match=message) as info:
        load_design(tmp_path / "d.toml")
    assert str(tmp_path / "sky.exr") in str(info.value)


def test_sphere_lights_around_names_the_spheres_holding_a_point():
    from pipeline.render.design import DEFAULT_LIGHTS, Light, sphere_lights_around

    lights = (*DEFAULT_LIGHTS, Light("bulb", "SphereLight", position=(0.0, 0.0, 700.0), radius=10.0))
    def names(position):
        return [light.name for light in sphere_lights_around(lights, position)]

    assert names((0.0, 0.0, 0.0)) == []
    assert names((0.0, 5.0, 708.0)) == ["bulb"]       # 9.4 mm from its centre
    assert names((0.0, 0.0, 710.5)) == []             # just outside
    assert names((590.0, 50.0, 660.0)) == ["fill"]    # the studio fill, 80 of 100 mm
