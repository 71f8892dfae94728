"""Time the morphable model (PCA, model.usdc) and measure its compactness and generalisation;
prints a table (not a test).

    python benchmarks/bench_pca.py [--repeat 5] [--components 50]
    python benchmarks/bench_pca.py --project DIR     # a real project's subjects/*/resample.usdc

Without ``--project`` the faces are SYNTHETIC stand-ins (pipeline.model.synthesis.
synthetic_training_faces: 30 + 30 parametric face-like height fields in the default 90,000-point
layout, gradually decaying spectrum), so the compactness and leave-one-out figures describe
that stand-in, not real faces; the timings hold for any 60 x 90,000 data.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.geometry.layout import GridLayout
from pipeline.model.pca import components_for, fit_morphable_model, fit_pca, leave_one_out_rms
from pipeline.model.synthesis import synthetic_training_faces
from pipeline.stages import pca as pca_stage
from pipeline.usd.model_layer import read_model_layer, write_model_layer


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--project", help="project directory with subjects/*/resample.usdc (default: synthetic)")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--components", type=int, default=50, help="fixed count for the model.usdc write timing")
    args = parser.parse_args()

    rows = []
    if args.project:
        t = time.perf_counter()
        points, colors, layout, subjects, sex, age, *_ = pca_stage.load_faces(pca_stage.find_faces(args.project))
        rows.append(("data", f"project {args.project}: {len(subjects)} faces x {layout.n_points:,} points "
                             f"(read + checked in {time.perf_counter() - t:.2f} s)"))
    else:
        layout = GridLayout()
        points, colors, subjects, sex, age = synthetic_training_faces(layout)
        rows.append(("data", f"SYNTHETIC stand-in: {len(subjects)} faces x {layout.n_points:,} points "
                             "(synthetic_training_faces, seed 0)"))
    m = len(subjects)
    shape_data, texture_data = points.reshape(m, -1), colors.reshape(m, -1)

    first, median, shape = timed(lambda: fit_pca(shape_data, variance=None), args.repeat)
    rows.append(("shape PCA (Gram, all components)", f"{median:.3f} s median of {args.repeat} "
                                                     f"(first call {first:.3f} s)"))
    first, median, texture = timed(lambda: fit_pca(texture_data, variance=None), args.repeat)
    rows.append(("texture PCA", f"{median:.3f} s median (first call {first:.3f} s)"))
    first, median, _ = timed(lambda: np.linalg.svd(shape_data - shape_data.mean(0), full_matrices=False), 1)
    rows.append(("shape PCA by SVD (for comparison)", f"{median:.3f} s"))
    error = np.abs(shape.reconstruct(shape.coefficients) - shape_data).max()
    rows.append(("training reconstruction, all comps", f"max |error| {error:.2e} mm"))

    first, median, model = timed(lambda: fit_morphable_model(points, colors, layout, subjects, sex, age,
                                                             n_components=args.components), args.repeat)
    rows.append((f"morphable model ({args.components} + {args.components} comps)", f"{median:.3f} s median"))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.usdc"
        first, median, _ = timed(lambda: write_model_layer(path, model), args.repeat)
        size = path.stat().st_size / 1e6
        rows.append(("model.usdc write (validated, atomic)",
                     f"{median:.3f} s median (first {first:.3f} s), {size:.1f} MB, "
                     f"{model.shape.n_components} blend shapes + {model.texture.n_components} texture primvars"))
        first, median, _ = timed(lambda: read_model_layer(path), args.repeat)
        rows.append(("model.usdc read", f"{median:.3f} s median"))

    for what, pca, data, per, unit in (("shape", shape, shape_data, 3, "mm"),
                                       ("texture", texture, texture_data, 1, "RGB")):
        ev = pca.explained_variance_ratio
        need = components_for(pca.eigenvalues, pca.total_variance, (0.9, 0.95, 0.98))
        rows.append((f"{what} compactness, first 10 (%)", " ".join(f"{100 * c:.1f}" for c in np.cumsum(ev)[:10])))
        rows.append((f"{what} components for 90/95/98 %", " / ".join(str(need[s]) for s in (0.9, 0.95, 0.98))))
        t = time.perf_counter()
        loo = leave_one_out_rms(data, per=per)
        seconds = time.perf_counter() - t
        k98 = need[0.98]
        ks = sorted({1, 5, 10, 20, k98, loo.shape[1] - 1})
        text = ", ".join(f"k={k}: {loo[:, k].mean():.3f}" for k in ks if k < loo.shape[1])
        rows.append((f"{what} leave-one-out RMS ({unit})", f"{text} (mean over {m} folds; k=0 mean only: "
                                                         f"{loo[:, 0].mean():.3f}; {seconds:.2f} s)"))

    width = max(len(r[0]) for r in rows)
    print(f"{'measure':<{width}}  value")
    print(f"{'-' * width}  {'-' * 60}")
    for name, value in rows:
        print(f"{name:<{width}}  {value}")


if __name__ == "__main__":
    main()
