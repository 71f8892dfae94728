"""pipeline.render.colour: the sRGB transfer against its formula written out here, the exposure
step's recorded clip, PNG (8/16 bit, sRGB chunk) and EXR (chromaticities, recipe) files read back,
and SHINE-style equalisation within 0.5 %."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from pipeline.render import colour


def _srgb_formula(x):
    """IEC 61966-2-1: 12.92 x for x <= 0.0031308, else 1.055 x^(1/2.4) - 0.055."""
    x = np.asarray(x, np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def test_srgb_encode_decode_follow_iec_61966_2_1():
    x = np.array([0.0, 0.001, 0.0031308, 0.0031309, 0.01, 0.18, 0.5, 1.0])
    assert np.allclose(colour.srgb_encode(x), _srgb_formula(x), rtol=0, atol=1e-15)
    assert colour.srgb_encode(0.18) == pytest.approx(0.46135612950044164, abs=1e-12)   # mid grey
    assert colour.srgb_encode(1.0) == pytest.approx(1.0, abs=1e-15)
    encoded = np.linspace(0, 1, 101)
    decoded = colour.srgb_decode(encoded)
    expected = np.where(encoded <= 0.04045, encoded / 12.92, ((encoded + 0.055) / 1.055) ** 2.4)
    assert np.allclose(decoded, expected, atol=1e-15)
    assert np.allclose(colour.srgb_encode(decoded), encoded, atol=1e-12)


def test_out_of_range_values_are_refused_not_clamped():
    with pytest.raises(ValueError, match=r"srgb_encode: values span \[0, 1.5\], outside \[0, 1\]; apply expose"):
        colour.srgb_encode([0.0, 1.5])
    with pytest.raises(ValueError, match="srgb_decode"):
        colour.srgb_decode([-0.1])


def test_exposure_scales_by_two_to_the_ev_and_records_the_clip():
    image = np.zeros((4, 5, 3), np.float32)
    image[0, 0] = (0.3, 0.2, 0.1)
    image[1, 1] = (0.6, 0.1, 0.1)      # 1.2 after +1 EV: clipped
    image[2, 2] = (-0.01, 0.1, 0.1)    # below 0
    exposed = colour.expose(image, ev=1.0)
    assert np.allclose(exposed.image[0, 0], (0.6, 0.4, 0.2))
    assert np.allclose(exposed.image[1, 1], (1.0, 0.2, 0.2))
    assert exposed.clipped_high == pytest.approx(1 / 20) and exposed.clipped_low == pytest.approx(1 / 20)
    assert exposed.record() == {"ev": 1.0, "clipped_high": 0.05, "clipped_low": 0.05}
    assert colour.expose(image, -1.0).clipped_high == 0.0


def test_png_8_and_16_bit_carry_srgb_and_the_encoded_values(tmp_path):
    rng = np.random.default_rng(0)
    image = rng.uniform(0, 1, (6, 7, 3)).astype(np.float32)
    for bits, top in ((8, 255), (16, 65535)):
        path = tmp_path / f"a{bits}.png"
        record = colour.write_png(path, image, bits=bits)
        assert record.clipped_high == 0.0
        data = path.read_bytes()
        assert b"sRGB\x00" in data and b"gAMA" in data and b"cHRM" in data
        if bits == 8:
            decoded = np.asarray(Image.open(path), np.int64)
        else:  # 16-bit RGB: parse the rows ourselves (Pillow reads 16-bit RGB as 8-bit)
            import zlib

            idat = data[data.index(b"IDAT") + 4:data.index(b"IEND") - 8]
            raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(6, 1 + 7 * 6)
            assert (raw[:, 0] == 0).all()
            decoded = raw[:, 1:].copy().view(">u2").reshape(6, 7, 3).astype(np.int64)
        expected = np.round(_srgb_formula(image.astype(np.float64)) * top).astype(np.int64)
        assert np.array_equal(decoded, expected)
    assert colour.encode_png(image) == colour.encode_png(image.copy())  # same bytes


def test_exr_holds_linear_values_chromaticities_and_the_recipe(tmp_path):
    import OpenEXR

    image = np.array([[[0.5, 2.0, -0.25], [1e-4, 100.0, 0.18]]], np.float32)
    recipe = {"identity": "average_female", "expression": {"AU12": 1.0}, "seed": 7}
    path = colour.write_exr(tmp_path / "a.exr", image, recipe)
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        header = dict(exr.header())
        channels = exr.channels()
        values = np.stack([channels[c].pixels for c in "RGB"], -1)
        assert channels["R"].pixels.dtype == np.float32
    assert np.array_equal(values, image)
    assert np.allclose(np.asarray(header["chromaticities"], float).ravel(),
                       [0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290], atol=1e-6)
    assert json.loads(header[colour.RECIPE_ATTRIBUTE]) == recipe
    back, head = colour.read_exr(path)
    assert np.array_equal(back, image) and head[colour.RECIPE_ATTRIBUTE] == recipe


def test_equalise_matches_mean_luminance_and_rms_contrast_within_half_a_percent():
    rng = np.random.default_rng(3)
    images = [np.clip(rng.normal(m, s, (24, 24, 3)) * np.array([1.0, 0.9, 0.8]), 0, None)
              for m, s in ((0.2, 0.05), (0.4, 0.15), (0.3, 0.1))]
    mask = np.zeros((24, 24), bool)
    mask[4:20, 4:20] = True
    out = colour.equalise(images, target_mean=0.25, target_rms=0.06, mask=mask)
    assert len(out) == 3
    for before, result in zip(images, out):
        y = result.image @ np.array([0.2126, 0.7152, 0.0722])
        assert abs(y[mask].mean() - 0.25) <= 0.005 * 0.25
        assert abs(y[mask].std() - 0.06) <= 0.005 * 0.06
        assert result.mean == pytest.approx(y[mask].mean(), rel=1e-5)
        assert np.array_equal(result.image[~mask], before[~mask].astype(np.float32))  # outside the mask untouched
        assert set(result.record()) == {"mean_before", "rms_before", "mean", "rms", "gain", "offset", "clipped"}
    # default targets: the set's own averages
    out = colour.equalise(images)
    means = [o.mean for o in out]
    assert max(means) - min(means) <= 0.01 * np.mean(means)


def test_equalise_rejects_a_flat_image():
    flat = np.full((4, 4, 3), 0.3)
    with pytest.raises(ValueError, match="image 1 has uniform luminance over the mask"):
        colour.equalise([np.random.default_rng(0).uniform(0, 1, (4, 4, 3)), flat], 0.3, 0.1)
