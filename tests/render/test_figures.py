"""The software rasteriser (pipeline.render.raster), the model figures (pipeline.render.figures,
rendered with Mitsuba through the USD bridge) and the lattice figure (pipeline.render.lattice)."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.errors import InputError
from pipeline.geometry.layout import GridLayout, ResampledFace
from pipeline.geometry.mesh import vertex_normals
from pipeline.project import Project
from pipeline.render import figures
from pipeline.render.colour import srgb_decode
from pipeline.render.lattice import PAD, TITLE, lattice_figure
from pipeline.render.raster import View, fit_view, linear_to_srgb, rasterize, shade
from pipeline.stages import pca as pca_stage
from tests.synthetic_faces import write_synthetic_subjects

# a 16 x 16 image of 1 mm pixels centred on the origin: pixel (i, j) centre at x = i - 7.5, y = 7.5 - j
VIEW = View((0.0, 0.0), 1.0, 16, 16)
SQUARE = np.array([[-4.0, -4.0, 0.0], [4.0, -4.0, 0.0], [4.0, 4.0, 0.0], [-4.0, 4.0, 0.0]])
SQUARE_FACES = np.array([[0, 1, 2], [0, 2, 3]])


def test_square_covers_exactly_its_pixels():
    frags = rasterize(SQUARE, SQUARE_FACES, VIEW)
    expected = np.zeros((16, 16), bool)
    expected[4:12, 4:12] = True                          # centres at -3.5 .. 3.5
    np.testing.assert_array_equal(frags.mask, expected)
    np.testing.assert_allclose(frags.barycentric[frags.mask].sum(1), 1.0)
    assert np.isneginf(frags.depth[~frags.mask]).all()


def test_nearest_triangle_wins():
    near = SQUARE + [0.0, 0.0, 5.0]
    far = SQUARE * [2.0, 2.0, 1.0]
    points = np.concatenate([far, near])
    faces = np.concatenate([SQUARE_FACES, SQUARE_FACES + 4])
    frags = rasterize(points, faces, VIEW)
    assert set(np.unique(frags.triangle[4:12, 4:12])) <= {2, 3}
    assert set(np.unique(frags.triangle[0:3, :])) <= {0, 1}
    # reversed order gives the same picture
    frags2 = rasterize(points, faces[::-1], VIEW)
    np.testing.assert_array_equal(frags2.depth, frags.depth)


def test_colour_interpolation_and_lambert_formula():
    colors = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])   # red bottom, blue top
    light = (0.0, 0.6, 0.8)
    image = shade(SQUARE, SQUARE_FACES, colors, VIEW, light=light, ambient=0.2, background=(0.0, 1.0, 0.0))
    # flat square facing +Z: n.l = 0.8, so every pixel is colour * (0.2 + 0.8 * 0.8)
    factor = 0.2 + 0.8 * 0.8
    row = 11                                             # centre y = -3.5: 1/16 of the way from red to blue
    t = (-3.5 + 4.0) / 8.0
    np.testing.assert_allclose(image[row, 8], factor * np.array([1 - t, 0.0, t]), atol=1e-12)
    np.testing.assert_allclose(image[0, 0], [0.0, 1.0, 0.0])
    np.testing.assert_allclose(vertex_normals(SQUARE, SQUARE_FACES), np.tile([0.0, 0.0, 1.0], (4, 1)))


def test_orientation_subject_right_on_image_left_and_y_up():
    tri = np.array([[-6.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [-6.0, 6.0, 0.0]])   # negative x (subject's right), y up
    frags = rasterize(tri, np.array([[0, 1, 2]]), VIEW)
    rows, cols = np.nonzero(frags.mask)
    assert cols.max() < 8 and rows.max() < 8


def test_srgb_encoding_formula():
    x = np.array([0.0, 0.002, 0.0031308, 0.18, 0.5, 1.0, 2.0, -1.0])
    expected = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.clip(x, 0, 1) ** (1 / 2.4) - 0.055)
    expected = np.round(np.clip(expected, 0, 1) * 255)
    np.testing.assert_array_equal(linear_to_srgb(x), expected.astype(np.uint8))


def test_fit_view_frames_points():
    view = fit_view(np.array([[-10.0, -5.0, 0.0], [10.0, 15.0, 3.0]]), 100, 50, margin=0.1)
    assert view.center == (0.0, 5.0) and view.mm_per_pixel == pytest.approx(20 / 40)
    px = view.to_pixels(np.array([[-10.0, -5.0, 0.0], [10.0, 15.0, 0.0]]))
    assert px[:, 1].min() >= 0 and px[:, 1].max() <= 50 and px[:, 0].min() >= 0 and px[:, 0].max() <= 100


def test_realistic_face_mesh_renders_quickly():
    layout = GridLayout()
    rc = layout.index_to_global.astype(float)
    rows, cols = layout.global_shape
    x, y = (rc[:, 1] - cols / 2) * 0.45, (rows / 2 - rc[:, 0]) * 0.6
    z = np.sqrt(np.clip(100.0**2 - x**2 - y**2, 0, None))
    points = np.stack([x, y, z], 1)
    image = shade(points, layout.faces, np.full(points.shape, 0.5), fit_view(points, 128, 128))
    assert image.shape == (128, 128, 3)
    covered = np.flatnonzero(image[64, :, 1] < 1.0)      # background is white
    centre, rim = image[64, 64, 0], image[64, covered[0], 0]
    assert centre > rim > 0                              # Lambert: the sphere darkens to the rim


def test_write_figures(tmp_path):
    layout = GridLayout(5, 6, 8, 6)
    write_synthetic_subjects(tmp_path, layout, 4, 4, seed=3)
    pca_stage.run(Project(tmp_path))
    written = figures.write_figures(tmp_path, tmp_path / "figures", size=64)
    names = [p.name for p in written]
    assert names == ["scree.png", "components_shape.png", "components_texture.png", "averages.png",
                     "caricatures.png"]
    for path in written:
        with Image.open(path) as image:
            assert image.mode == "RGB" and image.width > 64
            assert len(np.unique(np.asarray(image).reshape(-1, 3), axis=0)) > 10     # not blank
    with Image.open(tmp_path / "figures" / "components_shape.png") as image:
        assert image.size == (70 + 3 * 64, 52 + 3 * 64)
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == sorted(names)


def _plate(normal, size=40.0):
    """A square plate through the origin facing ``normal``: (points (4, 3), triangles)."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross([0.0, 1.0, 0.0], n)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * size / 2
    return corners[:, :1] * u + corners[:, 1:] * v, np.array([[0, 1, 2], [0, 2, 3]])


def test_panel_lighting_key_and_fill_as_documented():
    """A plate of albedo 0.5 facing the key reflects 0.5 * key from it; facing the viewer with the
    key off, 0.5 * fill (the fill covers the front hemisphere); the key comes from the viewer's
    upper left (the latlong orientation); the background composites to white."""
    albedo = 0.5
    key_dir = np.array(figures.KEY_DIRECTION) / np.linalg.norm(figures.KEY_DIRECTION)

    def centre_value(normal, light):
        points, faces = _plate(normal)
        render = figures.PanelRenderer(faces, points * 2.0, 16, light)      # framed twice as wide
        panel = render(points, np.full((4, 3), albedo))
        assert (panel[0, 0] == 255).all()                                       # white around
        return srgb_decode(panel[6:10, 6:10].astype(float) / 255).mean()

    # on top of the diffuse albedo * light, the bridge's principled BSDF (F0 0.04, roughness 0.5)
    # reflects a few per cent of the light specularly: measured 0.430 and 0.163 (0.155 mirrored)
    assert centre_value(key_dir, (0.8, 0.0)) == pytest.approx(albedo * 0.8, rel=0.12)
    assert centre_value((0.0, 0.0, 1.0), (0.0, 0.3)) == pytest.approx(albedo * 0.3, rel=0.12)
    mirrored = key_dir * [-1.0, 1.0, 1.0]                                       # facing the upper right instead
    assert centre_value(mirrored, (0.8, 0.0)) < 0.6 * albedo * 0.8
    image = figures.environment_map(1.0, 0.0)
    row, col = np.unravel_index(np.argmax(image[..., 0]), image.shape[:2])
    lon = np.pi * (1 - 2 * (col + 0.5) / image.shape[1])                      # OpenEXR latlong: +X on the left
    assert row < image.shape[0] / 2 and np.sin(lon) * key_dir[0] > 0          # above, on the key's side


def test_write_figures_needs_a_model(tmp_path):
    with pytest.raises(InputError, match=r"model.usdc: no morphable model \(run `facestim pca` first\)"):
        figures.write_figures(tmp_path, tmp_path / "figures")


def test_lattice_figure_of_a_tiny_face(tmp_path):
    layout = GridLayout(patch_rows=2, patch_cols=2, grid_rows=6, grid_cols=5)
    rows, cols = layout.global_shape                                   # 12 x 10
    r, c = np.mgrid[0:rows, 0:cols].astype(float)
    x, y = (c - (cols - 1) / 2) * 4.0, ((rows - 1) / 2 - r) * 4.0
    grid = np.stack([x, y, np.sqrt(60.0**2 - x**2 - y**2)], -1)      # a dome facing the viewer
    points = np.empty((layout.n_points, 3))
    points[layout.global_to_index] = grid
    filled_cells = np.zeros((rows, cols), bool)
    filled_cells[0:3, 7:10] = True                                     # the top right corner of the grid
    filled = np.zeros(layout.n_points, bool)
    filled[layout.global_to_index] = filled_cells
    lattice = grid[::6, ::5].reshape(-1, 3)
    face = ResampledFace(points=points, colors=np.full((layout.n_points, 3), 0.5, np.float32), filled=filled,
                         layout=layout, subject_id="tiny", lattice_names=[f"L{i}" for i in range(len(lattice))],
                         lattice_points=lattice)
    size = 120
    path = lattice_figure(face, tmp_path / "sub" / "lattice.png", size=size)
    assert path == tmp_path / "sub" / "lattice.png" and path.is_file()
    with Image.open(path) as image:
        assert image.size == (2 * size + 3 * PAD, size + TITLE + 2 * PAD)
        pixels = np.asarray(image.convert("RGB")).astype(int)
    magenta = (pixels[..., 0] > 200) & (pixels[..., 1] < 60) & (pixels[..., 2] > 200)
    # right panel: 10 px per grid cell (12 x 10 cells in 120 x 100 px); the centre of each cell
    x0, y0 = 2 * PAD + size, TITLE + PAD
    centres = magenta[y0 + 5:y0 + 120:10, x0 + 5:x0 + 100:10]
    np.testing.assert_array_equal(centres, filled_cells)
    # left panel: the shaded dome (grey, brighter towards the upper-left light), patch borders, lattice points
    front = pixels[y0:y0 + size, PAD:PAD + size]
    assert not magenta[y0:y0 + size, PAD:PAD + size].any()
    grey = (np.ptp(front, axis=-1) < 3) & (front.mean(-1) > 60) & (front.mean(-1) < 250)
    assert grey.mean() > 0.5
    assert ((front[..., 0] > 200) & (front[..., 1] < 80) & (front[..., 2] < 80)).any()       # lattice points
    assert ((front[..., 0] < 60) & (front[..., 2] > 150)).any()                             # patch borders
    assert grey[30, 30] and grey[90, 90] and front[30, 30, 0] > front[90, 90, 0]
