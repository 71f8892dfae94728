"""PLY scans: a numpy reader (ascii, binary little / big endian) and the project's binary writer.

Why not trimesh's PLY loader: it drops header comments (the project declares ``units`` and
``grid_shape`` there), its binary path assumes every list (face) has the length of the first one
(mixed triangles and quads break), and its errors do not say what is wrong. This reader reads the
whole file into memory and views fixed-size records with ``np.frombuffer`` (a 300k-point binary
scan reads in a few milliseconds); variable-length lists fall back to a record-by-record walk.

Header conventions understood here (the project's writer emits them):

``comment units mm``            coordinates are in mm (also cm, dm, m, in, unknown)
``comment grid_shape ROWS COLS`` with int vertex properties ``row`` and ``col``: a range image
``comment device TEXT``         the scanner, copied to ScanData.device

Vertex normals: ``nx ny nz`` (any float or int type) -> ScanData.normals, unit length.

Vertex colours: ``red green blue`` (also ``r g b`` or ``diffuse_red ...``), uchar (0-255),
ushort (0-65535) or float (0-1; a float file with any value > 1 is read as 0-255), sRGB-encoded.
"""

from __future__ import annotations

import logging
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.atomic import atomic_write_bytes
from pipeline.errors import InputError, ScanError
from pipeline.geometry.mesh import ScanData, linear_to_srgb, triangulate_polygons
from pipeline.io._common import (
    check_nonempty_file,
    check_units,
    colors_from_encoded,
    is_number,
    make_scan,
    resolve_units,
)

log = logging.getLogger(__name__)

#: PLY scalar type names -> numpy type codes (without byte order).
PLY_TYPES: dict[str, str] = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_COLOR_NAMES = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
_FACE_LISTS = ("vertex_indices", "vertex_index")


@dataclass
class PlyProperty:
    """One property of a PLY element: a scalar (``count_code`` None) or a list."""

    name: str
    code: str  # numpy type code of the value(s), e.g. 'f4'
    count_code: str | None = None  # numpy type code of a list's length prefix


@dataclass
class PlyElement:
    """An element declared in the header (``element vertex 300``) with its properties."""

    name: str
    count: int
    properties: list[PlyProperty] = field(default_factory=list)


@dataclass
class PlyHeader:
    """A parsed PLY header. ``byte_order`` is '<', '>' or None for ascii; ``data_offset`` in bytes."""

    byte_order: str | None
    elements: list[PlyElement]
    comments: list[str]
    data_offset: int


# ---------------------------------------------------------------------------------------- header


def parse_header(data: bytes, path: str | os.PathLike) -> PlyHeader:
    """Parse the header at the start of ``data`` (the whole file). Raises ScanError naming the line."""
    if not data.startswith(b"ply"):
        raise ScanError("not a PLY file (the first line is not 'ply')", path)
    end = data.find(b"\nend_header")
    if end < 0:
        raise ScanError("PLY header has no 'end_header' line", path)
    end += 1
    offset = end + len(b"end_header")
    if data[offset:offset + 2] == b"\r\n":
        offset += 2
    elif data[offset:offset + 1] in (b"\n", b"\r"):
        offset += 1
    text = data[:end].decode("ascii", errors="replace")
    byte_order: str | None | bool = False
    elements: list[PlyElement] = []
    comments: list[str] = []
    for lineno, raw in enumerate(text.splitlines()[1:], start=2):
        words = raw.split()
        if not words:
            continue
        key = words[0]
        if key in ("comment", "obj_info"):
            comments.append(raw.strip()[len(key):].strip())
        elif key == "format":
            if len(words) < 2 or words[1] not in _FORMATS:
                raise ScanError(f"unsupported PLY format line {raw.strip()!r} (line {lineno})", path)
            byte_order = _FORMATS[words[1]]
        elif key == "element":
            elements.append(_parse_element(words, lineno, path))
        elif key == "property":
            if not elements:
                raise ScanError(f"PLY property before any element (line {lineno})", path)
            prop = _parse_property(words, lineno, path)
            if any(p.name == prop.name for p in elements[-1].properties):
                raise ScanError(f"PLY property {prop.name!r} declared twice (line {lineno})", path)
            elements[-1].properties.append(prop)
        else:
            raise ScanError(f"unrecognised PLY header line {raw.strip()!r} (line {lineno})", path)
    if byte_order is False:
        raise ScanError("PLY header has no 'format' line", path)
    return PlyHeader(byte_order, elements, comments, offset)  # type: ignore[arg-type]


def _parse_element(words: list[str], lineno: int, path) -> PlyElement:
    """``element NAME COUNT`` -> PlyElement."""
    if len(words) != 3 or not words[2].isdigit():
        raise ScanError(f"bad PLY element line {' '.join(words)!r} (line {lineno})", path)
    return PlyElement(words[1], int(words[2]))


def _parse_property(words: list[str], lineno: int, path) -> PlyProperty:
    """``property TYPE NAME`` or ``property list COUNT_TYPE TYPE NAME`` -> PlyProperty."""
    if len(words) == 3 and words[1] in PLY_TYPES:
        return PlyProperty(words[2], PLY_TYPES[words[1]])
    if len(words) == 5 and words[1] == "list" and words[2] in PLY_TYPES and words[3] in PLY_TYPES:
        if PLY_TYPES[words[2]][0] == "f":
            raise ScanError(f"PLY list length type must be an integer (line {lineno})", path)
        return PlyProperty(words[4], PLY_TYPES[words[3]], PLY_TYPES[words[2]])
    raise ScanError(f"bad PLY property line {' '.join(words)!r} (line {lineno})", path)


# ---------------------------------------------------------------------------------------- body

#: Parsed element data: property name -> (count,) array for scalars, or (lengths (count,), flat values).
ElementData = dict[str, "np.ndarray | tuple[np.ndarray, np.ndarray]"]


def _truncated(element: PlyElement, path, detail: str) -> ScanError:
    return ScanError(f"truncated PLY: header declares {element.count} {element.name} records but {detail}", path)


def _read_binary(data: bytes, header: PlyHeader, path) -> dict[str, ElementData]:
    """Read all elements of a binary body. Raises ScanError when the body is shorter than declared."""
    order = header.byte_order
    pos = header.data_offset
    out: dict[str, ElementData] = {}
    for element in header.elements:
        if any(p.count_code for p in element.properties):
            values, pos = _binary_lists(data, pos, element, order, path)
        else:
            values, pos = _binary_fixed(data, pos, element, order, path)
        out[element.name] = values
    if pos < len(data):
        log.debug("%s: %d bytes after the last PLY element ignored", os.fspath(path), len(data) - pos)
    return out


def _binary_fixed(data: bytes, pos: int, element: PlyElement, order: str, path) -> tuple[ElementData, int]:
    """An element of scalar properties only: one structured view over the bytes."""
    dtype = np.dtype([(p.name, order + p.code) for p in element.properties])
    need = element.count * dtype.itemsize
    have = len(data) - pos
    if need > have:
        raise _truncated(element, path, f"only {have} of their {need} bytes are present "
                                        f"({have // max(dtype.itemsize, 1)} complete records)")
    rec = np.frombuffer(data, dtype=dtype, count=element.count, offset=pos)
    return {p.name: rec[p.name] for p in element.properties}, pos + need


def _binary_lists(data: bytes, pos: int, element: PlyElement, order: str, path) -> tuple[ElementData, int]:
    """An element with list properties: fast path when every list has the first record's lengths."""
    if element.count == 0:
        return _empty_element(element), pos
    lengths = _binary_record_lengths(data, pos, element, order, path, 0)
    fields = []
    for p, n in zip(element.properties, lengths):
        if p.count_code:
            fields.append((f"__len_{p.name}", order + p.count_code))
            fields.append((p.name, order + p.code, (n,)))
        else:
            fields.append((p.name, order + p.code))
    dtype = np.dtype(fields)
    need = element.count * dtype.itemsize
    if need <= len(data) - pos:
        rec = np.frombuffer(data, dtype=dtype, count=element.count, offset=pos)
        if all(np.all(rec[f"__len_{p.name}"] == n) for p, n in zip(element.properties, lengths) if p.count_code):
            result: ElementData = {}
            for p, n in zip(element.properties, lengths):
                if p.count_code:
                    result[p.name] = (np.full(element.count, n, np.int64), rec[p.name].reshape(-1))
                else:
                    result[p.name] = rec[p.name]
            return result, pos + need
    return _binary_walk(data, pos, element, order, path)


def _binary_record_lengths(data: bytes, pos: int, element: PlyElement, order: str, path, index: int) -> list[int]:
    """List lengths of the record starting at ``pos`` (0 for scalar properties)."""
    lengths = []
    for p in element.properties:
        if p.count_code:
            size = np.dtype(p.count_code).itemsize
            if pos + size > len(data):
                raise _truncated(element, path, f"the data ends in record {index}")
            n = int(np.frombuffer(data, order + p.count_code, 1, pos)[0])
            if n < 0:
                raise ScanError(f"negative list length in {element.name} record {index}", path)
            pos += size + n * np.dtype(p.code).itemsize
            lengths.append(n)
        else:
            pos += np.dtype(p.code).itemsize
            lengths.append(0)
    return lengths


def _binary_walk(data: bytes, pos: int, element: PlyElement, order: str, path) -> tuple[ElementData, int]:
    """Record-by-record read of an element whose lists vary in length (e.g. mixed triangles and quads)."""
    scalars: dict[str, list] = {p.name: [] for p in element.properties if not p.count_code}
    lists: dict[str, tuple[list, list]] = {p.name: ([], []) for p in element.properties if p.count_code}
    fmt = {p.name: (struct.Struct(order + _struct_code(p.code)),
                    struct.Struct(order + _struct_code(p.count_code)) if p.count_code else None)
           for p in element.properties}
    size = len(data)
    try:
        for index in range(element.count):
            for p in element.properties:
                value_fmt, count_fmt = fmt[p.name]
                if count_fmt is None:
                    scalars[p.name].append(value_fmt.unpack_from(data, pos)[0])
                    pos += value_fmt.size
                    continue
                n = count_fmt.unpack_from(data, pos)[0]
                pos += count_fmt.size
                end = pos + n * value_fmt.size
                if end > size:
                    raise struct.error("short")
                lists[p.name][0].append(n)
                lists[p.name][1].append(data[pos:end])
                pos = end
    except struct.error:
        raise _truncated(element, path, f"the data ends in record {index}") from None
    result: ElementData = {}
    for p in element.properties:
        if p.count_code:
            counts, chunks = lists[p.name]
            flat = np.frombuffer(b"".join(chunks), dtype=order + p.code)
            result[p.name] = (np.asarray(counts, np.int64), flat)
        else:
            result[p.name] = np.asarray(scalars[p.name], dtype=p.code)
    return result, pos


def _struct_code(code: str) -> str:
    return {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}[code]


def _empty_element(element: PlyElement) -> ElementData:
    return {p.name: (np.zeros(0, np.int64), np.zeros(0, p.code)) if p.count_code else np.zeros(0, p.code)
            for p in element.properties}


def _read_ascii(data: bytes, header: PlyHeader, path) -> dict[str, ElementData]:
    """Read all elements of an ascii body (whitespace-separated numbers, records in header order)."""
    try:
        text = data[header.data_offset:].decode("ascii")
    except UnicodeDecodeError as exc:
        raise ScanError(f"non-ASCII byte in ASCII PLY data at offset {header.data_offset + exc.start}", path) from None
    words = text.split()
    try:
        tokens = np.array(words, dtype=np.float64)
    except ValueError:
        bad = next(w for w in words if not is_number(w))
        raise ScanError(f"non-numeric value {bad[:20]!r} in ASCII PLY data", path) from None
    pos = 0
    out: dict[str, ElementData] = {}
    for element in header.elements:
        out[element.name], pos = _ascii_element(tokens, pos, element, path)
    if pos < len(tokens):
        log.warning("%s: %d values after the last PLY element ignored", os.fspath(path), len(tokens) - pos)
    return out


def _ascii_element(tokens: np.ndarray, pos: int, element: PlyElement, path) -> tuple[ElementData, int]:
    """One element from the token stream: a reshape when all records have the first one's length."""
    props = element.properties
    if element.count == 0:
        return _empty_element(element), pos
    lengths, width = [], 0
    for p in props:
        if p.count_code:
            if pos + width >= len(tokens):
                raise _truncated(element, path, "the data ends in record 0")
            n = _list_length(tokens[pos + width], element, 0, path)
            lengths.append(n)
            width += 1 + n
        else:
            lengths.append(0)
            width += 1
    need = element.count * width
    has_lists = any(p.count_code for p in props)
    if pos + need > len(tokens):
        if not has_lists:
            have = len(tokens) - pos
            raise _truncated(element, path, f"only {have // width} complete records are present")
        return _ascii_walk(tokens, pos, element, path)
    table = tokens[pos:pos + need].reshape(element.count, width)
    cols, col, uniform = {}, 0, True
    for p, n in zip(props, lengths):
        if p.count_code:
            uniform &= bool(np.all(table[:, col] == n))
            cols[p.name] = (np.full(element.count, n, np.int64), table[:, col + 1:col + 1 + n].reshape(-1))
            col += 1 + n
        else:
            cols[p.name] = table[:, col]
            col += 1
    if uniform:
        return {p.name: _cast(cols[p.name], p.code) for p in props}, pos + need
    return _ascii_walk(tokens, pos, element, path)


def _list_length(value: float, element: PlyElement, index: int, path) -> int:
    """A list length token, checked to be a non-negative integer."""
    if not (np.isfinite(value) and value >= 0 and value == int(value)):
        raise ScanError(f"bad list length {value:g} in {element.name} record {index}", path)
    return int(value)


def _cast(value, code: str):
    """Cast float64 tokens to the declared type: an array, or (lengths, flat values) for lists."""
    if isinstance(value, tuple):
        return value[0], value[1].astype(code)
    return value.astype(code)


def _ascii_walk(tokens: np.ndarray, pos: int, element: PlyElement, path) -> tuple[ElementData, int]:
    """Record-by-record read of an ascii element whose lists vary in length."""
    scalars = {p.name: [] for p in element.properties if not p.count_code}
    lists = {p.name: ([], []) for p in element.properties if p.count_code}
    size = len(tokens)
    for index in range(element.count):
        for p in element.properties:
            if pos >= size:
                raise _truncated(element, path, f"the data ends in record {index}")
            if not p.count_code:
                scalars[p.name].append(tokens[pos])
                pos += 1
                continue
            n = _list_length(tokens[pos], element, index, path)
            if pos + 1 + n > size:
                raise _truncated(element, path, f"the data ends in record {index}")
            lists[p.name][0].append(n)
            lists[p.name][1].append(tokens[pos + 1:pos + 1 + n])
            pos += 1 + n
    result: ElementData = {}
    for p in element.properties:
        if p.count_code:
            counts, chunks = lists[p.name]
            flat = np.concatenate(chunks) if chunks else np.zeros(0)
            result[p.name] = (np.asarray(counts, np.int64), flat.astype(p.code))
        else:
            result[p.name] = np.asarray(scalars[p.name]).astype(p.code)
    return result, pos


# ---------------------------------------------------------------------------------------- scan


def read_ply_elements(path: str | os.PathLike) -> tuple[PlyHeader, dict[str, ElementData]]:
    """Low-level read: the header and every element's properties as numpy arrays (file dtypes)."""
    path = check_nonempty_file(path)
    data = path.read_bytes()
    header = parse_header(data, path)
    if header.byte_order is None:
        return header, _read_ascii(data, header, path)
    return header, _read_binary(data, header, path)


def read_ply(path: str | os.PathLike, units: str | None = None) -> ScanData:
    """Read a PLY point cloud or mesh scan.

    units : the file's units when the header does not declare them (``comment units mm``);
    None and no declaration -> points kept raw, ``units='unknown'``. Polygons are fan-triangulated.
    Returns ScanData: points (n, 3) float64 mm (or raw), colors (n, 3) float32 linear, faces (m, 3)
    int64 or None, grid_index (n, 2) int32 (row, col) and grid_shape when ``row``/``col`` are present,
    normals (n, 3) float64 unit when ``nx ny nz`` are present (zero-length rows NaN: unknown).
    Raises ScanError for empty, malformed, truncated or non-finite files.
    """
    header, elements = read_ply_elements(path)
    notes: list[str] = []
    meta = _header_meta(header.comments, path)
    units_used = resolve_units(units, meta.get("units"), path, notes)
    vertex = elements.get("vertex")
    if vertex is None:
        raise ScanError("PLY has no 'vertex' element", path)
    missing = [c for c in "xyz" if c not in vertex]
    if missing:
        raise ScanError(f"PLY vertex element has no {'/'.join(missing)} property", path)
    points = np.stack([np.asarray(vertex[c], dtype=np.float64) for c in "xyz"], axis=1)
    colors = _vertex_colors(header, vertex, path)
    faces = _faces(elements.get("face"), len(points), path)
    grid_index, grid_shape = _grid(vertex, meta.get("grid_shape"), len(points), path, notes)
    scan = make_scan(path, points, colors, units_used, notes, faces=faces,
                     grid_index=grid_index, grid_shape=grid_shape, device=meta.get("device", ""))
    scan.normals = _normals(vertex, path, notes)
    return scan


def _header_meta(comments: list[str], path) -> dict:
    """``units``, ``grid_shape`` and ``device`` from header comments."""
    meta: dict = {}
    for comment in comments:
        words = comment.split()
        if not words:
            continue
        key = words[0].lower()
        if key == "units" and len(words) == 2:
            meta["units"] = check_units(words[1], path, what="units in PLY header", error=ScanError)
        elif key == "grid_shape":
            if len(words) != 3 or not (words[1].isdigit() and words[2].isdigit()):
                raise ScanError(f"bad header comment {comment!r} (expected 'grid_shape ROWS COLS')", path)
            meta["grid_shape"] = (int(words[1]), int(words[2]))
        elif key == "device":
            meta["device"] = comment[len(words[0]):].strip()
    return meta


def _vertex_colors(header: PlyHeader, vertex: ElementData, path) -> np.ndarray | None:
    """(n, 3) float32 linear colours from the vertex colour properties, or None."""
    for names in _COLOR_NAMES:
        if all(n in vertex for n in names):
            element = next(e for e in header.elements if e.name == "vertex")
            code = next(p.code for p in element.properties if p.name == names[0])
            scale = {"u1": 255.0, "i1": 255.0, "u2": 65535.0, "i2": 65535.0}.get(code)
            rgb = np.stack([np.asarray(vertex[n], dtype=np.float64) for n in names], axis=1)
            return colors_from_encoded(rgb, path, scale=scale)
    return None


def _faces(face: ElementData | None, n_points: int, path) -> np.ndarray | None:
    """(m, 3) int64 triangles from the face element's vertex index lists (polygons fan-split), or None."""
    if face is None:
        return None
    key = next((k for k in _FACE_LISTS if k in face), None)
    if key is None or not isinstance(face[key], tuple):
        raise ScanError("PLY face element has no 'vertex_indices' list", path)
    counts, flat = face[key]
    if len(counts) == 0:
        return None
    flat = flat.astype(np.int64)
    bad = (flat < 0) | (flat >= n_points)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        polygon = int(np.searchsorted(np.cumsum(counts), first, side="right"))
        raise ScanError(f"face {polygon} refers to vertex {int(flat[first])} but the scan has "
                        f"{n_points} vertices", path)
    triangles, _ = triangulate_polygons(counts, flat)
    return triangles if len(triangles) else None


def _normals(vertex: ElementData, path, notes: list[str]) -> np.ndarray | None:
    """(n, 3) float64 unit normals from ``nx ny nz`` vertex properties (file frame; unit
    conversion leaves directions alone), or None. Zero-length normals (some writers' "unknown")
    become NaN rows; non-finite ones are an error naming the first vertex."""
    if not all(c in vertex for c in ("nx", "ny", "nz")):
        return None
    n = np.stack([np.asarray(vertex[c], dtype=np.float64) for c in ("nx", "ny", "nz")], axis=1)
    bad = ~np.isfinite(n).all(axis=1)
    if bad.any():
        raise ScanError(f"vertex {int(np.flatnonzero(bad)[0])} has a non-finite normal "
                        f"({int(bad.sum())} vertices in all)", path)
    length = np.linalg.norm(n, axis=1)
    zero = length < 1e-12
    if zero.any():
        notes.append(f"{int(zero.sum())} of {len(n)} vertex normals are zero-length (treated as unknown)")
    return np.where(zero[:, None], np.nan, n / np.where(zero, 1.0, length)[:, None])


def _grid(vertex: ElementData, shape: tuple[int, int] | None, n: int, path, notes: list[str]):
    """grid_index (n, 2) int32 (row, col) and grid_shape from ``row``/``col`` properties, or (None, None)."""
    if "row" not in vertex or "col" not in vertex:
        if shape is not None:
            log.warning("%s: header declares grid_shape but vertices have no row/col; ignored", os.fspath(path))
        return None, None
    index = np.stack([np.asarray(vertex["row"]), np.asarray(vertex["col"])], axis=1).astype(np.int64)
    if (index < 0).any():
        raise ScanError("negative row/col grid index", path)
    if shape is None:
        shape = (int(index[:, 0].max()) + 1, int(index[:, 1].max()) + 1)
        notes.append(f"grid_shape not declared; inferred {shape[0]} x {shape[1]} from row/col")
    elif (index[:, 0] >= shape[0]).any() or (index[:, 1] >= shape[1]).any():
        raise ScanError(f"row/col grid index outside the declared grid_shape {shape[0]} x {shape[1]}", path)
    return index.astype(np.int32), shape


# ---------------------------------------------------------------------------------------- writer


def write_ply(
    path: str | os.PathLike,
    points: np.ndarray,
    colors_linear: np.ndarray | None = None,
    faces: np.ndarray | None = None,
    grid_index: np.ndarray | None = None,
    grid_shape: tuple[int, int] | None = None,
    comments: tuple[str, ...] | list[str] = (),
    units: str = "mm",
) -> Path:
    """Write a binary little-endian PLY atomically; the same arguments give the same bytes.

    points : (n, 3) float, mm (written as float32; ``units`` names other units, or 'unknown')
    colors_linear : (n, 3) float linear RGB in [0, 1] -> uchar sRGB (encoded, rounded), or None
    faces : (m, 3) int triangles, or None
    grid_index : (n, 2) int (row, col) -> int ``row``/``col`` properties, with
    grid_shape : (rows, cols) -> ``comment grid_shape`` (inferred from grid_index when None)
    comments : extra single-line header comments (not 'units' or 'grid_shape', written by this function)
    """
    points = _check_array(points, 3, "points", np.float64)
    n = len(points)
    if not np.isfinite(points).all():
        raise InputError("points have non-finite coordinates", path)
    unit_name = check_units(units, path) or "unknown"
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    props = ["property float x", "property float y", "property float z"]
    columns: dict[str, np.ndarray] = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}
    if colors_linear is not None:
        rgb = _encode_colors(colors_linear, n, path)
        for i, c in enumerate(("red", "green", "blue")):
            fields.append((c, "u1"))
            props.append(f"property uchar {c}")
            columns[c] = rgb[:, i]
    header_comments = [f"units {unit_name}"]
    if grid_index is not None:
        grid = _check_array(grid_index, 2, "grid_index", np.int64, n)
        if grid_shape is None:
            grid_shape = (int(grid[:, 0].max()) + 1, int(grid[:, 1].max()) + 1) if n else (0, 0)
        header_comments.append(f"grid_shape {int(grid_shape[0])} {int(grid_shape[1])}")
        fields += [("row", "<i4"), ("col", "<i4")]
        props += ["property int row", "property int col"]
        columns["row"], columns["col"] = grid[:, 0], grid[:, 1]
    header_comments += _check_comments(comments, path)
    vertex = np.empty(n, dtype=np.dtype(fields))
    for name, values in columns.items():
        vertex[name] = values
    lines = ["ply", "format binary_little_endian 1.0"]
    lines += [f"comment {c}" for c in header_comments]
    lines += [f"element vertex {n}", *props]
    body = [vertex.tobytes()]
    if faces is not None:
        tri = _check_faces(faces, n, path)
        face = np.empty(len(tri), dtype=np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
        face["n"] = 3
        face["v"] = tri
        lines += [f"element face {len(tri)}", "property list uchar int vertex_indices"]
        body.append(face.tobytes())
    lines.append("end_header")
    data = ("\n".join(lines) + "\n").encode("ascii") + b"".join(body)
    return atomic_write_bytes(path, data)


def _check_array(a, width: int, name: str, dtype, n: int | None = None) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2 or a.shape[1] != width or (n is not None and len(a) != n):
        want = f"({n if n is not None else 'n'}, {width})"
        raise InputError(f"{name} must have shape {want}, got {a.shape}")
    return a.astype(dtype)


def _encode_colors(colors: np.ndarray, n: int, path) -> np.ndarray:
    """(n, 3) linear float -> (n, 3) uint8 sRGB."""
    c = _check_array(colors, 3, "colors_linear", np.float64, n)
    if not np.isfinite(c).all():
        raise InputError("colors_linear has non-finite values", path)
    return np.rint(linear_to_srgb(c) * 255.0).astype(np.uint8)


def _check_faces(faces: np.ndarray, n: int, path) -> np.ndarray:
    tri = _check_array(faces, 3, "faces", np.int64)
    if len(tri) and (tri.min() < 0 or tri.max() >= n):
        raise InputError(f"faces refer to vertices outside 0..{n - 1}", path)
    return tri.astype(np.int32)


def _check_comments(comments, path) -> list[str]:
    out = []
    for c in comments:
        c = str(c)
        if "\n" in c or "\r" in c or not c.isascii():
            raise InputError(f"PLY comment {c[:40]!r} must be a single line of ASCII", path)
        if c.split()[:1] and c.split()[0].lower() in ("units", "grid_shape"):
            raise InputError(f"PLY comment {c!r} is reserved (use the units / grid_shape arguments)", path)
        out.append(c)
    return out
