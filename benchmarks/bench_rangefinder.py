"""Time the virtual range finder; prints a table (not a test).

    python benchmarks/bench_rangefinder.py [--repeat 5]

``rows(argv)`` returns the figures (benchmarks/_table.py): per mesh, the triangles, rays and kept
points, the median seconds of a scan (fresh and with a reused ray caster) and of ``save_truth``,
and the truth file's size.

Meshes: a bumpy 20k-triangle ellipsoid head stand-in (built in code) and, where ../shared/data is
present, the ICT-FaceKit neutral head (cm -> mm, all parts, ~53k triangles after triangulation)
and its face + head/neck parts only.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from _table import Row, print_table

from pipeline.cohort.config import RangeFinderConfig
from pipeline.cohort.rangefinder import save_truth, scan_mesh
from pipeline.geometry.mesh import TexturedMesh, triangulate_polygons
from pipeline.geometry.raycast import RayCaster

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
TITLE = "bench_rangefinder: virtual range finder, median times"


def bumpy_head() -> TexturedMesh:
    s = trimesh.creation.icosphere(subdivisions=5)  # 20,480 triangles
    v = np.asarray(s.vertices)
    bump = 1.0 + 0.03 * np.sin(7 * v[:, 0]) * np.cos(5 * v[:, 1])
    v = v * bump[:, None] * np.array([78.0, 110.0, 95.0])
    colors = np.clip(0.35 + 0.2 * v[:, 1:2] / 110.0, 0, 1).repeat(3, axis=1).astype(np.float32)
    return TexturedMesh(v, np.asarray(s.faces, dtype=np.int64), colors, name="bumpy-ellipsoid")


def ict_heads() -> list[TexturedMesh]:
    path = SHARED / "ict-facekit-light" / "ict_facekit_light.npz"
    if not path.exists():
        return []
    d = np.load(path)
    v = d["neutral"].astype(np.float64) * 10.0
    tri, _ = triangulate_polygons(d["face_vertex_counts"], d["face_vertex_indices"])
    grey = np.full((len(v), 3), 0.4, np.float32)
    full = TexturedMesh(v, tri, grey, name="ict-all-parts")
    names = [str(n) for n in d["part_names"]]
    ranges = d["part_vertex_ranges"]
    hi = max(ranges[names.index("face")][1], ranges[names.index("head_and_neck")][1])
    keep = np.all(tri <= hi, axis=1)
    return [full, TexturedMesh(v, tri[keep], grey, name="ict-face+head")]


def time_it(fn, repeat):
    fn()  # warm-up
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def rows(argv: list[str] | None = None) -> list[Row]:
    """The range-finder figures for the options in ``argv`` (default: the command line)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    cfg = RangeFinderConfig(holes=3)
    out_rows = [Row("rangefinder", "sensor (RangeFinderConfig)", f"{cfg.width}x{cfg.height}"),
                Row("rangefinder", "field of view / pose", f"{cfg.field_of_view_deg} / +-{cfg.pose_deg} deg"),
                Row("rangefinder", "landmarks", "30"),
                Row("rangefinder", "repeats (times are medians)", f"{args.repeat}")]
    for mesh in [bumpy_head(), *ict_heads()]:
        lm = {f"v{i}": mesh.vertices[mesh.faces[i * 97, 0]] for i in range(30)}
        scan = scan_mesh(mesh, lm, cfg, seed=0)
        t_scan = time_it(lambda: scan_mesh(mesh, lm, cfg, seed=1), args.repeat)
        caster = RayCaster(mesh.vertices, mesh.faces)
        t_reuse = time_it(lambda: scan_mesh(mesh, lm, cfg, seed=1, caster=caster), args.repeat)
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "s.truth.npz"
            t_save = time_it(lambda: save_truth(out, scan), args.repeat)
            size = out.stat().st_size / 1e6
        stage = f"rangefinder: {mesh.name}"
        out_rows += [
            Row(stage, "triangles / rays / kept points",
                f"{len(mesh.faces):,} / {scan.drop_counts['rays']:,} / {len(scan.points):,}"),
            Row(stage, "scan", f"{t_scan * 1e3:.0f} ms"),
            Row(stage, "scan, reused caster", f"{t_reuse * 1e3:.0f} ms"),
            Row(stage, "save_truth", f"{t_save * 1e3:.0f} ms"),
            Row(stage, "truth file", f"{size:.1f} MB"),
        ]
    return out_rows


def main() -> None:
    print_table(rows(), title=TITLE)


if __name__ == "__main__":
    main()
