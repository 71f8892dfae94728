"""Figures of a project's morphable model (PNG, for the README and reports).

:func:`write_figures` reads ``<project>/model.usdc`` and writes:

* ``scree.png`` — explained variance per component (bars) and cumulative (line) for shape and
  texture, with the kept share marked;
* ``components_shape.png`` — the paper's Fig. 4 for shape: PC1-PC3 at -2, 0, +2 sigma (eq. 3),
  rendered in a neutral grey;
* ``components_texture.png`` — the same for texture: the mean shape with the varied texture;
* ``averages.png`` — the average women, all subjects and the average men (paper 5.3), when the
  model's metadata has both sexes;
* ``caricatures.png`` — anti-caricature x0.5, the face itself and caricature x1.5 of the first
  training subject relative to the overall mean.

Faces are rendered with Mitsuba through the USD bridge (:mod:`pipeline.render.bridge`), the path
the stimuli take: :class:`PanelRenderer` builds one small in-memory USD stage per figure -- the
face as a ``UsdGeom.Mesh`` with per-vertex linear ``primvars:displayColor`` (no material: the
bridge's principled BSDF, roughness 0.5, F0 0.04) and smooth area-weighted vertex normals, a
``UsdLux.DomeLight`` whose environment (a latlong EXR in a temporary folder) is a uniform fill over
the front hemisphere plus a soft key spot from the viewer's upper left (:data:`KEY_SPREAD_DEG`; one emitter, which Mitsuba
importance-samples: a rect key beside a dome fill triples the noise, as Mitsuba picks the emitter
to sample uniformly), and a long-lens camera
(:data:`CAMERA_DISTANCE_MM` away, nearly orthographic) framing every panel of the figure alike --
renders the first panel and :meth:`pipeline.render.bridge.StageRenderer.update` the others (scene
reuse: new points, normals and colours only). Preview quality, direct light only, :data:`PANEL_SPP`
samples per pixel of the low-discrepancy sampler, a fixed seed; the coverage alpha composites the face on white, then the explicit exposure/clip
step and the IEC 61966-2-1 sRGB encoding of :mod:`pipeline.render.colour`. Labels are drawn with
Pillow's built-in font. (The software rasteriser :mod:`pipeline.render.raster` still draws the
lattice figure, :mod:`pipeline.render.lattice`, and bakes textures, :mod:`pipeline.render.bake`.)
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from pipeline.atomic import atomic_write
from pipeline.errors import InputError
from pipeline.model import synthesis
from pipeline.model.pca import MorphableModel
from pipeline.render.colour import write_exr
from pipeline.stages.face import load_model

#: Neutral linear albedo for shape renders.
NEUTRAL = (0.55, 0.55, 0.55)
BACKGROUND = (1.0, 1.0, 1.0)
SDS = (-2.0, 0.0, 2.0)
INK = (30, 30, 30)
SHAPE_INK = (40, 90, 170)
TEXTURE_INK = (200, 90, 40)

#: Panel renders (module docstring): samples per pixel of Mitsuba's low-discrepancy sampler (the
#: noise, seed to seed, is ~2 % of a panel's mean at 64 spp; the independent sampler: ~7 % at 64,
#: ~4.5 % at 256) and seed.
PANEL_SPP = 64
#: Face panel edge (pixels) by default, and the smallest :func:`write_figures` accepts.
PANEL_SIZE = 256
MIN_PANEL_SIZE = 32
PANEL_SAMPLER = "ldsampler"
PANEL_SEED = 0
#: Path depth: 2 is direct light only (camera -> face -> environment); the face's interreflection
#: adds little light and most of the noise.
PANEL_MAX_DEPTH = 2
#: The camera's distance from the frontmost point of the faces (a long lens: nearly orthographic), mm.
CAMERA_DISTANCE_MM = 3000.0
#: Share of the framed extent left free on each side.
MARGIN = 0.04
#: The key light: a soft Gaussian spot of this angular spread (1 sigma, deg) in the environment,
#: toward the viewer's upper left (subject's right, -X).
KEY_SPREAD_DEG = 15.0
KEY_DIRECTION = (-0.7, 0.6, 0.8)
#: The environment map's size (latlong, pixels).
ENVIRONMENT_SIZE = (64, 128)
#: Lighting of a panel: (key, fill) -- a surface facing the key reflects ``albedo * key`` from the
#: spot and an unoccluded one ``albedo * fill`` from the uniform rest of the environment. Texture
#: figures are lit flatter, so the colours read better.
SHAPE_LIGHT = (0.8, 0.15)
TEXTURE_LIGHT = (0.6, 0.4)


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:                       # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def draw_text(draw: ImageDraw.ImageDraw, xy, text: str, size: int = 14, anchor: str = "la", fill=INK) -> None:
    draw.text(xy, text, font=_font(size), fill=fill, anchor=anchor)


def environment_map(key: float, fill: float, size=ENVIRONMENT_SIZE) -> np.ndarray:
    """(h, w, 3) float32 latlong environment (OpenEXR's convention, the bridge's: longitude pi at
    the left edge to -pi at the right, u = 0.5 looking down +Z, +Y up): ``fill`` over the front
    hemisphere (+Z, toward the viewer; behind the face it would only cost samples) plus a
    Gaussian spot around :data:`KEY_DIRECTION`, scaled so that its irradiance on a surface facing it
    is ``pi * key`` (a facing white surface then reflects ``key`` from it, ``fill`` from the rest)."""
    h, w = size
    lon = np.pi * (1.0 - 2.0 * (np.arange(w) + 0.5) / w)
    lat = np.pi * (0.5 - (np.arange(h) + 0.5) / h)
    lat, lon = np.meshgrid(lat, lon, indexing="ij")
    d = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)
    axis = np.asarray(KEY_DIRECTION, np.float64) / np.linalg.norm(KEY_DIRECTION)
    cos = d @ axis
    spot = np.exp(-0.5 * (np.arccos(np.clip(cos, -1.0, 1.0)) / np.radians(KEY_SPREAD_DEG)) ** 2)
    solid_angle = np.cos(lat) * (2.0 * np.pi / w) * (np.pi / h)
    irradiance = float((spot * np.clip(cos, 0.0, None) * solid_angle).sum())
    radiance = fill * (d[..., 2] > 0) + key * np.pi / irradiance * spot
    return np.repeat(radiance[..., None], 3, -1).astype(np.float32)


def _look_at(eye, centre):
    """The local-to-world matrix of a camera / light at ``eye`` looking (down its -Z) at ``centre``, +Y up."""
    from pxr import Gf

    return Gf.Matrix4d().SetLookAt(Gf.Vec3d(*map(float, eye)), Gf.Vec3d(*map(float, centre)),
                                   Gf.Vec3d(0.0, 1.0, 0.0)).GetInverse()


class PanelRenderer:
    """The panels of one figure through the Mitsuba bridge (module docstring): one stage, one scene.

    faces : (m, 3) triangles of every panel's mesh; framing : (n, 3) mm, every point any panel will
    show (the faces look down +Z, +Y up); size : panel pixels; light : (key, fill)
    """

    def __init__(self, faces: np.ndarray, framing: np.ndarray, size: int, light=SHAPE_LIGHT,
                 spp: int | None = None):
        """spp: samples per pixel (None: :data:`PANEL_SPP`)."""
        from pxr import Sdf, Usd, UsdGeom, UsdLux

        from pipeline.render.bridge import RenderOptions
        from pipeline.usd.expression_layer import define_mesh

        self.faces = np.asarray(faces, np.int64)
        framing = np.asarray(framing, np.float64).reshape(-1, 3)
        lo, hi = framing.min(0), framing.max(0)
        centre = 0.5 * (lo + hi)
        half = 0.5 * max(hi[0] - lo[0], hi[1] - lo[1]) / (1.0 - 2.0 * MARGIN)
        stage = Usd.Stage.CreateInMemory()
        UsdGeom.SetStageMetersPerUnit(stage, 0.001)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        # the points and colours are set per panel (__call__); the scene is built on the first
        self.mesh = define_mesh(stage, Sdf.Path("/Figure/Face"), np.zeros((int(self.faces.max()) + 1, 3)),
                                self.faces)
        self.colour = self.mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
        camera = UsdGeom.Camera.Define(stage, "/Figure/Camera")
        eye = (centre[0], centre[1], hi[2] + CAMERA_DISTANCE_MM)
        camera.AddTransformOp().Set(_look_at(eye, (centre[0], centre[1], hi[2])))
        focal = 100.0
        camera.CreateFocalLengthAttr(focal)
        aperture = 2.0 * half / CAMERA_DISTANCE_MM * focal          # the frontmost plane just fills the frame
        camera.CreateHorizontalApertureAttr(aperture)
        camera.CreateVerticalApertureAttr(aperture)
        camera.CreateClippingRangeAttr((CAMERA_DISTANCE_MM - 500.0, CAMERA_DISTANCE_MM + 2000.0))
        self._folder = tempfile.TemporaryDirectory(prefix="facestim-figure-")
        environment = Path(self._folder.name) / "environment.exr"
        write_exr(environment, environment_map(*light))
        UsdLux.DomeLight.Define(stage, "/Figure/Light").CreateTextureFileAttr(Sdf.AssetPath(str(environment)))
        self.stage = stage
        self.options = RenderOptions(width=size, height=size, spp=spp or PANEL_SPP, seed=PANEL_SEED, alpha=True,
                                     max_depth=PANEL_MAX_DEPTH, sampler=PANEL_SAMPLER)
        self.renderer = None

    def __call__(self, points: np.ndarray, colours: np.ndarray) -> np.ndarray:
        """(size, size, 3) uint8 sRGB panel of the mesh at ``points`` (n, 3) with linear ``colours`` (n, 3)."""
        from pipeline.render.bridge import StageRenderer
        from pipeline.render.colour import expose, srgb_encode
        from pipeline.usd import convert

        self.mesh.GetPointsAttr().Set(convert.vec3f_array(points))
        self.colour.Set(convert.vec3f_array(np.clip(colours, 0.0, 1.0)))
        if self.renderer is None:
            self.renderer = StageRenderer(self.stage, self.options)
        else:
            self.renderer.update(self.stage)
        rgba = self.renderer.render()
        rgb = rgba[..., :3] + (1.0 - rgba[..., 3:]) * np.asarray(BACKGROUND, np.float32)
        return np.round(srgb_encode(expose(rgb).image) * 255).astype(np.uint8)


def panel_grid(panels: list[list[np.ndarray]], row_labels: list[str], col_labels: list[str], title: str,
               label_width: int = 70, header: int = 52) -> Image.Image:
    """Compose (rows x cols) uint8 panels of equal size with row and column labels and a title."""
    h, w = panels[0][0].shape[:2]
    rows, cols = len(panels), len(panels[0])
    image = Image.new("RGB", (label_width + cols * w, header + rows * h), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    draw_text(draw, (label_width + cols * w // 2, 6), title, 16, "ma")
    for j, label in enumerate(col_labels):
        draw_text(draw, (label_width + j * w + w // 2, header - 6), label, 14, "md")
    for i, row in enumerate(panels):
        draw_text(draw, (label_width // 2, header + i * h + h // 2), row_labels[i], 14, "mm")
        for j, panel in enumerate(row):
            image.paste(Image.fromarray(panel), (label_width + j * w, header + i * h))
    return image


def component_figure(model: MorphableModel, kind: str, count: int = 3, size: int = PANEL_SIZE) -> Image.Image:
    """Fig. 4: components 1..count at -2, 0, +2 SD (eq. 3) for ``kind`` "shape" or "texture"."""
    mean_points, mean_colors = model.mean_face()
    pca = model.shape if kind == "shape" else model.texture
    count = min(count, pca.n_components)
    faces = []
    for k in range(count):
        row = []
        for sd in SDS:
            c = np.zeros(pca.n_components)
            c[k] = sd
            if kind == "shape":
                points, colors = pca.reconstruct(c).reshape(-1, 3), np.tile(NEUTRAL, (model.n_points, 1))
            else:
                points, colors = mean_points, pca.reconstruct(c).reshape(-1, 3)
            row.append((points, colors))
        faces.append(row)
    render = PanelRenderer(model.layout.faces, np.concatenate([mean_points, *(p for row in faces for p, _ in row)]),
                           size, SHAPE_LIGHT if kind == "shape" else TEXTURE_LIGHT)
    panels = [[render(p, c) for p, c in row] for row in faces]
    share = pca.explained_variance_ratio
    labels = [f"PC{k + 1}\n{100 * share[k]:.1f}%" for k in range(count)]
    title = f"{kind.capitalize()} components (eq. 3: mean + c sigma_k U_k), {model.n_subjects} faces"
    return panel_grid(panels, labels, [f"{sd:+g} sigma" if sd else "mean" for sd in SDS], title)


def face_row_figure(model: MorphableModel, faces: list[synthesis.Coefficients], labels: list[str], title: str,
                    size: int = PANEL_SIZE) -> Image.Image:
    """One row of synthesised faces (shape and texture) with labels."""
    rendered = [synthesis.synthesize(model, c) for c in faces]
    render = PanelRenderer(model.layout.faces, np.concatenate([model.mean_face()[0], *(p for p, _ in rendered)]),
                           size, TEXTURE_LIGHT)
    panels = [[render(p, c) for p, c in rendered]]
    return panel_grid(panels, [""], labels, title, label_width=0)


def _axes_box(draw, box, ymax: float, k: int, xlabel: str) -> None:
    x0, y0, x1, y1 = box
    draw.line([(x0, y0), (x0, y1), (x1, y1)], fill=INK, width=1)
    for pct in range(0, int(ymax) + 1, 20):
        y = y1 - (y1 - y0) * pct / ymax
        draw.line([(x0 - 4, y), (x0, y)], fill=INK)
        draw.line([(x0 + 1, y), (x1, y)], fill=(228, 228, 228))
        draw_text(draw, (x0 - 7, y), f"{pct}%", 11, "rm")
    step = max(1, int(np.ceil(k / 10)))
    width = (x1 - x0) / k
    for i in range(0, k, step):
        x = x0 + width * (i + 0.5)
        draw.line([(x, y1), (x, y1 + 4)], fill=INK)
        draw_text(draw, (x, y1 + 6), str(i + 1), 11, "ma")
    draw_text(draw, ((x0 + x1) / 2, y1 + 22), xlabel, 12, "ma")


def _dashed(draw, start, end, fill, dash: int = 6) -> None:
    (xa, y), (xb, _) = start, end
    x = xa
    while x < xb:
        draw.line([(x, y), (min(x + dash, xb), y)], fill=fill, width=1)
        x += 2 * dash


def scree_plot(model: MorphableModel, width: int = 520, height: int = 340) -> Image.Image:
    """Explained variance per kept component (bars) and cumulative (line), shape and texture."""
    image = Image.new("RGB", (2 * width, height), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    for p, (kind, pca, ink) in enumerate((("shape", model.shape, SHAPE_INK), ("texture", model.texture, TEXTURE_INK))):
        share = 100 * pca.explained_variance_ratio
        cumulative = np.cumsum(share)
        k = len(share)
        box = (p * width + 62, 44, p * width + width - 20, height - 50)
        x0, y0, x1, y1 = box
        draw_text(draw, ((x0 + x1) / 2, 10), f"{kind.capitalize()}: {k} components, {cumulative[-1]:.1f}% of the "
              f"variance of {model.n_subjects} faces", 14, "ma")
        _axes_box(draw, box, 100.0, k, "component")
        bar = (x1 - x0) / k
        scale = (y1 - y0) / 100.0
        for i, s in enumerate(share):
            top = min(y1 - s * scale, y1 - 1)
            draw.rectangle([x0 + bar * i + bar * 0.15, top, x0 + bar * (i + 0.85), y1 - 1], fill=ink)
        pts = [(x0 + bar * (i + 0.5), y1 - c * scale) for i, c in enumerate(cumulative)]
        if len(pts) > 1:
            draw.line(pts, fill=INK, width=2)
        for x, y in pts:
            draw.ellipse([x - 2.5, y - 2.5, x + 2.5, y + 2.5], fill=INK)
        if model.variance_kept > 0:
            y = y1 - 100 * model.variance_kept * scale
            _dashed(draw, (x0, y), (x1, y), (150, 150, 150))
            draw_text(draw, (x1 - 2, y + 3), f"{100 * model.variance_kept:g}% kept", 11, "ra", (120, 120, 120))
        legend_x = x0 + 0.45 * (x1 - x0)
        draw.rectangle([legend_x, y0 + 0.45 * (y1 - y0), legend_x + 10, y0 + 0.45 * (y1 - y0) + 10], fill=ink)
        draw_text(draw, (legend_x + 16, y0 + 0.45 * (y1 - y0) - 1), "per component", 12)
        draw.line([(legend_x, y0 + 0.45 * (y1 - y0) + 24), (legend_x + 10, y0 + 0.45 * (y1 - y0) + 24)],
                  fill=INK, width=2)
        draw_text(draw, (legend_x + 16, y0 + 0.45 * (y1 - y0) + 17), "cumulative", 12)
    return image


def figures(model: MorphableModel, size: int = PANEL_SIZE) -> dict[str, Image.Image]:
    """{file name: image} of every figure the model supports."""
    out = {
        "scree.png": scree_plot(model),
        "components_shape.png": component_figure(model, "shape", size=size),
        "components_texture.png": component_figure(model, "texture", size=size),
    }
    sexes = set(model.sex)
    if {"female", "male"} <= sexes:
        women = synthesis.average(model, synthesis.select_subjects(model, sex="female"))
        men = synthesis.average(model, synthesis.select_subjects(model, sex="male"))
        n_f, n_m = model.sex.count("female"), model.sex.count("male")
        out["averages.png"] = face_row_figure(
            model, [women, synthesis.zeros(model), men],
            [f"{n_f} women", f"all {model.n_subjects}", f"{n_m} men"], "Average faces (paper 5.3)", size)
    first = synthesis.training_coefficients(model, 0)
    mean = synthesis.zeros(model)
    out["caricatures.png"] = face_row_figure(
        model, [synthesis.caricature(first, mean, f) for f in (0.5, 1.0, 1.5)],
        ["x0.5 (anti-caricature)", model.subjects[0], "x1.5 (caricature)"],
        f"{model.subjects[0]} relative to the mean of all {model.n_subjects}", size)
    return out


def write_figures(project: str | os.PathLike, out_dir: str | os.PathLike, size: int = PANEL_SIZE) -> list[Path]:
    """Write the model's figures (PNG) into ``out_dir``; returns their paths."""
    if size < MIN_PANEL_SIZE:
        raise InputError(f"panel size must be at least {MIN_PANEL_SIZE} pixels, got {size}")
    model = load_model(project)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, image in figures(model, size).items():
        written.append(atomic_write(out_dir / name, lambda tmp: image.save(tmp, format="PNG", optimize=True)))
    return written
