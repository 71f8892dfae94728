"""Time the morphable model (PCA, model.usdc) and measure its compactness and generalisation;
prints a table (not a test).

    python benchmarks/bench_pca.py [--repeat 5] [--components 50] [--detail]
    python benchmarks/bench_pca.py --project DIR     # a real project's subjects/*/resample.usdc

Without ``--project`` the faces are SYNTHETIC stand-ins (tests/synthetic_faces.py,
synthetic_training_faces: 30 + 30 parametric face-like height fields in the default 90,000-point
layout, gradually decaying spectrum), so the compactness and leave-one-out figures describe
that stand-in, not real faces; the timings hold for any 60 x 90,000 data.

``rows(argv)`` returns the figures (benchmarks/_table.py); target (issue 3): the PCA maths (shape
+ texture, the morphable model fit) <= 1 s. With a project's faces it also compares the texture
model with and without the eye-opening and filled-point mask (issue 7: PC shares, and each
component's energy inside the eye region, which the mask brings to 0). ``--detail`` also prints the cumulative variance of
the first 10 components and the leave-one-out RMS at several component counts.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from _table import Row, print_table  # also makes the repository root importable (tests/)

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.geometry.layout import GridLayout
from pipeline.model.pca import (TrainingSet, components_for, fit_morphable_model, fit_pca, leave_one_out_rms,
                                masked_texels)
from pipeline.project import RESAMPLE_LAYER, Project
from pipeline.stages import pca as pca_stage
from pipeline.usd.model_layer import read_model_layer, write_model_layer
from tests.synthetic_faces import synthetic_training_faces

TITLE = "bench_pca: morphable model (PCA, model.usdc) timings, compactness, generalisation"


def timed(fn, repeat: int):
    """(first-call seconds, median of ``repeat`` further calls, last result)."""
    t = time.perf_counter()
    result = fn()
    first = time.perf_counter() - t
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return first, statistics.median(times), result


def rows(argv: list[str] | None = None) -> list[Row]:
    """The PCA figures for the options in ``argv`` (default: the command line)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--project", help="project directory with subjects/*/resample.usdc (default: synthetic)")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--components", type=int, default=50, help="fixed count for the model.usdc write timing")
    parser.add_argument("--detail", action="store_true", help="also print the compactness and leave-one-out lists")
    args = parser.parse_args(argv)

    out, detail = [], []
    if args.project:
        t = time.perf_counter()
        project = Project(args.project)
        training = pca_stage.load_faces([project.resample_layer(s) for s in project.subject_ids(RESAMPLE_LAYER)])
        points, colors, layout, subjects = training.points, training.colors, training.layout, training.subjects
        seconds = time.perf_counter() - t
        out.append(Row("pca", f"data: project {args.project}", f"{len(subjects)} faces x {layout.n_points:,} points"))
        out.append(Row("pca", "data read + checked", f"{seconds:.2f} s"))
    else:
        layout = GridLayout()
        points, colors, subjects, sex, age = synthetic_training_faces(layout)
        training = TrainingSet(points, colors, layout, subjects, sex, age)
        out.append(Row("pca", "data: SYNTHETIC (synthetic_training_faces, seed 0)",
                       f"{len(subjects)} faces x {layout.n_points:,} points"))
    m = len(subjects)
    shape_data, texture_data = points.reshape(m, -1), colors.reshape(m, -1)
    of = f"median of {args.repeat}"

    first, median, shape = timed(lambda: fit_pca(shape_data, variance=None), args.repeat)
    out.append(Row("pca", f"shape PCA (Gram, all components), {of}", f"{median:.3f} s (first call {first:.3f} s)"))
    first, median, texture = timed(lambda: fit_pca(texture_data, variance=None), args.repeat)
    out.append(Row("pca", f"texture PCA, {of}", f"{median:.3f} s (first call {first:.3f} s)"))
    first, median, _ = timed(lambda: np.linalg.svd(shape_data - shape_data.mean(0), full_matrices=False), 1)
    out.append(Row("pca", "shape PCA by SVD (for comparison)", f"{median:.3f} s"))
    error = np.abs(shape.reconstruct(shape.coefficients) - shape_data).max()
    out.append(Row("pca", "training reconstruction, all comps: max |error|", f"{error:.2e} mm"))

    first, median, model = timed(lambda: fit_morphable_model(training, n_components=args.components), args.repeat)
    out.append(Row("pca", f"morphable model ({args.components} + {args.components} comps), {of}",
                   f"{median:.3f} s", "<= 1 s"))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.usdc"
        first, median, _ = timed(lambda: write_model_layer(path, model), args.repeat)
        size = path.stat().st_size / 1e6
        out.append(Row("pca", f"model.usdc write (validated, atomic), {of}", f"{median:.3f} s (first {first:.3f} s)"))
        out.append(Row("pca", f"model.usdc size ({model.shape.n_components} blend shapes + "
                              f"{model.texture.n_components} texture primvars)", f"{size:.1f} MB"))
        first, median, _ = timed(lambda: read_model_layer(path), args.repeat)
        out.append(Row("pca", f"model.usdc read, {of}", f"{median:.3f} s"))

    for what, pca, data, per, unit in (("shape", shape, shape_data, 3, "mm"),
                                       ("texture", texture, texture_data, 1, "RGB")):
        ev = pca.explained_variance_ratio
        need = components_for(pca.eigenvalues, pca.total_variance, (0.9, 0.95, 0.98))
        first10 = np.cumsum(ev)[:10]
        detail.append((f"{what} compactness, first 10 (%)", " ".join(f"{100 * c:.1f}" for c in first10)))
        out.append(Row("pca", f"{what} variance in the first {len(first10)} components", f"{100 * first10[-1]:.1f} %"))
        out.append(Row("pca", f"{what} components for 90 / 95 / 98 %",
                       " / ".join(str(need[s]) for s in (0.9, 0.95, 0.98))))
        t = time.perf_counter()
        loo = leave_one_out_rms(data, per=per)
        seconds = time.perf_counter() - t
        k98 = need[0.98]
        ks = sorted({1, 5, 10, 20, k98, loo.shape[1] - 1})
        text = ", ".join(f"k={k}: {loo[:, k].mean():.3f}" for k in ks if k < loo.shape[1])
        detail.append((f"{what} leave-one-out RMS ({unit})", f"{text} (mean over {m} folds; k=0 mean only: "
                                                             f"{loo[:, 0].mean():.3f}; {seconds:.2f} s)"))
        k = min(k98, loo.shape[1] - 1)
        out.append(Row("pca", f"{what} leave-one-out RMS, k={k} (98 %), {m} folds",
                       f"{loo[:, k].mean():.3f} {unit}"))
        out.append(Row("pca", f"{what} leave-one-out time, {m} folds", f"{seconds:.2f} s"))

    # texture without the eye openings and filled points (pca --texture-mask eyes, the default)
    eyes, masked = masked_texels(training, "eyes")
    if eyes.any() or masked.any():
        t = time.perf_counter()
        kept = fit_morphable_model(training, variance=None, scale="paper", mask="eyes").texture
        seconds = time.perf_counter() - t
        out.append(Row("pca", "texture mask: eye region; filled values imputed",
                       f"{int(eyes.sum()):,} points ({100 * eyes.mean():.1f} %); {int(masked.sum() - m * eyes.sum()):,}"))
        for label, model in (("none", texture), ("eyes", kept)):
            ev = 100 * model.explained_variance_ratio
            energy = [float((c.reshape(-1, 3)[eyes] ** 2).sum()) for c in model.components[:3]]
            out.append(Row("pca", f"texture PC1 / PC2 / PC3 share, --texture-mask {label}",
                           f"{ev[0]:.1f} / {ev[1]:.1f} / {ev[2]:.1f} %"))
            out.append(Row("pca", f"eye-region share of PC1 / PC2 / PC3 energy, --texture-mask {label}",
                           " / ".join(f"{e:.2g}" for e in energy)))
        out.append(Row("pca", "masked texture fit (all components, shape included)", f"{seconds:.2f} s"))
    else:
        out.append(Row("pca", "texture mask", "no eye corners or filled points in these faces: nothing masked"))

    if args.detail:
        width = max(len(name) for name, _ in detail)
        print(f"{'measure':<{width}}  value")
        print(f"{'-' * width}  {'-' * 60}")
        for name, value in detail:
            print(f"{name:<{width}}  {value}")
        print()
    return out


def main() -> None:
    print_table(rows(), title=TITLE)


if __name__ == "__main__":
    main()
