"""Wavefront OBJ scans: geometry, UVs, ``mtllib`` / ``map_Kd`` colour textures, ``v x y z r g b`` colours.

Colour per vertex: a vertex on a UV seam has several texture coordinates, so a per-vertex colour is
ambiguous there. ``read_obj`` samples the texture at the *first* UV the vertex is given (in face
order, then corner order; bilinear, sRGB decoded to linear). For exact colour anywhere on the
surface use ``read_textured_mesh`` (or ``read_obj_scan_and_mesh``), whose TexturedMesh keeps the UVs
per triangle corner and the texture, and samples them with ``TexturedMesh.colors_at``.

Rules: polygons are fan-triangulated; ``vn``, ``l``, ``p``, groups and smoothing are ignored;
``Kd`` is ignored (only ``map_Kd`` gives colour: many exporters write ``Kd 0.8 0.8 0.8`` beside a
texture, and multiplying would darken the scan); when faces use several textures, the one used
by most faces is kept and the others' faces take vertex colour (warning and note). A missing
``.mtl`` or texture file is an error (a broken scan), naming the missing path.
OBJ declares no units: pass ``units`` or the points stay raw (``units='unknown'``).
"""

from __future__ import annotations

import io
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from pipeline.errors import ScanError
from pipeline.geometry.mesh import ScanData, TexturedMesh, sample_texture, srgb_to_linear, triangulate_polygons
from pipeline.io._common import (
    check_finite_points,
    check_nonempty_file,
    colors_from_encoded,
    grey_colors,
    is_number,
    make_scan,
    resolve_units,
)
from pipeline.io.ply import read_ply

log = logging.getLogger(__name__)

#: map_Kd options and how many arguments each takes (``-o``/``-s``/``-t`` take 1 to 3 numbers).
_MAP_OPTIONS = {"-blendu": 1, "-blendv": 1, "-boost": 1, "-mm": 2, "-o": 3, "-s": 3, "-t": 3,
                "-texres": 1, "-clamp": 1, "-bm": 1, "-imfchan": 1, "-type": 1, "-cc": 1}


@dataclass
class ObjData:
    """An OBJ file as parsed (indices 0-based).

    vertices : (n, 3) float64 raw file units
    vertex_rgb : (n, 3) float64 encoded colour from ``v x y z r g b`` lines, or None
    uv : (k, 2) float64 texture coordinates
    counts : (p,) int64 corners per polygon; v_index, vt_index : (sum(counts),) int64 (vt -1: none)
    material : (p,) int64 index into ``material_names`` per polygon (-1: none)
    """

    vertices: np.ndarray
    vertex_rgb: np.ndarray | None
    uv: np.ndarray
    counts: np.ndarray
    v_index: np.ndarray
    vt_index: np.ndarray
    material: np.ndarray
    material_names: list[str]
    mtllibs: list[str]


# ---------------------------------------------------------------------------------------- parsing


class _ObjSyntaxError(ValueError):
    """A malformed OBJ statement (the message says what is wrong)."""


class _LineError(Exception):
    """A malformed statement found after the line loop, with its line number."""

    def __init__(self, lineno: int, message: str):
        super().__init__(message)
        self.lineno = lineno


def _resolve_many(raw: np.ndarray, count: np.ndarray, allow_none: bool) -> np.ndarray | None:
    """Vectorised OBJ index resolution. raw : (f, k) int64 1-based or negative (0: none when
    ``allow_none``); count : (f, 1) items defined before each face. Returns (f, k) 0-based (-1: none)
    or None when any index is out of range."""
    j = np.where(raw > 0, raw - 1, count + raw)
    none = raw == 0
    if (none.any() and not allow_none) or ((~none) & ((j < 0) | (j >= count))).any():
        return None
    j[none] = -1
    return j


class _Parser:
    """Line-by-line OBJ parser collecting vertices, UVs and polygons."""

    def __init__(self, path: Path):
        self.path = path
        self.v: list[tuple[float, float, float]] = []
        self.rgb: list[tuple[float, float, float] | None] = []
        self.vt: list[tuple[float, float]] = []
        # face lines are kept as text and converted together at the end (see faces())
        self.f_lines: list[tuple[int, str]] = []  # (line number, text after 'f')
        self.f_state: list[tuple[int, int, int]] = []  # (#v so far, #vt so far, material) per face
        self.counts: list[int] = []
        self.vi: list[int] = []
        self.ti: list[int] = []
        self.material_names: list[str] = []
        self.current = -1
        self.mtllibs: list[str] = []

    def feed(self, lineno: int, line: str) -> None:
        if line.startswith("f "):  # the most common line: kept as text, converted in faces()
            self.f_lines.append((lineno, line[2:]))
            self.f_state.append((len(self.v), len(self.vt), self.current))
            return
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            return
        key = parts[0]
        if key == "v":
            if len(parts) < 4:
                raise _ObjSyntaxError("a 'v' line needs x y z")
            self.v.append((float(parts[1]), float(parts[2]), float(parts[3])))
            self.rgb.append((float(parts[4]), float(parts[5]), float(parts[6])) if len(parts) >= 7 else None)
        elif key == "vt":
            if len(parts) < 2:
                raise _ObjSyntaxError("a 'vt' line needs u [v]")
            self.vt.append((float(parts[1]), float(parts[2]) if len(parts) >= 3 else 0.0))
        elif key == "f":
            self.f_lines.append((lineno, line.split(None, 1)[1] if len(parts) > 1 else ""))
            self.f_state.append((len(self.v), len(self.vt), self.current))
        elif key == "usemtl":
            name = line.strip()[len("usemtl"):].strip()
            if name not in self.material_names:
                self.material_names.append(name)
            self.current = self.material_names.index(name)
        elif key == "mtllib":
            self.mtllibs.append(line.strip()[len("mtllib"):].strip())

    def faces(self) -> None:
        """Convert the face lines: vectorised when all faces share one corner count and form, else one
        by one (which also names the line of a bad face). Fills counts, vi, ti."""
        if not self.f_lines or self._faces_fast():
            return
        for (lineno, rest), (nv, nvt, _) in zip(self.f_lines, self.f_state):
            try:
                self._face(rest.split(), nv, nvt)
            except _ObjSyntaxError as exc:
                raise _LineError(lineno, f"{exc} ('f {rest.strip()[:58]}')") from None
            except ValueError:
                raise _LineError(lineno, f"non-numeric value ('f {rest.strip()[:58]}')") from None

    def _faces_fast(self) -> bool:
        """All faces at once through numpy's parser; False (nothing filled) when the faces are not
        uniform or any index is bad, so that the line-by-line path can report it."""
        rests = [rest for _, rest in self.f_lines]
        first = rests[0].split()
        corners, slashes = len(first), rests[0].count("/")
        if corners < 3 or slashes % corners or any(len(r.split()) != corners or r.count("/") != slashes
                                                   for r in rests):
            return False
        text = "\n".join(rests).replace("//", "/0/").replace("/", " ")
        try:
            table = np.loadtxt(io.StringIO(text), dtype=np.int64, ndmin=2, comments=None)
        except ValueError:
            return False
        fields = slashes // corners + 1
        if table.shape != (len(rests), corners * fields):
            return False
        table = table.reshape(len(rests), corners, fields)
        state = np.array(self.f_state, dtype=np.int64)
        vi = _resolve_many(table[:, :, 0], state[:, :1], allow_none=False)
        ti = _resolve_many(table[:, :, 1], state[:, 1:2], allow_none=True) if fields > 1 else \
            np.full_like(vi, -1)
        if vi is None or ti is None:
            return False
        ti[(ti < 0).any(axis=1)] = -1  # a face with UVs on some corners only has none
        self.counts = np.full(len(rests), corners, np.int64)
        self.vi, self.ti = vi.reshape(-1), ti.reshape(-1)
        return True

    def _face(self, corners: list[str], nv: int, nvt: int) -> None:
        if len(corners) < 3:
            raise _ObjSyntaxError(f"a face needs at least 3 corners, got {len(corners)}")
        vis, tis = [], []
        for corner in corners:
            fields = corner.split("/")
            vis.append(self._resolve(fields[0], nv, "vertex"))
            has_t = len(fields) > 1 and fields[1] != ""
            tis.append(self._resolve(fields[1], nvt, "texture coordinate") if has_t else -1)
        if min(tis) < 0:  # a face with UVs on some corners only has none
            tis = [-1] * len(tis)
        self.counts.append(len(corners))
        self.vi.extend(vis)
        self.ti.extend(tis)

    @staticmethod
    def _resolve(token: str, count: int, what: str) -> int:
        """1-based (or negative, relative) OBJ index -> 0-based index, checked against ``count``."""
        i = int(token)
        j = i - 1 if i > 0 else count + i
        if i == 0 or not 0 <= j < count:
            raise _ObjSyntaxError(f"face refers to {what} {i} but only {count} are defined so far")
        return j

    def result(self) -> ObjData:
        vertices = np.array(self.v, dtype=np.float64).reshape(-1, 3)
        n_rgb = sum(c is not None for c in self.rgb)
        vertex_rgb = None
        if n_rgb == len(self.rgb) and n_rgb:
            vertex_rgb = np.array(self.rgb, dtype=np.float64)
        elif n_rgb:
            log.warning("%s: only %d of %d vertices carry colour; vertex colours ignored",
                        self.path, n_rgb, len(self.rgb))
        return ObjData(
            vertices=vertices,
            vertex_rgb=vertex_rgb,
            uv=np.array(self.vt, dtype=np.float64).reshape(-1, 2),
            counts=np.array(self.counts, dtype=np.int64),
            v_index=np.array(self.vi, dtype=np.int64),
            vt_index=np.array(self.ti, dtype=np.int64),
            material=np.array([m for _, _, m in self.f_state], dtype=np.int64),
            material_names=self.material_names,
            mtllibs=self.mtllibs,
        )


def parse_obj(path: str | os.PathLike) -> ObjData:
    """Parse an OBJ file's geometry. Raises ScanError naming the line of a malformed entry."""
    path = check_nonempty_file(path)
    text = path.read_bytes().decode("utf-8", errors="replace")
    parser = _Parser(path)
    for lineno, line in enumerate(text.splitlines(), start=1):
        try:
            parser.feed(lineno, line)
        except _ObjSyntaxError as exc:
            raise ScanError(f"line {lineno}: {exc} ({line.strip()[:60]!r})", path) from None
        except ValueError:
            raise ScanError(f"line {lineno}: non-numeric value ({line.strip()[:60]!r})", path) from None
    try:
        parser.faces()
    except _LineError as exc:
        raise ScanError(f"line {exc.lineno}: {exc}", path) from None
    data = parser.result()
    if len(data.vertices) == 0:
        raise ScanError("OBJ holds no vertices ('v' lines)", path)
    check_finite_points(data.vertices, path)
    if len(data.uv) and not np.isfinite(data.uv).all():
        raise ScanError("OBJ has non-finite texture coordinates", path)
    return data


def parse_mtl(path: Path) -> dict[str, str | None]:
    """Material name -> the ``map_Kd`` file name as written (None when the material has no texture)."""
    materials: dict[str, str | None] = {}
    name = None
    for line in path.read_bytes().decode("utf-8", errors="replace").splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "newmtl":
            name = line.strip()[len("newmtl"):].strip()
            materials[name] = None
        elif parts[0] == "map_Kd" and name is not None:
            materials[name] = _map_file_name(parts[1:])
    return materials


def _map_file_name(args: list[str]) -> str | None:
    """The file name of a ``map_Kd`` statement, skipping options such as ``-s 1 1 1``."""
    i = 0
    while i < len(args) and args[i] in _MAP_OPTIONS:
        i += 1
        for _ in range(_MAP_OPTIONS[args[i - 1]]):
            if i < len(args) and (is_number(args[i]) or args[i] in ("on", "off")):
                i += 1
    rest = " ".join(args[i:]).strip()
    return rest or None


# ---------------------------------------------------------------------------------------- textures


def load_texture(path: Path, obj_path: Path, named_by: str) -> np.ndarray:
    """Read a colour texture. Returns (H, W, 3) float32 linear RGB, row 0 at the top (v = 1).

    Raises ScanError naming the texture path when it is missing or unreadable.
    """
    if not path.is_file():
        raise ScanError(f"texture file {str(path)!r} (map_Kd in {named_by}) not found", obj_path)
    try:
        with Image.open(path) as image:
            image.load()
            rgb = _image_to_rgb(image)
    except (UnidentifiedImageError, OSError) as exc:
        raise ScanError(f"texture file {str(path)!r} cannot be read: {exc}", obj_path) from None
    return rgb


def _image_to_rgb(image: Image.Image) -> np.ndarray:
    """PIL image -> (H, W, 3) float32 linear RGB (sRGB decoded; 16-bit greyscale kept at full depth)."""
    if image.mode in ("I;16", "I;16B", "I;16L", "I"):
        grey = np.asarray(image, dtype=np.float64) / 65535.0
        encoded = np.repeat(np.clip(grey, 0, 1)[..., None], 3, axis=2)
    else:
        encoded = np.asarray(image.convert("RGB"), dtype=np.float64) / 255.0
    return srgb_to_linear(encoded).astype(np.float32)


def _resolve_texture(name: str, mtl_path: Path) -> Path:
    """A map_Kd name relative to its .mtl; Windows separators and foreign absolute paths fall back
    to the bare file name beside the .mtl."""
    name = name.replace("\\", "/")
    candidate = (mtl_path.parent / name) if not os.path.isabs(name) else Path(name)
    if candidate.is_file():
        return candidate
    beside = mtl_path.parent / Path(name).name
    return beside if beside.is_file() else candidate


def _resolve_mtllib(entry: str, obj_path: Path) -> list[Path]:
    """An ``mtllib`` line's file(s): the whole remainder if it names a file, else one per word."""
    whole = obj_path.parent / entry.replace("\\", "/")
    if whole.is_file():
        return [whole]
    return [obj_path.parent / w.replace("\\", "/") for w in entry.split()]


def _material_textures(data: ObjData, path: Path) -> dict[int, tuple[Path, str]]:
    """Material index -> (texture path, .mtl name), for the materials used that have a map_Kd.

    Raises ScanError when an .mtl file is missing.
    """
    textures_by_name: dict[str, tuple[str, Path]] = {}
    for entry in data.mtllibs:
        for mtl in _resolve_mtllib(entry, path):
            if not mtl.is_file():
                raise ScanError(f"material library {str(mtl)!r} (mtllib) not found", path)
            for name, tex in parse_mtl(mtl).items():
                if tex is not None:
                    textures_by_name[name] = (tex, mtl)
                else:
                    textures_by_name.pop(name, None)
    out = {}
    for index, name in enumerate(data.material_names):
        if name in textures_by_name:
            tex, mtl = textures_by_name[name]
            out[index] = (_resolve_texture(tex, mtl), mtl.name)
    return out


def _choose_texture(data: ObjData, textures: dict[int, tuple[Path, str]], path: Path, notes: list[str]):
    """Pick the texture used by most polygons. Returns (texture path, .mtl name, polygon mask) or None."""
    if not textures:
        return None
    by_path: dict[Path, np.ndarray] = {}
    for index, (tex, _) in textures.items():
        mask = (data.material == index) & _polygon_has_uv(data)
        by_path[tex] = by_path.get(tex, np.zeros(len(data.counts), bool)) | mask
    used = {p: m for p, m in by_path.items() if m.any()}
    if not used:
        return None
    best = max(used, key=lambda p: (int(used[p].sum()), str(p)))
    if len(used) > 1:
        others = sorted(str(p.name) for p in used if p != best)
        msg = (f"faces use {len(used)} textures; only {best.name} is kept, faces textured by "
               f"{', '.join(others)} take vertex colour")
        log.warning("%s: %s", path, msg)
        notes.append(msg)
    mtl_name = next(m for t, m in textures.values() if t == best)
    return best, mtl_name, used[best]


def _polygon_has_uv(data: ObjData) -> np.ndarray:
    """(p,) bool: the polygon's corners carry texture coordinates."""
    starts = np.concatenate([[0], np.cumsum(data.counts)[:-1]]).astype(np.int64)
    return data.vt_index[starts] >= 0 if len(starts) else np.zeros(0, bool)


# ---------------------------------------------------------------------------------------- assembly


def read_obj_scan_and_mesh(path: str | os.PathLike, units: str | None = None) -> tuple[ScanData, TexturedMesh]:
    """Read an OBJ once, as a scan (per-vertex colour) and as a TexturedMesh (per-corner UVs).

    units : the file's units ('mm', 'cm', 'dm', 'm', 'in') or None (raw, 'unknown').
    Both share points / vertices (n, 3) float64 mm (or raw) and triangles (m, 3) int64.
    Raises ScanError for empty or malformed files and missing .mtl / texture files.
    """
    path = Path(path)
    data = parse_obj(path)
    notes: list[str] = []
    units_used = resolve_units(units, None, path, notes)
    triangles, polygon = triangulate_polygons(data.counts, data.v_index)
    uv_triangles, _ = triangulate_polygons(data.counts, data.vt_index)
    chosen = _choose_texture(data, _material_textures(data, path), path, notes)
    texture = None
    colors = _colors_without_texture(data, path)
    if chosen is not None:
        tex_path, mtl_name, textured_polygons = chosen
        texture = load_texture(tex_path, path, mtl_name)
        uv_triangles[~textured_polygons[polygon]] = -1
        colors = _colors_from_texture(data, texture, textured_polygons, colors, path, notes)
    else:
        uv_triangles[:] = -1
    scan = make_scan(path, data.vertices, colors, units_used, notes,
                     faces=triangles if len(triangles) else None)
    libraries = [mtl for entry in data.mtllibs for mtl in _resolve_mtllib(entry, path)]
    scan.source_files = list(dict.fromkeys(libraries + ([chosen[0]] if chosen is not None else [])))
    mesh = TexturedMesh(
        vertices=scan.points,
        faces=triangles.reshape(-1, 3),
        vertex_colors=scan.colors,
        uv=data.uv if texture is not None else None,
        uv_faces=uv_triangles.reshape(-1, 3) if texture is not None else None,
        texture=texture,
        name=path.stem,
    )
    return scan, mesh


def _colors_without_texture(data: ObjData, path: Path) -> np.ndarray | None:
    """(n, 3) float32 linear from ``v x y z r g b`` (0-1, or 0-255 when any value > 1), or None."""
    if data.vertex_rgb is None:
        return None
    return colors_from_encoded(data.vertex_rgb, path)


def _colors_from_texture(data: ObjData, texture: np.ndarray, textured_polygons: np.ndarray,
                         fallback: np.ndarray | None, path: Path, notes: list[str]) -> np.ndarray:
    """(n, 3) float32 linear: the texture (H, W, 3) at each vertex's first UV among the polygons
    with ``textured_polygons`` (p,) bool; other vertices keep ``fallback`` (n, 3) or grey."""
    corner_polygon = np.repeat(np.arange(len(data.counts)), data.counts)
    keep = textured_polygons[corner_polygon]
    vi, ti = data.v_index[keep], data.vt_index[keep]
    vertices, first = np.unique(vi, return_index=True)
    colors = fallback.copy() if fallback is not None else grey_colors(len(data.vertices))
    colors[vertices] = sample_texture(texture, data.uv[ti[first]]).astype(np.float32)
    uncovered = len(data.vertices) - len(vertices)
    if uncovered and fallback is None:
        notes.append(f"{uncovered} vertices are on no textured face; grey albedo there")
    return colors


def read_obj(path: str | os.PathLike, units: str | None = None) -> ScanData:
    """Read an OBJ scan. Colour per vertex from the texture at its first UV (see the module doc),
    else ``v x y z r g b`` colours, else grey with a warning (``has_color`` False, a note).

    Returns ScanData: points (n, 3) float64 mm (or raw), colors (n, 3) float32 linear,
    faces (m, 3) int64 or None (a point-cloud OBJ).
    """
    return read_obj_scan_and_mesh(path, units)[0]


def read_textured_mesh(path: str | os.PathLike, units: str | None = None) -> TexturedMesh:
    """Read a mesh with its colour for exact surface sampling (the virtual range finder's input).

    ``.obj``: texture + per-corner UVs (TexturedMesh.uv (k, 2), uv_faces (m, 3), texture (H, W, 3)
    float32 linear) and per-vertex colours; ``.ply``: per-vertex colours only.
    vertices : (n, 3) float64 mm when ``units`` is known (or declared by the PLY), else raw.
    Raises ScanError for a file without faces.
    """
    path = Path(path)
    if path.suffix.lower() == ".ply":
        scan = read_ply(path, units)
        mesh = TexturedMesh(vertices=scan.points, faces=_require_faces(scan, path),
                            vertex_colors=scan.colors, name=path.stem)
    else:
        scan, mesh = read_obj_scan_and_mesh(path, units)
        _require_faces(scan, path)
    return mesh


def _require_faces(scan: ScanData, path: Path) -> np.ndarray:
    if scan.faces is None or len(scan.faces) == 0:
        raise ScanError("mesh has no faces (a textured mesh is needed)", path)
    return scan.faces


__all__ = ["ObjData", "parse_obj", "parse_mtl", "load_texture", "read_obj", "read_obj_scan_and_mesh",
           "read_textured_mesh"]
