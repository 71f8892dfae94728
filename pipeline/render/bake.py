"""Bake the morphable model's texture into a head's UV map (issue 8 item 3, texture), pure numpy + Pillow.

The fit stage says where each vertex of the generic head lies on the 90,000-point face
(``vertex_grid``: (row, col) on the layout's global grid, NaN off the resampled region). A texel
is **inside** when it lies in a UV triangle whose three vertices all have grid coordinates and
the bilinear footprint of its interpolated grid point touches only usable face samples (not in
``eye_mask``, all in ``inside_mask``); it takes the face colour sampled bilinearly there, exactly.

Every other texel covered by a UV triangle (scalp, ears, neck, eye openings, the eyeball and mouth
islands) is **outside**: it takes a template colour matched to the face, and near the face the
face's own colour continues into it so that no seam shows:

* template field ``T``: the optional template texture (linear RGB, same UV layout), or 1
  everywhere; matched to the face by a per-channel gain, median(face colour over the inside
  texels) / median(T over the inside texels). With no template the field is the face's median
  skin colour (``BakedTexture.skin``).
* the residual ``face - gain T`` on the inside texels is extended over the whole map by push-pull
  (a pyramid fill: Gortler et al. 1996, "The Lumigraph", section 3.3; a fast stand-in for a
  harmonic fill) and faded out with the geodesic distance ``d`` from the inside texels (texels,
  chessboard metric, measured through covered texels only so it never jumps to another UV island):
  ``outside = gain T + residual * (1 - smoothstep(d / band))``.

Finally every UV island gets ``gutter`` texels of dilation (the mean of the already coloured
8-neighbours, ring by ring), and the texels beyond the gutter are push-pull filled from the
coloured ones, so mip-mapping never averages in a background colour.

Conventions: texture ``(size, size, 3)`` float32 **linear** Rec.709 RGB, row 0 at v = 1 (the PNG's
top row; ``pipeline.geometry.mesh.sample_texture``'s convention), texel (row j, column i) centred at
``u = (i + 0.5) / size``, ``v = 1 - (j + 0.5) / size``; UVs are not wrapped (outside [0, 1] is off
the map). Grid coordinates are those of :class:`pipeline.geometry.layout.GridLayout`: sample
(r, c) of the global grid sits at (row r, col c), so ``vertex_grid`` values lie in
[0, rows - 1] x [0, cols - 1]; values up to one cell beyond are clamped to the edge samples,
farther is an error. PNG files are sRGB encoded (IEC 61966-2-1) and carry an ``sRGB`` chunk.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from pipeline.geometry.layout import DEFAULT_LAYOUT, GridLayout
from pipeline.render.colour import encode_png, exr_bytes
from pipeline.render.raster import View, rasterize

#: Default texture edge (texels).
DEFAULT_SIZE = 1024
#: Smallest texture edge accepted (texels); sizes must also be powers of two (mip-mapping, push-pull).
MIN_SIZE = 64
#: Default blend band (texels) = size / BAND_DIVISOR: 32 texels at 1024.
BAND_DIVISOR = 32
#: Default gutter (texels) = max(2, size / GUTTER_DIVISOR): 8 texels at 1024 (mip level 3 stays clean).
GUTTER_DIVISOR = 128
#: A texel is inside when its bilinear weights on usable face samples sum to at least this.
_INSIDE_WEIGHT = 1.0 - 1e-9


@dataclass(frozen=True)
class BakedTexture:
    """A baked albedo map.

    linear : (size, size, 3) float32 linear Rec.709 RGB, row 0 at v = 1 (module docstring)
    inside : (size, size) bool, texels sampled from the face
    covered : (size, size) bool, texels whose centre lies in a UV triangle (inside is a subset)
    skin : (3,) float64 linear RGB, the face's median colour over the inside texels
    gain : (3,) float64, the per-channel gain matching the template field to the face
    band, gutter : the blend band and gutter widths used (texels)
    """

    linear: np.ndarray
    inside: np.ndarray
    covered: np.ndarray
    skin: np.ndarray
    gain: np.ndarray
    band: int
    gutter: int

    @property
    def size(self) -> int:
        return int(self.linear.shape[0])


def bake_albedo(uv: np.ndarray, uv_faces: np.ndarray, faces: np.ndarray, vertex_grid: np.ndarray,
                face_colors: np.ndarray, *, inside_mask: np.ndarray | None = None,
                eye_mask: np.ndarray | None = None, size: int = DEFAULT_SIZE, template: np.ndarray | None = None,
                band: int | None = None, gutter: int | None = None,
                layout: GridLayout = DEFAULT_LAYOUT) -> BakedTexture:
    """Bake ``face_colors`` into the head's UV map (rules: module docstring).

    uv : (k, 2) float texture coordinates; uv_faces : (m, 3) int indices into ``uv`` per triangle
    corner; faces : (m, 3) int the same triangles' vertex indices (into ``vertex_grid``)
    vertex_grid : (n, 2) float (row, col) of each head vertex on the layout's global grid, NaN for
        vertices outside the resampled face
    face_colors : (layout.n_points, 3) float linear RGB in layout order (a synthesised face's albedo)
    inside_mask : (layout.n_points,) bool or None (all): the samples that may be baked
    eye_mask : (layout.n_points,) bool or None (none): the eye openings
        (:func:`pipeline.model.pca.eye_region_mask`; the texture model holds only the mean there),
        filled like outside texels from the surrounding skin
    size : texture edge, a power of two >= MIN_SIZE
    template : (h, w, 3) float linear RGB or None: a skin texture in the same UV layout whose relative
        variation modulates the outside (resized to ``size`` when it differs)
    band : blend band in texels (default size / BAND_DIVISOR); 0 = no blend (a hard seam)
    gutter : dilation beyond every UV island in texels (default max(2, size / GUTTER_DIVISOR))
    """
    uv, uv_faces, faces, vertex_grid, colors, usable = _check(
        uv, uv_faces, faces, vertex_grid, face_colors, inside_mask, eye_mask, size, layout)
    band = size // BAND_DIVISOR if band is None else _non_negative("band", band)
    gutter = max(2, size // GUTTER_DIVISOR) if gutter is None else _non_negative("gutter", gutter)

    # rasterise the UV triangles: texel -> triangle, barycentrics
    frags = rasterize(np.column_stack([uv, np.zeros(len(uv))]), uv_faces, View((0.5, 0.5), 1.0 / size, size, size))
    covered = frags.mask
    tri = frags.triangle[covered]
    lam = frags.barycentric[covered]
    grid = np.einsum("pk,pkd->pd", lam, vertex_grid[faces[tri]])       # NaN when any corner is NaN
    on_face = np.isfinite(grid).all(1)

    # bilinear samples of the face colour image and of the usable-sample mask
    order = layout.global_to_index
    image = np.where(usable[:, None], colors, 0.0)[order]                # (rows, cols, 3)
    weight_image = usable[order].astype(np.float64)
    sampled, weight = _bilinear(image, weight_image, grid[on_face])
    texel = np.flatnonzero(covered.ravel())
    ok = weight >= _INSIDE_WEIGHT
    inside = np.zeros(size * size, bool)
    inside[texel[on_face][ok]] = True
    inside = inside.reshape(size, size)
    if not inside.any():
        raise ValueError("bake: no texel samples the face (every UV triangle has a vertex without grid coordinates, "
                         "or only unusable samples)")
    linear = np.zeros((size, size, 3), np.float32)
    linear.reshape(-1, 3)[texel[on_face][ok]] = sampled[ok]

    # the template field, matched to the face
    skin = np.median(sampled[ok], axis=0)
    field = np.ones((size, size, 3), np.float32) if template is None else _template(template, size)
    reference = np.median(field[inside].astype(np.float64), axis=0)
    if not (reference > 0).all():
        raise ValueError(f"bake: the template's median over the face texels is {reference.tolist()} "
                         "(must be > 0 in every channel)")
    gain = skin / reference
    field *= gain.astype(np.float32)

    # outside: the template field plus the face's residual, faded out over the band
    outside = covered & ~inside
    if band > 0:
        residual = _push_pull(np.where(inside[..., None], linear - field, np.float32(0)), inside)
        distance = _geodesic_distance(inside, covered, band)
        t = np.clip(distance / band, 0.0, 1.0)
        fade = (1.0 - t * t * (3.0 - 2.0 * t)).astype(np.float32)
        linear[outside] = field[outside] + residual[outside] * fade[outside][:, None]
    else:
        linear[outside] = field[outside]

    # gutter, then the rest of the map from the coloured texels
    known = _dilate_colours(linear, covered.copy(), gutter)
    if not known.all():
        linear[~known] = _push_pull(linear, known)[~known]
    return BakedTexture(linear, inside, covered, skin, gain, int(band), int(gutter))


def seam_step(baked: BakedTexture) -> float:
    """The colour step across the inside / outside border, as a fraction of the mean skin value:
    the mean over 4-neighbour texel pairs with one texel inside and the other covered but outside
    of the channel-mean |colour inside - colour outside|, divided by mean(``baked.skin``)."""
    lin = baked.linear.astype(np.float64)
    inside, outside = baked.inside, baked.covered & ~baked.inside
    steps = []
    for a, b in (((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
                 ((slice(None, -1), slice(None)), (slice(1, None), slice(None)))):
        pair = (inside[a] & outside[b]) | (outside[a] & inside[b])
        steps.append(np.abs(lin[a][pair] - lin[b][pair]).mean(1))
    steps = np.concatenate(steps)
    if not len(steps):
        return 0.0
    return float(steps.mean() / baked.skin.mean())


def to_png(baked: BakedTexture | np.ndarray, bits: int = 8) -> bytes:
    """The texture as PNG bytes: values clipped to [0, 1] (a texture is reflectance), then
    :func:`pipeline.render.colour.encode_png` (IEC 61966-2-1 transfer, ``bits`` 8 or 16 per channel,
    sRGB chunk with intent perceptual and the gAMA / cHRM chunks PNG recommends beside it).
    Deterministic: the same texture gives the same bytes."""
    linear = baked.linear if isinstance(baked, BakedTexture) else np.asarray(baked)
    if linear.ndim != 3 or linear.shape[2] != 3:
        raise ValueError(f"to_png: texture must be (h, w, 3), got {linear.shape}")
    if bits not in (8, 16):
        raise ValueError(f"to_png: bits must be 8 or 16, got {bits!r}")
    return encode_png(np.clip(np.asarray(linear, np.float64), 0.0, 1.0), bits)


def to_exr(baked: BakedTexture | np.ndarray, path: str | os.PathLike | None = None) -> bytes:
    """The linear texture as an OpenEXR file (:func:`pipeline.render.colour.exr_bytes`: float32 R,
    G, B, ZIP compression, Rec.709 / D65 chromaticities): returns its bytes, and writes them to
    ``path`` when given. Needs the ``OpenEXR`` package."""
    linear = np.asarray(baked.linear if isinstance(baked, BakedTexture) else baked)
    if linear.ndim != 3 or linear.shape[2] != 3:
        raise ValueError(f"to_exr: texture must be (h, w, 3), got {linear.shape}")
    data = exr_bytes(linear)
    if path is not None:
        from pipeline.atomic import atomic_write_bytes

        atomic_write_bytes(path, data)
    return data


# --- helpers -------------------------------------------------------------------------------------


def _non_negative(name: str, value) -> int:
    if int(value) != value or value < 0:
        raise ValueError(f"bake: {name} must be a non-negative integer (texels), got {value!r}")
    return int(value)


def _check(uv, uv_faces, faces, vertex_grid, face_colors, inside_mask, eye_mask, size, layout):
    if not isinstance(size, (int, np.integer)) or size < MIN_SIZE or size & (size - 1):
        raise ValueError(f"bake: size must be a power of two >= {MIN_SIZE}, got {size!r}")
    uv = np.asarray(uv, np.float64)
    uv_faces = np.asarray(uv_faces)
    faces = np.asarray(faces)
    vertex_grid = np.asarray(vertex_grid, np.float64)
    colors = np.asarray(face_colors, np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2 or not np.isfinite(uv).all():
        raise ValueError(f"bake: uv must be (k, 2) finite, got {uv.shape}")
    if uv_faces.ndim != 2 or uv_faces.shape[1] != 3 or uv_faces.dtype.kind not in "iu":
        raise ValueError(f"bake: uv_faces must be (m, 3) integers, got {uv_faces.shape} {uv_faces.dtype}")
    if faces.shape != uv_faces.shape or faces.dtype.kind not in "iu":
        raise ValueError(f"bake: faces must be (m, 3) integers like uv_faces {uv_faces.shape}, got {faces.shape}")
    if uv_faces.size and (uv_faces.min() < 0 or uv_faces.max() >= len(uv)):
        raise ValueError(f"bake: uv_faces index outside uv (0..{len(uv) - 1})")
    if vertex_grid.ndim != 2 or vertex_grid.shape[1] != 2:
        raise ValueError(f"bake: vertex_grid must be (n, 2) (row, col), got {vertex_grid.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertex_grid)):
        raise ValueError(f"bake: faces index outside vertex_grid (0..{len(vertex_grid) - 1})")
    partial = np.isnan(vertex_grid).any(1) & ~np.isnan(vertex_grid).all(1)
    if partial.any() or np.isinf(vertex_grid).any():
        bad = int(np.flatnonzero(partial | np.isinf(vertex_grid).any(1))[0])
        raise ValueError(f"bake: vertex_grid[{bad}] is {vertex_grid[bad].tolist()} (both finite, or both NaN)")
    rows, cols = layout.global_shape
    finite = np.isfinite(vertex_grid[:, 0])
    g = vertex_grid[finite]
    off = (g[:, 0] < -1) | (g[:, 0] > rows) | (g[:, 1] < -1) | (g[:, 1] > cols)
    if off.any():
        bad = int(np.flatnonzero(finite)[np.flatnonzero(off)[0]])
        raise ValueError(f"bake: vertex_grid[{bad}] = {vertex_grid[bad].tolist()} is off the {rows} x {cols} grid "
                         "(more than one cell beyond its edge)")
    vertex_grid = vertex_grid.copy()
    vertex_grid[finite, 0] = np.clip(g[:, 0], 0, rows - 1)
    vertex_grid[finite, 1] = np.clip(g[:, 1], 0, cols - 1)
    n = layout.n_points
    if colors.shape != (n, 3):
        raise ValueError(f"bake: face_colors must be ({n}, 3) linear RGB in layout order, got {colors.shape}")
    usable = np.ones(n, bool)
    for name, mask, keep in (("inside_mask", inside_mask, True), ("eye_mask", eye_mask, False)):
        if mask is None:
            continue
        mask = np.asarray(mask)
        if mask.shape != (n,) or mask.dtype != bool:
            raise ValueError(f"bake: {name} must be ({n},) bool, got {mask.shape} {mask.dtype}")
        usable &= mask if keep else ~mask
    bad = usable & ~np.isfinite(colors).all(1)
    if bad.any():
        raise ValueError(f"bake: face_colors has {int(bad.sum())} non-finite rows among the usable samples "
                         f"(first: sample {int(np.flatnonzero(bad)[0])})")
    return uv, uv_faces.astype(np.int64), faces.astype(np.int64), vertex_grid, colors, usable


def _template(template, size: int) -> np.ndarray:
    t = np.asarray(template, np.float64)
    if t.ndim != 3 or t.shape[2] != 3 or not np.isfinite(t).all() or (t < 0).any():
        raise ValueError(f"bake: template must be (h, w, 3) finite linear RGB >= 0, got {t.shape}")
    if t.shape[:2] != (size, size):
        from PIL import Image

        t = np.stack([np.asarray(Image.fromarray(t[:, :, c].astype(np.float32), "F").resize(
            (size, size), Image.Resampling.BILINEAR), np.float64) for c in range(3)], -1)
    return np.array(t, np.float32)


def _bilinear(image: np.ndarray, weights: np.ndarray, grid: np.ndarray):
    """Bilinear samples of image (R, C, 3) and weights (R, C) at grid (p, 2) (row, col) in range."""
    rows, cols = weights.shape
    r, c = grid[:, 0], grid[:, 1]
    r0 = np.clip(np.floor(r).astype(np.int64), 0, rows - 1)
    c0 = np.clip(np.floor(c).astype(np.int64), 0, cols - 1)
    fr, fc = r - r0, c - c0
    r1, c1 = np.minimum(r0 + 1, rows - 1), np.minimum(c0 + 1, cols - 1)
    out = np.zeros((len(grid), 3))
    weight = np.zeros(len(grid))
    for rr, cc, w in ((r0, c0, (1 - fr) * (1 - fc)), (r0, c1, (1 - fr) * fc),
                      (r1, c0, fr * (1 - fc)), (r1, c1, fr * fc)):
        used = w > 0                       # a zero-weight corner neither counts nor vetoes
        out += np.where(used[:, None], image[rr, cc] * w[:, None], 0.0)
        weight += np.where(used, weights[rr, cc] * w, 0.0)
    return out, weight


def _upsample(coarse: np.ndarray) -> np.ndarray:
    """(h, w, C) -> (2h, 2w, C), bilinear (texel centres; edges clamped)."""
    for axis in (0, 1):
        n = coarse.shape[axis]
        padded = np.concatenate([np.take(coarse, [0], axis), coarse, np.take(coarse, [n - 1], axis)], axis)
        lo = [slice(None)] * coarse.ndim
        hi = [slice(None)] * coarse.ndim
        lo[axis], hi[axis] = slice(0, n), slice(2, n + 2)
        even = 0.75 * coarse + 0.25 * padded[tuple(lo)]
        odd = 0.75 * coarse + 0.25 * padded[tuple(hi)]
        shape = list(coarse.shape)
        shape[axis] = 2 * n
        coarse = np.stack([even, odd], axis + 1).reshape(shape)
    return coarse


def _push_pull(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill (H, W, C) ``values`` where ``known`` (H, W) is False (H, W powers of two, some known);
    float32. Push: 2 x 2 weighted means with weights min(1, sum); pull: w v + (1 - w) upsample(coarser)."""
    levels = [(np.asarray(values, np.float32), known.astype(np.float32))]
    while levels[-1][1].shape[0] > 1 and levels[-1][1].shape[1] > 1:
        v, w = levels[-1]
        h, wd = w.shape
        ws = w.reshape(h // 2, 2, wd // 2, 2).sum((1, 3))
        vs = (v * w[..., None]).reshape(h // 2, 2, wd // 2, 2, -1).sum((1, 3))
        levels.append((np.divide(vs, ws[..., None], out=np.zeros_like(vs), where=ws[..., None] > 0),
                       np.minimum(ws, 1.0)))
    filled = levels[-1][0]
    for v, w in reversed(levels[:-1]):
        w = w[..., None]
        filled = w * v + (1.0 - w) * _upsample(filled)
    return filled


def _dilate(mask: np.ndarray) -> np.ndarray:
    """3 x 3 binary dilation (separable)."""
    out = mask.copy()
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    row = out.copy()
    out[:, 1:] |= row[:, :-1]
    out[:, :-1] |= row[:, 1:]
    return out


def _geodesic_distance(source: np.ndarray, domain: np.ndarray, limit: int) -> np.ndarray:
    """(H, W) float64 chessboard distance (texels) from ``source`` through ``domain`` texels, up to
    ``limit`` (inf beyond; 0 on the source)."""
    distance = np.full(source.shape, np.inf)
    distance[source] = 0.0
    reached, front = source.copy(), source
    for step in range(1, limit + 1):
        front = _dilate(front) & domain & ~reached
        if not front.any():
            break
        distance[front] = step
        reached |= front
    return distance


#: The 8 neighbours (row, column offsets) of a texel, in a fixed order.
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def _dilate_colours(linear: np.ndarray, known: np.ndarray, rings: int) -> np.ndarray:
    """Grow the coloured texels ``known`` (H, W) by ``rings`` rings, each new texel the mean of its
    coloured 8-neighbours (in place on ``linear`` (H, W, 3)); returns the grown mask. Sparse: only
    each ring's texels are touched."""
    h, w = known.shape
    flat, kflat = linear.reshape(-1, 3), known.reshape(-1)
    for _ in range(rings):
        ring = np.flatnonzero(_dilate(known) & ~known)
        if not len(ring):
            break
        r, c = np.divmod(ring, w)
        sums = np.zeros((len(ring), 3))
        counts = np.zeros(len(ring))
        for dr, dc in _NEIGHBOURS:
            rr, cc = r + dr, c + dc
            ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
            nb = np.where(ok, rr * w + cc, 0)
            ok &= kflat[nb]
            sums += np.where(ok[:, None], flat[nb], 0.0)
            counts += ok
        flat[ring] = sums / counts[:, None]
        kflat[ring] = True
    return known
