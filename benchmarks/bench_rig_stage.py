"""Rig stage per identity (issue 8's target: rig <= 10 s per identity): the stage's seconds and
its eye fit's; prints a table.

    .venv/bin/python benchmarks/bench_rig_stage.py [--count 4] [--seed 0] [--model PATH] [--keep DIR]

A default cohort of ``count`` subjects (half women, half men, cohort ``seed``, 256^2 textures) is
built (scan -> pca) and the fit stage run (neither timed); then each subject and the two average
faces (``facestim face`` averages) are rigged with the stage's defaults (forced; anatomical eyes,
1024^2 texture; ``--model``: another generic model folder). Per face: the stage's seconds, the
eye fit's seconds within it (:func:`pipeline.model.eye_socket.fit_rig_eyes`: lid conform and AU
offset correction over every checked gaze and lid pose) and the number of those poses; then the
mean over the faces.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from _table import Row, print_table

from pipeline.build import build
from pipeline.cohort.config import CohortConfig
from pipeline.cohort.writer import write_cohort
from pipeline.project import Project
from pipeline.stages import face, fit, rig

TARGET = "<= 10 s"


def rows(argv: list[str] | None = None) -> list[Row]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=4, help="cohort size (default 4)")
    parser.add_argument("--seed", type=int, default=0, help="cohort seed (default 0)")
    parser.add_argument("--model", help="generic model folder (default: the CC0 one)")
    parser.add_argument("--keep", help="folder to keep the scans and project in (default: temporary)")
    args = parser.parse_args(argv)
    root = Path(args.keep or tempfile.mkdtemp(prefix="bench-rig-stage-"))
    half = args.count // 2
    if not (root / "scans").is_dir():
        write_cohort(root / "scans", CohortConfig(groups=(("female", args.count - half), ("male", half)),
                                                  texture_size=256, seed=args.seed))
    project = Project(root / "project", root / "scans")
    build(project)
    fit.run(project, fit.Config(model=args.model))
    names = project.subject_ids("resample.usdc")
    for sex in ("female", "male"):
        face.average(project, f"average_{sex}", sex=sex)
        names.append(f"average_{sex}")
    out, totals, eyes = [], [], []
    for name in names:
        report = rig.run(project, name, rig.Config(model=args.model), force=True)
        details = report.details[str(project.rig_layer(name))]
        totals.append(details["seconds"])
        eyes.append(details["eye_seconds"])
        out.append(Row(f"rig {name}", "stage seconds / eye fit seconds (poses)",
                       f"{details['seconds']:.1f} / {details['eye_seconds']:.1f} s ({details['eye_poses']})", TARGET))
    out.append(Row("rig", f"mean over {len(names)} faces: stage / eye fit",
                   f"{statistics.mean(totals):.1f} / {statistics.mean(eyes):.1f} s", TARGET))
    return out


def main() -> None:
    print_table(rows(), title=__doc__.splitlines()[0])


if __name__ == "__main__":
    main()
