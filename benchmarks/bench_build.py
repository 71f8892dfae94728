"""60 cohort scans -> model: total and per-stage seconds of `facestim build` (issue 3 targets:
<= 60 s in total, resample <= 0.5 s per scan, PCA <= 1 s), plus the model's compactness.

The cohort itself is generated first and not timed (see bench_cohort.py).
Usage: .venv/bin/python benchmarks/bench_build.py [--count 60] [--keep DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from pipeline.assets.default_cohort import write_cohort
from pipeline.build import build_project
from pipeline.cli import COHORT_POSE_DEG
from pipeline.geometry.rangefinder import RangeFinderConfig
from pipeline.model.cohort import CohortConfig
from pipeline.model.pca import fit_pca
from pipeline.stages.pca import find_faces, load_faces


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=60)
    parser.add_argument("--keep", help="project directory to keep (default: temporary)")
    args = parser.parse_args()
    root = Path(args.keep or tempfile.mkdtemp(prefix="bench-build-"))
    half = args.count // 2
    write_cohort(root / "scans", CohortConfig(groups=(("female", args.count - half), ("male", half))),
                 RangeFinderConfig(pose_deg=COHORT_POSE_DEG))
    start = time.perf_counter()
    report = build_project(root / "scans", root / "project")
    total = time.perf_counter() - start
    n = len(report.subjects)
    print(f"facestim build: {n} cohort scans -> model.usdc ({report.model['shape_components']} shape / "
          f"{report.model['texture_components']} texture components)")
    print(f"{'stage':<12}{'seconds':>10}{'s / scan':>10}   target")
    targets = {"resample": "<= 0.5 s / scan", "pca": "<= 1 s (PCA incl. reading + writing model.usdc)"}
    for stage, seconds in report.seconds.items():
        per = "" if stage == "pca" else f"{seconds / n:.3f}"
        print(f"{stage:<12}{seconds:>10.2f}{per:>10}   {targets.get(stage, '')}")
    print(f"{'total':<12}{total:>10.2f}{'':>10}   <= 60 s")
    # the PCA maths alone, on the faces just written
    points, colors, *_ = load_faces(find_faces(root / "project"))
    for name, data in (("shape", points), ("texture", colors)):
        t = time.perf_counter()
        fit_pca(data.reshape(len(data), -1))
        print(f"PCA maths alone ({name}): {time.perf_counter() - t:.3f} s")
    filled = [v["filled_percent"] for v in report.subjects.values()]
    print(f"filled points per face: mean {sum(filled) / n:.2f} %, max {max(filled):.2f} %")


if __name__ == "__main__":
    main()
