"""Scan readers (PLY, OBJ + texture, XYZRGB, depth + colour pairs), the PLY writer, the scans folder.

Every test file is built in code in tmp_path; the real Lee Perry-Smith scan is read from
../shared/data when it is there.
"""

from __future__ import annotations

import json
import logging
import struct
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.errors import InputError, LandmarkError, ScanError
from pipeline.io import find_scans, read_scan
from pipeline.io.depth import read_depth_pair
from pipeline.io.obj import parse_mtl, read_obj, read_obj_scan_and_mesh, read_textured_mesh
from pipeline.io.ply import read_ply, write_ply
from pipeline.io.xyzrgb import read_xyzrgb
from pipeline.tolerances import DEFAULT_GREY_ALBEDO

LEE = Path(__file__).resolve().parents[3] / "shared" / "data" / "lee-perry-smith" / "LeePerrySmith.obj"


def srgb_decode(c):
    """IEC 61966-2-1, written out: c in [0, 1] encoded -> linear."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def srgb_encode(c):
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)


def ply_header(fmt, n_vertex, vertex_props, n_face=None, face_prop="property list uchar int vertex_indices",
               comments=()):
    lines = ["ply", f"format {fmt} 1.0", *[f"comment {c}" for c in comments], f"element vertex {n_vertex}",
             *[f"property {p}" for p in vertex_props]]
    if n_face is not None:
        lines += [f"element face {n_face}", face_prop]
    return ("\n".join(lines) + "\nend_header\n").encode("ascii")


# ------------------------------------------------------------------------------------------- PLY


def test_write_ply_round_trip_and_deterministic_bytes(tmp_path):
    rng = np.random.default_rng(0)
    points = rng.normal(size=(50, 3)) * 80.0
    colors = rng.random((50, 3))
    faces = np.array([[0, 1, 2], [2, 3, 4]])
    grid = np.stack([np.arange(50) // 10, np.arange(50) % 10], axis=1)
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    for p in (a, b):
        write_ply(p, points, colors, faces=faces, grid_index=grid, grid_shape=(5, 10),
                  comments=["device virtual range finder"])
    assert a.read_bytes() == b.read_bytes()
    header = a.read_bytes().split(b"end_header\n")[0].decode()
    assert header.startswith("ply\nformat binary_little_endian 1.0\ncomment units mm\ncomment grid_shape 5 10\n")
    assert "property uchar red" in header and "property int row" in header
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file was renamed away

    scan = read_ply(a)
    assert scan.units == "mm" and scan.declared_units == "mm"
    assert scan.device == "virtual range finder"
    np.testing.assert_allclose(scan.points, points.astype(np.float32), rtol=0, atol=0)
    # colours: linear -> sRGB uchar (rounded) -> linear
    expected = srgb_decode(np.rint(srgb_encode(colors) * 255) / 255)
    np.testing.assert_allclose(scan.colors, expected, atol=1e-6)
    assert scan.colors.dtype == np.float32 and scan.has_color
    np.testing.assert_array_equal(scan.faces, faces)
    np.testing.assert_array_equal(scan.grid_index, grid)
    assert scan.grid_index.dtype == np.int32 and scan.grid_shape == (5, 10)


def test_ascii_ply_float_colours_quads_and_units_comment(tmp_path):
    header = ply_header("ascii", 5, ["float x", "float y", "float z", "float red", "float green", "float blue"],
                        n_face=2, comments=["units cm"])
    body = "0 0 0 0 0 0\n1 0 0 1 1 1\n1 1 0 0.5 0.5 0.5\n0 1 0 0.2 0.4 0.6\n2 2 2 1 0 0\n4 0 1 2 3\n3 1 2 4\n"
    path = tmp_path / "quad.ply"
    path.write_bytes(header + body.encode())
    scan = read_ply(path)
    assert scan.units == "mm" and scan.declared_units == "cm"
    np.testing.assert_allclose(scan.points[1], [10.0, 0.0, 0.0])
    np.testing.assert_allclose(scan.colors[3], srgb_decode([0.2, 0.4, 0.6]), atol=1e-6)
    # quad 0 1 2 3 fans into (0 1 2), (0 2 3)
    np.testing.assert_array_equal(scan.faces, [[0, 1, 2], [0, 2, 3], [1, 2, 4]])


def test_binary_big_endian_mixed_polygons_uchar_colours(tmp_path):
    header = ply_header("binary_big_endian", 5,
                        ["double x", "double y", "double z", "uchar red", "uchar green", "uchar blue"], n_face=2)
    rgb = [(0, 0, 0), (255, 255, 255), (10, 128, 200), (1, 2, 3), (40, 50, 60)]
    body = b"".join(struct.pack(">dddBBB", i, 2.0 * i, -i, *rgb[i]) for i in range(5))
    body += struct.pack(">B3i", 3, 0, 1, 2) + struct.pack(">B4i", 4, 1, 2, 3, 4)
    path = tmp_path / "be.ply"
    path.write_bytes(header + body)
    scan = read_ply(path, units="mm")
    np.testing.assert_allclose(scan.points[:, 1], 2.0 * np.arange(5))
    np.testing.assert_allclose(scan.colors[2], srgb_decode(np.array([10, 128, 200]) / 255), atol=1e-6)
    np.testing.assert_array_equal(scan.faces, [[0, 1, 2], [1, 2, 3], [1, 3, 4]])


def test_ply_units_unknown_given_and_conflicting(tmp_path, caplog):
    path = tmp_path / "raw.ply"
    path.write_bytes(ply_header("ascii", 1, ["float x", "float y", "float z"]) + b"1 2 3\n")
    assert read_ply(path).units == "unknown"
    np.testing.assert_allclose(read_ply(path).points, [[1, 2, 3]])
    np.testing.assert_allclose(read_ply(path, units="m").points, [[1000, 2000, 3000]])
    declared = tmp_path / "cm.ply"
    declared.write_bytes(ply_header("ascii", 1, ["float x", "float y", "float z"],
                                    comments=["end_header is not here", "units centimetres"]) + b"1 2 3\n")
    with caplog.at_level(logging.WARNING):
        scan = read_ply(declared, units="mm")
    np.testing.assert_allclose(scan.points, [[10, 20, 30]])  # the file's declaration wins
    assert scan.declared_units == "cm"
    assert any("declares units 'cm'; using them, not the requested 'mm'" in n for n in scan.notes)
    assert "declares units 'cm'" in caplog.text
    with pytest.raises(InputError, match="unknown units 'furlong'"):
        read_ply(path, units="furlong")


def test_ply_reads_third_party_binary(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.creation.icosphere(subdivisions=2)
    path = tmp_path / "ico.ply"
    path.write_bytes(mesh.export(file_type="ply", encoding="binary"))
    scan = read_ply(path, units="mm")
    np.testing.assert_allclose(scan.points, mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(scan.faces, mesh.faces)


def test_ply_without_colour_is_accepted_with_grey_and_a_warning(tmp_path, caplog):
    path = tmp_path / "grey.ply"
    write_ply(path, np.eye(3))
    with caplog.at_level(logging.WARNING):
        scan = read_ply(path)
    assert not scan.has_color
    np.testing.assert_array_equal(scan.colors, np.full((3, 3), DEFAULT_GREY_ALBEDO, np.float32))
    assert any("no colour" in n for n in scan.notes)
    assert "no colour" in caplog.text


def test_ply_empty_file(tmp_path):
    path = tmp_path / "empty.ply"
    path.write_bytes(b"")
    with pytest.raises(ScanError, match=r"empty\.ply: empty file"):
        read_ply(path)


def test_ply_truncated_binary(tmp_path):
    header = ply_header("binary_little_endian", 10, ["float x", "float y", "float z"])
    path = tmp_path / "cut.ply"
    path.write_bytes(header + np.zeros((4, 3), "<f4").tobytes() + b"\0\0")
    with pytest.raises(ScanError, match=r"cut\.ply: truncated PLY: header declares 10 vertex records but only "
                                        r"50 of their 120 bytes are present \(4 complete records\)"):
        read_ply(path)


def test_ply_truncated_faces(tmp_path):
    header = ply_header("binary_little_endian", 3, ["float x", "float y", "float z"], n_face=2)
    body = np.eye(3, dtype="<f4").tobytes() + struct.pack("<B3i", 3, 0, 1, 2) + struct.pack("<B2i", 3, 0, 1)
    path = tmp_path / "cutf.ply"
    path.write_bytes(header + body)
    with pytest.raises(ScanError, match="truncated PLY: header declares 2 face records but the data ends in record 1"):
        read_ply(path)


def test_ply_truncated_ascii(tmp_path):
    path = tmp_path / "cut.ply"
    path.write_bytes(ply_header("ascii", 3, ["float x", "float y", "float z"]) + b"0 0 0\n1 1 1\n2 2\n")
    with pytest.raises(ScanError, match="truncated PLY: header declares 3 vertex records but only 2 complete"):
        read_ply(path)


def test_ply_non_finite_coordinates(tmp_path):
    points = np.zeros((30, 3))
    points[17, 0] = np.nan
    points[20, 1] = np.inf
    points[25, 2] = -np.inf
    header = ply_header("binary_little_endian", 30, ["float x", "float y", "float z"])
    path = tmp_path / "nan.ply"
    path.write_bytes(header + points.astype("<f4").tobytes())
    with pytest.raises(ScanError, match=r"nan\.ply: 3 points have non-finite coordinates \(first at index 17\)"):
        read_ply(path)


def test_ply_bad_face_index_and_not_a_ply(tmp_path):
    path = tmp_path / "bad.ply"
    path.write_bytes(ply_header("ascii", 3, ["float x", "float y", "float z"], n_face=1)
                     + b"0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    with pytest.raises(ScanError, match="face 0 refers to vertex 7 but the scan has 3 vertices"):
        read_ply(path)
    other = tmp_path / "other.ply"
    other.write_bytes(b"solid cube\nfacet normal 0 0 1\n")
    with pytest.raises(ScanError, match="not a PLY file"):
        read_ply(other)
    nohdr = tmp_path / "nohdr.ply"
    nohdr.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\n")
    with pytest.raises(ScanError, match="no 'end_header' line"):
        read_ply(nohdr)


def test_ply_grid_index_outside_grid_shape(tmp_path):
    path = tmp_path / "grid.ply"
    path.write_bytes(ply_header("ascii", 1, ["float x", "float y", "float z", "int row", "int col"],
                                comments=["grid_shape 2 2"]) + b"0 0 0 5 0\n")
    with pytest.raises(ScanError, match="outside the declared grid_shape 2 x 2"):
        read_ply(path)


def test_write_ply_rejects_bad_input(tmp_path):
    with pytest.raises(InputError, match="non-finite"):
        write_ply(tmp_path / "x.ply", np.array([[np.nan, 0, 0]]))
    with pytest.raises(InputError, match="faces refer to vertices outside 0..0"):
        write_ply(tmp_path / "x.ply", np.zeros((1, 3)), faces=[[0, 1, 2]])
    with pytest.raises(InputError, match="reserved"):
        write_ply(tmp_path / "x.ply", np.zeros((1, 3)), comments=["units cm"])
    assert not (tmp_path / "x.ply").exists()


# ------------------------------------------------------------------------------------------- OBJ


def make_textured_obj(folder: Path, texture_name="tex.png", write_texture=True) -> Path:
    """A unit quad with UVs in the four texels of a 2x2 texture (row 0 = top = v 1).

    Texel colours (sRGB uchar): top-left red, top-right green, bottom-left blue, bottom-right white.
    """
    if write_texture:
        texels = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 255]]], np.uint8)
        Image.fromarray(texels).save(folder / texture_name)
    (folder / "quad.mtl").write_text(f"newmtl skin\nKd 0.8 0.8 0.8\nmap_Kd -s 1 1 1 {texture_name}\n")
    (folder / "quad.obj").write_text(
        "# a quad\nmtllib quad.mtl\n"
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
        "vt 0.25 0.25\nvt 0.75 0.25\nvt 0.75 0.75\nvt 0.25 0.75\n"
        "vn 0 0 1\nusemtl skin\n"
        "f 1/1/1 2/2/1 -2/-2/1 -1/-1/1\n"
    )
    return folder / "quad.obj"


def test_obj_texture_colours_per_vertex(tmp_path):
    path = make_textured_obj(tmp_path)
    scan = read_obj(path, units="cm")
    assert scan.has_color and scan.units == "mm" and scan.declared_units == "cm"
    np.testing.assert_allclose(scan.points[2], [10, 10, 0])
    np.testing.assert_array_equal(scan.faces, [[0, 1, 2], [0, 2, 3]])
    # vertex 0 at uv (0.25, 0.25) = bottom-left texel (blue); vertex 2 at (0.75, 0.75) = top-right (green)
    np.testing.assert_allclose(scan.colors, [[0, 0, 1], [1, 1, 1], [0, 1, 0], [1, 0, 0]], atol=1e-6)


def test_read_textured_mesh_keeps_uvs_and_samples_like_the_scan(tmp_path):
    mesh = read_textured_mesh(make_textured_obj(tmp_path))
    assert mesh.texture.shape == (2, 2, 3) and mesh.texture.dtype == np.float32
    np.testing.assert_array_equal(mesh.uv_faces, [[0, 1, 2], [0, 2, 3]])
    # the centre of the quad samples the average of the four texels (bilinear)
    centre = mesh.colors_at(np.array([0]), np.array([[0.5, 0.0, 0.5]]))
    np.testing.assert_allclose(centre[0], [0.5, 0.5, 0.5], atol=1e-6)


def test_obj_seam_vertex_takes_first_uv(tmp_path):
    texels = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 255]]], np.uint8)
    Image.fromarray(texels).save(tmp_path / "t.png")
    (tmp_path / "m.mtl").write_text("newmtl a\nmap_Kd t.png\n")
    (tmp_path / "seam.obj").write_text(
        "mtllib m.mtl\nusemtl a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\n"
        "vt 0.25 0.25\nvt 0.75 0.25\nvt 0.25 0.75\nvt 0.75 0.75\n"
        "f 1/1 2/2 3/3\nf 2/4 4/4 3/4\n")  # vertices 2 and 3 appear again with another uv
    scan, mesh = read_obj_scan_and_mesh(tmp_path / "seam.obj")
    np.testing.assert_allclose(scan.colors[1], [1, 1, 1], atol=1e-6)  # its first uv (0.75, 0.25)
    np.testing.assert_allclose(mesh.colors_at(np.array([1]), np.array([[1.0, 0, 0]]))[0], [0, 1, 0], atol=1e-6)


def test_obj_vertex_colours(tmp_path):
    path = tmp_path / "vc.obj"
    path.write_text("v 0 0 0 255 0 0\nv 1 0 0 0 128 0\nv 0 1 0 0 0 64\nf 1 2 3\n")
    scan = read_obj(path)
    assert scan.has_color and scan.units == "unknown"
    np.testing.assert_allclose(scan.colors[1], srgb_decode([0, 128 / 255, 0]), atol=1e-6)
    path.write_text("v 0 0 0 1 0 0\nv 1 0 0 0 0.5 0\nv 0 1 0 0 0 0.25\nf 1//1 2//1 3//1\n")
    np.testing.assert_allclose(read_obj(path).colors[1], srgb_decode([0, 0.5, 0]), atol=1e-6)


def test_obj_without_colour_is_grey_with_warning(tmp_path, caplog):
    path = tmp_path / "plain.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with caplog.at_level(logging.WARNING):
        scan = read_obj(path)
    assert not scan.has_color
    np.testing.assert_array_equal(scan.colors, np.full((3, 3), DEFAULT_GREY_ALBEDO, np.float32))
    assert scan.notes and "grey albedo" in scan.notes[0]
    assert "no colour" in caplog.text


def test_obj_missing_texture_is_an_error_naming_it(tmp_path):
    path = make_textured_obj(tmp_path, texture_name="gone.jpg", write_texture=False)
    with pytest.raises(ScanError, match=r"quad\.obj: texture file '.*gone\.jpg' \(map_Kd in quad\.mtl\) not found"):
        read_obj(path)


def test_obj_missing_mtl_and_malformed_lines(tmp_path):
    path = tmp_path / "a.obj"
    path.write_text("mtllib nothere.mtl\nv 0 0 0\n")
    with pytest.raises(ScanError, match=r"material library '.*nothere\.mtl' \(mtllib\) not found"):
        read_obj(path)
    path.write_text("v 0 0 0\nv 1 x 0\n")
    with pytest.raises(ScanError, match=r"a\.obj: line 2: non-numeric value"):
        read_obj(path)
    path.write_text("v 0 0 0\nv 1 0 0\nf 1 2 3\n")
    with pytest.raises(ScanError, match="line 3: face refers to vertex 3 but only 2 are defined"):
        read_obj(path)
    path.write_text("v 0 0 0\nv nan 0 0\nv inf 0 0\n")
    with pytest.raises(ScanError, match=r"2 points have non-finite coordinates \(first at index 1\)"):
        read_obj(path)
    path.write_text("")
    with pytest.raises(ScanError, match="empty file"):
        read_obj(path)


@pytest.mark.skipif(not LEE.parent.parent.is_dir(), reason="../shared/data is absent")
def test_lee_perry_smith_scan_imports():
    assert parse_mtl(LEE.with_suffix(".mtl")) == {"head": "Map-COL.jpg"}
    scan, mesh = read_obj_scan_and_mesh(LEE)
    assert scan.points.shape == (8838, 3) and scan.faces.shape == (17672, 3)  # 8836 quads
    assert scan.has_color and scan.units == "unknown" and not scan.notes
    assert mesh.texture.shape == (1024, 1024, 3)  # Map-COL.jpg
    assert (mesh.uv_faces >= 0).all()
    # skin-coloured on average: red > green > blue, linear values well inside (0, 1)
    mean = scan.colors.mean(axis=0)
    assert mean[0] > mean[1] > mean[2] > 0.05


# ------------------------------------------------------------------------------------------- XYZRGB


def test_xyzrgb_whitespace_commas_comments_and_255_detection(tmp_path):
    path = tmp_path / "cloud.xyz"
    path.write_text("# exported\n# units cm\n0 0 0 255 0 0\n1.5, 2, 3, 0, 128, 0  # trailing\n\n4\t5\t6\t0 0 1\n")
    scan = read_xyzrgb(path)
    assert scan.units == "mm" and scan.declared_units == "cm"
    np.testing.assert_allclose(scan.points[1], [15, 20, 30])
    np.testing.assert_allclose(scan.colors[1], srgb_decode([0, 128 / 255, 0]), atol=1e-6)
    np.testing.assert_allclose(scan.colors[2], srgb_decode([0, 0, 1 / 255]), atol=1e-6)  # 0-255 file-wide


def test_xyzrgb_float_colours_and_no_colour(tmp_path, caplog):
    path = tmp_path / "f.txt"
    path.write_text("0 0 0 1 0.5 0\n1 1 1 0 0 0.25\n")
    scan = read_scan(path)
    np.testing.assert_allclose(scan.colors[0], srgb_decode([1, 0.5, 0]), atol=1e-6)
    assert scan.units == "unknown"
    path.write_text("0 0 0\n1 1 1\n")
    with caplog.at_level(logging.WARNING):
        scan = read_scan(path)
    assert not scan.has_color and scan.notes


def test_xyzrgb_bad_input(tmp_path):
    path = tmp_path / "bad.xyz"
    path.write_text("0 0 0 1 1 1\n1 1 1 1\n")
    with pytest.raises(ScanError, match=r"bad\.xyz: line 2 has 4 values \(expected 6 values like the first"):
        read_xyzrgb(path)
    path.write_text("0 0 zero\n")
    with pytest.raises(ScanError, match="line 1 holds a non-numeric value"):
        read_xyzrgb(path)
    path.write_text("# nothing\n\n")
    with pytest.raises(ScanError, match="no points"):
        read_xyzrgb(path)
    path.write_text("0 0 0 300 0 0\n")
    with pytest.raises(ScanError, match=r"colour values span 0\.\.300, outside 0\.\.255"):
        read_xyzrgb(path)
    path.write_text("".join("0 0 0\n" for _ in range(17)) + "nan 0 0\n")
    with pytest.raises(ScanError, match=r"1 point has non-finite coordinates \(first at index 17\)"):
        read_xyzrgb(path)


# ------------------------------------------------------------------------------------------- depth


def write_depth_pair(folder: Path, depth: np.ndarray, color: np.ndarray | None, depth_name="s01_depth.png",
                     **extra) -> Path:
    if depth_name.endswith(".exr"):
        import OpenEXR

        OpenEXR.File({"type": OpenEXR.scanlineimage}, {"Z": depth.astype(np.float32)}).write(str(folder / depth_name))
    else:
        Image.fromarray(depth.astype(np.uint16)).save(folder / depth_name)
    spec = {"depth": depth_name, "fx": 100.0, "fy": 120.0, "cx": 1.5, "cy": 1.0, "depth_scale_mm": 0.5, **extra}
    if color is not None:
        Image.fromarray(color).save(folder / "s01_color.png")
        spec["color"] = "s01_color.png"
    path = folder / "s01.intrinsics.json"
    path.write_text(json.dumps(spec))
    return path


def test_depth_pair_back_projection(tmp_path):
    depth = np.array([[0, 1000, 1000, 1000], [1000, 1000, 2000, 1000], [1000, 1000, 1000, 1000]])
    color = np.zeros((3, 4, 3), np.uint8)
    color[1, 2] = (255, 128, 0)
    path = write_depth_pair(tmp_path, depth, color, device="test sensor")
    scan = read_scan(path)
    assert scan.units == "mm" and scan.grid_shape == (3, 4) and scan.device == "test sensor"
    assert len(scan.points) == 11  # the zero pixel has no data
    k = int(np.flatnonzero((scan.grid_index == [1, 2]).all(axis=1))[0])
    z = 2000 * 0.5
    np.testing.assert_allclose(scan.points[k], [(2 - 1.5) * z / 100.0, -(1 - 1.0) * z / 120.0, -z])
    np.testing.assert_allclose(scan.colors[k], srgb_decode([1, 128 / 255, 0]), atol=1e-6)
    first = scan.grid_index[0]
    np.testing.assert_array_equal(first, [0, 1])  # row-major, (v, u)
    np.testing.assert_allclose(scan.points[0], [(1 - 1.5) * 500 / 100, -(0 - 1.0) * 500 / 120, -500])


def test_depth_exr_float_and_no_colour(tmp_path, caplog):
    depth = np.full((2, 3), 0.4)
    depth[0, 0] = np.nan
    path = write_depth_pair(tmp_path, depth, None, depth_name="s01_depth.exr", depth_scale_mm=1000.0)
    with caplog.at_level(logging.WARNING):
        scan = read_depth_pair(path)
    assert len(scan.points) == 5 and not scan.has_color
    np.testing.assert_allclose(scan.points[:, 2], -400.0, rtol=1e-6)


def test_depth_colour_size_mismatch(tmp_path):
    path = write_depth_pair(tmp_path, np.full((3, 4), 500), np.zeros((6, 8, 3), np.uint8))
    with pytest.raises(ScanError, match=r"s01\.intrinsics\.json: colour image s01_color\.png is 8x6 but depth "
                                        r"image s01_depth\.png is 4x3"):
        read_depth_pair(path)


def test_depth_bad_intrinsics(tmp_path):
    path = write_depth_pair(tmp_path, np.full((3, 4), 500), None, fx=-1.0)
    with pytest.raises(ScanError, match="intrinsics 'fx' must be positive, got -1"):
        read_depth_pair(path)
    path.write_text("{not json")
    with pytest.raises(ScanError, match="malformed JSON"):
        read_depth_pair(path)
    path.write_text(json.dumps({"depth": "missing.png", "fx": 1, "fy": 1, "cx": 0, "cy": 0,
                                "depth_scale_mm": 1}))
    with pytest.raises(ScanError, match=r"depth image '.*missing\.png' not found"):
        read_depth_pair(path)
    write_depth_pair(tmp_path, np.zeros((3, 4)), None)
    with pytest.raises(ScanError, match="has no valid pixel"):
        read_depth_pair(path)


# ------------------------------------------------------------------------------------------- dispatch + folder


def test_read_scan_dispatch(tmp_path):
    path = tmp_path / "s.ply"
    write_ply(path, np.eye(3), np.eye(3))
    assert read_scan(path).has_color
    with pytest.raises(ScanError, match=r"s\.stl: unsupported scan format '\.stl'"):
        read_scan(tmp_path / "s.stl")
    with pytest.raises(ScanError, match="file not found"):
        read_scan(tmp_path / "none.ply")


def test_find_scans(tmp_path):
    write_ply(tmp_path / "s02.ply", np.eye(3))
    (tmp_path / "s02.json").write_text("{}")
    (tmp_path / "s02.truth.npz").write_bytes(b"x")
    (tmp_path / "s01.intrinsics.json").write_text("{}")
    (tmp_path / "s01.pp").write_text("<PickedPoints/>")
    (tmp_path / "s01_depth.png").write_bytes(b"x")
    (tmp_path / "s03.obj").write_text("v 0 0 0\n")
    (tmp_path / "s03.csv").write_text("name,x,y,z\n")
    (tmp_path / "s03.mtl").write_text("")
    (tmp_path / "subjects.csv").write_text("subject_id\n")
    entries = find_scans(tmp_path)
    assert [e.subject_id for e in entries] == ["s01", "s02", "s03"]
    assert entries[0].scan_path.name == "s01.intrinsics.json" and entries[0].landmark_path.name == "s01.pp"
    assert entries[1].landmark_path.name == "s02.json"


def test_find_scans_errors(tmp_path):
    with pytest.raises(InputError, match="scans folder not found"):
        find_scans(tmp_path / "nope")
    with pytest.raises(ScanError, match="no scan files"):
        find_scans(tmp_path)
    (tmp_path / "s01.ply").write_bytes(b"ply")
    with pytest.raises(LandmarkError, match=r"s01\.ply: scan has no landmark file \(expected one of s01\.pp"):
        find_scans(tmp_path)
    (tmp_path / "s01.obj").write_text("v 0 0 0\n")
    with pytest.raises(ScanError, match="two scan files for subject 's01': s01.obj and s01.ply"):
        find_scans(tmp_path)
