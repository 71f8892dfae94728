"""The MakeHuman hm08 base mesh and its morph targets, read from the default data wheel.

Units in the files are MakeHuman decimetres; everything returned here is converted to mm.
Frame: Y up, the body faces +Z, x toward the subject's *left* (MakeHuman's convention), which
matches the project convention (x runs from the right eye corner to the left one).
"""

from __future__ import annotations

import gzip
import io
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from pipeline.assets.anny import AnnyData
from pipeline.errors import AssetError

DM_TO_MM = 100.0
BASE_OBJ = "mpfb2/3dobjs/base.obj"
TARGETS = "mpfb2/targets/"
TEXTURES = "mpfb2/textures/"


@dataclass(frozen=True)
class BaseMesh:
    """The hm08 base mesh.

    vertices : (19158, 3) float64, mm
    uv : (k, 2) float64
    quads : (q, 4) int64 vertex indices; quad_uv : (q, 4) int64 uv indices
    quad_group : (q,) int64 index into ``groups`` (``body``, ``helper-l-eye``, ...)
    """

    vertices: np.ndarray
    uv: np.ndarray
    quads: np.ndarray
    quad_uv: np.ndarray
    quad_group: np.ndarray
    groups: tuple[str, ...]

    def group_quads(self, name: str) -> np.ndarray:
        """Indices of the quads in group ``name``."""
        return np.flatnonzero(self.quad_group == self.groups.index(name))


def parse_obj_quads(text: str) -> BaseMesh:
    """Parse the all-quad hm08 OBJ text (``v``, ``vt``, ``g``, ``f v/vt ...``)."""
    verts, uvs, quads, quad_uv, quad_group, groups = [], [], [], [], [], []
    group = 0
    for line in text.splitlines():
        if line.startswith("v "):
            verts.append(line[2:])
        elif line.startswith("vt "):
            uvs.append(line[3:])
        elif line.startswith("g "):
            name = line[2:].strip()
            if name not in groups:
                groups.append(name)
            group = groups.index(name)
        elif line.startswith("f "):
            corners = [c.split("/") for c in line.split()[1:]]
            if len(corners) != 4:
                raise AssetError(f"base mesh face with {len(corners)} corners (expected quads)", BASE_OBJ)
            quads.append([int(c[0]) - 1 for c in corners])
            quad_uv.append([int(c[1]) - 1 for c in corners])
            quad_group.append(group)
    vertices = np.loadtxt(io.StringIO("\n".join(verts)), dtype=np.float64) * DM_TO_MM
    uv = np.loadtxt(io.StringIO("\n".join(uvs)), dtype=np.float64)
    return BaseMesh(vertices, uv, np.array(quads, np.int64), np.array(quad_uv, np.int64),
                    np.array(quad_group, np.int64), tuple(groups))


def parse_target(raw: bytes, n_vertices: int, name: str = "target") -> tuple[np.ndarray, np.ndarray]:
    """Parse a MakeHuman ``.target`` (optionally gzipped): lines ``index dx dy dz`` in dm.

    Returns (indices (k,) int64, deltas (k, 3) float64 mm).
    """
    if raw[:2] == b"\x1f\x8b":
        raw = gzip.decompress(raw)
    lines = [ln for ln in raw.decode("ascii").splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    table = np.loadtxt(io.StringIO("\n".join(lines)), dtype=np.float64, ndmin=2)
    if table.shape[1] != 4:
        raise AssetError(f"target {name} has {table.shape[1]} columns (expected 4)", name)
    index = table[:, 0].astype(np.int64)
    if index.min() < 0 or index.max() >= n_vertices:
        raise AssetError(f"target {name} refers to vertex {index.max()} of a {n_vertices}-vertex mesh", name)
    return index, table[:, 1:] * DM_TO_MM


class MakeHumanAssets:
    """Lazy, cached access to the hm08 base mesh, its targets and skin masks in the wheel."""

    def __init__(self, data: AnnyData):
        self.data = data
        self._targets: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def base(self) -> BaseMesh:
        return _base_mesh(self.data)

    def target_names(self, folder: str) -> list[str]:
        """Target names (``nose/nose-hump-incr``) under ``mpfb2/targets/<folder>``."""
        names = self.data.list(TARGETS + folder + "/")
        return [n[len(TARGETS):].removesuffix(".gz").removesuffix(".target") for n in names
                if n.endswith((".target", ".target.gz"))]

    def target(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Sparse target ``name`` (e.g. ``macrodetails/asian-female-young``) as (indices, deltas mm)."""
        if name not in self._targets:
            try:
                raw = self.data.read(f"{TARGETS}{name}.target.gz")
            except AssetError:
                raw = self.data.read(f"{TARGETS}{name}.target")
            self._targets[name] = parse_target(raw, len(self.base.vertices), name)
        return self._targets[name]

    def mask(self, name: str, size: int) -> np.ndarray:
        """A skin region mask (``lips``, ``eyelids``, ``ears``, ...) as (size, size) float32 in [0, 1]."""
        from PIL import Image

        image = Image.open(io.BytesIO(self.data.read(f"{TEXTURES}mpfb_{name}.jpg"))).convert("L")
        image = image.resize((size, size), Image.Resampling.BILINEAR)
        return np.asarray(image, dtype=np.float32) / 255.0


@lru_cache(maxsize=2)
def _base_mesh(data: AnnyData) -> BaseMesh:
    return parse_obj_quads(data.read(BASE_OBJ).decode("utf-8"))
