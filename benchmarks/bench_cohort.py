"""Cohort generation + virtual scan of N subjects (default 60): seconds per subject, by step.

Target (issue 2): <= 1 s per subject for generation + virtual scan on the 2-core machine.
Usage: .venv/bin/python benchmarks/bench_cohort.py [--count 60] [--out DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from pipeline.assets.anny import default_data
from pipeline.assets.default_cohort import GENERATOR, scan_seed, write_virtual_scan
from pipeline.assets.makehuman import MakeHumanAssets
from pipeline.geometry.rangefinder import RangeFinderConfig, scan_mesh
from pipeline.model.cohort import CohortConfig, generate_subject
from pipeline.stages import scan as scan_stage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=60)
    parser.add_argument("--out", help="scans folder (default: a temporary one)")
    args = parser.parse_args()
    out = Path(args.out or tempfile.mkdtemp(prefix="bench-cohort-"))
    half = args.count // 2
    config = CohortConfig(groups=(("female", args.count - half), ("male", half)))
    finder = RangeFinderConfig()
    t0 = time.perf_counter()
    assets = MakeHumanAssets(default_data())
    _ = assets.base
    setup = time.perf_counter() - t0
    steps = {"generate subject": 0.0, "virtual scan": 0.0, "write files": 0.0}
    points = 0
    for i in range(config.count):
        t = time.perf_counter()
        subject = generate_subject(assets, config, i)
        steps["generate subject"] += time.perf_counter() - t
        t = time.perf_counter()
        scan = scan_mesh(subject.mesh, subject.landmarks, finder, scan_seed(config.seed, i))
        steps["virtual scan"] += time.perf_counter() - t
        t = time.perf_counter()
        write_virtual_scan(out, subject.subject_id, scan, subject.mesh, comments=(f"generator {GENERATOR}",))
        steps["write files"] += time.perf_counter() - t
        points += len(scan.points)
    t = time.perf_counter()
    scan_stage.run_folder(out, out / "project")
    steps_import = time.perf_counter() - t
    n = config.count
    print(f"cohort benchmark: {n} subjects, {finder.width}x{finder.height} sensor, "
          f"{points / n:,.0f} points per scan on average")
    print(f"{'step':<34}{'total s':>10}{'s / subject':>14}")
    print(f"{'open wheel + parse base mesh':<34}{setup:>10.2f}{'':>14}")
    for name, total in steps.items():
        print(f"{name:<34}{total:>10.2f}{total / n:>14.3f}")
    gen_scan = steps["generate subject"] + steps["virtual scan"]
    print(f"{'generate + virtual scan':<34}{gen_scan:>10.2f}{gen_scan / n:>14.3f}   (target <= 1 s / subject)")
    everything = setup + sum(steps.values())
    print(f"{'cohort command total':<34}{everything:>10.2f}{everything / n:>14.3f}")
    print(f"{'scan stage import (scan.usdc)':<34}{steps_import:>10.2f}{steps_import / n:>14.3f}")


if __name__ == "__main__":
    main()
