"""How the shape model depends on the sizing of the faces (pca --scale metric | paper | procrustes);
prints a table (not a test).

    python benchmarks/bench_scale.py                    # builds a 60-subject cohort in a temp folder
    python benchmarks/bench_scale.py --project DIR      # a built project (subjects/*/resample.usdc)
    python benchmarks/bench_scale.py --count 8 --keep DIR

For each choice (pipeline.model.pca.sized_shapes, the code the pca stage runs) the full shape PCA of
the faces is fitted and reported: PC1's share of the shape variance, the Pearson correlation of the
faces' PC1 coefficients with their true centroid size (mm) and with their true mouth width (mm,
before normalisation), the point-biserial correlation with sex (female 0, male 1), the number of
components that reach 98 % of the variance, and the share of the variance along the pure scale
mode (the unit vector of the mean shape about the frame's origin: uniform scaling). Correlations
are signed; a component's sign is the model's convention (the farthest face is positive), so
compare magnitudes across choices. Also: the faces' outer-canthal widths (mm) as the model sees
them, and the Procrustes iterations. Needs faces with normalize.usda layers of known units (the
default cohort's are mm). The default cohort takes a few minutes to generate and build.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from _table import Row, print_table  # also makes the repository root importable

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.model.pca import SCALES, components_for, fit_pca, sized_shapes
from pipeline.project import RESAMPLE_LAYER, Project
from pipeline.stages import pca as pca_stage
from pipeline.usd.normalize_layer import read_normalization

TITLE = "bench_scale: shape PC1 and compactness by --scale (metric, paper, procrustes)"


def build_cohort(root: Path, count: int) -> Project:
    """Generate ``count`` default-cohort subjects (half women) with the demo's range finder and
    build them into ``root/project``; returns the project."""
    from pipeline.build import build
    from pipeline.cohort.config import COHORT_POSE_DEG, CohortConfig, RangeFinderConfig
    from pipeline.cohort.writer import write_cohort

    half = count // 2
    write_cohort(root / "scans", CohortConfig(groups=(("female", count - half), ("male", half))),
                 RangeFinderConfig(pose_deg=COHORT_POSE_DEG))
    project = Project(root / "project", root / "scans")
    build(project)
    return project


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3 or np.ptp(a[ok]) == 0 or np.ptp(b[ok]) == 0:
        return float("nan")
    return float(np.corrcoef(a[ok], b[ok])[0, 1])


def _ocw(lattice_names, lattices: np.ndarray) -> np.ndarray | None:
    """(M,) outer-canthal widths of per-face lattices (their units), None without the corners."""
    names = list(lattice_names)
    if "eye:eye_outer_r" not in names or "eye:eye_outer_l" not in names:
        return None
    r, l = names.index("eye:eye_outer_r"), names.index("eye:eye_outer_l")
    return np.linalg.norm(lattices[:, l] - lattices[:, r], axis=1)


def rows(argv: list[str] | None = None) -> list[Row]:
    """The sizing figures for the options in ``argv`` (default: the command line)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--project", help="built project directory (default: build a cohort in a temp folder)")
    parser.add_argument("--count", type=int, default=60, help="cohort size when building one (default 60)")
    parser.add_argument("--keep", help="folder to build the cohort in and keep (default: temporary)")
    args = parser.parse_args(argv)

    out: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as tmp:
        if args.project:
            project = Project(args.project)
            source = f"project {args.project}"
        else:
            t = time.perf_counter()
            project = build_cohort(Path(args.keep or tmp), args.count)
            source = f"default cohort, {args.count} subjects, built in {time.perf_counter() - t:.0f} s"
        ids = project.subject_ids(RESAMPLE_LAYER)
        t = time.perf_counter()
        training = pca_stage.load_training(project, ids, "procrustes")   # reads the scales, refuses nothing
        records = [read_normalization(project.normalize_layer(s), project.scan_layer(s))
                   if project.normalize_layer(s).is_file() else None for s in ids]
        seconds = time.perf_counter() - t
    m = len(ids)
    out.append(Row("scale", f"data: {source}", f"{m} faces x {training.layout.n_points:,} points"))
    out.append(Row("scale", "faces + normalisation scales read", f"{seconds:.2f} s"))
    if not training.size_known.all():
        unknown = [s for s, k in zip(ids, training.size_known) if not k]
        out.append(Row("scale", "faces of unknown units (no true size; left out of metric)", ", ".join(unknown)))
        return out

    male = np.array([{"female": 0.0, "male": 1.0}.get(s, np.nan) for s in training.sex])
    mouth = np.array([r.mouth_width if r is not None else np.nan for r in records])
    true_size = sized_shapes(training, "metric").centroid_sizes
    out.append(Row("scale", "true centroid size, mean (range)",
                   f"{true_size.mean():,.0f} mm ({true_size.min():,.0f}-{true_size.max():,.0f}); "
                   f"RMS radius {true_size.mean() / np.sqrt(training.layout.n_points):.1f} mm"))
    for scale in SCALES:
        t = time.perf_counter()
        sized = sized_shapes(training, scale)
        data = sized.points.reshape(m, -1)
        pca = fit_pca(data, variance=None)
        seconds = time.perf_counter() - t
        pc1 = pca.coefficients[:, 0]
        need = components_for(pca.eigenvalues, pca.total_variance, (0.98,))[0.98]
        direction = pca.mean / np.linalg.norm(pca.mean)
        scale_share = float(np.var((data - pca.mean) @ direction, ddof=1) / pca.total_variance)
        out.append(Row(scale, "shape PC1 share of the variance", f"{100 * pca.explained_variance_ratio[0]:.1f} %"))
        out.append(Row(scale, "PC1 r with true centroid size", f"{_corr(pc1, true_size):+.2f}"))
        out.append(Row(scale, "PC1 r with true mouth width", f"{_corr(pc1, mouth):+.2f}"))
        out.append(Row(scale, "PC1 r with sex (point-biserial, male = 1)", f"{_corr(pc1, male):+.2f}"))
        out.append(Row(scale, "components for 98 %", f"{need}"))
        out.append(Row(scale, "variance along the pure scale mode", f"{100 * scale_share:.1f} %"))
        if scale == "paper":
            ocw = _ocw(training.lattice_names, training.face_lattice_points)
        elif scale == "metric":
            ocw = _ocw(training.lattice_names, training.face_lattice_points / training.normalize_scale[:, None, None])
        else:
            ocw = None
            out.append(Row(scale, "Procrustes iterations; aligned centroid sizes",
                           f"{sized.procrustes.iterations}; {centroid_size_range(sized.points)}"))
        if ocw is not None:
            out.append(Row(scale, "outer-canthal width, range", f"{ocw.min():.1f}-{ocw.max():.1f} mm"))
        out.append(Row(scale, "sizing + full shape PCA", f"{seconds:.2f} s"))
    return out


def centroid_size_range(points: np.ndarray) -> str:
    from pipeline.model.pca import centroid_size

    sizes = centroid_size(points)
    return f"{sizes.min():.12f}-{sizes.max():.12f}"


def main() -> None:
    print_table(rows(), title=TITLE)


if __name__ == "__main__":
    main()
