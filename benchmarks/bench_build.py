"""60 cohort scans -> model: `facestim build` per stage, the rerun on unchanged scans, peak memory.

Targets: the whole build <= 90 s with the dense refinement (issue 7; <= 60 s before it, issue 3),
resample <= 0.5 s per scan, PCA <= 1 s (issue 3); a second build over unchanged scans <= 5 % of
the first and changing no byte (issue 6). The same scans are then built with ``--no-refine`` in a
fresh project, so the refinement's cost is measured side by side. Each build runs in
a fresh Python process (as the CLI does: interpreter start, imports, the stages), so the wall
times and the peak resident memory (the child's ru_maxrss) are those a user sees. The cohort is
generated first and not timed (see bench_cohort.py).

Usage: .venv/bin/python benchmarks/bench_build.py [--count 60] [--keep DIR] [--compare-with CHECKOUT]

``--compare-with /work/main`` builds the same scans with that checkout's code right after the first
build (so both ran under the same load) and compares the two projects' resample.usdc.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _table import Row, print_table

from pipeline.cohort.config import COHORT_POSE_DEG, CohortConfig, RangeFinderConfig
from pipeline.cohort.writer import write_cohort

#: The build in a child process; prints each stage's report as JSON.
_CHILD = """
import json, sys
from pipeline.build import build
from pipeline.project import Project
from pipeline.stages import resample
configs = {"resample": resample.Config(refine=False)} if sys.argv[3:] == ["--no-refine"] else {}
reports = build(Project(sys.argv[1], sys.argv[2]), configs)
print(json.dumps([{"stage": r.stage, "written": len(r.written), "up_to_date": len(r.up_to_date),
                   "seconds": r.seconds, "details": r.details} for r in reports]))
"""


def _child_build(project: Path, scans: Path, *extra: str, code: Path | None = None) -> tuple[list[dict], float, float]:
    """(reports, wall seconds, peak RSS in MiB) of one build in a fresh process (its own rusage,
    from wait4, so earlier children of this process do not count); ``code``: run another checkout's
    ``pipeline`` (its root first on PYTHONPATH) instead of this one."""
    env = None
    if code is not None:  # `python -c` puts the working directory first on sys.path: run it there
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(code), os.environ.get("PYTHONPATH", "")])}
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(project.resolve()), str(scans.resolve()), *extra],
                            stdout=subprocess.PIPE, text=True, env=env, cwd=code)
    out = proc.stdout.read()
    proc.stdout.close()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"the build failed (exit {proc.returncode})")
    return json.loads(out.splitlines()[-1]), wall, usage.ru_maxrss / 1024  # ru_maxrss: KiB on Linux


def _layer_bytes(project: Path) -> dict[str, str]:
    return {str(p.relative_to(project)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(project.rglob("*.usd?"))}


def _compare_layers(here: Path, there: Path, label: str) -> list[Row]:
    """Rows: the largest differences between two projects' resample.usdc (points and lattice mm,
    linear colour), the subjects whose filled / mirrored masks differ, and identical files."""
    import numpy as np

    import pipeline.usd  # noqa: F401  (registers the schema plugin)
    from pipeline.usd.resample_layer import read_face_layer

    points = colours = lattice = 0.0
    masks = same = total = 0
    for a in sorted(here.glob("subjects/*/resample.usdc")):
        b = there / a.relative_to(here)
        fa, fb = read_face_layer(a), read_face_layer(b)
        points = max(points, float(np.abs(fa.points - fb.points).max()))
        colours = max(colours, float(np.abs(fa.colors.astype(np.float64) - fb.colors).max()))
        lattice = max(lattice, float(np.abs(fa.lattice_points - fb.lattice_points).max()))
        masks += not (np.array_equal(fa.filled, fb.filled) and np.array_equal(fa.mirrored_mask, fb.mirrored_mask))
        same += a.read_bytes() == b.read_bytes()
        total += 1
    return [Row("compare", f"resample.usdc vs {label}: max |d| points / lattice",
                f"{points:.1e} / {lattice:.1e} mm", ""),
            Row("compare", f"resample.usdc vs {label}: max |d| colour (linear)", f"{colours:.1e}", ""),
            Row("compare", f"resample.usdc vs {label}: faces with other filled masks / identical files",
                f"{masks} / {same} of {total}", "")]


def rows(argv: list[str] | None = None) -> list[Row]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=60, help="cohort size (default 60)")
    parser.add_argument("--keep", help="folder to keep the scans and project in (default: temporary)")
    parser.add_argument("--no-baseline", action="store_true", help="skip the --no-refine build beside it")
    parser.add_argument("--compare-with", type=Path, metavar="CHECKOUT",
                        help="also build the same scans with another checkout's code (e.g. the main branch) right "
                             "after the first build, and compare its resample.usdc values with this one's")
    args = parser.parse_args(argv)
    root = Path(args.keep or tempfile.mkdtemp(prefix="bench-build-"))
    half = args.count // 2
    write_cohort(root / "scans", CohortConfig(groups=(("female", args.count - half), ("male", half))),
                 RangeFinderConfig(pose_deg=COHORT_POSE_DEG))
    project = root / "project"
    first, first_wall, first_peak = _child_build(project, root / "scans")
    layers = _layer_bytes(project)
    other = None
    if args.compare_with:  # the same scans with the other code, next in time (the machine's load alike)
        other = _child_build(root / "project-compared", root / "scans", code=args.compare_with.resolve())
    second, second_wall, _ = _child_build(project, root / "scans")
    changed = sum(1 for k, v in _layer_bytes(project).items() if layers.get(k) != v)
    n = args.count
    by_stage = {r["stage"]: r for r in first}
    model = by_stage["pca"]["details"]["model.usdc"]
    filled = [v["filled_percent"] for v in by_stage["resample"]["details"].values()]
    out = [Row("build", f"{n} scans -> model.usdc, wall (fresh process)", f"{first_wall:.1f} s", "<= 90 s")]
    for stage in ("scan", "normalize", "resample"):
        seconds = by_stage[stage]["seconds"]
        out.append(Row(stage, f"stage seconds ({n} subjects)", f"{seconds:.2f} s = {seconds / n:.3f} s/scan",
                       "<= 0.5 s/scan" if stage == "resample" else ""))
    out.append(Row("pca", f"read {n} faces, fit, write model.usdc", f"{by_stage['pca']['seconds']:.2f} s", ""))
    out.append(Row("pca", "components kept (shape / texture)",
                   f"{model['shape_components']} / {model['texture_components']}", ""))
    out.append(Row("resample", "filled points per face (mean / max)",
                   f"{sum(filled) / len(filled):.2f} / {max(filled):.2f} %", "< 5 %"))
    out.append(Row("build", "peak resident memory (first build)", f"{first_peak:.0f} MiB", ""))
    written = sum(r["written"] for r in second)
    out.append(Row("rebuild", "second build, unchanged scans, wall", f"{second_wall:.2f} s", ""))
    out.append(Row("rebuild", "second / first build (wall)", f"{100 * second_wall / first_wall:.1f} %", "<= 5 %"))
    out.append(Row("rebuild", "second build: in-process stage seconds",
                   f"{sum(r['seconds'] for r in second):.2f} s", ""))
    out.append(Row("rebuild", "layers written / bytes changed", f"{written} / {changed}", "0 / 0"))
    if other is not None:
        reports, wall, peak = other
        seconds = {r["stage"]: r["seconds"] for r in reports}["resample"]
        label = args.compare_with.name
        out.append(Row("compare", f"{label}: {n} scans -> model.usdc, wall (fresh process)", f"{wall:.1f} s", ""))
        out.append(Row("compare", f"{label}: resample stage seconds",
                       f"{seconds:.2f} s = {seconds / n:.3f} s/scan", ""))
        out.append(Row("compare", f"{label}: peak resident memory", f"{peak:.0f} MiB", ""))
        out.append(Row("compare", "resample s/scan, this code / " + label,
                       f"{by_stage['resample']['seconds'] / seconds:.2f}", ""))
        out += _compare_layers(project, root / "project-compared", label)
    if not args.no_baseline:  # the same scans without dense refinement, side by side
        _, plain_wall, _ = _child_build(root / "project-no-refine", root / "scans", "--no-refine")
        out.append(Row("build", "--no-refine: wall (fresh process)", f"{plain_wall:.1f} s", ""))
        out.append(Row("build", "dense refinement's cost (default - --no-refine)",
                       f"{first_wall - plain_wall:.1f} s = {(first_wall - plain_wall) / n:.2f} s/scan", ""))
    return out


def main() -> None:
    print_table(rows(), title=__doc__.splitlines()[0])


if __name__ == "__main__":
    main()
