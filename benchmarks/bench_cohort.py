"""Cohort generation + virtual scan of N subjects (default 60): seconds per subject, by step.

Target (issue 2): <= 1 s per subject for generation + virtual scan on the 2-core machine.
Usage: .venv/bin/python benchmarks/bench_cohort.py [--count 60] [--out DIR]
``rows(argv)`` returns the figures (benchmarks/_table.py); without ``--out`` the scans go to a
temporary folder that is removed afterwards.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from _table import Row, print_table

from pipeline.assets.anny import default_data
from pipeline.assets.makehuman import MakeHumanAssets
from pipeline.cohort.config import CohortConfig, RangeFinderConfig
from pipeline.cohort.rangefinder import scan_mesh
from pipeline.cohort.subjects import generate_subject
from pipeline.cohort.writer import GENERATOR, scan_seed, write_virtual_scan
from pipeline.project import Project
from pipeline.stages import scan as scan_stage

TITLE = "bench_cohort: cohort generation + virtual scan, seconds per subject"


def rows(argv: list[str] | None = None) -> list[Row]:
    """The cohort figures for the options in ``argv`` (default: the command line)."""
    options = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    options.add_argument("--count", type=int, default=60)
    options.add_argument("--out", help="scans folder (default: a temporary one, removed afterwards)")
    args = options.parse_args(argv)
    if args.out:
        return _measure(Path(args.out), args.count)
    with tempfile.TemporaryDirectory(prefix="bench-cohort-") as tmp:
        return _measure(Path(tmp), args.count)


def _measure(out: Path, count: int) -> list[Row]:
    half = count // 2
    config = CohortConfig(groups=(("female", count - half), ("male", half)))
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
    scan_stage.run(Project(out / "project", scans=out))
    steps_import = time.perf_counter() - t
    n = config.count

    def per_subject(stage: str, total: float, target: str = "") -> Row:
        return Row("cohort", stage, f"{total / n:.3f} s / subject ({total:.2f} s)", target)

    gen_scan = steps["generate subject"] + steps["virtual scan"]
    everything = setup + sum(steps.values())
    return [
        Row("cohort", "subjects (sensor)", f"{n} ({finder.width}x{finder.height})"),
        Row("cohort", "points per scan, mean", f"{points / n:,.0f}"),
        Row("cohort", "open wheel + parse base mesh", f"{setup:.2f} s"),
        *(per_subject(name, total) for name, total in steps.items()),
        per_subject("generate + virtual scan", gen_scan, "<= 1 s / subject"),
        per_subject("cohort command total", everything),
        per_subject("scan stage import (scan.usdc)", steps_import),
    ]


def main() -> None:
    print_table(rows(), title=TITLE)


if __name__ == "__main__":
    main()
