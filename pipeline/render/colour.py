"""Colour management for stimuli: linear Rec.709 renders -> exposure -> explicit clip -> sRGB files.

Conventions. Images are ``(h, w, 3)`` (or ``(h, w, 4)`` with alpha for EXR) float32 **linear**
Rec.709 / sRGB primaries, D65 white -- what Mitsuba's ``*_rgb`` variants produce. Relative luminance
is Rec.709 Y = 0.2126 R + 0.7152 G + 0.0722 B (:func:`pipeline.geometry.mesh.luminance`).

The tone step is documented and never implicit (issue 10 item 4):

1. exposure: ``linear * 2**ev`` (``ev`` in stops, 0 = the render's own scale);
2. clip: values outside [0, 1] are set to the nearest bound, and the share of pixels that had a
   channel above 1 (and below 0) is **returned** (:class:`Exposed`) so a manifest can record it;
3. encode: the IEC 61966-2-1 sRGB transfer function, :func:`srgb_encode`
   (``12.92 x`` for ``x <= 0.0031308``, else ``1.055 x^(1/2.4) - 0.055``), quantised by rounding
   to 8 or 16 bits.

:func:`srgb_encode` / :func:`srgb_decode` refuse values outside [0, 1] rather than clamping them.
EXR files (:func:`write_exr`) hold the linear values unchanged (no exposure, no clip), float32,
with the ``chromaticities`` attribute (Rec.709 primaries, D65 white) and the stimulus recipe as a
JSON string attribute :data:`RECIPE_ATTRIBUTE`. PNG files carry an ``sRGB`` chunk (rendering intent
perceptual) and the ``gAMA`` / ``cHRM`` chunks PNG 1.2 recommends beside it.

:func:`equalise` matches mean luminance and RMS contrast across a stimulus set (SHINE's
``lumMatch``, Willenbockel et al. 2010, applied to linear luminance; see its docstring). The
PyPI port ``shinier`` (0.2.3, BSD-3, Charestlab) was considered and not used: it works on 8-bit
grey levels of image files, ships as an sdist with a C++ extension, and pulls matplotlib,
pydantic and tqdm, while the step needed here is a two-parameter linear map on float linear
luminance inside a mask.
"""

from __future__ import annotations

import io
import json
import os
import struct
import tempfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.atomic import atomic_write_bytes
from pipeline.geometry.mesh import linear_to_srgb, luminance, srgb_to_linear

#: Header attribute of an EXR written by :func:`write_exr` holding the recipe (JSON, sorted keys).
RECIPE_ATTRIBUTE = "faceStimRecipe"
#: CIE 1931 xy of the Rec.709 / sRGB primaries (red, green, blue) and the D65 white point.
REC709_PRIMARIES = ((0.64, 0.33), (0.30, 0.60), (0.15, 0.06))
D65_WHITE = (0.3127, 0.3290)
#: Equalisation: the relative tolerance met on mean luminance and RMS contrast (issue 10: 0.5 %).
EQUALISE_TOLERANCE = 0.005

#: PNG sRGB chunk rendering intent 0 (perceptual); gAMA 1/2.2 x 1e5 and the sRGB cHRM (white, r,
#: g, b x y, x 1e5) as PNG 1.2 recommends beside the sRGB chunk for decoders that ignore it.
_SRGB_CHUNK = b"\x00"
_GAMA_CHUNK = struct.pack(">I", 45455)
_CHRM_CHUNK = struct.pack(">8I", 31270, 32900, 64000, 33000, 30000, 60000, 15000, 6000)


def _in_unit_range(values, what: str) -> np.ndarray:
    x = np.asarray(values, np.float64)
    if not np.isfinite(x).all():
        raise ValueError(f"{what}: {int((~np.isfinite(x)).sum())} values are not finite")
    if x.size and (x.min() < 0.0 or x.max() > 1.0):
        raise ValueError(f"{what}: values span [{x.min():.6g}, {x.max():.6g}], outside [0, 1]; apply expose() "
                         "(exposure and an explicit, recorded clip) first")
    return x


def srgb_encode(linear) -> np.ndarray:
    """IEC 61966-2-1 encoding of linear values in [0, 1] (any shape) -> float64 in [0, 1].
    ValueError for values outside [0, 1] (no implicit clamp: use :func:`expose`)."""
    return linear_to_srgb(_in_unit_range(linear, "srgb_encode"))


def srgb_decode(encoded) -> np.ndarray:
    """IEC 61966-2-1 decoding of encoded values in [0, 1] (any shape) -> float64 linear in [0, 1].
    ValueError for values outside [0, 1]."""
    return srgb_to_linear(_in_unit_range(encoded, "srgb_decode"))


@dataclass(frozen=True, eq=False)
class Exposed:
    """What :func:`expose` returns.

    image : (h, w, c) float32 in [0, 1], linear, after exposure and clip
    ev : the exposure applied (stops; the image is the render times 2**ev before the clip)
    clipped_high : share of pixels (0-1) with at least one colour channel above 1 before the clip
    clipped_low : share of pixels with at least one channel below 0 (noise of signed filters)
    """

    image: np.ndarray
    ev: float
    clipped_high: float
    clipped_low: float

    def record(self) -> dict:
        """The tone step for a manifest / recipe: ev and both clipped shares."""
        return {"ev": self.ev, "clipped_high": self.clipped_high, "clipped_low": self.clipped_low}


def expose(linear, ev: float = 0.0) -> Exposed:
    """Exposure ``linear * 2**ev`` then an explicit clip to [0, 1] whose pixel shares are returned.

    linear : (h, w, 3) float linear Rec.709 (alpha, when a 4th channel is there, is clipped but not
    exposed); ev : stops."""
    x = np.asarray(linear, np.float64)
    if x.ndim != 3 or x.shape[2] not in (3, 4):
        raise ValueError(f"expose: image must be (h, w, 3) or (h, w, 4), got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"expose: {int((~np.isfinite(x)).sum())} values are not finite")
    if not np.isfinite(ev):
        raise ValueError(f"expose: ev is {ev!r}")
    x = x.copy()
    x[..., :3] *= 2.0 ** float(ev)
    rgb = x[..., :3]
    high = float((rgb > 1.0).any(-1).mean()) if rgb.size else 0.0
    low = float((rgb < 0.0).any(-1).mean()) if rgb.size else 0.0
    return Exposed(np.clip(x, 0.0, 1.0).astype(np.float32), float(ev), high, low)


def encode_png(linear, bits: int = 8) -> bytes:
    """PNG bytes of a linear (h, w, 3) image already in [0, 1] (ValueError otherwise: expose it
    first): sRGB transfer, rounded to ``bits`` 8 or 16 per channel, with sRGB / gAMA / cHRM
    chunks. Deterministic: the same image gives the same bytes."""
    x = np.asarray(linear)
    if x.ndim != 3 or x.shape[2] != 3:
        raise ValueError(f"encode_png: image must be (h, w, 3), got {x.shape}")
    if bits == 8:
        from PIL import Image, PngImagePlugin

        info = PngImagePlugin.PngInfo()
        info.add(b"sRGB", _SRGB_CHUNK)
        info.add(b"gAMA", _GAMA_CHUNK)
        info.add(b"cHRM", _CHRM_CHUNK)
        buffer = io.BytesIO()
        Image.fromarray(np.round(srgb_encode(x) * 255).astype(np.uint8), "RGB").save(
            buffer, "PNG", pnginfo=info, compress_level=6)
        return buffer.getvalue()
    if bits == 16:
        return _png16(np.round(srgb_encode(x) * 65535).astype(">u2"))
    raise ValueError(f"encode_png: bits must be 8 or 16, got {bits!r}")


def write_png(path: str | os.PathLike, linear, bits: int = 8, ev: float = 0.0) -> Exposed:
    """Expose (``2**ev``, explicit clip) and write ``linear`` (h, w, 3) as an sRGB PNG at ``path``
    atomically; returns the :class:`Exposed` record (clipped shares)."""
    exposed = expose(linear, ev)
    if exposed.image.shape[2] != 3:
        raise ValueError(f"write_png: image must be (h, w, 3), got {exposed.image.shape}")
    atomic_write_bytes(path, encode_png(exposed.image, bits))
    return exposed


def _png16(data: np.ndarray) -> bytes:
    """(h, w, 3) big-endian uint16 -> 16-bit RGB PNG bytes with sRGB, gAMA, cHRM chunks."""
    h, w, _ = data.shape

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    raw = np.concatenate([np.zeros((h, 1), np.uint8), data.reshape(h, -1).view(np.uint8)], 1).tobytes()
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0))
            + chunk(b"sRGB", _SRGB_CHUNK) + chunk(b"gAMA", _GAMA_CHUNK) + chunk(b"cHRM", _CHRM_CHUNK)
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def _openexr():
    try:
        import OpenEXR
    except ImportError as exc:  # habit 11
        raise ImportError("EXR files need the OpenEXR package: pip install OpenEXR") from exc
    return OpenEXR


def exr_bytes(linear, recipe: dict | None = None) -> bytes:
    """OpenEXR bytes of a linear (h, w, 3|4) image: float32 R, G, B (, A), ZIP compression,
    ``chromaticities`` = Rec.709 primaries / D65 white, and ``recipe`` (JSON-serialisable; sorted
    keys) as the string attribute :data:`RECIPE_ATTRIBUTE`. Values are written unchanged."""
    OpenEXR = _openexr()
    x = np.ascontiguousarray(linear, np.float32)
    if x.ndim != 3 or x.shape[2] not in (3, 4):
        raise ValueError(f"exr: image must be (h, w, 3) or (h, w, 4), got {x.shape}")
    (rx, ry), (gx, gy), (bx, by) = REC709_PRIMARIES
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              "chromaticities": (rx, ry, gx, gy, bx, by, *D65_WHITE)}
    if recipe is not None:
        header[RECIPE_ATTRIBUTE] = json.dumps(recipe, sort_keys=True, default=str)
    channels = {c: np.ascontiguousarray(x[:, :, i]) for i, c in enumerate("RGBA"[:x.shape[2]])}
    with tempfile.TemporaryDirectory() as folder:
        file = os.path.join(folder, "image.exr")
        with OpenEXR.File(header, channels) as exr:
            exr.write(file)
        return Path(file).read_bytes()


def write_exr(path: str | os.PathLike, linear, recipe: dict | None = None) -> Path:
    """Write :func:`exr_bytes` to ``path`` atomically; returns ``path``."""
    return atomic_write_bytes(path, exr_bytes(linear, recipe))


def read_exr(path: str | os.PathLike) -> tuple[np.ndarray, dict]:
    """(image (h, w, 3|4) float32, header dict) of an EXR file; the recipe attribute, when present,
    is parsed back from JSON into ``header[RECIPE_ATTRIBUTE]``."""
    OpenEXR = _openexr()
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        header = dict(exr.header())
        channels = exr.channels()
        names = [c for c in "RGBA" if c in channels]
        image = np.stack([np.asarray(channels[c].pixels, np.float32) for c in names], -1)
    if isinstance(header.get(RECIPE_ATTRIBUTE), (str, bytes)):
        header[RECIPE_ATTRIBUTE] = json.loads(header[RECIPE_ATTRIBUTE])
    return image, header


# --------------------------------------------------------------------------- equalisation


@dataclass(frozen=True, eq=False)
class Equalised:
    """One image of :func:`equalise`.

    image : (h, w, 3) float32 linear, the equalised image
    mean_before, rms_before : mean and standard deviation of its luminance over the mask before
    mean, rms : the same after (within EQUALISE_TOLERANCE of the targets, relative)
    gain, offset : the luminance map applied, ``Y' = gain Y + offset`` (colour scaled by Y'/Y)
    clipped : share of masked pixels whose equalised value left [0, inf) and was clipped at 0
    """

    image: np.ndarray
    mean_before: float
    rms_before: float
    mean: float
    rms: float
    gain: float
    offset: float
    clipped: float

    def record(self) -> dict:
        return {k: getattr(self, k) for k in ("mean_before", "rms_before", "mean", "rms", "gain", "offset", "clipped")}


def equalise(images, target_mean: float | None = None, target_rms: float | None = None, mask=None,
             max_iterations: int = 20) -> list[Equalised]:
    """Match mean luminance and RMS contrast across a stimulus set (SHINE ``lumMatch``).

    images : sequence of (h, w, 3) float linear Rec.709 images (one size)
    target_mean, target_rms : the target mean and standard deviation of Rec.709 luminance Y over
        ``mask`` (linear units); None: the set's average of each (SHINE's default)
    mask : (h, w) bool or None (every pixel): the pixels measured and changed (e.g. the face
        region, so the background stays as rendered); the same mask for every image

    Per image, luminance is mapped linearly ``Y' = mean_t + (Y - mean) * rms_t / rms`` (SHINE's
    lumMatch, there on grey levels; here on linear luminance so that the match holds in
    physical units) and each pixel's RGB is scaled by ``Y' / Y`` (chromaticity kept; pixels with
    Y = 0 get the grey Y'). Y' below 0 is clipped to 0 and the step repeated on the clipped image
    until mean and RMS are within :data:`EQUALISE_TOLERANCE` (0.5 %) of the targets, or
    ValueError naming the image (a target RMS too large for the target mean). Values above 1 are
    kept: the output stays linear, to be exposed / clipped by the writer, which reports its clip.
    """
    stack = [np.asarray(image, np.float64) for image in images]
    if not stack:
        raise ValueError("equalise: no images")
    shape = stack[0].shape
    for i, image in enumerate(stack):
        if image.shape != shape or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"equalise: image {i} is {image.shape}; all must be (h, w, 3) of one size ({shape})")
        if not np.isfinite(image).all():
            raise ValueError(f"equalise: image {i} has non-finite values")
    m = np.ones(shape[:2], bool) if mask is None else np.asarray(mask, bool)
    if m.shape != shape[:2] or not m.any():
        raise ValueError(f"equalise: mask must be (h, w) = {shape[:2]} with some True pixels, got {m.shape}")
    ys = [luminance(image)[m] for image in stack]
    before = [(float(y.mean()), float(y.std())) for y in ys]
    mean_t = float(np.mean([b[0] for b in before])) if target_mean is None else float(target_mean)
    rms_t = float(np.mean([b[1] for b in before])) if target_rms is None else float(target_rms)
    if not (mean_t > 0 and rms_t >= 0):
        raise ValueError(f"equalise: target mean {mean_t} must be > 0 and target rms {rms_t} >= 0")
    out = []
    for i, (image, y0) in enumerate(zip(stack, ys)):
        if before[i][1] == 0 and rms_t > 0:
            raise ValueError(f"equalise: image {i} has uniform luminance over the mask (no contrast to scale)")
        y = y0.copy()
        gain_total, offset_total = 1.0, 0.0
        clipped = np.zeros(len(y), bool)
        for _ in range(max_iterations):
            mean, rms = y.mean(), y.std()
            gain = rms_t / rms if rms > 0 else 0.0
            offset = mean_t - gain * mean
            y_new = gain * y + offset
            clipped |= y_new < 0
            y = np.maximum(y_new, 0.0)
            gain_total, offset_total = gain * gain_total, gain * offset_total + offset
            if _within(y.mean(), mean_t) and _within(y.std(), rms_t):
                break
        else:
            raise ValueError(f"equalise: image {i} does not reach mean {mean_t:.6g} / rms {rms_t:.6g} within "
                             f"{EQUALISE_TOLERANCE:.1%} (now {y.mean():.6g} / {y.std():.6g}; the target contrast "
                             "needs negative luminance)")
        result = image.copy()
        pixels = result[m]
        scale = np.divide(y, y0, out=np.zeros_like(y), where=y0 > 0)
        pixels = np.where((y0 > 0)[:, None], pixels * scale[:, None], y[:, None])
        result[m] = pixels
        y_check = luminance(result)[m]
        out.append(Equalised(result.astype(np.float32), before[i][0], before[i][1], float(y_check.mean()),
                             float(y_check.std()), float(gain_total), float(offset_total), float(clipped.mean())))
    return out


def _within(value: float, target: float) -> bool:
    return abs(value - target) <= EQUALISE_TOLERANCE * abs(target) if target else abs(value) < 1e-12
