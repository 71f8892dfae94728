"""Reverse correlation (pipeline.model.revcorr, pipeline.render.revcorr): template recovery against
trial count and internal noise, and the cost of a stimulus; prints a table (not a test).

    python benchmarks/bench_revcorr.py [--dims 16 50] [--noise 0.5 1 2 4] [--seeds 10] [--size 256]
                                       [--renders 6] [--project DIR] [--mitsuba]

Recovery (issue 11 validity): for each number of noise dimensions (``--dims``; 16 = the demo
model's shape components) and internal-noise level (``--noise``, the SD of the observer's
internal noise in units of the SD of its template response to the stimulus noise, see
:func:`pipeline.model.revcorr.simulate_observer`), a simulated template observer answers 2,000
two-alternative shape-space trials (sigma 1 SD) with a seeded random template; the table gives
the Pearson correlation of the difference CI of the first 100, 200, 500, 1000, 2000 trials with the
template, the mean over ``--seeds`` (template, noise and observer seeds) and its minimum. Target:
>= 0.8 at 2,000 trials.

Cost: drawing 2,000 pairs and writing their table; the classification image of 2,000 answers;
and the fast render path per stimulus (synthesise + rasterise + PNG, ``--size``\\ :sup:`2`, median
of ``--renders``) on the 90,000-point layout: a model built from 8 synthetic subjects, or the
model of ``--project`` (a copy is used; nothing in it is changed), and an AU stimulus on the
project's first rig when it has one. With ``--project`` and
``--mitsuba``, the existing photoreal path for one stimulus too: the face layer, ``facestim rig
--no-eyes`` and a 256^2, 16 spp preview Mitsuba render (needs the project's fit.usdc).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from _table import Row, print_table  # also makes the repository root importable

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.model import revcorr as rc

TITLE = "bench_revcorr: classification-image recovery vs trials and internal noise; cost per stimulus"
COUNTS = (100, 200, 500, 1000, 2000)
TARGET = 0.8


def recovery(dims: int, internal_noise: float, seeds: int) -> dict[int, list[float]]:
    out: dict[int, list[float]] = {n: [] for n in COUNTS}
    for seed in range(seeds):
        stimuli = rc.make_stimuli("shape", np.zeros(dims), [f"shape_pc{i + 1}" for i in range(dims)], max(COUNTS),
                                  1.0, seed, pairs=True)
        template = np.random.default_rng(1000 + seed).standard_normal(dims)
        for n, r in rc.recovery_curve(stimuli, template, COUNTS, internal_noise, seed=2000 + seed).items():
            out[n].append(r)
    return out


def _project(folder: Path, source: Path | None) -> Path:
    if source is not None:
        shutil.copytree(source, folder / "project", ignore=shutil.ignore_patterns("renders", "revcorr", "stimuli"))
        return folder / "project"
    from pipeline.project import Project
    from pipeline.stages import pca as pca_stage
    from tests.synthetic_faces import write_synthetic_subjects

    write_synthetic_subjects(folder / "project", n_female=4, n_male=4, seed=0)
    pca_stage.run(Project(folder / "project"))
    return folder / "project"


def _mitsuba_path(project: Path, stimuli, size: int) -> list[Row]:
    """One stimulus through face.usdc -> rig -> Mitsuba (the existing path)."""
    from bench_render import stimulus_stage
    from pxr import Usd

    from pipeline.render import revcorr as study
    from pipeline.render.bridge import RenderOptions, render_stage
    from pipeline.stages import rig

    t0 = time.perf_counter()
    study.write_ci_face_layer(project, "rc_bench", stimuli, stimuli.vectors(0)[0], "revcorr bench stimulus 1")
    t1 = time.perf_counter()
    rig.run(project, "rc_bench", rig.Config(eyes=False), force=True)
    t2 = time.perf_counter()
    path = stimulus_stage(project / "faces" / "rc_bench", project / "faces" / "rc_bench" / "rig.usdc")
    render_stage(Usd.Stage.Open(str(path)), RenderOptions(width=size, height=size, spp=16))
    t3 = time.perf_counter()
    return [Row("revcorr", "existing path: face.usdc write", f"{t1 - t0:.2f} s"),
            Row("revcorr", "existing path: rig --no-eyes", f"{t2 - t1:.2f} s"),
            Row("revcorr", f"existing path: Mitsuba {size}^2 16 spp (incl. scene build)", f"{t3 - t2:.2f} s"),
            Row("revcorr", "existing path: per stimulus", f"{t3 - t0:.2f} s")]


def _median_render(source, stimuli, size: int, count: int, folder: Path) -> float:
    """Median seconds to render and write one stimulus (trials alternate plus / minus)."""
    from PIL import Image

    from pipeline.render import revcorr as study

    view = source.view(size)
    times = []
    for t in range(count):
        t0 = time.perf_counter()
        image = study.render_vector(source, stimuli.vectors(t % 2)[t], view)
        Image.fromarray(image).save(folder / f"stimulus{t}.png")
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def rows(argv=None) -> list[Row]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dims", type=int, nargs="+", default=[16, 50])
    parser.add_argument("--noise", type=float, nargs="+", default=[0.5, 1.0, 2.0, 4.0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--renders", type=int, default=6)
    parser.add_argument("--project", type=Path, help="a project with model.usdc (copied; default: synthetic)")
    parser.add_argument("--mitsuba", action="store_true", help="also time the face -> rig -> Mitsuba path")
    args = parser.parse_args(argv)
    out: list[Row] = []
    for dims in args.dims:
        for noise in args.noise:
            curve = recovery(dims, noise, args.seeds)
            text = "  ".join(f"{n}: {statistics.mean(v):.2f}" for n, v in curve.items())
            out.append(Row("revcorr", f"r(CI, template), k={dims}, internal noise {noise:g}", text))
            out.append(Row("revcorr", f"  min over {args.seeds} seeds at 2000 trials", f"{min(curve[2000]):.3f}",
                           f">= {TARGET}"))

    from pipeline.render import revcorr as study

    with tempfile.TemporaryDirectory() as tmp:
        project = _project(Path(tmp), args.project)
        t0 = time.perf_counter()
        stimuli = study.make_study(project, "shape", "average", 2000, seed=0, pairs=True)
        rc.write_stimulus_table(Path(tmp) / "table", stimuli)
        out.append(Row("revcorr", f"2000 pairs ({len(stimuli.labels)} dims): draw + write table",
                       f"{time.perf_counter() - t0:.2f} s"))
        answers = rc.simulate_observer(stimuli, np.ones(len(stimuli.labels)))
        t0 = time.perf_counter()
        rc.classification_image(stimuli, answers)
        out.append(Row("revcorr", "classification image of 2000 answers",
                       f"{1000 * (time.perf_counter() - t0):.1f} ms"))
        t0 = time.perf_counter()
        source = study.face_source(project, stimuli)
        source.view(args.size)
        out.append(Row("revcorr", "fast path: load model, framing", f"{time.perf_counter() - t0:.2f} s"))
        out.append(Row("revcorr", f"fast path: per stimulus {args.size}^2 (synthesise, rasterise, PNG)",
                       f"{_median_render(source, stimuli, args.size, args.renders, Path(tmp)):.3f} s"))
        rigs = sorted((project / "faces").glob("*/rig.usdc")) if (project / "faces").is_dir() else []
        if rigs:
            au = study.make_study(project, "au", rigs[0].parent.name, 10, pairs=True, expression="happiness")
            au_source = study.face_source(project, au)
            out.append(Row("revcorr", f"fast path: AU stimulus {args.size}^2 ({len(au.labels)} AUs, "
                           f"{au_source.faces.shape[0]} triangles)",
                           f"{_median_render(au_source, au, args.size, args.renders, Path(tmp)):.3f} s"))
        if args.mitsuba and args.project is not None:
            out += _mitsuba_path(project, stimuli, args.size)
    return out


def main() -> None:
    print_table(rows(), title=TITLE)


if __name__ == "__main__":
    main()
