"""Figures of a project's morphable model (PNG, for the README and reports).

:func:`write_figures` reads ``<project>/model.usdc`` and writes:

* ``scree.png`` — explained variance per component (bars) and cumulative (line) for shape and
  texture, with the kept share marked;
* ``components_shape.png`` — the paper's Fig. 4 for shape: PC1-PC3 at -2, 0, +2 sigma (eq. 3),
  rendered in a neutral grey with Lambert shading;
* ``components_texture.png`` — the same for texture: the mean shape with the varied texture;
* ``averages.png`` — the average women, all subjects and the average men (paper 5.3), when the
  model's metadata has both sexes;
* ``caricatures.png`` — anti-caricature x0.5, the face itself and caricature x1.5 of the first
  training subject relative to the overall mean.

Faces are drawn by the software rasteriser (:mod:`pipeline.render.raster`: orthographic front
view, Lambert shading with its light and ambient constants, linear colours encoded to sRGB), all
panels of a figure with one framing; labels are drawn with Pillow's built-in font.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from pipeline.errors import InputError
from pipeline.model import synthesis
from pipeline.model.pca import MorphableModel
from pipeline.render.raster import DEFAULT_AMBIENT, TEXTURE_AMBIENT, fit_view, render_srgb
from pipeline.atomic import atomic_write
from pipeline.stages.face import load_model

#: Neutral linear albedo for shape renders.
NEUTRAL = (0.55, 0.55, 0.55)
BACKGROUND = (1.0, 1.0, 1.0)
SDS = (-2.0, 0.0, 2.0)
INK = (30, 30, 30)
SHAPE_INK = (40, 90, 170)
TEXTURE_INK = (200, 90, 40)


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:                       # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def _text(draw: ImageDraw.ImageDraw, xy, text: str, size: int = 14, anchor: str = "la", fill=INK) -> None:
    draw.text(xy, text, font=_font(size), fill=fill, anchor=anchor)


def _render(model: MorphableModel, points: np.ndarray, colors: np.ndarray, view,
            ambient: float = DEFAULT_AMBIENT) -> np.ndarray:
    return render_srgb(points, model.layout.faces, colors, view, ambient, BACKGROUND)


def _view(model: MorphableModel, size: int, extra=()):
    """One framing for all panels: the mean face and any extra (n, 3) point sets."""
    mean, _ = model.mean_face()
    return fit_view(np.concatenate([mean, *extra]), size, size, margin=0.04)


def panel_grid(panels: list[list[np.ndarray]], row_labels: list[str], col_labels: list[str], title: str,
               label_width: int = 70, header: int = 52) -> Image.Image:
    """Compose (rows x cols) uint8 panels of equal size with row and column labels and a title."""
    h, w = panels[0][0].shape[:2]
    rows, cols = len(panels), len(panels[0])
    image = Image.new("RGB", (label_width + cols * w, header + rows * h), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    _text(draw, (label_width + cols * w // 2, 6), title, 16, "ma")
    for j, label in enumerate(col_labels):
        _text(draw, (label_width + j * w + w // 2, header - 6), label, 14, "md")
    for i, row in enumerate(panels):
        _text(draw, (label_width // 2, header + i * h + h // 2), row_labels[i], 14, "mm")
        for j, panel in enumerate(row):
            image.paste(Image.fromarray(panel), (label_width + j * w, header + i * h))
    return image


def component_figure(model: MorphableModel, kind: str, count: int = 3, size: int = 256) -> Image.Image:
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
    view = _view(model, size, [p for row in faces for p, _ in row])
    ambient = DEFAULT_AMBIENT if kind == "shape" else TEXTURE_AMBIENT
    panels = [[_render(model, p, c, view, ambient) for p, c in row] for row in faces]
    share = pca.explained_variance_ratio
    labels = [f"PC{k + 1}\n{100 * share[k]:.1f}%" for k in range(count)]
    title = f"{kind.capitalize()} components (eq. 3: mean + c sigma_k U_k), {model.n_subjects} faces"
    return panel_grid(panels, labels, [f"{sd:+g} sigma" if sd else "mean" for sd in SDS], title)


def face_row_figure(model: MorphableModel, faces: list[synthesis.Coefficients], labels: list[str], title: str,
                    size: int = 256) -> Image.Image:
    """One row of synthesised faces (shape and texture) with labels."""
    rendered = [synthesis.synthesize(model, c) for c in faces]
    view = _view(model, size, [p for p, _ in rendered])
    panels = [[_render(model, p, np.clip(c, 0, 1), view) for p, c in rendered]]
    return panel_grid(panels, [""], labels, title, label_width=0)


def _axes_box(draw, box, ymax: float, k: int, xlabel: str) -> None:
    x0, y0, x1, y1 = box
    draw.line([(x0, y0), (x0, y1), (x1, y1)], fill=INK, width=1)
    for pct in range(0, int(ymax) + 1, 20):
        y = y1 - (y1 - y0) * pct / ymax
        draw.line([(x0 - 4, y), (x0, y)], fill=INK)
        draw.line([(x0 + 1, y), (x1, y)], fill=(228, 228, 228))
        _text(draw, (x0 - 7, y), f"{pct}%", 11, "rm")
    step = max(1, int(np.ceil(k / 10)))
    width = (x1 - x0) / k
    for i in range(0, k, step):
        x = x0 + width * (i + 0.5)
        draw.line([(x, y1), (x, y1 + 4)], fill=INK)
        _text(draw, (x, y1 + 6), str(i + 1), 11, "ma")
    _text(draw, ((x0 + x1) / 2, y1 + 22), xlabel, 12, "ma")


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
        _text(draw, ((x0 + x1) / 2, 10), f"{kind.capitalize()}: {k} components, {cumulative[-1]:.1f}% of the "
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
            _text(draw, (x1 - 2, y + 3), f"{100 * model.variance_kept:g}% kept", 11, "ra", (120, 120, 120))
        legend_x = x0 + 0.45 * (x1 - x0)
        draw.rectangle([legend_x, y0 + 0.45 * (y1 - y0), legend_x + 10, y0 + 0.45 * (y1 - y0) + 10], fill=ink)
        _text(draw, (legend_x + 16, y0 + 0.45 * (y1 - y0) - 1), "per component", 12)
        draw.line([(legend_x, y0 + 0.45 * (y1 - y0) + 24), (legend_x + 10, y0 + 0.45 * (y1 - y0) + 24)],
                  fill=INK, width=2)
        _text(draw, (legend_x + 16, y0 + 0.45 * (y1 - y0) + 17), "cumulative", 12)
    return image


def figures(model: MorphableModel, size: int = 256) -> dict[str, Image.Image]:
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


def write_figures(project: str | os.PathLike, out_dir: str | os.PathLike, size: int = 256) -> list[Path]:
    """Write the model's figures (PNG) into ``out_dir``; returns their paths."""
    if size < 32:
        raise InputError(f"panel size must be at least 32 pixels, got {size}")
    model = load_model(project)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, image in figures(model, size).items():
        written.append(atomic_write(out_dir / name, lambda tmp: image.save(tmp, format="PNG", optimize=True)))
    return written
