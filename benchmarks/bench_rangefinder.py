"""Time the virtual range finder; prints a table (not a test).

    python benchmarks/bench_rangefinder.py [--repeat 5]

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

from pipeline.geometry.mesh import TexturedMesh, triangulate_polygons
from pipeline.geometry.raycast import RayCaster
from pipeline.geometry.rangefinder import RangeFinderConfig, save_truth, scan_mesh

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    cfg = RangeFinderConfig(holes=3)
    rows = []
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
        rows.append(
            (mesh.name, len(mesh.faces), scan.drop_counts["rays"], len(scan.points),
             t_scan * 1e3, t_reuse * 1e3, t_save * 1e3, size)
        )
    head = ("mesh", "triangles", "rays", "kept", "scan ms", "scan, reused caster ms", "save_truth ms", "truth MB")
    print(f"RangeFinderConfig {cfg.width}x{cfg.height}, fov {cfg.field_of_view_deg} deg, "
          f"pose +-{cfg.pose_deg} deg, 30 landmarks, median of {args.repeat}")
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    for r in rows:
        print(f"{r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]:.0f} | {r[5]:.0f} | {r[6]:.0f} | {r[7]:.1f}")


if __name__ == "__main__":
    main()
