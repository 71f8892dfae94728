"""Resample stage: ``subjects/<id>/resample.usdc`` = the normalised scan resampled into the shared
90,000-point layout (paper section 4.3; :mod:`pipeline.geometry.resample`).

Two entry points:

* :func:`run` resamples one subject. Without a reference (``Config.reference is None``) the
  subject's own patch lattice bounds its patches (the paper's method);
* :func:`run_group` resamples a group (normally every subject of a project) against the group's
  mean landmark configuration (:func:`group_reference`): better correspondence across faces
  (see the geometry module). Layers are staged beside their final names and moved into place
  only when every subject resampled, so a failing subject leaves the project as it was.

Errors are :class:`~pipeline.errors.InputError` (one line naming the layer and the problem).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from pipeline.errors import InputError
from pipeline.geometry.lattice import LatticeRules
from pipeline.geometry.layout import DEFAULT_LAYOUT, GridLayout, ResampledFace
from pipeline.geometry.mesh import linear_to_srgb
from pipeline.geometry.resample import (DEFAULT_MAX_FILLED_FRACTION, ReferenceFace, WarpRules, mean_reference,
                                        resample_scan)

log = logging.getLogger(__name__)

LAYER_NAME = "resample.usdc"
NORMALIZE_LAYER = "normalize.usda"
_STAGING_NAME = "resample.staging.usdc"


@dataclass(frozen=True)
class Config:
    """max_filled_fraction : more points than this without scan surface under them is an error
    layout : the shared sample layout; lattice : the lattice rules; warp : the reference warp's
    constants; reference : the reference face to warp from (None: the subject's own lattice)."""

    max_filled_fraction: float = DEFAULT_MAX_FILLED_FRACTION
    layout: GridLayout = DEFAULT_LAYOUT
    lattice: LatticeRules = field(default_factory=LatticeRules)
    warp: WarpRules = field(default_factory=WarpRules)
    reference: ReferenceFace | None = None

    def __post_init__(self):
        if not 0.0 <= self.max_filled_fraction <= 1.0:
            raise InputError(f"max_filled_fraction is {self.max_filled_fraction}; it must be in [0, 1]")


def _normalize_layer(subject_dir: Path) -> Path:
    path = Path(subject_dir) / NORMALIZE_LAYER
    if not path.is_file():
        raise InputError("no normalisation layer (run `facestim normalize` first)", path)
    return path


def _read(path: Path):
    from pipeline.usd.normalize_layer import read_normalized_scan

    try:
        return read_normalized_scan(path)
    except ValueError as exc:
        raise InputError(str(exc).splitlines()[0], path) from None


def group_reference(subject_dirs: Iterable[str | os.PathLike]) -> ReferenceFace:
    """The mean normalised landmark configuration of the subjects (names all of them have)."""
    sets = [_read(_normalize_layer(Path(d)))[1] for d in subject_dirs]
    if not sets:
        raise InputError("no subjects to build a reference face from")
    return mean_reference(sets)


def compute(subject_dir: str | os.PathLike, config: Config = Config()) -> ResampledFace:
    """Resample one subject's normalize.usda (nothing written)."""
    path = _normalize_layer(Path(subject_dir))
    scan, landmarks, info = _read(path)
    subject_id = info.get("subject_id") or Path(subject_dir).name
    try:
        res = resample_scan(scan, landmarks, config.layout, config.max_filled_fraction, subject_id,
                            config.lattice, config.reference, config.warp)
    except InputError as exc:
        raise type(exc)(exc.problem, path) from None
    if not (np.all(np.isfinite(res.points)) and np.all(np.isfinite(res.colors))
            and np.all(np.isfinite(res.lattice_points))):
        raise RuntimeError(f"{path}: internal error: the resampled face of {subject_id} holds NaN or inf")
    if res.filled.any():
        log.debug("%s: %.2f %% of points filled", subject_id, 100 * res.filled_fraction)
    return ResampledFace(points=res.points, colors=res.colors, filled=res.filled, layout=config.layout,
                         subject_id=subject_id, lattice_names=list(res.lattice.names),
                         lattice_points=res.lattice_points, subject=info.get("subject"))


def run(subject_dir: str | os.PathLike, config: Config = Config()) -> Path:
    """Resample one subject; returns the written ``resample.usdc`` (validated, saved atomically)."""
    from pipeline.usd.resample_layer import write_face_layer

    return write_face_layer(Path(subject_dir) / LAYER_NAME, compute(subject_dir, config))


def run_group(subject_dirs: Iterable[str | os.PathLike], config: Config = Config(),
              progress: Callable[[str], None] | None = None) -> list[Path]:
    """Resample a group against its mean landmarks (``config.reference`` when given instead).

    Every layer is written to a staging file first and moved into place when all subjects
    succeeded; on an error none of the group's previous ``resample.usdc`` files change.
    """
    from pipeline.usd.resample_layer import write_face_layer

    dirs = [Path(d) for d in subject_dirs]
    if config.reference is None:
        config = replace(config, reference=group_reference(dirs))
    staged: list[Path] = []
    try:
        for d in dirs:
            staged.append(write_face_layer(d / _STAGING_NAME, compute(d, config)))
            if progress:
                progress(d.name)
        written = []
        for d, s in zip(dirs, staged):
            os.replace(s, d / LAYER_NAME)
            written.append(d / LAYER_NAME)
        return written
    finally:
        for s in staged:
            if s.exists():
                s.unlink()


# ----------------------------------------------------------------------------- figure


def lattice_figure(face: ResampledFace, path: str | os.PathLike, size: int = 560) -> Path:
    """A PNG of a resampled face: left, an orthographic front view (albedo x Lambert shading,
    sRGB) with the patch borders and the lattice points; right, the colours on the global
    sample grid (rows top to bottom, the subject's right on the left) with the patch borders and
    the filled points in magenta. Returns the path written (atomically)."""
    from PIL import Image, ImageDraw
    from scipy.spatial import cKDTree

    from pipeline.io._common import atomic_write_bytes

    layout = face.layout
    rows, cols = layout.global_shape
    g = layout.global_to_index
    grid = face.points[g]                                            # (rows, cols, 3)
    colors = np.asarray(face.colors, np.float64)[g]
    # shading from the grid's surface normals (smoothed over ~2 samples: scanner noise)
    from scipy.ndimage import gaussian_filter

    smooth = gaussian_filter(grid, sigma=(1.5, 1.5, 0), mode="nearest")
    du = np.gradient(smooth, axis=1)
    dv = -np.gradient(smooth, axis=0)
    n = np.cross(du, dv)
    n /= np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-12)
    light = np.array([-0.35, 0.45, 1.0]) / np.linalg.norm([-0.35, 0.45, 1.0])
    shaded = colors * (0.25 + 0.75 * np.clip(n @ light, 0.0, 1.0))[..., None]

    # left panel: front view
    lo, hi = grid[..., :2].reshape(-1, 2).min(axis=0), grid[..., :2].reshape(-1, 2).max(axis=0)
    scale = 0.92 * size / float(np.max(hi - lo))
    centre = 0.5 * (lo + hi)

    def to_px(xy: np.ndarray) -> np.ndarray:
        return np.column_stack([size / 2 + (xy[:, 0] - centre[0]) * scale, size / 2 - (xy[:, 1] - centre[1]) * scale])

    py, px = np.mgrid[0:size, 0:size]
    pix_xy = np.column_stack([(px.ravel() + 0.5 - size / 2) / scale + centre[0],
                              (size / 2 - py.ravel() - 0.5) / scale + centre[1]])
    # each pixel shows its nearest sample (the samples are ~2 pixels apart)
    xy2 = grid[..., :2]
    step = np.zeros(xy2.shape[:2])  # per sample: the longest step to a grid neighbour
    for axis in (0, 1):
        d = np.linalg.norm(np.diff(xy2, axis=axis), axis=2)
        pad = [(0, 0), (0, 0)]
        pad[axis] = (1, 0)
        step = np.maximum(step, np.pad(d, pad, mode="edge"))
        pad[axis] = (0, 1)
        step = np.maximum(step, np.pad(d, pad, mode="edge"))
    tree = cKDTree(xy2.reshape(-1, 2))
    dist, nearest = tree.query(pix_xy)
    inside = dist <= step.ravel()[nearest] + 0.5 / scale
    front = np.full((size * size, 3), 1.0)
    front[inside] = linear_to_srgb(shaded.reshape(-1, 3)[nearest[inside]])
    left = Image.fromarray((255 * front.reshape(size, size, 3) + 0.5).astype(np.uint8))
    draw = ImageDraw.Draw(left)

    def border(line: np.ndarray) -> list[tuple[float, float]]:
        return [tuple(p) for p in to_px(line)]

    # patch borders: lines midway between neighbouring samples across each seam, and the outline
    half = lambda a, b: 0.5 * (a + b)  # noqa: E731
    xy = grid[..., :2]
    row_lines = [xy[0] - 0.5 * (xy[1] - xy[0])] + [half(xy[r - 1], xy[r]) for r in range(layout.grid_rows, rows, layout.grid_rows)] \
        + [xy[-1] + 0.5 * (xy[-1] - xy[-2])]
    col_lines = [xy[:, 0] - 0.5 * (xy[:, 1] - xy[:, 0])] + [half(xy[:, c - 1], xy[:, c]) for c in range(layout.grid_cols, cols, layout.grid_cols)] \
        + [xy[:, -1] + 0.5 * (xy[:, -1] - xy[:, -2])]
    for line in row_lines + col_lines:
        draw.line(border(line), fill=(20, 90, 200), width=1)
    for p in to_px(np.asarray(face.lattice_points)[:, :2]):
        draw.ellipse([p[0] - 3.5, p[1] - 3.5, p[0] + 3.5, p[1] + 3.5], fill=(230, 40, 40), outline=(255, 255, 255))

    # right panel: the global grid
    flat = linear_to_srgb(colors)
    flat[face.filled[g]] = (1.0, 0.0, 1.0)
    right = Image.fromarray((255 * flat + 0.5).astype(np.uint8)).resize((size * cols // max(rows, cols),
                                                                         size * rows // max(rows, cols)),
                                                                        Image.NEAREST)
    rd = ImageDraw.Draw(right)
    sx, sy = right.width / cols, right.height / rows
    for r in range(0, rows + 1, layout.grid_rows):
        rd.line([(0, r * sy), (right.width, r * sy)], fill=(20, 90, 200), width=1)
    for c in range(0, cols + 1, layout.grid_cols):
        rd.line([(c * sx, 0), (c * sx, right.height)], fill=(20, 90, 200), width=1)

    pad, title = 12, 22
    canvas = Image.new("RGB", (2 * size + 3 * pad, size + title + 2 * pad), (255, 255, 255))
    canvas.paste(left, (pad, title + pad))
    canvas.paste(right, (2 * pad + size, title + pad))
    cd = ImageDraw.Draw(canvas)
    cd.text((pad, 6), f"{face.subject_id}: front view, 30 patches, {len(face.lattice_points)} lattice points",
            fill=(0, 0, 0))
    cd.text((2 * pad + size, 6), f"global {rows} x {cols} sample grid ({100 * face.filled.mean():.1f} % filled, magenta)",
            fill=(0, 0, 0))
    import io

    buf = io.BytesIO()
    canvas.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(buf, format="PNG", optimize=True)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
    return path
