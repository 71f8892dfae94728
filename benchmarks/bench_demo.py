"""The whole demo (README's main command) on a clean project, and its split.

Target (issue 10): `facestim demo --project DIR` -- cohort, virtual scans, build, figures, fit, the
two rigs and the 84 demo renders (EXR + PNG, manifest, contact sheet) -- <= 15 min on this 2-core
machine. The demo runs in a fresh Python process (as a user runs it); the split comes from its own
log line ("demo finished in ... (cohort ..., build ..., figures ..., rigs ..., renders ...)") and
the per-image cost from the batch summary. A second run over the finished project is timed too
(everything up to date: nothing is rendered again).

Usage: .venv/bin/python benchmarks/bench_demo.py [--women 30 --men 30] [--keep DIR] [--no-rerun]
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _table import ROOT, Row, print_table


def _run(project: Path, extra: list[str]) -> tuple[float, str]:
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "-q", "-v", "demo", "--project", str(project),
                           *extra], cwd=ROOT, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode:
        raise SystemExit(f"demo failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return seconds, done.stderr


def rows(argv=None) -> list[Row]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--women", type=int, default=30)
    parser.add_argument("--men", type=int, default=30)
    parser.add_argument("--keep", help="project folder to keep (default: a temporary one, removed)")
    parser.add_argument("--no-rerun", action="store_true", help="skip the second, up-to-date run")
    args = parser.parse_args(argv)
    temp = None if args.keep else tempfile.mkdtemp(prefix="facestim-demo-")
    project = Path(args.keep or temp) / "demo"
    cohort = ["--women", str(args.women), "--men", str(args.men)]
    try:
        wall, log = _run(project, cohort)
        out = [Row("demo", f"whole demo, clean project ({args.women + args.men} subjects)", f"{wall:.0f} s",
                   "<= 900 s")]
        split = re.search(r"demo finished in [\d.]+ s \(([^)]*)\)", log)
        for part in (split.group(1).split(", ") if split else []):
            name, seconds = part.rsplit(" ", 2)[0], part.rsplit(" ", 2)[1]
            out.append(Row("demo", f"  {name}", f"{float(seconds):.1f} s"))
        summary = re.search(r"demo: (\d+) rendered, (\d+) up to date in ([\d.]+) s, ([\d.]+) s per image", log)
        if summary:
            n, seconds, per = int(summary.group(1)), float(summary.group(3)), float(summary.group(4))
            out.append(Row("demo", "images rendered", f"{n}"))
            out.append(Row("demo", "batch seconds per image (plan, render, write)", f"{seconds / max(n, 1):.2f} s"))
            out.append(Row("demo", "worker seconds per image (compose + mi.render)", f"{per:.2f} s"))
        renders = project / "renders" / "demo"
        out.append(Row("demo", "files in renders/demo", f"{sum(1 for _ in renders.iterdir())}"))
        if not args.no_rerun:
            again, log = _run(project, cohort)
            out.append(Row("demo", "second run, unchanged project", f"{again:.0f} s"))
        return out
    finally:
        if temp:
            shutil.rmtree(temp, ignore_errors=True)


def main() -> None:
    print_table(rows(), title="facestim demo (fresh process, clean project)")


if __name__ == "__main__":
    main()
