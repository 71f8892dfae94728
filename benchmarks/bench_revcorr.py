"""Reverse correlation (pipeline.model.revcorr, pipeline.render.revcorr): template recovery against
trial count and internal noise, and the cost of a stimulus; prints a table (not a test).

    python benchmarks/bench_revcorr.py [--dims 16 50] [--noise 0.5 1 2 4] [--seeds 10] [--size 256]
                                       [--renders 6] [--project DIR] [--mitsuba]
                                       [--dynamic-aus 6 12] [--dynamic-noise 1 2] [--dynamic-clips 2]
                                       [--no-static]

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

Dynamic (AU time curves, :func:`pipeline.model.revcorr.make_pulse_stimuli` and the ``bins`` kind):
2,000 two-alternative trials of 1 s clips at 12 fps (13 frames), 4 time bins, ``--dynamic-aus``
AUs around a neutral base (bins kind: around weight 0.5, sigma 0.25, so the noise is not clipped
away); templates: ``random`` (N(0, 1) per AU x bin, seeded) and ``smile`` (the first AU x 2 in
bins 1-3, the second x 0.7 in bins 2-3, the third x -0.5 in bins 0-1, as AU12 / AU06 / AU04);
internal noise ``--dynamic-noise`` in units of the template response's SD over the trials; every
CI method (difference, regression, whitened); mean over ``--seeds`` and the minimum at 2,000 trials. Cost: the scene build and the
seconds per trial (a pair of 13-frame clips, render + MP4) at ``--size``, 8 spp preview, through
the stimulus stage and Mitsuba (:class:`pipeline.render.revcorr.ClipRenderer`), on the project's
first rig or the generic test rig, ``--dynamic-clips`` trials.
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


DYNAMIC_FRAMES, DYNAMIC_BINS, DYNAMIC_FPS = 13, 4, "12"


def dynamic_template(kind: str, m: int, seed: int) -> np.ndarray:
    """(DYNAMIC_BINS * m,) a planted AU x time template (module docstring)."""
    if kind == "random":
        return np.random.default_rng(1000 + seed).standard_normal(DYNAMIC_BINS * m)
    t = np.zeros((DYNAMIC_BINS, m))
    t[1:, 0], t[2:, 1], t[:2, 2] = 1.0, 0.7, -0.5
    return t.ravel()


def dynamic_recovery(kind: str, m: int, template: str, internal_noise: float, seeds: int,
                     method: str) -> dict[int, list[float]]:
    out: dict[int, list[float]] = {n: [] for n in COUNTS}
    tokens = [f"AU{i + 1:02d}" for i in range(m)]
    for seed in range(seeds):
        if kind == "pulses":
            stimuli = rc.make_pulse_stimuli(tokens, np.zeros((DYNAMIC_FRAMES, m)), DYNAMIC_BINS, max(COUNTS), seed,
                                            True, DYNAMIC_FPS)
        else:
            stimuli = rc.make_dynamic_stimuli(tokens, np.full((DYNAMIC_FRAMES, m), 0.5), DYNAMIC_BINS, max(COUNTS),
                                              0.25, seed, True, DYNAMIC_FPS)
        counts = [n for n in COUNTS if method != "regression" or n > DYNAMIC_BINS * m + 1]
        curve = rc.recovery_curve(stimuli, dynamic_template(template, m, seed), counts, internal_noise,
                                  seed=2000 + seed, method=method)
        for n, r in curve.items():
            out[n].append(r)
    return {n: v for n, v in out.items() if v}


def dynamic_rows(args) -> list[Row]:
    out = []
    for m in args.dynamic_aus:
        for kind in ("pulses", "bins"):
            for template in ("smile", "random"):
                for noise in args.dynamic_noise:
                    for method in rc.METHODS:
                        curve = dynamic_recovery(kind, m, template, noise, args.seeds, method)
                        text = "  ".join(f"{n}: {statistics.mean(v):.2f}" for n, v in curve.items())
                        out.append(Row("revcorr dynamic", f"{kind}, {m} AUs x {DYNAMIC_BINS} bins, {template}, "
                                       f"internal noise {noise:g}, {method}", text))
                        out.append(Row("revcorr dynamic", f"  min over {args.seeds} seeds at 2000 trials",
                                       f"{min(curve[2000]):.3f}  (seeds: "
                                       + " ".join(f"{r:.2f}" for r in curve[2000]) + ")", f">= {TARGET}"))
    return out


def dynamic_cost(project: Path, size: int, clips: int) -> list[Row]:
    """Scene build and seconds per trial of a dynamic study on the project's first rig."""
    from pipeline.render import revcorr as study
    from pipeline.usd.rig_layer import read_rig_layer

    rigs = sorted((project / "faces").glob("*/rig.usdc")) if (project / "faces").is_dir() else []
    if not rigs:
        from tests.stimulus_rigs import make_rigs

        make_rigs(project)
        rigs = sorted((project / "faces").glob("*/rig.usdc"))
    base = rigs[0].parent.name
    stimuli = study.make_dynamic_study(project, base, clips, seed=0, pairs=True,
                                       aus=["AU01", "AU02", "AU04", "AU06", "AU12", "AU26"])
    report = study.write_dynamic_study(project, "bench_dynamic", stimuli, size, study.DYNAMIC_SPP, ("mp4",),
                                       force=True)
    vertices = read_rig_layer(rigs[0]).head.n_vertices
    return [Row("revcorr dynamic", f"clips on {base} ({vertices} vertices): Mitsuba scene build",
                f"{report.build_seconds:.2f} s"),
            Row("revcorr dynamic", f"per trial: 2 clips x {stimuli.n_frames} frames {size}^2 {study.DYNAMIC_SPP} spp "
                f"preview + MP4 (mean of {clips})", f"{report.seconds_per_trial:.2f} s"),
            Row("revcorr dynamic", "per frame", f"{report.seconds_per_trial / (2 * stimuli.n_frames):.3f} s")]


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
    parser.add_argument("--dynamic-aus", type=int, nargs="+", default=[6, 12], help="AUs of the dynamic studies")
    parser.add_argument("--dynamic-noise", type=float, nargs="+", default=[1.0, 2.0])
    parser.add_argument("--dynamic-clips", type=int, default=2, help="trials rendered for the dynamic cost")
    parser.add_argument("--no-static", action="store_true", help="only the dynamic section")
    args = parser.parse_args(argv)
    out: list[Row] = dynamic_rows(args)
    if args.no_static:
        with tempfile.TemporaryDirectory() as tmp:
            project = Path(tmp) / "project"
            if args.project is not None:
                shutil.copytree(args.project / "faces", project / "faces")
            return out + (dynamic_cost(project, args.size, args.dynamic_clips) if args.dynamic_clips else [])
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
        if args.dynamic_clips:
            out += dynamic_cost(project, args.size, args.dynamic_clips)
    return out


def main() -> None:
    print_table(rows(), title=TITLE)


if __name__ == "__main__":
    main()
