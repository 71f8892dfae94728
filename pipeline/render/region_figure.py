"""Figure of the facial regions (:mod:`pipeline.model.regions`) on a model's mean face (PNG).

Two panels drawn by the software rasteriser (:mod:`pipeline.render.raster`, orthographic front
view, Lambert shading): the hard masks, each region tinted in its own colour over the mean
texture (samples in no region keep the texture), and the soft weights of one region set
(default: eyes + mouth at the default blend band) in a white-to-red ramp, so the blend band is
visible. A legend names the regions.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from pipeline.atomic import atomic_write
from pipeline.model import regions as R
from pipeline.model.pca import MorphableModel
from pipeline.render.figures import draw_text, panel_grid
from pipeline.render.raster import TEXTURE_AMBIENT, fit_view, render_srgb

#: Linear RGB tint of each base region (sides share a colour).
COLOURS = {"eye": (0.05, 0.35, 0.9), "brow": (0.55, 0.1, 0.7), "nose": (0.95, 0.55, 0.0),
           "mouth": (0.85, 0.02, 0.05), "chin": (0.1, 0.6, 0.55), "outline": (0.25, 0.25, 0.25),
           "cheek": (0.2, 0.7, 0.1), "forehead": (0.95, 0.85, 0.1)}
TINT = 0.7


def _colour(region: str):
    return COLOURS[region.split("_")[0]]


def region_figure(model: MorphableModel, size: int = 320, soft: str = "eyes,mouth",
                  blend_mm: float = R.DEFAULT_BLEND_MM) -> Image.Image:
    """The regions (left) and the soft weights of ``soft`` (right) on the mean face, with a legend."""
    regions = R.model_regions(model)
    points, texture = model.mean_face()
    texture = np.clip(texture, 0, 1)
    tinted = texture.copy()
    for r in R.PRIORITY:
        m = regions.hard[r]
        tinted[m] = (1 - TINT) * texture[m] + TINT * np.asarray(_colour(r))
    w = regions.weights(soft, blend_mm)[:, None]
    ramp = (1 - w) * np.array([0.9, 0.9, 0.9]) + w * np.array([0.8, 0.02, 0.02])
    view = fit_view(points, size, size, margin=0.04)
    panels = [[render_srgb(points, model.layout.faces, c, view, TEXTURE_AMBIENT) for c in (tinted, ramp)]]
    grid = panel_grid(panels, [""], ["regions (hard masks)", f"weights: {soft}, blend {blend_mm:g} mm"],
                      "Facial regions on the mean face (90,000-point layout)", label_width=0)
    legend_h = 28
    image = Image.new("RGB", (grid.width, grid.height + legend_h), (255, 255, 255))
    image.paste(grid, (0, 0))
    draw = ImageDraw.Draw(image)
    x = 8
    for name, colour in COLOURS.items():
        srgb = tuple(int(round(255 * (1.055 * c ** (1 / 2.4) - 0.055))) for c in colour)
        draw.rectangle([x, grid.height + 8, x + 12, grid.height + 20], fill=srgb)
        draw_text(draw, (x + 16, grid.height + 7), name, 13)
        x += 16 + 8 * len(name) + 14
    return image


def write_region_figure(model: MorphableModel, path: str | os.PathLike, size: int = 320) -> Path:
    """Write :func:`region_figure` as a PNG (atomically)."""
    image = region_figure(model, size)
    return atomic_write(path, lambda tmp: image.save(tmp, format="PNG"))


def faces_figure(model: MorphableModel, rows: list[list[tuple[np.ndarray, np.ndarray]]], row_labels: list[str],
                 col_labels: list[str], title: str, size: int = 240) -> Image.Image:
    """A grid of faces in the model's layout: rows of (points (n, 3) mm, colors (n, 3) linear),
    one framing for all (e.g. originals above, their standardised versions below)."""
    points, _ = model.mean_face()
    view = fit_view(np.concatenate([points, *(p for row in rows for p, _ in row)]), size, size, margin=0.04)
    panels = [[render_srgb(p, model.layout.faces, np.clip(c, 0, 1), view, TEXTURE_AMBIENT) for p, c in row]
              for row in rows]
    return panel_grid(panels, row_labels, col_labels, title, label_width=90)
