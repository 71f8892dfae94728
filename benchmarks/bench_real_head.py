"""The real head scan (Lee Perry-Smith, CC BY 3.0, unknown units) in a cohort model: it goes through
`facestim build` with the cohort (``--scale paper``: its true size is unknown) and is projected
into a model of the cohort alone (held out); prints the reconstruction error and writes a figure.

Usage: .venv/bin/python benchmarks/bench_real_head.py [--count 20] [--figure docs/real_head.png]

The figure shows, left to right: the resampled scan and its reconstruction from the cohort-only
model (all components), rendered by the software rasteriser. Needs ../shared/data.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from _table import ROOT, Row, print_table

from pipeline.build import build
from pipeline.cohort.config import COHORT_POSE_DEG, CohortConfig, RangeFinderConfig
from pipeline.cohort.writer import write_cohort
from pipeline.project import RESAMPLE_LAYER, Project
from pipeline.stages import face, pca

TITLE = __doc__.splitlines()[0]
SHARED = ROOT.parent / "shared" / "data" / "lee-perry-smith"
LPS = "LeePerrySmith"


def rows(argv: list[str] | None = None) -> list[Row]:
    parser = argparse.ArgumentParser(description=TITLE)
    parser.add_argument("--count", type=int, default=20, help="cohort size (default 20)")
    parser.add_argument("--figure", help="write the figure here (PNG)")
    args = parser.parse_args(argv)
    if not SHARED.is_dir():
        return [Row("real head", "Lee Perry-Smith", "skipped: ../shared/data is absent")]
    with tempfile.TemporaryDirectory(prefix="bench-real-head-") as tmp:
        root = Path(tmp)
        half = args.count // 2
        write_cohort(root / "scans", CohortConfig(groups=(("female", args.count - half), ("male", half))),
                     RangeFinderConfig(pose_deg=COHORT_POSE_DEG))
        for name in (f"{LPS}.obj", f"{LPS}.mtl", "Map-COL.jpg"):
            os.symlink(SHARED / name, root / "scans" / name)
        shutil.copy(ROOT / "tests" / "data" / "lee_perry_smith.pp", root / "scans" / f"{LPS}.pp")
        project = Project(root / "p", root / "scans")
        start = time.perf_counter()
        reports = {r.stage: r for r in build(project, {"pca": pca.Config(scale="paper")})}
        seconds = time.perf_counter() - start
        filled = reports["resample"].details[LPS]["filled_percent"]
        cohort = [s for s in project.subject_ids(RESAMPLE_LAYER) if s != LPS]
        out = [Row("real head", f"build: {args.count} cohort scans + the real head (--scale paper)",
                   f"{seconds:.1f} s"),
               Row("real head", "filled points of the real head", f"{filled:.2f} %", "< 5 %")]
        for label, config in (("98 % of the variance", pca.Config(scale="paper")),
                              ("all components", pca.Config(scale="paper", components=len(cohort) - 1))):
            pca.run(project, config, cohort, force=True)  # the cohort alone: the real head is held out
            result = face.project_scan(project, "real-head", project.resample_layer(LPS))
            out.append(Row("real head", f"held-out reconstruction ({label}), shape / texture RMS",
                           f"{result.shape_rms_mm:.2f} mm / {result.texture_rms:.4f} linear RGB"))
        if args.figure:
            _figure(project, Path(args.figure))
            out.append(Row("real head", "figure", args.figure))
        return out


def _figure(project: Project, path: Path) -> None:
    """The resampled real head beside its reconstruction (the face written by project_scan)."""
    from PIL import Image

    from pipeline.atomic import atomic_write
    from pipeline.render.raster import fit_view, render_srgb
    from pipeline.usd.resample_layer import read_face_layer

    scan = read_face_layer(project.resample_layer(LPS))
    again = read_face_layer(project.face_layer("real-head"))
    view = fit_view(np.vstack([scan.points, again.points]), 320, 400)
    panels = [render_srgb(f.points, f.layout.faces, f.colors, view) for f in (scan, again)]
    image = Image.fromarray(np.hstack(panels))
    atomic_write(path, lambda tmp: image.save(tmp, format="PNG", optimize=True))


def main() -> None:
    print_table(rows(), title=TITLE)


if __name__ == "__main__":
    main()
